"""Chessboard corner detection for hyper-hemispherical images (SPEC 6; issue 4).

Two modes:

- blind: find the board with no knowledge of the truth. OpenCV's findChessboardCornersSB
  first (exhaustive + accuracy), then fallbacks where it fails (2x upsampling for small
  squares, local contrast normalisation, the classic findChessboardCorners). The grid is
  then given the board's ids (orientation, below), checked, and refined to subpixel.
- seeded: start from given positions (the truth plus a random offset of seed_offset_px in a
  random direction) and refine them the same way: separates detector error from model error.

Ids are those of the board frame (fixed for the project): inner corners nx along X, ny along
Y, id k = j*nx + i at (i*s, j*s, 0); the square diagonally before corner 0 is black; a
one-square white border surrounds the squares. The board's +z axis points away from the
camera (OpenCV's convention: a frontal board has R = I; scenes.poses poses it so), so the
image of the board frame is right-handed in (u, v): cross(dP/di, dP/dj) > 0 everywhere, past
90 degrees too, since every lens here maps directions to the image without a mirror. A found
grid is oriented in two steps: (1) mirror its i axis if its handedness is wrong; (2) choose
between the grid and its half-turn from the colours of the squares (square (a, b), between
corners a-1..a and b-1..b, is black iff a + b is even), each square judged against its
neighbours so that shading and vignetting do not matter. A board with nx + ny even looks the
same after a half-turn (any real 9 x 7-square board): its ids are then fixed by an image
convention (corner 0 at the end of the grid's diagonal nearer the top-left) and the report
says so; ids are then consistent up to that half-turn, which maps the board's corners onto
themselves and so leaves a calibration unchanged. A grid whose colours or handedness cannot
be read is rejected, as is a grid that continues past its outer corners (a larger board than
the one given) or one whose rows jump.

Subpixel refinement: cv2.cornerSubPix per corner with a window that follows the local
spacing (a fixed fraction of the distance to the nearest grid neighbour), since the scale
changes 4:1 inside one HH image; then the edge-model fit of harness.subpix (the corner's two
board lines as curved edges with a symmetric profile, fitted to the pixels within 0.75 of a
square), which removes cornerSubPix's bias on the acute, curved corners of the outer field and
gives each corner's uncertainty (sigma_px, per coordinate). A corner the fit fails on, or fits with
a sigma_px above SIGMA_OUTLIER x its image's median (a square cut by the paper's edge, glare), is
dropped, and the image's report says how many.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy import ndimage

from common.tables import CORNER_COLUMNS, write_table
from common.errors import HhcalError

from . import subpix

HANDEDNESS = 1.0            # sign of cross(dP/di, dP/dj) in (u, v): board +z away from the camera
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
WIN_FRACTION = 0.3          # cornerSubPix half-window as a fraction of the free neighbourhood (local_scale)
WIN_FLOOR, WIN_NEIGHBOUR = 5, 0.45   # ... but at least 5 px, where that stays within 0.45 of the neighbour distance
WIN_MIN, WIN_MAX = 2, 20    # half-window bounds, px
MIN_COLOUR_CONTRAST = 0.05  # median |square - its neighbours| as a fraction of the image's range
PARITY_AGREEMENT = 0.9      # fraction of squares whose colour must fit one orientation
MIN_X_SCORE = 0.3           # below this x_junction_score a refined corner is re-started from its neighbours
SIGMA_OUTLIER = 5.0         # a corner with sigma_px above this x its image's median is dropped
CSP_MAX_RUN = 1.0           # px: where cornerSubPix moved a start farther, the edge model tries both
SEEDED_MAX_MOVE = 3.0       # seeded: a corner may end at most 3x the offset (+0.5 px) from its start
MAX_PREDICTION_OFF = 0.2    # a corner farther than this x spacing from its neighbours' prediction is re-started
EDGE_SCORE = -0.5           # below this (after the re-start) it sits on an edge: the grid is rejected
MAX_BEND = 0.8              # largest second difference along a row, as a fraction of the spacing
MAX_MISSING = 0.5           # grow finder: at most this fraction of the corners missing from the board's span
RIM_PX = 3.0                # a corner within this many px of the image's edge (or the image circle's
                            # rim) is outside the image: left out, not searched for (see outside_image)
IMAGE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")
REPORT_COLUMNS = ["pose", "path", "ok", "n_corners", "detector", "reason"]   # reason: why not, or a note


class DetectError(HhcalError):
    """Detection cannot run at all (bad folder, bad board description)."""


class ImageError(Exception):
    """One image cannot be used; the run goes on and the report gives the reason."""


# --- the board -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Board:
    nx: int                 # inner corners along X
    ny: int                 # inner corners along Y
    square_mm: float

    def __post_init__(self):
        if self.nx < 3 or self.ny < 3:
            raise DetectError(f"a board needs at least 3 x 3 inner corners, got {self.nx} x {self.ny}")
        if not (self.square_mm > 0 and math.isfinite(self.square_mm)):
            raise DetectError(f"square size must be positive, got {self.square_mm}")

    @classmethod
    def from_squares(cls, squares, square_mm):
        return cls(int(squares[0]) - 1, int(squares[1]) - 1, float(square_mm))

    @property
    def n(self) -> int:
        return self.nx * self.ny

    @property
    def half_turn_symmetric(self) -> bool:
        """A half-turn maps square parity a+b -> a+b+nx+ny: the board looks the same iff nx+ny is even."""
        return (self.nx + self.ny) % 2 == 0

    def points(self) -> np.ndarray:
        """(n, 3) board-frame corner positions in id order k = j*nx + i."""
        j, i = np.divmod(np.arange(self.n), self.nx)
        return np.stack([i * self.square_mm, j * self.square_mm, np.zeros(self.n)], -1)


# --- images ------------------------------------------------------------------------------------

def read_image(path) -> np.ndarray:
    """float32 grey image in [0, 1] through harness.dataset.read_image; ImageError with a reason."""
    from harness.dataset import read_image as dataset_read

    try:
        img = np.asarray(dataset_read(path), dtype=np.float32)
    except Exception as exc:  # any reader failure is that image's reason, never the run's end
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ImageError(msg.replace(f"{path}: ", "")) from None
    if img.ndim != 2 or min(img.shape) < 16:
        raise ImageError(f"not a usable grey image (shape {img.shape})")
    if not np.isfinite(img).all():
        raise ImageError("image holds NaN or inf pixels")
    return img


def to_uint8(img: np.ndarray) -> np.ndarray:
    """8-bit copy for the OpenCV board finders, stretched between robust dark and bright levels."""
    lo, hi = np.percentile(img, [0.5, 99.5])
    if hi - lo < 1e-6:
        hi = lo + 1e-6
    return np.clip((img - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)


# --- finding the grid (blind) ------------------------------------------------------------------

def _sb(img8, size):
    ok, c = cv2.findChessboardCornersSB(img8, size, flags=SB_FLAGS)
    return c.reshape(-1, 2).astype(np.float64) if ok else None


def _classic(img8, size):
    ok, c = cv2.findChessboardCorners(img8, size, flags=CLASSIC_FLAGS)
    return c.reshape(-1, 2).astype(np.float64) if ok else None


def _clahe(img8):
    return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(img8)


def _upsampled(finder, factor=2):
    def run(img8, size):
        big = cv2.resize(img8, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
        c = finder(big, size)
        return None if c is None else (c + 0.5) / factor - 0.5  # pixel centres at integers
    return run


# --- a grid grower for boards OpenCV's finders miss (strongly curved, sheared HH boards) ---------

def saddle_candidates(img: np.ndarray, sigmas=(1.0, 1.6, 2.5, 4.0), rel: float = 0.08):
    """Saddle points of the image (det Hessian < 0, scale-normalised, best scale), refined and kept
    when they are X junctions: (points (n, 2), scale (n,))."""
    f = img.astype(np.float64)
    best = np.zeros_like(f)
    scale = np.zeros_like(f)
    for s in sigmas:
        gxx = ndimage.gaussian_filter(f, s, order=(0, 2))
        gyy = ndimage.gaussian_filter(f, s, order=(2, 0))
        gxy = ndimage.gaussian_filter(f, s, order=(1, 1))
        r = -(gxx * gyy - gxy ** 2) * s ** 4
        better = r > best
        best, scale = np.where(better, r, best), np.where(better, s, scale)
    if not (best > 0).any():
        return np.zeros((0, 2)), np.zeros(0)
    thr = rel * np.percentile(best[best > 0], 99.9)
    ys, xs = np.nonzero((best == ndimage.maximum_filter(best, size=5)) & (best > thr))
    pts, sc = np.stack([xs, ys], -1).astype(np.float64), scale[ys, xs]
    q, _, _, _ = refine_corners(img, pts, np.maximum(np.round(1.5 * sc), 2).astype(int))
    ok = np.isfinite(q).all(axis=1)
    q, sc = q[ok], sc[ok]
    corr, _ = x_junction_score(img, q, np.maximum(2 * sc, 2.0))
    keep = corr > 0.5
    q, sc = q[keep], sc[keep]
    # merge duplicates (two maxima converging on one corner)
    if len(q) > 1:
        d = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(len(q)) * 1e9
        dup = np.any(np.triu(d < 1.0), axis=0)
        q, sc = q[~dup], sc[~dup]
    return q, sc


def edge_links(img: np.ndarray, pts: np.ndarray, k: int = 8) -> np.ndarray:
    """Pairs (m, 2) of points joined by a board edge: along the segment, the two sides differ
    strongly and consistently in colour (a diagonal pair's segment crosses one square: no edge)."""
    n = len(pts)
    if n < 2:
        return np.zeros((0, 2), int)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    nb = np.argsort(d, axis=1)[:, 1:min(k, n - 1) + 1]
    a = np.repeat(np.arange(n), nb.shape[1])
    b = nb.ravel()
    a, b = np.minimum(a, b), np.maximum(a, b)
    pairs = np.unique(np.stack([a, b], -1), axis=0)
    p, q = pts[pairs[:, 0]], pts[pairs[:, 1]]
    seg = q - p
    length = np.linalg.norm(seg, axis=-1)
    normal = np.stack([-seg[:, 1], seg[:, 0]], -1) / np.maximum(length, 1e-9)[:, None]
    off = np.clip(0.12 * length, 0.8, 2.5)[:, None]
    t = np.array([0.3, 0.5, 0.7])
    mid = p[:, None] + t[None, :, None] * seg[:, None]                       # (m, 3, 2)
    left = mid + (off * normal)[:, None]
    right = mid - (off * normal)[:, None]
    sample = lambda x: ndimage.map_coordinates(img, [x[..., 1].ravel(), x[..., 0].ravel()], order=1,
                                               mode="nearest").reshape(x.shape[:-1])
    diff = sample(left) - sample(right)
    contrast = float(np.percentile(img, 95) - np.percentile(img, 5)) or 1e-6
    strong = np.abs(diff) > 0.35 * contrast
    same_sign = np.all(np.sign(diff) == np.sign(diff[:, :1]), axis=1)
    return pairs[np.all(strong, axis=1) & same_sign & (length > 2.0)]


def label_grid(pts: np.ndarray, links: np.ndarray, seed: int | None = None):
    """Integer grid coordinates (n, 2) for the points reachable from `seed` (default: the
    best-connected point), by walking the links and keeping each point's two axis directions
    (NaN: not labelled)."""
    n = len(pts)
    nbrs = [[] for _ in range(n)]
    for a, b in links:
        nbrs[a].append(b)
        nbrs[b].append(a)
    deg = np.array([len(x) for x in nbrs])
    ij = np.full((n, 2), np.nan)
    if n == 0 or deg.max() < 2:
        return ij
    seed = int(np.argmax(deg)) if seed is None else int(seed)
    if deg[seed] < 2:
        return ij
    e = [pts[b] - pts[seed] for b in nbrs[seed]]
    ei = e[0]
    ej = min(e[1:], key=lambda v: abs(np.dot(v, ei)) / (np.linalg.norm(v) * np.linalg.norm(ei)))
    axes = {seed: (ei, ej)}
    ij[seed] = 0, 0
    taken = {(0, 0): seed}
    queue = [seed]
    while queue:
        c = queue.pop(0)
        ei, ej = axes[c]
        for q in nbrs[c]:
            d = pts[q] - pts[c]
            cos = [np.dot(d, ei) / (np.linalg.norm(d) * np.linalg.norm(ei)),
                   np.dot(d, ej) / (np.linalg.norm(d) * np.linalg.norm(ej))]
            ax = int(np.argmax(np.abs(cos)))
            if abs(cos[ax]) < 0.7:
                continue
            sgn = 1 if cos[ax] > 0 else -1
            step = np.array([sgn, 0] if ax == 0 else [0, sgn])
            target = tuple((ij[c] + step).astype(int))
            if np.isfinite(ij[q, 0]):
                continue
            if target in taken:
                continue
            ij[q] = target
            taken[target] = q
            along = sgn * d                                   # q's axis ax, the other from q's links
            other = ej if ax == 0 else ei
            # q's other axis: its link most nearly perpendicular to `along`, unless that one is `along`
            # itself (q has links along one axis only: keep the parent's other axis)
            cand = [pts[r] - pts[q] for r in nbrs[q] if r != c]
            cosine = lambda v: abs(np.dot(v, along)) / (np.linalg.norm(v) * np.linalg.norm(along))  # noqa: E731
            if cand:
                best = min(cand, key=cosine)
                if cosine(best) < 0.9:
                    other = best if np.dot(best, other) > 0 else -best
            axes[q] = (along, other) if ax == 0 else (other, along)
            queue.append(q)
    return ij


GROW_PIECE: dict = {}    # the grow finder's last labelled piece (corners, span): for the reason of a rejection


def _consistent_labels(pts, links, tries: int = 8):
    """label_grid from the best-connected points in turn, until a labelling agrees with every link
    (each linked pair one grid step apart): a walk that took a wrong turn in a strongly sheared
    part of the board does not, and is not used. None if no seed gives one."""
    deg = np.bincount(links.ravel(), minlength=len(pts)) if len(links) else np.zeros(len(pts), int)
    best = None
    for seed in np.argsort(-deg, kind="stable")[:tries]:
        ij = label_grid(pts, links, seed)
        la, lb = ij[links[:, 0]], ij[links[:, 1]]
        both = np.isfinite(la[:, 0]) & np.isfinite(lb[:, 0])
        if not np.all(np.abs(la[both] - lb[both]).sum(1) == 1):
            continue
        if best is None or np.isfinite(ij[:, 0]).sum() > np.isfinite(best[:, 0]).sum():
            best = ij
        if np.isfinite(ij[:, 0]).sum() == len(pts):
            break
    return best


def grow_grid(img8, size, valid=None):
    """Finder of last resort: saddle points linked along board edges, labelled by walking the grid.
    Returns corners in OpenCV's order (rows of size[0]) or None. The labelled points must span the
    whole board (every row and column of it); up to MAX_MISSING of the corners may be missing (NaN):
    a board that the image circle's rim cuts, see detect_blind."""
    img = img8.astype(np.float32) / 255.0
    pts, _ = saddle_candidates(img)
    if valid is not None and len(pts):          # no corner at the image circle's rim: the board meets the
        pts = pts[~near_rim(pts, valid)]        # dark outside there in junctions that are not the board's
    links = edge_links(img, pts)
    GROW_PIECE.clear()
    ij = _consistent_labels(pts, links)
    if ij is None:
        return None
    have = np.isfinite(ij[:, 0])
    ij = ij[have].astype(int)
    pts = pts[have]
    if not len(ij):
        return None
    ij -= ij.min(axis=0)
    span = tuple(int(v) for v in ij.max(axis=0) + 1)
    GROW_PIECE.update(corners=len(ij), span=span)
    if len(ij) < (1 - MAX_MISSING) * size[0] * size[1]:
        return None
    if span == (size[1], size[0]):
        ij = ij[:, ::-1]
    elif span != tuple(size):
        return None
    grid = np.full((size[1], size[0], 2), np.nan)
    grid[ij[:, 1], ij[:, 0]] = pts
    # the board's whole span with some corners missing (cut off by the image circle): the span fixes
    # the ids, detect_blind places the missing ones and keeps only those inside the image
    missing = int(np.isnan(grid[..., 0]).sum())
    return None if missing > MAX_MISSING * size[0] * size[1] else grid.reshape(-1, 2)


# (name, preprocessing, finder): tried in order until one finds the whole grid
FINDERS = (
    ("sb", None, _sb),
    ("sb-clahe", _clahe, _sb),
    ("sb-x2", None, _upsampled(_sb)),
    ("classic", None, _classic),
    ("classic-x2", _clahe, _upsampled(_classic)),
    ("grow", None, grow_grid),
)


def find_grid(img8: np.ndarray, board: Board, finders=FINDERS, valid=None):
    """First finder that returns the full nx x ny grid: (grid (ny, nx, 2), name) or (None, tried).
    The grow finder may return the board's whole span with corners missing (NaN); valid: optional
    mask of the image circle (the grow finder ignores saddle points at its rim).

    OpenCV's finders are not history-free: the same image can be found or missed depending on
    which images the process searched before (measured: a render missed by findChessboardCornersSB
    after 19 other images, found when searched alone or after fewer; the same with one thread and
    OpenCL off). So each image is searched in a process of its own, forked from a server process
    that has searched nothing (harness.finder_server; ISOLATE): the same image gives the same result whatever came before it."""
    if ISOLATE and finders is FINDERS:
        from . import finder_server
        return finder_server.find(img8, board, valid)
    return _find_grid(img8, board, finders, valid)


ISOLATE = True


def _find_grid(img8, board, finders=FINDERS, valid=None):
    size = (board.nx, board.ny)
    for name, pre, finder in finders:
        x = pre(img8) if pre else img8
        c = finder(x, size, valid) if finder is grow_grid else finder(x, size)
        if c is not None and len(c) == board.n:
            return c.reshape(board.ny, board.nx, 2), name
    tried = "+".join(n for n, _, _ in finders)
    piece = GROW_PIECE if any(f is grow_grid for _, _, f in finders) else {}
    if piece.get("corners", 0) >= 6:
        a, b = piece["span"]
        if (a <= board.nx and b <= board.ny) or (a <= board.ny and b <= board.nx):
            tried += (f"; the largest consistent piece of a chessboard has {piece['corners']} corners spanning "
                      f"{a} x {b} of the board's {board.nx} x {board.ny}: a partial board (cut by the image's "
                      "edge or circle, or partly hidden), rejected: its ids would be ambiguous")
        else:
            tried += (f"; the grow finder's grid walk went astray ({piece['corners']} corners spanning {a} x {b}, "
                      f"more than the board's {board.nx} x {board.ny}): ambiguous")
    return None, tried


# --- orientation and checks --------------------------------------------------------------------

def grid_handedness(grid: np.ndarray) -> np.ndarray:
    """Sign of cross(dP/di, dP/dj) for every cell of a (ny, nx, 2) grid."""
    di = grid[:-1, 1:] - grid[:-1, :-1]
    dj = grid[1:, :-1] - grid[:-1, :-1]
    return np.sign(di[..., 0] * dj[..., 1] - di[..., 1] * dj[..., 0])


def extend_grid(grid: np.ndarray, k: int = 2) -> np.ndarray:
    """Grid (ny, nx, 2) extended by k virtual corners on every side: each virtual corner comes from
    the homography of the nearest 3 x 3 block of real corners (follows perspective foreshortening
    and, over a few cells, the lens's compression; a polynomial extrapolation folds there)."""
    ny, nx = grid.shape[:2]
    J, I = np.mgrid[-k:ny + k, -k:nx + k]
    bi = np.clip(I - 1, 0, max(nx - 3, 0))
    bj = np.clip(J - 1, 0, max(ny - 3, 0))
    blocks, inverse = np.unique(np.stack([bj.ravel(), bi.ravel()], -1), axis=0, return_inverse=True)
    H = _block_homographies(grid, blocks)
    x = np.stack([(I.ravel() - blocks[inverse, 1]), (J.ravel() - blocks[inverse, 0]), np.ones(I.size)], -1)
    y = np.einsum("nij,nj->ni", H[inverse.ravel()], x)
    ext = (y[:, :2] / y[:, 2:]).reshape(I.shape + (2,))
    ext[k:k + ny, k:k + nx] = grid
    return ext


def _block_homographies(grid, blocks):
    """Batched DLT: homographies (B, 3, 3) from block-local board coordinates (0..2) to the image."""
    ny, nx = grid.shape[:2]
    dj, di = np.mgrid[0:min(3, ny), 0:min(3, nx)]
    src = np.stack([di.ravel(), dj.ravel()], -1).astype(float)                         # (m, 2)
    dst = grid[blocks[:, 0, None] + dj.ravel(), blocks[:, 1, None] + di.ravel()]       # (B, m, 2)
    mu = dst.mean(1, keepdims=True)
    sc = np.sqrt(np.mean(np.sum((dst - mu) ** 2, -1), 1))[:, None, None] + 1e-12
    d = (dst - mu) / sc
    x, y = src[None, :, 0], src[None, :, 1]
    one, zero = np.ones_like(d[..., 0]), np.zeros_like(d[..., 0])
    xx, yy = x * one, y * one
    r1 = np.stack([xx, yy, one, zero, zero, zero, -d[..., 0] * xx, -d[..., 0] * yy, -d[..., 0]], -1)
    r2 = np.stack([zero, zero, zero, xx, yy, one, -d[..., 1] * xx, -d[..., 1] * yy, -d[..., 1]], -1)
    A = np.concatenate([r1, r2], 1)                                                     # (B, 2m, 9)
    h = np.linalg.svd(A)[2][:, -1].reshape(-1, 3, 3)
    T = np.zeros_like(h)                                                                # undo the normalisation
    T[:, 0, 0] = T[:, 1, 1] = sc[:, 0, 0]
    T[:, :2, 2] = mu[:, 0]
    T[:, 2, 2] = 1.0
    return T @ h


def square_levels(img: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Mean intensity near the centre of every square of an extended grid: (rows-1, cols-1)."""
    c = 0.25 * (ext[:-1, :-1] + ext[:-1, 1:] + ext[1:, :-1] + ext[1:, 1:])
    # sample a small cross around each centre, a quarter of the way to the corners
    pts = [c] + [c + 0.25 * (ext[a:a + ext.shape[0] - 1, b:b + ext.shape[1] - 1] - c)
                 for a in (0, 1) for b in (0, 1)]
    pts = np.stack(pts, 0)
    vals = ndimage.map_coordinates(img, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest")
    return vals.reshape(pts.shape[:-1]).mean(0)


def orient_grid(img: np.ndarray, grid: np.ndarray, board: Board):
    """Give a found (ny, nx, 2) grid the board's ids. Returns (grid, note); ImageError if it cannot."""
    hand = grid_handedness(grid)
    if not (np.all(hand == hand.flat[0]) and hand.flat[0] != 0):
        raise ImageError("grid folds over itself (cells of both handedness): ambiguous detection")
    if hand.flat[0] != HANDEDNESS:
        grid = grid[:, ::-1]                      # mirror i: now the frame has the board's handedness
    agree, contrast = parity_vote(img, grid)
    if contrast < MIN_COLOUR_CONTRAST:
        raise ImageError(f"cannot tell the squares' colours apart (local contrast {contrast:.2f} of range)")
    if 1 - PARITY_AGREEMENT < agree < PARITY_AGREEMENT:
        raise ImageError(f"square colours do not alternate cleanly ({agree:.0%} of squares as expected): "
                         "ambiguous detection")
    note = "parity"
    if board.half_turn_symmetric:
        if agree < 0.5:
            raise ImageError("the squares at the grid's corners are white: not this board (its corner squares are black)")
        note = "half-turn symmetric board: ids by image convention"
        if _prefer_half_turn(grid):
            grid = grid[::-1, ::-1]
    elif agree < 0.5:
        grid = grid[::-1, ::-1]                   # the half-turn swaps the parity of every square
    _check_border(img, grid)
    return np.ascontiguousarray(grid), note


def parity_vote(img, grid):
    """Fraction of the squares between detected corners whose colour fits the board's parity (square
    (a, b) black iff a + b even), judged against its neighbours so that shading does not matter;
    and their median local contrast as a fraction of the image's range."""
    levels = square_levels(img, grid)                 # (ny-1, nx-1): square (a, b) = (i+1, j+1) at [j, i]
    b, a = np.mgrid[1:levels.shape[0] + 1, 1:levels.shape[1] + 1]
    expect_dark = (a + b) % 2 == 0
    d = levels - _neighbour_mean(levels)
    rng = float(np.percentile(img, 99.5) - np.percentile(img, 0.5)) or 1e-6
    return float(np.mean((d < 0) == expect_dark)), float(np.median(np.abs(d)) / rng)


def _neighbour_mean(a):
    """Mean of each cell's existing 4-neighbours (edges have fewer)."""
    k = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], float)
    s = ndimage.convolve(a, k, mode="constant", cval=0.0)
    n = ndimage.convolve(np.ones_like(a), k, mode="constant", cval=0.0)
    return s / np.maximum(n, 1)


