"""Starts for the edge model at a ChArUco corner, where the first starts failed (issue 16).

The clean X junction of a ChArUco corner reaches only the white margin between the markers and the
squares' sides, a few px at the rim of an HH image, so the edge model's window is small and its fit
converges only from a start within about a px of the corner. OpenCV's corner and the markers'
prediction are often 1-5 px off there (measured on scenes/charuco_rim.toml at 1024 px: 9 of 131
corners lost so, each fitted exactly from its true position). Two searches:

- saddle_near: the strongest saddle point of the image smoothed at SADDLE_SCALE of the cell;
- search_x_junction: the edge model started from every point of a 1 px lattice within
  SEARCH_PX of the given points. From such starts it also converges to places that are no
  corner: the meeting of a square's side with a marker's border, or a marker's own cells (measured
  on the 5 corners of one charuco_rim image that the first starts lost: false fits 3.4-6.7 px from
  the corner with point symmetry -0.5 to 0.84 on the rings below, the true ones 0.97-0.99; over
  the fits of seeds 3, 7 and 9, 92% of those on a true corner score above X_SYMMETRY on the inner
  ring, 98.6% on the outer, so the search gives up some corners rather than take a false one). A
  fit counts only where the image is point-symmetric about it on rings of RING_FRACTIONS of the
  clean cell (refine.x_junction_score above X_SYMMETRY), i.e. an X junction of the board's lines
  at the cell's scale; the corner is taken only where every such fit agrees within AGREE_PX (one X
  junction there), else it stays unfitted.

unlike_others then judges any fit against the image's other corners (contrast, edge width).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .refine import x_junction_score
from .subpix import refine_edge_model

SADDLE_SCALE = 0.12         # the saddle search smooths with this x the cell's side (markers' cells blur out)
SEARCH_PX = 3.0             # search_x_junction: starts on a 1 px lattice within this of each given point,
INNER_PX = 1.5              # ... those within this first
RING_FRACTIONS = (0.4, 0.7)  # rings, x the clean cell's shortest side, on which an X junction is point-symmetric
X_SYMMETRY = 0.9            # ... with x_junction_score above this on every ring
CONTRAST_RATIO = (0.85, 1.2)  # unlike_others: a fit's contrast outside this x the image's median
EDGE_RATIO_MAX = 1.5        # ... or its edge width above this x the median
MIN_LOOKS = 4               # ... judged where this many fits give the medians
AGREE_PX = 0.5              # every fit that passes must lie within this of the others: one X junction


def saddle_near(img: np.ndarray, pts: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(n, 2) the strongest saddle point (Hessian determinant most negative, image smoothed at
    SADDLE_SCALE of the cell, so that the markers' small cells blur out and the board's corner
    dominates) within `radius` px of each point (n,): a start for the edge model."""
    out = np.full((len(pts), 2), np.nan)
    h, w = img.shape
    for k, (p, r) in enumerate(zip(pts, radius)):
        R = int(np.ceil(r)) + 4
        x0, y0 = int(round(p[0])), int(round(p[1]))
        xa, xb, ya, yb = max(x0 - 2 * R, 0), min(x0 + 2 * R + 1, w), max(y0 - 2 * R, 0), min(y0 + 2 * R + 1, h)
        if xb - xa < 5 or yb - ya < 5:
            continue
        patch = ndimage.gaussian_filter(np.asarray(img[ya:yb, xa:xb], np.float64), max(1.0, SADDLE_SCALE * 2 * r))
        gy, gx = np.gradient(patch)
        gyy, gyx = np.gradient(gy)
        _, gxx = np.gradient(gx)
        sad = gyx ** 2 - gxx * gyy
        yy, xx = np.mgrid[ya:yb, xa:xb]
        sad[np.hypot(xx - p[0], yy - p[1]) > r] = -np.inf
        j = np.unravel_index(np.argmax(sad), sad.shape)
        if np.isfinite(sad[j]) and sad[j] > 0:
            out[k] = (xx[j], yy[j])
    return out


def point_symmetric(img, pts, e_i, e_j) -> np.ndarray:
    """(n,) bool: the image is point-symmetric about each point (n, 2) on rings of RING_FRACTIONS of
    its clean cell (axes e_i, e_j (n, 2)): an X junction at the cell's scale (module docstring)."""
    cell = np.minimum(np.linalg.norm(e_i, axis=1), np.linalg.norm(e_j, axis=1))
    sym = np.ones(len(pts), bool)
    for frac in RING_FRACTIONS:
        if len(pts):
            sym &= x_junction_score(np.asarray(img, float), pts, np.maximum(frac * cell, 1.0))[0] > X_SYMMETRY
    return sym


