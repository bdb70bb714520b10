"""Geometry of a found grid of corners, (ny, nx, 2) image positions in id order (NaN where absent):
handedness, spacing, predictions from neighbours, extension past its edges, and the row check."""
from __future__ import annotations

import numpy as np

from .images import ImageError

MAX_BEND = 0.8              # largest second difference along a row, as a fraction of the spacing


def grid_handedness(grid: np.ndarray) -> np.ndarray:
    """Sign of cross(dP/di, dP/dj) for every cell of a (ny, nx, 2) grid."""
    di = grid[:-1, 1:] - grid[:-1, :-1]
    dj = grid[1:, :-1] - grid[:-1, :-1]
    return np.sign(di[..., 0] * dj[..., 1] - di[..., 1] * dj[..., 0])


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


def predict_any(g):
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


def place_missing(grid: np.ndarray) -> np.ndarray:
    """Place the corners a finder left out (NaN; only the grow finder does, on a board whose span
    it found whole) by extrapolating along the grid from their neighbours, again and again: the
    grid with every corner placed. A placed corner inside the image is a corner the finder missed:
    it is refined from its placement like any other (see region.outside_image for the others).
    ImageError if a corner cannot be placed."""
    holes = ~np.isfinite(grid).all(-1)
    g = grid.copy()
    for _ in range(sum(g.shape[:2])):
        todo = ~np.isfinite(g).all(-1)
        if not todo.any():
            break
        pred = predict_any(g)
        can = todo & np.isfinite(pred).all(-1)
        if not can.any():
            break
        g[can] = pred[can]
    if not np.isfinite(g).all():
        raise ImageError(f"{int(holes.sum())} corners missing from the grid and some cannot be placed: "
                         "partial detection")
    return g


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