def _prefer_half_turn(grid) -> bool:
    """Image convention for symmetric boards: corner 0 is the end of the diagonal nearer the top-left."""
    a, b = grid[0, 0], grid[-1, -1]
    return (b[0] + b[1]) < (a[0] + a[1])


def x_junction_score(img, pts, radius):
    """Point symmetry of the intensity on a circle around each point: a chessboard corner (an X
    junction) looks the same after a half-turn (score near 1); an edge or an L corner of the border
    does not (score near -1 or 0). Also the ring's contrast (max - min)."""
    th = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    r = np.asarray(radius, float)[:, None]
    x = pts[:, 0, None] + r * np.cos(th)
    y = pts[:, 1, None] + r * np.sin(th)
    v = ndimage.map_coordinates(img, [y.ravel(), x.ravel()], order=1, mode="nearest").reshape(x.shape)
    v = v - v.mean(1, keepdims=True)
    w = np.roll(v, 16, axis=1)
    corr = (v * w).sum(1) / np.maximum(np.sqrt((v * v).sum(1) * (w * w).sum(1)), 1e-12)
    return corr, v.max(1) - v.min(1)


def _check_border(img, grid):
    """No chessboard corners just outside the grid: on each side the virtual corners one step out,
    refined, must not be X junctions (they lie on the white border); if most of a side's are, the
    board has more corners than given and the ids would be wrong."""
    ext = extend_grid(grid, 1)
    ny, nx = grid.shape[:2]
    sides = {"i < 0": ext[1:-1, 0], "i > nx": ext[1:-1, -1], "j < 0": ext[0, 1:-1], "j > ny": ext[-1, 1:-1]}
    edge = {"i < 0": grid[:, 0], "i > nx": grid[:, -1], "j < 0": grid[0], "j > ny": grid[-1]}
    levels = square_levels(img, grid)
    contrast = float(np.percentile(levels, 90) - np.percentile(levels, 10))
    for side, pts in sides.items():
        step = np.linalg.norm(pts - edge[side], axis=-1)
        inside = (pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < img.shape[1] - 1) & (pts[:, 1] < img.shape[0] - 1)
        if inside.sum() < 2:
            continue
        p, st = pts[inside], step[inside]
        q, _, _, _ = refine_corners(img, p, window_sizes(st))
        corr, amp = x_junction_score(img, q, np.maximum(0.25 * st, 2.0))
        real = (corr > 0.5) & (amp > 0.5 * contrast)
        if real.sum() > 0.5 * len(pts):
            raise ImageError(f"the chessboard continues past the detected grid ({int(real.sum())} corners "
                             f"beyond side {side}): the board has more corners than given")


