"""Starts for the edge model at a ChArUco corner, where the first starts failed (issue 16).

The clean X junction of a ChArUco corner reaches only the white margin between the markers and the
squares' sides, a few px at the rim of an HH image, so the edge model's window is small and its fit
converges only from a start within about a px of the corner. OpenCV's corner and the markers'
prediction are often 1-5 px off there (measured on scenes/charuco_rim.toml at 1024 px: 9 of 131
corners lost so, each fitted exactly from its true position). Worse, on a small board or where the
markers take most of a square the clean cell is 2-4 px and the edge model cannot fit in it at all:
its window shrinks to 2-6 pixels once the edge width is known (measured on 8 random ChArUco cases,
seeds 8-15 of harness.robustness, 946 visible corners to 125 deg: 75 of the 117 corners blind
detection missed had passed every id check and failed only the fit; from their true positions the
clean-cell fit failed for most of them).

- fit_marker_free: the edge model in a window of FREE_SQUARES of a square along the corner's two
  board lines, the markers' pixels left out (charuco_refine.marker_side_mask: the two black squares
  are whole and each line runs on between a black square and a white strip, so the X junction's
  edges reach half a square while the clean cell is only the strip's width). The mask is placed at
  the start, so each fit is made twice, the second from the first's corner with the mask placed
  there (and the first fit's edge width), and counts only where the two agree within AGREE_PX
  (measured from starts 0.7 / 1.5 / 2.5 px off the true corners of those cases, in random directions:
  98% / 90% / 70% converged, none more than 1 px from the corner; from the true corners 99.5%, where
  the clean cell fitted 89%);
- cross_search: for a square large beside SEARCH_PX (at the rim the lines' predictions of a grown
  corner are 0.1-0.3 square off, 6-25 px on squares of 40-90 px), the point of best cross_score
  near the start, on a lattice within COARSE_SQUARES along both axes: the image beside the four
  arms of the two lines must alternate black and white as an X of the board does, a pattern no
  marker cell and no square side meeting a marker's border gives over half a square;
- saddle_near: the strongest saddle point of the image smoothed at SADDLE_SCALE of the cell;
- search_x_junction: fit_marker_free from the given centres and cross_search's point, then the
  clean-cell edge model started from every point of a 1 px lattice within SEARCH_PX of the given
  points. From such starts it also converges to places that are no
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

from .charuco_refine import marker_side_mask
from .refine import x_junction_score
from .subpix import refine_edge_model

SADDLE_SCALE = 0.12         # the saddle search smooths with this x the cell's side (markers' cells blur out)
SEARCH_PX = 3.0             # search_x_junction: starts on a 1 px lattice within this of each given point,
INNER_PX = 1.5              # ... those within this first
RING_FRACTIONS = (0.4, 0.7)  # rings, x the clean cell's shortest side, on which an X junction is point-symmetric
X_SYMMETRY = 0.9            # ... with x_junction_score above this on every ring
MIN_RING_PX = 1.5           # ... and at least this radius: on a ring of 1 px the pixels' own grid breaks the
                            # symmetry of a true corner (measured on random ChArUco cases, seeds 8-15: the
                            # edge model's fits from the true corners that scored under X_SYMMETRY mostly did
                            # so on a 1 px inner ring, 0.72-0.9, and 0.94-0.99 at 0.55-0.7 of the cell)
CONTRAST_RATIO = (0.85, 1.2)  # unlike_others: a fit's contrast outside this x the image's median
EDGE_RATIO_MAX = 1.5        # ... or its edge width above this x the median
MIN_LOOKS = 4               # ... judged where this many fits give the medians
AGREE_PX = 0.5              # every fit that passes must lie within this of the others: one X junction
FREE_SQUARES = 0.5          # the marker-free fits: the edge model's axes are this x a square (its window 0.75 of it)
COARSE_SQUARES = 0.35       # the marker-free fits start also from the best X of the board's lines (cross_score)
                            # within this of the first centre along both axes,
COARSE_STEP = 0.25          # ... on a lattice of this x the clean cell (at least 1 px),
CROSS_AT = (0.1, 0.2, 0.3)    # cross_score's samples: squares along each of the four arms of the corner's lines
CROSS_MIN = 0.8             # ... taken where |cross_score| reaches this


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
            sym &= x_junction_score(np.asarray(img, float), pts, np.maximum(frac * cell, MIN_RING_PX))[0] > X_SYMMETRY
    return sym


def _lattice() -> np.ndarray:
    g = np.arange(-int(SEARCH_PX), int(SEARCH_PX) + 1, dtype=float)
    off = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return off[np.hypot(*off.T) <= SEARCH_PX + 1e-9]


def search_x_junction(img, centres, e_i, e_j, k_i, k_j, valid=None, margin=None):
    """The edge model from a lattice of starts around each corner's centres (n, c, 2) (NaN rows: none),
    with its clean cell's axes e_i, e_j (n, 2) and curvatures (module docstring): given the board's
    margin (squares), first in the marker-free window (charuco_window) from each centre in turn and
    from the best X of the board's lines near the first (cross_search); then the starts within INNER_PX
    in the clean cell, the rest of the
    lattice only for the corners where none of those passed. Returns (uv (n, 2), sigma (n,), ok (n,),
    look (n, 2): the fit's contrast and edge width): ok where the passing fits agree on one X junction."""
    centres = np.asarray(centres, float)
    n = len(centres)
    out, sigma, found, look = np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, bool), np.full((n, 2), np.nan)
    if margin is not None and n:
        coarse = cross_search(img, centres[:, 0], e_i / margin, e_j / margin, margin)
        tries = [centres[:, c] for c in range(centres.shape[1])] + [coarse]
        for st in tries:
            todo = np.nonzero(~found & np.isfinite(st).all(1))[0]
            if not len(todo):
                continue
            f, g, ok, lk = fit_marker_free(img, st[todo], e_i[todo] / margin, e_j[todo] / margin, k_i[todo], k_j[todo],
                                           margin, valid)
            ok[ok] = point_symmetric(img, f[ok], e_i[todo][ok], e_j[todo][ok])
            k = todo[ok]
            out[k], sigma[k], found[k], look[k] = f[ok], g[ok], True, lk[ok]
    left = np.nonzero(~found)[0]
    if len(left):
        r = _lattice_search(img, centres[left], e_i[left], e_j[left], k_i[left], k_j[left], valid)
        out[left], sigma[left], found[left], look[left] = r
    return out, sigma, found, look


