"""An independent reference renderer: numpy ray-plane intersection of the same board (issue 3).

It shares nothing with the Mitsuba path but the lens equations (numpy, float64) and the board
geometry (Board.radiance_at, computed from square indices, not from the texture). With the
"grid" sampler both renderers use the same film samples (the k x k strata centres of every
pixel), so their images agree pixel by pixel up to float32 rounding in Mitsuba; a
half-pixel shift, a flipped texture, a wrong pose direction or a wrong pupil sign in the
sensor shows up as a large difference.
"""
from __future__ import annotations

import math

import numpy as np


def grid_offsets(spp: int) -> np.ndarray:
    """(spp, 2) sample offsets inside a pixel, in pixels from its centre: the strata centres."""
    k = math.isqrt(spp)
    if k * k != spp:
        raise ValueError(f"grid sampling needs a square spp, got {spp}")
    a = (np.arange(k) + 0.5) / k - 0.5
    ox, oy = np.meshgrid(a, a)
    return np.stack([ox.ravel(), oy.ravel()], axis=-1)


def shade(lens, board, R, t, u, v, background: float) -> np.ndarray:
    """Radiance of the rays through film positions (u, v) (px, any shape); 0 where the lens has no ray."""
    rays = lens.unproject(np.stack([u, v], axis=-1))
    Rt = np.asarray(R).T
    o = (rays.origin - np.asarray(t)) @ Rt.T      # board frame: R^T (o - t)
    d = rays.direction @ Rt.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o[..., 2] / d[..., 2]
    hit = np.isfinite(s) & (s > 0)
    x = o[..., 0] + s * d[..., 0]
    y = o[..., 1] + s * d[..., 1]
    val = board.radiance_at(np.where(hit, x, np.inf), np.where(hit, y, np.inf))
    on_board = np.isfinite(val)
    front = o[..., 2] < 0                          # the emitting side faces -Z
    out = np.where(on_board, np.where(front, val, 0.0), background)
    return np.where(rays.valid, out, 0.0)


def render_reference(lens, board, R, t, spp: int = 16, background: float = 0.5, rows_per_chunk: int = 32) -> np.ndarray:
    """(H, W) float64 image of the board at pose (R, t), `grid` film samples, box filter."""
    w, h = lens.image_size
    off = grid_offsets(spp)
    img = np.empty((h, w))
    cols = np.arange(w, dtype=np.float64)
    for r0 in range(0, h, rows_per_chunk):
        rows = np.arange(r0, min(r0 + rows_per_chunk, h), dtype=np.float64)
        vv, uu = np.meshgrid(rows, cols, indexing="ij")
        u = uu[..., None] + off[:, 0]
        v = vv[..., None] + off[:, 1]
        img[r0:r0 + len(rows)] = shade(lens, board, R, t, u, v, background).mean(axis=-1)
    return img