# --- subpixel refinement -----------------------------------------------------------------------

def neighbour_spacing(grid: np.ndarray) -> np.ndarray:
    """(ny, nx) distance from each corner to its nearest 4-neighbour in the grid (NaN-aware)."""
    d = np.full(grid.shape[:2], np.inf)
    for axis in (0, 1):
        step = np.linalg.norm(np.diff(grid, axis=axis), axis=-1)
        step = np.where(np.isfinite(step), step, np.inf)
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        d[tuple(lo)] = np.minimum(d[tuple(lo)], step)
        d[tuple(hi)] = np.minimum(d[tuple(hi)], step)
    return d


def local_scale(grid: np.ndarray) -> np.ndarray:
    """(ny, nx) size of the free neighbourhood of each corner: the smaller of its nearest-neighbour
    distance and the heights of its adjacent cells (a foreshortened cell is a thin parallelogram
    whose far edges come much closer than its corners). NaN-aware."""
    di = grid[:-1, 1:] - grid[:-1, :-1]
    dj = grid[1:, :-1] - grid[:-1, :-1]
    area = np.abs(di[..., 0] * dj[..., 1] - di[..., 1] * dj[..., 0])
    h = area / np.maximum(np.maximum(np.linalg.norm(di, axis=-1), np.linalg.norm(dj, axis=-1)), 1e-9)
    h = np.where(np.isfinite(h), h, np.inf)
    cell = np.full(grid.shape[:2], np.inf)
    for a, b in ((0, 0), (0, 1), (1, 0), (1, 1)):         # each corner touches up to 4 cells
        sl = (slice(a, a + h.shape[0]), slice(b, b + h.shape[1]))
        cell[sl] = np.minimum(cell[sl], h)
    return np.minimum(neighbour_spacing(grid), cell)


