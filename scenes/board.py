"""The boards (SPEC 4), one definition for the scene, the renderer and the detectors: the
chessboard (Board) and the ChArUco board (CharucoBoard: the same chessboard with an ArUco marker
in every white square, OpenCV's cv2.aruco.CharucoBoard layout).

Board frame and corner ids (fixed for every stage and both kinds): nx = squares[0] - 1 inner
corners along X, ny = squares[1] - 1 along Y; corner k = j*nx + i is at (i*square_mm,
j*square_mm, 0). The square diagonally before corner 0 (x in [-s, 0], y in [-s, 0]) is black, and
a one-square white border surrounds the squares. The camera sees the board's -Z side (the board
normal +Z points away from the lens).

ChArUco: OpenCV's board frame is ours moved by one square: its chessboard corner id k lies at
((i+1) s, (j+1) s) with the same k = j*nx + i, its square (0, 0) (ours: the square before corner
0) is black, its axes are ours (x along the columns of its drawn image, y down its rows, seen
from -Z as ours). So OpenCV's ChArUco corner ids are our ids, unchanged. Square (p, q) (p = 0
the column before corner 0) is white where p + q is odd and holds marker id = the number of
white squares before it in row-major order (q outer), the marker centred in it with side
marker_ratio * s, its (bits + 2) x (bits + 2) cells (one-cell black border) with cell row 0 at
the square's lowest Y. tests/test_charuco.py checks this against cv2.aruco's drawing and
against cv2.aruco's detector on renders.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class Board:
    """The chessboard: squares (columns, rows), square size, radiances. Frame in the module docstring."""

    squares: tuple
    square_mm: float
    white: float = 0.9
    black: float = 0.1

    kind = "chessboard"

    @property
    def inner(self) -> tuple:
        return (self.squares[0] - 1, self.squares[1] - 1)

    @property
    def n_corners(self) -> int:
        return self.inner[0] * self.inner[1]

    def corners_board(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame (mm), id k = j*nx + i."""
        nx, ny = self.inner
        j, i = np.divmod(np.arange(nx * ny), nx)
        return np.stack([i * self.square_mm, j * self.square_mm, np.zeros(nx * ny)], axis=-1)

    @property
    def extent(self) -> tuple:
        """(x0, x1, y0, y1) mm of the whole board including its one-square white border."""
        s = self.square_mm
        return (-2 * s, (self.squares[0] - 0) * s, -2 * s, (self.squares[1] - 0) * s)

    @property
    def centre(self) -> np.ndarray:
        x0, x1, y0, y1 = self.extent
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])

    def texture(self) -> np.ndarray:
        """(rows, cols) radiance texture, one texel per square plus the border; row 0 at the lowest Y."""
        sx, sy = self.squares
        tex = np.full((sy + 2, sx + 2), self.white)
        q, p = np.mgrid[0:sy, 0:sx]
        tex[1:-1, 1:-1] = np.where((p + q) % 2 == 0, self.black, self.white)
        return tex

    def radiance_at(self, x, y) -> np.ndarray:
        """Radiance at board points (x, y) mm from the geometry (not the texture); NaN off the board."""
        s = self.square_mm
        x0, x1, y0, y1 = self.extent
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        p = np.floor(np.where(inside, x, 0.0) / s).astype(np.int64) + 1   # square column; 0: before corner 0
        q = np.floor(np.where(inside, y, 0.0) / s).astype(np.int64) + 1
        in_squares = (p >= 0) & (p < self.squares[0]) & (q >= 0) & (q < self.squares[1])
        val = np.where(in_squares & ((p + q) % 2 == 0), self.black, self.white)
        return np.where(inside, val, np.nan)


MAX_TEXELS_PER_SQUARE = 400


