"""X junctions of an image: the chessboard corners, found one by one with no board model (issue 16).

Candidates are the saddle points of the image at several blur scales (det Hessian < 0, scale
normalised), moved to the blurred image's stationary point by Newton steps. A candidate is an X
junction when rings of growing radius around it, from the smallest (1.5 px) outwards, each cross
the ring's mid level exactly four times at point-symmetric angles (two lines through the point)
and those angles stay the same from ring to ring: the two board lines pass through the point.
Edges (two crossings), the board's L corners (not symmetric) and the centres of thin sheared
cells (their rings cross the cell's long sides at angles that change with the radius, and the
smallest rings lie inside the cell) are not X junctions. The largest consistent ring gives the
junction's scale, the crossing angles its two edge directions (the cells may be sheared and
anisotropic: the two directions need not be perpendicular).

    junctions(img) -> Junctions(pts (n, 2), dirs (n, 2, 2) unit line directions, scale (n,))
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

SIGMAS = (0.8, 1.2, 1.8, 2.7, 4.0)     # blur scales of the saddle response, px
NEWTON_SIGMA, MAX_RUN = 1.0, 2.5       # blur of the stationary-point search, px; farthest move from a candidate
REL_THRESHOLD = 0.04                    # candidate: saddle response above this x the image's 99.9th percentile
RADII = 1.5 * 1.35 ** np.arange(11)     # ring radii, px: 1.5 .. 30
N_ANGLES = 64                           # samples per ring
MIN_RINGS = 3                           # an X junction: at least this many consecutive consistent rings ...
FIRST_RING = 0                          # ... the first of them this ring (the lines reach the point)
SHARP_RING = 2                          # the lines' angles from this ring on
ANGLE_TOL = np.radians(14.0)            # crossings point-symmetric and ring-to-ring stable to this
MIN_CONTRAST = 0.12                     # a ring's p90 - p10 at least this fraction of the image's p99 - p1
MIN_LINE_ANGLE = np.radians(12.0)       # the two lines at least this far apart (a degenerate X is no corner)


@dataclass
class Junctions:
    pts: np.ndarray         # (n, 2) x, y px
    dirs: np.ndarray        # (n, 2, 2) unit direction of each of the two lines through the point
    scale: np.ndarray       # (n,) radius of the largest consistent ring, px


def saddle_responses(f: np.ndarray, sigmas=SIGMAS):
    """Scale-normalised saddle strength -(det H) sigma^4 (> 0 at saddles) at each blur scale."""
    out = []
    for s in sigmas:
        g = cv2.GaussianBlur(f, (0, 0), s)
        gxx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
        gyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
        gxy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3)   # all three kernels are 4x the differences
        out.append(-(gxx * gyy - gxy ** 2) * s ** 4)
    return out


def saddle_points(f: np.ndarray, sigmas=SIGMAS, rel: float = REL_THRESHOLD) -> np.ndarray:
    """Local maxima of the saddle response at each scale above rel x the 99.9th percentile of the
    strongest response over all scales (a sheared junction's maximum moves with the scale: the union
    of the scales' maxima, one of which lies near it): points (n, 2)."""
    resp = saddle_responses(f, sigmas)
    best = np.max(resp, axis=0)
    if not (best > 0).any():
        return np.zeros((0, 2))
    thr = rel * np.percentile(best[best > 0], 99.9)
    pts = []
    for r in resp:
        ys, xs = np.nonzero((r == ndimage.maximum_filter(r, size=3)) & (r > thr))
        pts.append(np.stack([xs, ys], -1))
    return np.unique(np.concatenate(pts), axis=0).astype(np.float64)


def newton_saddle(f: np.ndarray, pts: np.ndarray, steps: int = 4, sigma: float = NEWTON_SIGMA):
    """Move each point to the stationary point of the image blurred at `sigma` (Newton on the
    gradient, steps of at most 1 px; a small blur: a larger one mixes in the neighbouring corners of
    thin cells); a point that would run farther than MAX_RUN px is dropped (NaN)."""
    out = pts.copy()
    if len(pts):
        sel = np.arange(len(pts))
        g = cv2.GaussianBlur(f, (0, 0), sigma)
        d = {k: cv2.Sobel(g, cv2.CV_32F, *k, ksize=3) / (8.0 if sum(k) == 1 else 1.0) for k in ((1, 0), (0, 1))}
        d[(2, 0)] = np.diff(g, 2, axis=1, prepend=g[:, :1], append=g[:, -1:])
        d[(0, 2)] = np.diff(g, 2, axis=0, prepend=g[:1], append=g[-1:])
        d[(1, 1)] = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) / 4.0
        p = out[sel]
        for _ in range(steps):
            v = {k: ndimage.map_coordinates(a, [p[:, 1], p[:, 0]], order=1, mode="nearest") for k, a in d.items()}
            det = v[(2, 0)] * v[(0, 2)] - v[(1, 1)] ** 2
            det = np.where(np.abs(det) > 1e-12, det, np.nan)
            dx = -(v[(0, 2)] * v[(1, 0)] - v[(1, 1)] * v[(0, 1)]) / det
            dy = -(v[(2, 0)] * v[(0, 1)] - v[(1, 1)] * v[(1, 0)]) / det
            step = np.stack([dx, dy], -1)
            n = np.linalg.norm(step, axis=-1, keepdims=True)
            p = p + step * np.minimum(1.0, 1.0 / np.maximum(n, 1e-12))
        out[sel] = p
    run = np.linalg.norm(out - pts, axis=-1)
    out[~(run <= MAX_RUN)] = np.nan
    return out