def window_sizes(scale: np.ndarray, spacing: np.ndarray | None = None) -> np.ndarray:
    """cornerSubPix half-window per corner: a fraction of its free neighbourhood (local_scale), but
    at least WIN_FLOOR px where the nearest neighbour corner is far enough (thin foreshortened cells
    are better served by a window that spans their far edges than by a few noisy pixels; measured
    on renders against truth), never reaching a neighbour corner."""
    scale = np.where(np.isfinite(scale), scale, 2 * WIN_MIN / WIN_FRACTION)
    w = np.floor(WIN_FRACTION * scale)
    if spacing is not None:
        spacing = np.where(np.isfinite(spacing), spacing, scale)
        w = np.maximum(w, np.minimum(WIN_FLOOR, np.floor(WIN_NEIGHBOUR * spacing)))
    return np.clip(w, WIN_MIN, WIN_MAX).astype(int)


def grid_windows(grid: np.ndarray) -> np.ndarray:
    """(n,) half-windows for the corners of a (ny, nx, 2) grid (NaN where absent)."""
    return window_sizes(local_scale(grid).ravel(), neighbour_spacing(grid).ravel())


def refine_corners(img: np.ndarray, uv: np.ndarray, half_win: np.ndarray, axes=None, valid=None):
    """cornerSubPix with one window per corner (grouped by size), then, where `axes` (the local
    board axes of each corner, from corner_axes) are given, the edge-model fit of harness.subpix
    started from cornerSubPix's result (and also from the given start where cornerSubPix ran more
    than CSP_MAX_RUN px away: the fit with the smaller residual wins). valid: optional (H, W) mask
    of the pixels inside the image circle (the edge model leaves the others out).
    Returns (uv, sigma_px, moved_px, fitted): sigma from the edge model where it fitted (fitted
    True), else NaN with cornerSubPix's position (fitted False: callers that asked for the edge
    model drop such corners, see detect_blind)."""
    out = uv.astype(np.float32).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    h, w_img = img.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w_img - 1) & (uv[:, 1] <= h - 1)
    out[~inside] = np.nan
    for w in np.unique(half_win[inside]):
        sel = np.nonzero((half_win == w) & inside)[0]
        pts = out[sel].reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(img, pts, (int(w), int(w)), (-1, -1), crit)
        out[sel] = pts.reshape(-1, 2)
    out = out.astype(np.float64)
    sigma = np.full(len(uv), np.nan)
    fitted = np.zeros(len(uv), bool)
    if axes is not None and inside.any():
        sel = np.nonzero(inside & np.isfinite(out).all(-1))[0]
        fit, sig, ok, info = subpix.refine_edge_model(img, out[sel], *_take(axes, sel), valid=valid)
        # where cornerSubPix ran far from the start, the start is tried too (the better fit wins)
        far = np.nonzero(np.linalg.norm(out[sel] - uv[sel], axis=-1) > CSP_MAX_RUN)[0]
        if len(far):
            f2, s2, ok2, info2 = subpix.refine_edge_model(img, uv[sel[far]], *_take(axes, sel[far]), valid=valid)
            take = ok2 & (~ok[far] | (info2["rms"] < info["rms"][far]))
            fit[far[take]], sig[far[take]], ok[far[take]] = f2[take], s2[take], True
        out[sel[ok]], sigma[sel[ok]], fitted[sel[ok]] = fit[ok], sig[ok], True
    return out, sigma, np.linalg.norm(out - uv, axis=-1), fitted


