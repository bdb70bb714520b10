"""The chessboard (SPEC 4), one definition for the scene, the renderer and the detectors.

Board frame and corner ids (fixed for every stage): nx = squares[0] - 1 inner corners along
X, ny = squares[1] - 1 along Y; corner k = j*nx + i is at (i*square_mm, j*square_mm, 0). The
square diagonally before corner 0 (x in [-s, 0], y in [-s, 0]) is black, and a one-square
white border surrounds the squares. The camera sees the board's -Z side (the board normal
+Z points away from the lens).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Board:
    """The chessboard: squares (columns, rows), square size, radiances. Frame in the module docstring."""

    squares: tuple
    square_mm: float
    white: float = 0.9
    black: float = 0.1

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