def ring_crossings(img: np.ndarray, pts: np.ndarray, r: float, contrast: float):
    """For each point, the ring of radius r: (ok (n,), line angles (n, 2) in [0, pi)): ok where the ring
    has contrast, crosses its mid level exactly 4 times, and the crossings are point-symmetric
    (two lines through the point, at the returned angles)."""
    th = np.linspace(0, 2 * np.pi, N_ANGLES, endpoint=False)
    x = pts[:, 0, None] + r * np.cos(th)
    y = pts[:, 1, None] + r * np.sin(th)
    v = ndimage.map_coordinates(img, [y.ravel(), x.ravel()], order=1, mode="nearest").reshape(x.shape)
    lo, hi = np.percentile(v, 10, axis=1), np.percentile(v, 90, axis=1)
    s = v - 0.5 * (lo + hi)[:, None]
    s = np.where(s == 0, 1e-9, s)
    nxt = np.roll(s, -1, axis=1)
    cross = np.sign(s) != np.sign(nxt)
    ok = (cross.sum(1) == 4) & (hi - lo > MIN_CONTRAST * contrast)
    ang = np.full((len(pts), 2), np.nan)
    idx = np.nonzero(ok)[0]
    if not len(idx):
        return ok, ang
    k = np.nonzero(cross[idx])[1].reshape(-1, 4)                       # sample index before each crossing
    a, b = np.take_along_axis(s[idx], k, 1), np.take_along_axis(nxt[idx], k, 1)
    c = (k + a / (a - b)) * (2 * np.pi / N_ANGLES)                     # crossing angles, increasing
    opp1 = _angle_diff(c[:, 2] - c[:, 0], np.pi)
    opp2 = _angle_diff(c[:, 3] - c[:, 1], np.pi)
    sym = (np.abs(opp1) < ANGLE_TOL) & (np.abs(opp2) < ANGLE_TOL)
    la = np.mod(c[:, 0] + 0.5 * opp1, np.pi)
    lb = np.mod(c[:, 1] + 0.5 * opp2, np.pi)
    sep = np.abs(_angle_diff(la - lb, 0.0, np.pi))
    good = sym & (sep > MIN_LINE_ANGLE)
    ok[idx] = good
    ang[idx[good]] = np.stack([la, lb], -1)[good]
    return ok, ang


def _angle_diff(a, ref, period=2 * np.pi):
    """a - ref wrapped to [-period/2, period/2)."""
    return np.mod(a - ref + period / 2, period) - period / 2


def _same_lines(a, b):
    """(n,) the line pairs a and b (n, 2) angles mod pi agree, in either order, within ANGLE_TOL."""
    d = lambda x, y: np.abs(_angle_diff(x, y, np.pi))      # noqa: E731
    straight = np.maximum(d(a[:, 0], b[:, 0]), d(a[:, 1], b[:, 1]))
    swapped = np.maximum(d(a[:, 0], b[:, 1]), d(a[:, 1], b[:, 0]))
    return np.minimum(straight, swapped) < ANGLE_TOL, swapped < straight