def corner_axes(grid: np.ndarray):
    """subpix.grid_axes of a (ny, nx, 2) grid, flattened to per-corner arrays in id order."""
    e_i, e_j, k_i, k_j = subpix.grid_axes(grid)
    return e_i.reshape(-1, 2), e_j.reshape(-1, 2), k_i.ravel(), k_j.ravel()


def _take(axes, sel):
    return tuple(a[sel] for a in axes)


def check_rows(grid: np.ndarray) -> None:
    """Reject a grid whose rows or columns jump: the second difference of neighbouring corners must
    stay well below their spacing (a curved or foreshortened row bends smoothly)."""
    for axis in (0, 1):
        g = np.moveaxis(grid, axis, 0)
        if len(g) < 3:
            continue
        second = np.linalg.norm(g[:-2] - 2 * g[1:-1] + g[2:], axis=-1)
        step = 0.5 * (np.linalg.norm(g[1:-1] - g[:-2], axis=-1) + np.linalg.norm(g[2:] - g[1:-1], axis=-1))
        worst = float(np.max(second / np.maximum(step, 1e-9)))
        if worst > MAX_BEND:
            raise ImageError(f"grid rows jump (second difference {worst:.2f} of the spacing): ambiguous detection")


# --- one image -----------------------------------------------------------------------------------

