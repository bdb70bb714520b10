"""Seeded detection: start from given positions (the truth plus a random offset of seed_offset_px in
a random direction) and refine them as blind detection does: separates detector error from model
error. Seeded mode may read the truth; blind mode never does."""
from __future__ import annotations

import numpy as np

from scenes.board import Board

from .grid import local_scale
from .refine import corner_axes, grid_windows, refine_corners, take, uncertain
from .result import ImageResult, empty_result

SEEDED_MAX_MOVE = 3.0       # a corner may end at most 3x the offset (+0.5 px) from its start


def detect_seeded(img: np.ndarray, board: Board, seed_uv: np.ndarray, start_uv: np.ndarray,
                  max_move: float = np.inf, valid=None) -> ImageResult:
    """Refine given start positions; windows from the spacing of the seed grid (NaN: not visible).
    A corner that moves more than max_move px from its start has run off (e.g. at the edge of the
    image circle) and is dropped, as is one the edge model could not fit or fitted with a sigma_px
    above SIGMA_OUTLIER x the image's median: the report's detection rate counts them as missed."""
    nx, ny = board.inner
    n = board.n_corners
    grid = np.asarray(seed_uv, float).reshape(ny, nx, 2)
    spacing = local_scale(grid).ravel()
    start = np.asarray(start_uv, float)
    have = np.isfinite(start).all(axis=1) & np.isfinite(spacing)
    if not have.any():
        return empty_result(board, "no visible corner to refine", "seeded")
    uv = np.full((n, 2), np.nan)
    sigma = np.full(n, np.nan)
    fitted = np.zeros(n, bool)
    uv[have], sigma[have], _, fitted[have] = refine_corners(img, start[have], grid_windows(grid)[have],
                                                            take(corner_axes(grid), have), valid)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= img.shape[1] - 1) & (uv[:, 1] <= img.shape[0] - 1)
    ran_off = ~(np.linalg.norm(uv - start, axis=-1) <= max_move)
    drop = ~inside | ran_off | ~fitted
    drop |= uncertain(np.where(drop, np.nan, sigma))
    uv[drop], sigma[drop] = np.nan, np.nan
    return ImageResult(uv, sigma, "seeded+subpix")


def seed_positions(truth, board: Board, poses, offset_px, seed):
    """Per image: (truth uv grid with NaN where not visible, truth + random offset)."""
    n = board.n_corners
    rng = np.random.default_rng([int(seed), 0x5EED])
    out = []
    for pose in poses:
        t = truth[truth["pose"] == pose]
        uv = np.full((n, 2), np.nan)
        vis = t["visible"].to_numpy().astype(bool) if "visible" in t else np.ones(len(t), bool)
        k = t["corner"].to_numpy(dtype=int)[vis]
        uv[k] = t[["u", "v"]].to_numpy(dtype=float)[vis]
        phi = rng.uniform(0, 2 * np.pi, n)
        start = uv + offset_px * np.stack([np.cos(phi), np.sin(phi)], -1)
        out.append((uv, start))
    return out