@dataclass(frozen=True)
class CharucoBoard(Board):
    """The ChArUco board: the chessboard plus a marker of `dictionary` (a cv2.aruco predefined
    dictionary name) in every white square, side marker_ratio * square_mm. Frame and ids as the
    chessboard's (module docstring); ValueError for a dictionary or layout that cannot be drawn."""

    dictionary: str = "DICT_5X5_1000"
    marker_ratio: float = 0.75

    kind = "charuco"

    def __post_init__(self):
        import cv2

        if not (isinstance(self.dictionary, str) and self.dictionary.startswith("DICT_")
                and isinstance(getattr(cv2.aruco, self.dictionary, None), int)):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (a cv2.aruco name such as DICT_5X5_1000)")
        if not 0 < self.marker_ratio < 1:
            raise ValueError(f"marker_ratio must lie in (0, 1), got {self.marker_ratio!r}")
        n = self.n_markers
        size = len(self.aruco_dictionary().bytesList)
        if n > size:
            raise ValueError(f"{self.squares[0]} x {self.squares[1]} squares need {n} markers; {self.dictionary} "
                             f"holds {size}")
        self.texels_per_square       # raises if the marker's cells cannot be drawn exactly

    @property
    def n_markers(self) -> int:
        return (self.squares[0] * self.squares[1]) // 2

    @property
    def marker_mm(self) -> float:
        return self.marker_ratio * self.square_mm

    @property
    def margin(self) -> float:
        """White margin between a marker and its square's sides, in squares: the clean X junction
        around each corner reaches this far along the board axes."""
        return (1.0 - self.marker_ratio) / 2

    def aruco_dictionary(self):
        import cv2

        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """The same board as cv2.aruco.CharucoBoard (OpenCV's frame: ours moved by one square)."""
        import cv2

        return cv2.aruco.CharucoBoard(tuple(int(v) for v in self.squares), float(self.square_mm),
                                      float(self.marker_mm), self.aruco_dictionary())

    @property
    def cells(self) -> int:
        """Cells across a marker: its bits plus the one-cell black border."""
        return int(self.aruco_dictionary().markerSize) + 2

    @property
    def texels_per_square(self) -> int:
        """Smallest texels per square at which every marker cell and the margin are whole texels."""
        c = self.cells
        for S in range(c, MAX_TEXELS_PER_SQUARE + 1, c):
            for k in range(1, S // c + 1):
                if abs(k * c - self.marker_ratio * S) < 1e-9 * S and (S - k * c) % 2 == 0:
                    return S
        raise ValueError(f"marker_ratio {self.marker_ratio!r} with {c} cells per marker needs more than "
                         f"{MAX_TEXELS_PER_SQUARE} texels per square to draw exactly (use e.g. 0.5, 0.6, 0.75)")

    def marker_ids(self) -> np.ndarray:
        """(sy, sx) marker id of each square (p along X, q along Y), -1 on the black squares."""
        sx, sy = self.squares
        q, p = np.mgrid[0:sy, 0:sx]
        white = (p + q) % 2 == 1
        ids = np.cumsum(white.ravel()).reshape(sy, sx) - 1
        return np.where(white, ids, -1)

    def marker_cells(self) -> np.ndarray:
        """(n_markers, cells, cells) bool, True where a marker cell is white; row = cell along Y."""
        return _marker_cells(self.dictionary, self.n_markers)

    def texture(self) -> np.ndarray:
        """(rows, cols) radiance texture drawn by cv2.aruco (CharucoBoard.generateImage),
        texels_per_square texels a square, plus the one-square white border; row 0 at the lowest Y."""
        S = self.texels_per_square
        sx, sy = self.squares
        img = self.cv_board().generateImage((sx * S, sy * S), marginSize=0, borderBits=1)
        tex = np.full(((sy + 2) * S, (sx + 2) * S), self.white)
        tex[S:-S, S:-S] = np.where(img > 127, self.white, self.black)
        return tex

    def radiance_at(self, x, y) -> np.ndarray:
        """Radiance at board points (x, y) mm from the geometry (square indices, marker cells), not
        the texture; NaN off the board."""
        base = super().radiance_at(x, y)
        s = self.square_mm
        sx, sy = self.squares
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        fx = np.where(np.isfinite(x), x, 0.0) / s + 1.0          # square coordinates, 0 at the square before corner 0
        fy = np.where(np.isfinite(y), y, 0.0) / s + 1.0
        p, q = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        in_sq = (p >= 0) & (p < sx) & (q >= 0) & (q < sy) & np.isfinite(base)
        mid = self.marker_ids()[np.clip(q, 0, sy - 1), np.clip(p, 0, sx - 1)]
        c = self.cells
        a = (fx - p - self.margin) / self.marker_ratio * c            # cell coordinates inside the marker
        b = (fy - q - self.margin) / self.marker_ratio * c
        in_marker = in_sq & (mid >= 0) & (a >= 0) & (a < c) & (b >= 0) & (b < c)
        ca = np.clip(np.floor(np.where(in_marker, a, 0)).astype(np.int64), 0, c - 1)
        cb = np.clip(np.floor(np.where(in_marker, b, 0)).astype(np.int64), 0, c - 1)
        cells = self.marker_cells()
        bit = cells[np.clip(mid, 0, None), cb, ca]
        return np.where(in_marker, np.where(bit, self.white, self.black), base)


@lru_cache(maxsize=8)
def _marker_cells(dictionary: str, n: int) -> np.ndarray:
    """cv2.aruco's cells of markers 0..n-1 (one cell per bit, one-cell border), white = True."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    c = int(d.markerSize) + 2
    cells = np.stack([cv2.aruco.generateImageMarker(d, m, c, borderBits=1) > 127 for m in range(n)])
    cells.setflags(write=False)
    return cells