@dataclass
class ImageResult:
    """Corners of one image in id order: uv (n, 2) and sigma (n,), NaN where not detected."""
    uv: np.ndarray
    sigma: np.ndarray
    detector: str = ""
    reason: str = ""
    note: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason

    @property
    def n_corners(self) -> int:
        return int(np.isfinite(self.uv[:, 0]).sum())


def _empty(board, reason, detector=""):
    return ImageResult(np.full((board.n, 2), np.nan), np.full(board.n, np.nan), detector, reason)


def detect_blind(img: np.ndarray, board: Board, valid=None) -> ImageResult:
    """Find, orient, check and refine the whole board with no prior knowledge of the corners
    (valid: optional mask of the pixels inside the image circle, for the subpixel fit)."""
    grid, name = find_grid(to_uint8(img), board, valid=valid)
    if grid is None:
        return _empty(board, f"no board of {board.nx} x {board.ny} inner corners found (tried {name})")
    try:
        grid, note = orient_grid(img, place_missing(grid), board)
        absent = outside_image(grid, img.shape, valid)
        check_rows(grid)
    except ImageError as exc:
        return _empty(board, str(exc), name)
    uv, sigma, fitted = refine_grid(img, np.where(absent[..., None], np.nan, grid), valid)
    uv, sigma, fitted = _repair_edge_points(img, uv.reshape(grid.shape), sigma, fitted, valid)
    try:                                   # the refined grid must still be a clean board
        refined = np.where(absent[..., None], grid, uv.reshape(grid.shape))
        if not np.all(grid_handedness(refined) == HANDEDNESS):
            raise ImageError("subpixel refinement folded the grid: ambiguous detection")
        check_rows(refined)
        bad = np.nonzero(~_is_x_junction(img, refined, EDGE_SCORE).ravel() & ~absent.ravel())[0]
        if len(bad):
            raise ImageError(f"{len(bad)} refined corners lie on a straight edge, not a corner (first: id "
                             f"{bad[0]}): partial or ambiguous detection")
    except ImageError as exc:
        return _empty(board, str(exc), name)
    notes = [] if note == "parity" else [note]
    if absent.any():
        notes.append(f"{int(absent.sum())} corners outside the image (circle): the board is cut by its edge")
    unfit = ~fitted & ~absent.ravel()
    uv[~fitted], sigma[~fitted] = np.nan, np.nan
    if unfit.any():                        # not a clean X junction (cut square, glare): no position to trust
        notes.append(f"{int(unfit.sum())} corners dropped: the edge model did not fit them")
    wild = _uncertain(sigma)
    if wild.any():
        uv[wild], sigma[wild] = np.nan, np.nan
        notes.append(f"{int(wild.sum())} corners dropped: uncertainty above {SIGMA_OUTLIER:g}x the image's median")
    if not fitted.any():
        return _empty(board, "no corner could be fitted by the edge model", name)
    return ImageResult(uv, sigma, f"{name}+subpix", "", "; ".join(notes))


def place_missing(grid: np.ndarray) -> np.ndarray:
    """Place the corners a finder left out (NaN; only the grow finder does, on a board whose span
    it found whole) by extrapolating along the grid from their neighbours, again and again: the
    grid with every corner placed. A placed corner inside the image is a corner the finder missed:
    it is refined from its placement like any other (see outside_image for the others).
    ImageError if a corner cannot be placed."""
    holes = ~np.isfinite(grid).all(-1)
    g = grid.copy()
    for _ in range(sum(g.shape[:2])):
        todo = ~np.isfinite(g).all(-1)
        if not todo.any():
            break
        pred = _predict_any(g)
        can = todo & np.isfinite(pred).all(-1)
        if not can.any():
            break
        g[can] = pred[can]
    if not np.isfinite(g).all():
        raise ImageError(f"{int(holes.sum())} corners missing from the grid and some cannot be placed: "
                         "partial detection")
    return g


def outside_image(grid: np.ndarray, shape, valid=None) -> np.ndarray:
    """(ny, nx) bool: the corners that lie outside the image, or within RIM_PX of its edge or of the
    image circle's rim (valid mask). They are absent: not searched for and not reported (placed
    corners past the rim, and those a finder returned there: findChessboardCornersSB extrapolates a
    board's corners past the rim)."""
    h, w = shape[:2]
    x, y = grid[..., 0], grid[..., 1]
    out = ~((x >= RIM_PX) & (y >= RIM_PX) & (x <= w - 1 - RIM_PX) & (y <= h - 1 - RIM_PX))
    if valid is not None:
        out |= near_rim(grid.reshape(-1, 2), valid).reshape(out.shape)
    return out


def near_rim(pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n,) bool: the image circle's rim (valid False) lies within RIM_PX of the point, judged by
    the mask at the point's 8 neighbours at that distance."""
    h, w = valid.shape
    near = np.zeros(len(pts), bool)
    for a in np.arange(8) * np.pi / 4:
        xi = np.clip(np.round(pts[:, 0] + RIM_PX * np.cos(a)), 0, w - 1).astype(int)
        yi = np.clip(np.round(pts[:, 1] + RIM_PX * np.sin(a)), 0, h - 1).astype(int)
        near |= ~valid[yi, xi]
    return near


def _predict_any(g):
    """Each corner extrapolated (or interpolated) from its neighbours along either grid axis, using
    whichever pair exists: the mean of the predictions that exist (NaN where none does)."""
    preds = []
    for axis in (0, 1):
        a = np.moveaxis(g, axis, 0)
        n = len(a)
        for k1, k2 in ((1, 2), (-1, -2)):           # 2 p[k+k1] - p[k+k2]: from one side
            p = np.full_like(a, np.nan)
            lo, hi = max(0, -min(k1, k2)), n - max(0, max(k1, k2))
            if hi > lo:
                p[lo:hi] = 2 * a[lo + k1:hi + k1] - a[lo + k2:hi + k2]
            preds.append(np.moveaxis(p, 0, axis))
        p = np.full_like(a, np.nan)                 # midpoint of both neighbours
        p[1:-1] = 0.5 * (a[:-2] + a[2:])
        preds.append(np.moveaxis(p, 0, axis))
    P = np.stack(preds)
    ok = np.isfinite(P).all(-1)
    cnt = ok.sum(0)
    mean = np.where(ok[..., None], P, 0.0).sum(0) / np.maximum(cnt, 1)[..., None]
    return np.where((cnt > 0)[..., None], mean, np.nan)


