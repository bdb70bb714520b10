"""Subpixel refinement of corners: cv2.cornerSubPix per corner with a window that follows the local
spacing (a fixed fraction of the distance to the nearest grid neighbour, since the scale changes
4:1 inside one HH image), then the edge-model fit of subpix.py (the corner's two board lines as
curved edges with a symmetric profile, fitted to the pixels within 0.75 of a square), which
removes cornerSubPix's bias on the acute, curved corners of the outer field and gives each
corner's uncertainty (sigma_px, per coordinate). Also the X-junction test of a point, the repair
of corners that cornerSubPix left on an edge, and the rule that drops corners with an outlying
sigma_px."""
from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from .subpix import grid_axes, refine_edge_model
from .grid import local_scale, neighbour_spacing, predict_from_neighbours

WIN_FRACTION = 0.3          # cornerSubPix half-window as a fraction of the free neighbourhood (local_scale)
WIN_FLOOR, WIN_NEIGHBOUR = 5, 0.45   # ... but at least 5 px, where that stays within 0.45 of the neighbour distance
WIN_MIN, WIN_MAX = 2, 20    # half-window bounds, px
MIN_X_SCORE = 0.3           # below this x_junction_score a refined corner is re-started from its neighbours
SIGMA_OUTLIER = 5.0         # a corner with sigma_px above this x its image's median is dropped
CSP_MAX_RUN = 1.0           # px: where cornerSubPix moved a start farther, the edge model tries both
MAX_PREDICTION_OFF = 0.2    # a corner farther than this x spacing from its neighbours' prediction is re-started
EDGE_SCORE = -0.5           # below this (after the re-start) it sits on an edge: the grid is rejected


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


def corner_axes(grid: np.ndarray):
    """subpix.grid_axes of a (ny, nx, 2) grid, flattened to per-corner arrays in id order."""
    e_i, e_j, k_i, k_j = grid_axes(grid)
    return e_i.reshape(-1, 2), e_j.reshape(-1, 2), k_i.ravel(), k_j.ravel()


def take(axes, sel):
    """The per-corner arrays of corner_axes at the corners `sel`."""
    return tuple(a[sel] for a in axes)


def refine_corners(img: np.ndarray, uv: np.ndarray, half_win: np.ndarray, axes=None, valid=None):
    """cornerSubPix with one window per corner (grouped by size), then, where `axes` (the local
    board axes of each corner, from corner_axes) are given, the edge-model fit of subpix
    started from cornerSubPix's result (and also from the given start where cornerSubPix ran more
    than CSP_MAX_RUN px away: the fit with the smaller residual wins). valid: optional (H, W) mask
    of the pixels that are image (the edge model leaves the others out).
    Returns (uv, sigma_px, moved_px, fitted): sigma from the edge model where it fitted (fitted
    True), else NaN with cornerSubPix's position (fitted False: callers that asked for the edge
    model drop such corners, see blind.detect_blind)."""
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
        fit, sig, ok, info = refine_edge_model(img, out[sel], *take(axes, sel), valid=valid)
        # where cornerSubPix ran far from the start, the start is tried too (the better fit wins)
        far = np.nonzero(np.linalg.norm(out[sel] - uv[sel], axis=-1) > CSP_MAX_RUN)[0]
        if len(far):
            f2, s2, ok2, info2 = refine_edge_model(img, uv[sel[far]], *take(axes, sel[far]), valid=valid)
            pick = ok2 & (~ok[far] | (info2["rms"] < info["rms"][far]))
            fit[far[pick]], sig[far[pick]], ok[far[pick]] = f2[pick], s2[pick], True
        out[sel[ok]], sigma[sel[ok]], fitted[sel[ok]] = fit[ok], sig[ok], True
    return out, sigma, np.linalg.norm(out - uv, axis=-1), fitted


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
                                                                 take(corner_axes(grid), have), valid)
    return out, sigma, fitted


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


def is_x_junction(img, grid, threshold=None):
    """(ny, nx) mask: the point looks like a chessboard corner (point-symmetric ring, see
    x_junction_score) at the given score threshold (MIN_X_SCORE by default)."""
    scale = local_scale(grid).ravel()
    pts = grid.reshape(-1, 2)
    have = np.isfinite(pts).all(-1) & np.isfinite(scale)
    corr = np.full(len(pts), -1.0)                  # an absent corner is no X junction
    if have.any():
        corr[have] = x_junction_score(img, pts[have], np.maximum(0.3 * scale[have], 1.5))[0]
    return (corr > (MIN_X_SCORE if threshold is None else threshold)).reshape(grid.shape[:2])


def repair_edge_points(img, grid, sigma, fitted, valid=None):
    """cornerSubPix stays put on a straight edge or inside a square when the finder's start was off
    the corner: such points (not X junctions, or far from where their neighbours put them) are
    re-started from their neighbours' prediction and refined again; the better X junction is kept."""
    start = predict_from_neighbours(grid).reshape(-1, 2)
    off = np.linalg.norm(grid.reshape(-1, 2) - start, axis=-1) > MAX_PREDICTION_OFF * neighbour_spacing(grid).ravel()
    have = np.isfinite(grid).all(-1) & np.isfinite(start).all(-1).reshape(grid.shape[:2])
    bad = (~is_x_junction(img, grid) | off.reshape(grid.shape[:2])) & have     # absent corners stay absent
    if not bad.any():
        return grid.reshape(-1, 2), sigma, fitted
    win = grid_windows(grid)
    sel = bad.ravel()
    new, sig, _, fit_new = refine_corners(img, start[sel], win[sel], take(corner_axes(grid), sel), valid)
    uv = grid.reshape(-1, 2).copy()
    radius = np.maximum(0.3 * local_scale(grid).ravel()[sel], 1.5)
    ok = np.isfinite(new).all(axis=1)
    better = ok & (x_junction_score(img, np.where(ok[:, None], new, 0.0), radius)[0]
                   > x_junction_score(img, uv[sel], radius)[0])      # keep the re-start only if it helps
    idx = np.nonzero(sel)[0][better]
    sigma, fitted = sigma.copy(), fitted.copy()
    uv[idx], sigma[idx], fitted[idx] = new[better], sig[better], fit_new[better]
    return uv, sigma, fitted


def uncertain(sigma: np.ndarray) -> np.ndarray:
    """Corners whose fitted sigma_px exceeds SIGMA_OUTLIER x the median of the image's corners: the
    edge model fitted them badly (a square cut by the paper's edge, glare), so their positions are
    not to be trusted. On renders the largest ratio within an image is 2-2.5x (the outer field)."""
    ok = np.isfinite(sigma)
    if ok.sum() < 4:
        return np.zeros(len(sigma), bool)
    return ok & (sigma > SIGMA_OUTLIER * np.median(sigma[ok]))