def _lattice() -> np.ndarray:
    g = np.arange(-int(SEARCH_PX), int(SEARCH_PX) + 1, dtype=float)
    off = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return off[np.hypot(*off.T) <= SEARCH_PX + 1e-9]


def search_x_junction(img, centres, e_i, e_j, k_i, k_j, valid=None):
    """The edge model from a lattice of starts around each corner's centres (n, c, 2) (NaN rows: none),
    with its clean cell's axes e_i, e_j (n, 2) and curvatures (module docstring): the starts within
    INNER_PX first, the rest of the lattice only for the corners where none of those passed. Returns
    (uv (n, 2), sigma (n,), ok (n,), look (n, 2): the fit's contrast and edge width): ok where the
    passing fits agree on one X junction."""
    off = _lattice()
    inner = np.hypot(*off.T) <= INNER_PX
    out, sigma, found, look, any_pass = _search(img, centres, off[inner], e_i, e_j, k_i, k_j, valid)
    rest = np.nonzero(~any_pass)[0]
    if len(rest):
        r = _search(img, np.asarray(centres)[rest], off[~inner], e_i[rest], e_j[rest], k_i[rest], k_j[rest], valid)
        out[rest], sigma[rest], found[rest], look[rest] = r[:4]
    return out, sigma, found, look


def _search(img, centres, off, e_i, e_j, k_i, k_j, valid):
    """search_x_junction from the starts centres + off: (uv, sigma, ok, look, any fit passed (n,))."""
    n = len(centres)
    st = (np.asarray(centres, float)[:, :, None, :] + off[None, None]).reshape(n, -1, 2)   # (n, s, 2)
    s = st.shape[1]
    rep = lambda a: np.repeat(np.asarray(a, float), s, axis=0)  # noqa: E731
    flat = st.reshape(-1, 2)
    use = np.isfinite(flat).all(1)
    fit = np.full_like(flat, np.nan)
    sig = np.full(len(flat), np.nan)
    good = np.zeros(len(flat), bool)
    lk = np.full((len(flat), 2), np.nan)
    if use.any():
        f, g, ok, info = refine_edge_model(img, flat[use], rep(e_i)[use], rep(e_j)[use], rep(k_i)[use], rep(k_j)[use],
                                           valid=valid)
        sym = point_symmetric(img, f[ok], rep(e_i)[use][ok], rep(e_j)[use][ok])
        k = np.nonzero(use)[0][np.nonzero(ok)[0][sym]]
        fit[k], sig[k], good[k] = f[ok][sym], g[ok][sym], True
        lk[k] = np.stack([info["contrast"], info["edge_sigma"]], -1)[ok][sym]
    fit, sig, good, lk = fit.reshape(n, s, 2), sig.reshape(n, s), good.reshape(n, s), lk.reshape(n, s, 2)
    out = np.full((n, 2), np.nan)
    sigma = np.full(n, np.nan)
    found = np.zeros(n, bool)
    look = np.full((n, 2), np.nan)
    for c in range(n):
        p = fit[c][good[c]]
        if not len(p):
            continue
        med = np.median(p, axis=0)
        if np.linalg.norm(p - med, axis=1).max() > AGREE_PX:
            continue                        # two X junctions within reach: not one corner
        best = np.argmin(np.linalg.norm(p - med, axis=1))
        out[c], sigma[c], found[c], look[c] = p[best], sig[c][good[c]][best], True, lk[c][good[c]][best]
    return out, sigma, found, look, good.any(1)


def unlike_others(look: np.ndarray) -> np.ndarray:
    """(n,) bool: fits (contrast, edge width) (n, 2) (NaN: none) unlike the image's other corners: one
    board in one image has one contrast and one blur, and a fit on a square's side meeting a marker's
    border has less of the first and more of the second (measured over the rim scenes and random
    ChArUco cases: every fit within 0.5 px of a true corner had 0.93-2.05 x its image's median
    contrast, 99% of them 0.98-1.02, and at most 1.27 x its median edge width; the fits 1.8-12 px off
    0-0.81 x or 1.5-5.7 x in most cases). Judged where MIN_LOOKS fits give the medians."""
    have = np.isfinite(look).all(1)
    out = np.zeros(len(look), bool)
    if have.sum() < MIN_LOOKS:
        return out
    con, edge = look[have].T / np.median(look[have], axis=0)[:, None]
    out[have] = (con < CONTRAST_RATIO[0]) | (con > CONTRAST_RATIO[1]) | (edge > EDGE_RATIO_MAX)
    return out