def _uncertain(sigma: np.ndarray) -> np.ndarray:
    """Corners whose fitted sigma_px exceeds SIGMA_OUTLIER x the median of the image's corners: the
    edge model fitted them badly (a square cut by the paper's edge, glare), so their positions are
    not to be trusted. On renders the largest ratio within an image is 2-2.5x (the outer field)."""
    ok = np.isfinite(sigma)
    if ok.sum() < 4:
        return np.zeros(len(sigma), bool)
    return ok & (sigma > SIGMA_OUTLIER * np.median(sigma[ok]))


def _is_x_junction(img, grid, threshold=None):
    """(ny, nx) mask: the point looks like a chessboard corner (point-symmetric ring, see
    x_junction_score) at the given score threshold (MIN_X_SCORE by default)."""
    scale = local_scale(grid).ravel()
    pts = grid.reshape(-1, 2)
    have = np.isfinite(pts).all(-1) & np.isfinite(scale)
    corr = np.full(len(pts), -1.0)                  # an absent corner is no X junction
    if have.any():
        corr[have] = x_junction_score(img, pts[have], np.maximum(0.3 * scale[have], 1.5))[0]
    return (corr > (MIN_X_SCORE if threshold is None else threshold)).reshape(grid.shape[:2])


def predict_from_neighbours(grid: np.ndarray) -> np.ndarray:
    """Each corner predicted from its grid neighbours: the midpoint of its two neighbours along an
    axis, or 2 p1 - p2 from the two beyond it at an edge; the mean over both axes."""
    preds = []
    for axis in (0, 1):
        g = np.moveaxis(grid, axis, 0)
        p = np.empty_like(g)
        p[1:-1] = 0.5 * (g[:-2] + g[2:])
        p[0] = 2 * g[1] - g[2]
        p[-1] = 2 * g[-2] - g[-3]
        preds.append(np.moveaxis(p, 0, axis))
    return 0.5 * (preds[0] + preds[1])


def _repair_edge_points(img, grid, sigma, fitted, valid=None):
    """cornerSubPix stays put on a straight edge or inside a square when the finder's start was off
    the corner: such points (not X junctions, or far from where their neighbours put them) are
    re-started from their neighbours' prediction and refined again; the better X junction is kept."""
    start = predict_from_neighbours(grid).reshape(-1, 2)
    off = np.linalg.norm(grid.reshape(-1, 2) - start, axis=-1) > MAX_PREDICTION_OFF * neighbour_spacing(grid).ravel()
    have = np.isfinite(grid).all(-1) & np.isfinite(start).all(-1).reshape(grid.shape[:2])
    bad = (~_is_x_junction(img, grid) | off.reshape(grid.shape[:2])) & have     # absent corners stay absent
    if not bad.any():
        return grid.reshape(-1, 2), sigma, fitted
    win = grid_windows(grid)
    sel = bad.ravel()
    new, sig, _, fit_new = refine_corners(img, start[sel], win[sel], _take(corner_axes(grid), sel), valid)
    uv = grid.reshape(-1, 2).copy()
    radius = np.maximum(0.3 * local_scale(grid).ravel()[sel], 1.5)
    ok = np.isfinite(new).all(axis=1)
    better = ok & (x_junction_score(img, np.where(ok[:, None], new, 0.0), radius)[0]
                   > x_junction_score(img, uv[sel], radius)[0])      # keep the re-start only if it helps
    idx = np.nonzero(sel)[0][better]
    sigma, fitted = sigma.copy(), fitted.copy()
    uv[idx], sigma[idx], fitted[idx] = new[better], sig[better], fit_new[better]
    return uv, sigma, fitted


def refine_grid(img: np.ndarray, grid: np.ndarray, valid=None):
    """Refine a (ny, nx, 2) grid (NaN where absent) with windows from its local spacing:
    (uv, sigma, fitted) as refine_corners."""
    uv = grid.reshape(-1, 2)
    have = np.isfinite(uv).all(axis=1)
    out = np.full_like(uv, np.nan, dtype=np.float64)
    sigma = np.full(len(uv), np.nan)
    fitted = np.zeros(len(uv), bool)
    if have.any():
        win = grid_windows(grid)[have]
        out[have], sigma[have], _, fitted[have] = refine_corners(img, uv[have], win,
                                                                 _take(corner_axes(grid), have), valid)
    return out, sigma, fitted


def detect_seeded(img: np.ndarray, board: Board, seed_uv: np.ndarray, start_uv: np.ndarray,
                  max_move: float = np.inf, valid=None) -> ImageResult:
    """Refine given start positions; windows from the spacing of the seed grid (NaN: not visible).
    A corner that moves more than max_move px from its start has run off (e.g. at the edge of the
    image circle) and is dropped, as is one the edge model could not fit or fitted with a sigma_px
    above SIGMA_OUTLIER x the image's median: the report's detection rate counts them as missed."""
    grid = np.asarray(seed_uv, float).reshape(board.ny, board.nx, 2)
    spacing = local_scale(grid).ravel()
    start = np.asarray(start_uv, float)
    have = np.isfinite(start).all(axis=1) & np.isfinite(spacing)
    if not have.any():
        return _empty(board, "no visible corner to refine", "seeded")
    uv = np.full((board.n, 2), np.nan)
    sigma = np.full(board.n, np.nan)
    fitted = np.zeros(board.n, bool)
    uv[have], sigma[have], _, fitted[have] = refine_corners(img, start[have], grid_windows(grid)[have],
                                                            _take(corner_axes(grid), have), valid)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= img.shape[1] - 1) & (uv[:, 1] <= img.shape[0] - 1)
    ran_off = ~(np.linalg.norm(uv - start, axis=-1) <= max_move)
    drop = ~inside | ran_off | ~fitted
    drop |= _uncertain(np.where(drop, np.nan, sigma))
    uv[drop], sigma[drop] = np.nan, np.nan
    return ImageResult(uv, sigma, "seeded+subpix")


# --- many images ---------------------------------------------------------------------------------

def _tables(board: Board, results, paths):
    """Corners table (SPEC 6, with detector and sigma_px) and the per-image report."""
    X = board.points()
    frames, rows = [], []
    for pose, (res, path) in enumerate(zip(results, paths)):
        rows.append(dict(pose=pose, path=str(path), ok=res.ok, n_corners=res.n_corners if res.ok else 0,
                         detector=res.detector, reason=res.reason or res.note))
        if not res.ok:
            continue
        k = np.nonzero(np.isfinite(res.uv[:, 0]))[0]
        frames.append(pd.DataFrame({"pose": pose, "corner": k, "X": X[k, 0], "Y": X[k, 1], "Z": X[k, 2],
                                    "u": res.uv[k, 0], "v": res.uv[k, 1], "detector": res.detector,
                                    "sigma_px": res.sigma[k]}))
    cols = CORNER_COLUMNS + ["detector", "sigma_px"]
    corners = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=cols)
    return corners[cols], pd.DataFrame(rows, columns=REPORT_COLUMNS)