def fit_marker_free(img, starts, e_i, e_j, k_i, k_j, margin: float, valid=None):
    """The edge model from starts (n, 2) (NaN: none) in the marker-free window (module docstring);
    e_i, e_j (n, 2) one square along the board axes, k_i, k_j (n,) the lines' curvatures. Returns
    (uv (n, 2), sigma (n,), ok (n,), look (n, 2): the fit's contrast and edge width)."""
    n = len(starts)
    out, sigma, ok, look = np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, bool), np.full((n, 2), np.nan)
    idx = np.nonzero(np.isfinite(starts).all(1) & np.isfinite(e_i).all(1) & np.isfinite(e_j).all(1))[0]
    if not len(idx):
        return out, sigma, ok, look
    ax_i, ax_j, ki, kj = FREE_SQUARES * e_i[idx], FREE_SQUARES * e_j[idx], k_i[idx], k_j[idx]

    def fit(at, edge):
        free = ~marker_side_mask(img.shape, at, e_i[idx], e_j[idx], margin, edge)
        return refine_edge_model(img, at, ax_i, ax_j, ki, kj, valid=free if valid is None else free & valid)

    f1, _, ok1, info1 = fit(starts[idx], np.full(len(idx), np.nan))
    f1 = np.where(ok1[:, None], f1, np.nan)
    f2, s2, ok2, info = fit(f1, info1["edge_sigma"])
    good = ok1 & ok2 & (np.linalg.norm(f2 - f1, axis=1) <= AGREE_PX)
    k = idx[good]
    out[k], sigma[k], ok[k] = f2[good], s2[good], True
    look[k] = np.stack([info["contrast"], info["edge_sigma"]], -1)[good]
    return out, sigma, ok, look


def cross_score(img, pts, e_i, e_j, margin: float) -> np.ndarray:
    """(n,) how well the image about each point (n, 2) is an X of the board's two lines along its
    square's axes e_i, e_j (n, 2): the correlation of the intensity beside the four arms (CROSS_AT
    squares along each, half the white margin to either side: a black square on one side, the white
    strip between the line and the next marker on the other) with the quadrants' alternating colours.
    Near +-1 only on a board corner: a marker's own cells, a square's side meeting a marker's border,
    or a point off the lines do not alternate so along half a square (its sign: which pair is white)."""
    pts, e_i, e_j = (np.asarray(a, float).reshape(-1, 2) for a in (pts, e_i, e_j))
    samples, pattern = [], []
    for arm, side in ((e_i, e_j), (e_j, e_i)):
        for sa in (1, -1):
            for d in CROSS_AT:
                for ss in (1, -1):
                    samples.append(pts + sa * d * arm + ss * 0.5 * margin * side)
                    pattern.append(sa * ss)
    q = np.stack(samples, 1)                                   # (n, 24, 2)
    v = ndimage.map_coordinates(np.asarray(img, float), [q[..., 1].ravel(), q[..., 0].ravel()], order=1,
                                mode="nearest").reshape(q.shape[:2])
    v = v - v.mean(1, keepdims=True)
    P = np.array(pattern, float)
    return (v @ P) / np.maximum(np.linalg.norm(v, axis=1) * np.linalg.norm(P), 1e-12)


def cross_search(img, centres, e_i, e_j, margin: float) -> np.ndarray:
    """(n, 2) the point of best |cross_score| within COARSE_SQUARES along both board axes of each
    centre (n, 2), on a lattice of COARSE_STEP of the clean cell along each (at least 1 px); NaN where
    none reaches CROSS_MIN, or where the search would reach no farther than the lattice of starts
    (SEARCH_PX)."""
    out = np.full((len(centres), 2), np.nan)
    for k, (c, a, b) in enumerate(zip(np.asarray(centres, float), e_i, e_j)):
        if not (np.isfinite(c).all() and np.isfinite(a).all() and np.isfinite(b).all()):
            continue
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        if COARSE_SQUARES * max(la, lb) <= SEARCH_PX:
            continue
        ga = np.arange(-COARSE_SQUARES, COARSE_SQUARES + 1e-9, max(1.0 / la, COARSE_STEP * margin))
        gb = np.arange(-COARSE_SQUARES, COARSE_SQUARES + 1e-9, max(1.0 / lb, COARSE_STEP * margin))
        s, t = (x.ravel() for x in np.meshgrid(ga, gb))
        pts = c + s[:, None] * a + t[:, None] * b
        sc = np.abs(cross_score(img, pts, np.broadcast_to(a, pts.shape), np.broadcast_to(b, pts.shape), margin))
        best = int(np.argmax(sc))
        if sc[best] >= CROSS_MIN:
            out[k] = pts[best]
    return out


def _lattice_search(img, centres, e_i, e_j, k_i, k_j, valid):
    """search_x_junction's lattice in the clean cell."""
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
