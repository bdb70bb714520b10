"""Orientation and ids: a found grid is given the board's ids (SPEC 6), and checked.

Ids are those of the board frame (scenes.board): inner corners nx along X, ny along Y, id
k = j*nx + i; the square diagonally before corner 0 is black; a one-square white border surrounds
the squares. The board's +z axis points away from the camera (OpenCV's convention: a frontal
board has R = I; scenes.poses poses it so), so the image of the board frame is right-handed in
(u, v): cross(dP/di, dP/dj) > 0 everywhere, past 90 degrees too, since every lens here maps
directions to the image without a mirror. A found grid is oriented in two steps: (1) mirror its i
axis if its handedness is wrong; (2) choose between the grid and its half-turn from the colours of
the squares (square (a, b), between corners a-1..a and b-1..b, is black iff a + b is even), each
square judged against its neighbours so that shading and vignetting do not matter. A board with
nx + ny even looks the same after a half-turn (any real 9 x 7-square board): its ids are then
fixed by an image convention (corner 0 at the end of the grid's diagonal nearer the top-left) and
the report says so; ids are then consistent up to that half-turn, which maps the board's corners
onto themselves and so leaves a calibration unchanged. A grid whose colours or handedness cannot
be read is rejected, as is a grid that continues past its outer corners (a larger board than the
one given).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from scenes.board import Board

from .grid import extend_grid, grid_handedness
from .images import ImageError, grey_levels
from .refine import refine_corners, window_sizes, x_junction_score

HANDEDNESS = 1.0            # sign of cross(dP/di, dP/dj) in (u, v): board +z away from the camera
MIN_COLOUR_CONTRAST = 0.05  # median |square - its neighbours| as a fraction of the image's range
PARITY_AGREEMENT = 0.9      # fraction of squares whose colour must fit one orientation


def half_turn_symmetric(board) -> bool:
    """A half-turn maps square parity a+b -> a+b+nx+ny: the board looks the same iff nx+ny is even."""
    return sum(board.inner) % 2 == 0


def orient_grid(img: np.ndarray, grid: np.ndarray, board: Board, grey=None):
    """Give a found (ny, nx, 2) grid the board's ids. Returns (grid, note); ImageError if it cannot.
    grey: the image's images.grey_levels where the caller has them (else computed here)."""
    hand = grid_handedness(grid)
    if not (np.all(hand == hand.flat[0]) and hand.flat[0] != 0):
        raise ImageError("grid folds over itself (cells of both handedness): ambiguous detection")
    if hand.flat[0] != HANDEDNESS:
        grid = grid[:, ::-1]                      # mirror i: now the frame has the board's handedness
    agree, contrast = parity_vote(img, grid, grey)
    if contrast < MIN_COLOUR_CONTRAST:
        raise ImageError(f"cannot tell the squares' colours apart (local contrast {contrast:.2f} of range)")
    if 1 - PARITY_AGREEMENT < agree < PARITY_AGREEMENT:
        raise ImageError(f"square colours do not alternate cleanly ({agree:.0%} of squares as expected): "
                         "ambiguous detection")
    note = "parity"
    if half_turn_symmetric(board):
        if agree < 0.5:
            raise ImageError("the squares at the grid's corners are white: not this board (its corner squares are black)")
        note = "half-turn symmetric board: ids by image convention"
        if _prefer_half_turn(grid):
            grid = grid[::-1, ::-1]
    elif agree < 0.5:
        grid = grid[::-1, ::-1]                   # the half-turn swaps the parity of every square
    _check_border(img, grid)
    return np.ascontiguousarray(grid), note


def parity_vote(img, grid, grey=None):
    """Fraction of the squares between detected corners whose colour fits the board's parity (square
    (a, b) black iff a + b even), judged against its neighbours so that shading does not matter;
    and their median local contrast as a fraction of the image's range (between its grey_levels)."""
    levels = square_levels(img, grid)                 # (ny-1, nx-1): square (a, b) = (i+1, j+1) at [j, i]
    b, a = np.mgrid[1:levels.shape[0] + 1, 1:levels.shape[1] + 1]
    expect_dark = (a + b) % 2 == 0
    d = levels - _neighbour_mean(levels)
    lo, hi = grey_levels(img) if grey is None else grey
    rng = float(hi - lo) or 1e-6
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


def square_levels(img: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Mean intensity near the centre of every square of an extended grid: (rows-1, cols-1)."""
    c = 0.25 * (ext[:-1, :-1] + ext[:-1, 1:] + ext[1:, :-1] + ext[1:, 1:])
    # sample a small cross around each centre, a quarter of the way to the corners
    pts = [c] + [c + 0.25 * (ext[a:a + ext.shape[0] - 1, b:b + ext.shape[1] - 1] - c)
                 for a in (0, 1) for b in (0, 1)]
    pts = np.stack(pts, 0)
    vals = ndimage.map_coordinates(img, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest")
    return vals.reshape(pts.shape[:-1]).mean(0)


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