def _progress(i, n, path, res, quiet):
    if not quiet:
        state = f"{res.n_corners} corners" if res.ok else res.reason
        print(f"detect [{i + 1}/{n}] {Path(path).name}: {state}", file=sys.stderr, flush=True)


def _run_images(paths, board, per_image, quiet):
    results = []
    for i, path in enumerate(paths):
        try:
            res = per_image(i, read_image(path))
        except ImageError as exc:
            res = _empty(board, str(exc))
        results.append(res)
        _progress(i, len(paths), path, res, quiet)
    return _tables(board, results, paths)


def detect_images(paths, inner, square_mm, mode="blind", quiet=True):
    """Blind detection on any images: (corners_df, report_df); pose = index of the image in paths."""
    if mode != "blind":
        raise DetectError(f"images without truth can only be detected blind, not {mode!r}")
    board = Board(int(inner[0]), int(inner[1]), float(square_mm))
    paths = [Path(p) for p in paths]
    return _run_images(paths, board, lambda i, img: detect_blind(img, board), quiet)


def detect_dataset(directory, mode="blind", seed_offset_px=0.5, seed=0, quiet=True):
    """Detect every image of a rendered data set (SPEC 5): (corners_df, report_df), pose ids of the set.

    seeded: start from the truth plus an offset of seed_offset_px in a random direction (seeded,
    deterministic), refine; corners that are not visible in the truth are not refined, corners that
    end farther than 3 x seed_offset_px + 0.5 px from their start are dropped (run off).
    Both modes leave the pixels outside the lens's image circle (image_circle_mask) out of the
    subpixel fit: they are not image. That is camera knowledge, not knowledge of the corners."""
    if mode not in ("blind", "seeded"):
        raise DetectError(f"mode must be blind or seeded, not {mode!r}")
    ds = _load_dataset(directory)
    board = _scene_board(ds.scene)
    valid = image_circle_mask(ds.lens)
    paths = list(ds.image_paths)
    poses = [int(k) for k in ds.poses["pose"]]
    if mode == "blind":
        per_image = lambda i, img: detect_blind(img, board, valid)  # noqa: E731
    else:
        seeds = _seed_positions(ds.truth, board, poses, seed_offset_px, seed)
        max_move = SEEDED_MAX_MOVE * seed_offset_px + 0.5
        per_image = lambda i, img: detect_seeded(img, board, *seeds[i], max_move=max_move, valid=valid)  # noqa: E731
    corners, report = _run_images(paths, board, per_image, quiet)
    index = np.asarray(poses)
    corners["pose"] = index[corners["pose"].to_numpy(dtype=int)]
    report["pose"] = index[report["pose"].to_numpy(dtype=int)]
    return corners, report


def image_circle_mask(lens) -> np.ndarray:
    """(H, W) bool: pixels whose whole area lies where the lens has rays (unproject valid at the
    pixel centre and its 8 neighbours, so that pixels cut by the rim are left out too)."""
    w, h = (int(x) for x in lens.image_size)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ok = np.asarray(lens.unproject(np.stack([u.ravel(), v.ravel()], -1)).valid).reshape(h, w)
    return ndimage.binary_erosion(ok, np.ones((3, 3), bool), border_value=1)


def _load_dataset(directory):
    from harness.dataset import load_dataset

    directory = Path(directory)
    if not directory.is_dir():
        raise DetectError(f"{directory}: no such folder")
    return load_dataset(directory)


def _scene_board(scene) -> Board:
    b = scene.board if hasattr(scene, "board") else scene["board"]
    squares = b.squares if hasattr(b, "squares") else b["squares"]
    square_mm = b.square_mm if hasattr(b, "square_mm") else b["square_mm"]
    return Board.from_squares(squares, square_mm)


def _seed_positions(truth, board, poses, offset_px, seed):
    """Per image: (truth uv grid with NaN where not visible, truth + random offset)."""
    rng = np.random.default_rng([int(seed), 0x5EED])
    out = []
    for pose in poses:
        t = truth[truth["pose"] == pose]
        uv = np.full((board.n, 2), np.nan)
        vis = t["visible"].to_numpy().astype(bool) if "visible" in t else np.ones(len(t), bool)
        k = t["corner"].to_numpy(dtype=int)[vis]
        uv[k] = t[["u", "v"]].to_numpy(dtype=float)[vis]
        phi = rng.uniform(0, 2 * np.pi, board.n)
        start = uv + offset_px * np.stack([np.cos(phi), np.sin(phi)], -1)
        out.append((uv, start))
    return out


# --- command line --------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="a rendered data set (SPEC 5) or a folder of images")
    p.add_argument("--mode", choices=("blind", "seeded"), default="blind",
                   help="blind: no knowledge of the truth; seeded: refine truth + offset (data sets only)")
    p.add_argument("--out", default="corners.csv", help="corners table to write (default corners.csv); "
                   "the per-image report goes beside it as <name>_images.csv")
    p.add_argument("--inner", nargs=2, type=int, metavar=("NX", "NY"),
                   help="inner corners of the board (a folder of real images)")
    p.add_argument("--square-mm", type=float, help="square size in mm (a folder of real images)")
    p.add_argument("--seed-offset-px", type=float, default=0.5, help="seeded mode: start offset from the truth, px")
    p.add_argument("--seed", type=int, default=0, help="seeded mode: seed of the random offset directions")
    p.add_argument("--report-dir", help="data sets: write the per-zenith-bin detector report (CSV + PNG) here")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    d = Path(args.dir)
    if not d.is_dir():
        raise DetectError(f"{d}: no such folder")
    is_dataset = (d / "scene.toml").is_file() or (d / "truth.csv").is_file()
    if is_dataset and args.inner is None:
        corners, report = detect_dataset(d, args.mode, args.seed_offset_px, args.seed, quiet=args.quiet)
    else:
        if args.inner is None or args.square_mm is None:
            raise DetectError(f"{d}: not a data set (no scene.toml); give --inner NX NY and --square-mm S for a folder of images")
        paths = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise DetectError(f"{d}: no images ({', '.join(IMAGE_SUFFIXES)})")
        corners, report = detect_images(paths, args.inner, args.square_mm, args.mode, quiet=args.quiet)
    out = Path(args.out)
    write_table(corners, out)
    write_table(report, out.with_name(out.stem + "_images.csv"))
    n_ok = int(report["ok"].sum())
    if args.report_dir and is_dataset:
        from harness.detect_report import write_zenith_report, zenith_report

        write_zenith_report(zenith_report(corners, _load_dataset(d).truth), args.report_dir)
    if n_ok == 0:
        print(f"hhcal detect: no image had a board ({len(report)} images; reasons in "
              f"{out.with_name(out.stem + '_images.csv')})", file=sys.stderr)
        return 1
    print(f"hhcal detect: board found in {n_ok} of {len(report)} images, {len(corners)} corners -> {out}",
          file=sys.stderr)
    return 0