def classify(img: np.ndarray, pts: np.ndarray, contrast: float | None = None):
    """The ring test of the module docstring for given points: (is_x (n,), line angles (n, 2): their
    mean over the run's rings from SHARP_RING on (blur bends the crossings of the smallest rings
    towards an acute wedge's bisector), scale (n,): the largest consistent ring's radius)."""
    n = len(pts)
    if contrast is None:
        contrast = float(np.percentile(img, 99) - np.percentile(img, 1)) or 1e-6
    run = np.zeros(n, int)          # consecutive consistent rings so far
    alive = np.ones(n, bool)        # the run can still grow
    ref = np.full((n, 2), np.nan)   # the run's mean angles
    outer = np.zeros((n, 2))        # sum of the angles at rings from SHARP_RING on (less blurred)
    n_outer = np.zeros(n)
    scale = np.zeros(n)
    for k, r in enumerate(RADII):
        sel = np.nonzero(alive)[0]
        if not len(sel):
            break
        ok, ang = ring_crossings(img, pts[sel], float(r), contrast)
        start = ok & (run[sel] == 0)
        if k > FIRST_RING:                       # a run must start at one of the smallest rings
            start[:] = False
        cont = ok & (run[sel] > 0)
        if cont.any():
            same, swap = _same_lines(ref[sel[cont]], ang[cont])
            a = ang[cont]
            a[swap] = a[swap][:, ::-1]
            cont_idx = sel[cont]
            m = cont_idx[same]
            a = _unwrap_to(a[same], ref[m])
            ref[m] = (ref[m] * run[m, None] + a) / (run[m, None] + 1)   # running mean
            if k >= SHARP_RING:
                outer[m] += a
                n_outer[m] += 1
            stop = cont_idx[~same]
            alive[stop] = False
            run[cont_idx[same]] += 1
            scale[cont_idx[same]] = r
        s_idx = sel[start]
        run[s_idx], ref[s_idx], scale[s_idx] = 1, ang[start], r
        ended = sel[~ok & (run[sel] > 0)]        # the run ends at the first ring that fails
        alive[ended] = False
        if k >= FIRST_RING:
            alive[sel[~ok & (run[sel] == 0)]] = False
    is_x = run >= MIN_RINGS
    ang = np.where((n_outer > 0)[:, None], outer / np.maximum(n_outer, 1)[:, None], ref)
    return is_x, np.mod(ang, np.pi), scale


def _unwrap_to(a, ref):
    """Angles a (mod pi) moved by multiples of pi to lie within pi/2 of ref."""
    return ref + _angle_diff(a, ref, np.pi)


def junctions(img: np.ndarray, valid: np.ndarray | None = None) -> Junctions:
    """The X junctions of an image (float, any range): see the module docstring."""
    f = np.ascontiguousarray(img, dtype=np.float32)
    q = newton_saddle(f, saddle_points(f))
    h, w = f.shape
    ok = np.isfinite(q).all(1) & (q[:, 0] >= 1) & (q[:, 1] >= 1) & (q[:, 0] <= w - 2) & (q[:, 1] <= h - 2)
    q = q[ok]
    is_x, ang, scale = classify(f, q)
    q, ang, scale = q[is_x], ang[is_x], scale[is_x]
    q, ang, scale = _merge(q, ang, scale)
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)              # (n, 2 lines, 2)
    return Junctions(q, dirs, scale)


def _merge(q, ang, scale, dist: float = 1.0):
    """One point per junction: of points within `dist` px of each other the one of largest scale."""
    if len(q) < 2:
        return q, ang, scale
    order = np.argsort(-scale, kind="stable")
    q, ang, scale = q[order], ang[order], scale[order]
    from scipy.spatial import cKDTree

    keep = np.ones(len(q), bool)
    for i, j in sorted(cKDTree(q).query_pairs(dist)):
        if keep[i] and keep[j]:
            keep[j] = False
    return q[keep], ang[keep], scale[keep]
