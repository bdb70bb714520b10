"""The edge model's pixel-locking error: the part of a corner's error that no noise-based sigma sees
(issue 16, check 3).

subpix.py fits each edge with an erf profile of width sigma. A sharp image's edge is not that: a
pixel integrates the step over its area (box filter), blurred by the optics (Gaussian of std s, so
the profile's variance is 1/12 + s^2 for an edge along a pixel axis). The erf fitted to such an
edge puts it off by b(phi), a periodic function of the edge's sub-pixel phase phi (where the step
falls inside its pixel): the bias of an erf of width sigma fitted to box-sampled samples of the
true profile. It is deterministic, so the fit's residuals cannot show it as noise (it survives any
spp: measured on the random suite, the same corners keep it at 256 spp); but an edge that is tilted
by alpha against the pixel grid crosses its rows at phases phi0 + j tan(alpha), j = 1 .. l, and
its fitted offset at the corner is their weighted mean (weights w_j of the offset at j = 0 of a
quadratic through them: the model fits each edge's offset, angle and curvature), so the error
averages away unless the edge runs within a few degrees of a pixel axis. Over a uniform phi0
(the corner's sub-pixel position is unknown) the edge's offset has the variance

    beta^2 = sum_m P_m(sigma) |D_m|^2,   D_m = sum_j w_j exp(2 pi i m j tan(alpha))

with P_m the power of the m-th harmonic of b. b is computed here from first principles (1-D
least squares of the erf at width sigma on one column of box pixels crossed by the step at angle
alpha, blurred by s^2 = sigma^2 - 1/12: the pixel's footprint across a tilted edge is a trapezoid,
in closed form; nothing measured on renders), once per process (about 1 s), on a grid of widths
and angles. At 45 deg the rows repeat each other's phase too (tan = 1), but the trapezoid profile
is closer to the erf: b is 5x smaller there than along an axis. The two edges' offsets move the corner to
N^-1 (beta_1, beta_2) (N: the rows of the two edge normals), independently.

    from harness.detect.pixel_lock import lock_covariance
    cov = lock_covariance(phi1, phi2, sigma, rows1, rows2)    # (n, 2, 2) px^2
"""
from __future__ import annotations

import functools

import numpy as np
from scipy.special import ndtr

HARMONICS = 8                     # harmonics of b(phi) kept (the rest carry < 1e-6 of its power)
PHASES = 64                       # phases per period at which b is computed
HALF_SPAN = 6                     # pixel rows each side of the step in the 1-D fit
FROZEN = 1e-14                    # a 1-D fit whose step fell below this (in m, a and c) is converged: not stepped again
GN_STEPS = 15                     # Gauss-Newton steps of the 1-D fits (from the true offset: converged to 1e-6 px)
WIDTHS = np.geomspace(0.18, 3.0, 40)   # the table's edge widths (px): narrower, the 1-D fit degenerates (taken as 0.18)
TILTS = np.radians(np.linspace(0.0, 45.0, 19))   # the table's edge angles to the nearer pixel axis
_TABLE = _DONE = None    # the table, filled lazily (_fill)


def _ramp2(x, s):
    """Second antiderivative of Phi(x / s) (s = 0: of the unit step)."""
    if s < 1e-9:
        return 0.5 * np.maximum(x, 0.0) ** 2
    t = x / s
    return s * s * (0.5 * (t * t + 1.0) * ndtr(t) + 0.5 * t * np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi))


def _ramp1(x, s):
    """First antiderivative of Phi(x / s) (s = 0: of the unit step)."""
    if s < 1e-9:
        return np.maximum(x, 0.0)
    t = x / s
    return s * (t * ndtr(t) + np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi))


def _pixel_values(d, tilt, s):
    """Box pixels (unit squares) whose centres lie at normal distance d from a straight step edge at
    angle tilt to a pixel axis, blurred by a Gaussian of std s: the mean of Phi((d + U1 cos + U2 sin)
    / s) over the pixel, in closed form (the box projected on the normal is a trapezoid)."""
    a, b = np.cos(tilt), np.sin(tilt)
    if b < 1e-3:
        return (_ramp1(d + a / 2, s) - _ramp1(d - a / 2, s)) / a
    return (_ramp2(d + (a + b) / 2, s) - _ramp2(d + (a - b) / 2, s) - _ramp2(d - (a - b) / 2, s)
            + _ramp2(d - (a + b) / 2, s)) / (a * b)


def _phase_bias(width, tilt: float = 0.0) -> np.ndarray:
    """(PHASES,) normal offset of the erf of the given width fitted (m + a Phi(d / width), d the
    pixel centres' normal distance) to one column of box pixels crossed by a step edge at angle
    tilt to the rows, the edge at the phases k / PHASES of a pixel row, blurred by
    s^2 = width^2 - 1/12 where that is positive (the profile's variance is 1/12 + s^2 at any tilt);
    Gauss-Newton on (m, a, c), all phases at once. width may be an array (W,): then (W, PHASES)."""
    widths = np.atleast_1d(np.asarray(width, float))
    y0 = np.tile(np.arange(PHASES) / PHASES - 0.5, len(widths))
    wd = np.repeat(widths, PHASES)[:, None]
    j = np.arange(-HALF_SPAN, HALF_SPAN + 1.0)
    cs = np.cos(tilt)
    v = np.concatenate([_pixel_values((j[None] - y0[:PHASES, None]) * cs, tilt, np.sqrt(max(w ** 2 - 1.0 / 12.0, 0.0)))
                        for w in widths])                                 # (W * PHASES, rows)
    p = np.stack([np.zeros_like(y0), np.ones_like(y0), y0], -1)          # m, a, c (rows) per phase
    live = np.arange(len(y0))            # fits still moving: one whose step fell below FROZEN is done
    for _ in range(GN_STEPS):
        pl, wl = p[live], wd[live]
        z = (j[None] - pl[:, 2:3]) * cs / wl
        F = ndtr(z)
        r = v[live] - (pl[:, 0:1] + pl[:, 1:2] * F)
        Jf = np.stack([np.ones_like(F), F, -pl[:, 1:2] * np.exp(-0.5 * z ** 2) * cs / (np.sqrt(2 * np.pi) * wl)], -1)
        step = np.linalg.solve(Jf.transpose(0, 2, 1) @ Jf + 1e-12 * np.eye(3), Jf.transpose(0, 2, 1) @ r[..., None])[..., 0]
        p[live] = pl + step
        live = live[np.abs(step).max(1) >= FROZEN]
        if not len(live):
            break
    out = ((p[:, 2] - y0) * cs).reshape(len(widths), PHASES)
    return out[0] if np.ndim(width) == 0 else out


def _fill(cells) -> np.ndarray:
    """The table, its cells (tilt index, width index) computed where not yet: each 1-D fit steps on
    its own until it converged (FROZEN), so a cell's value does not depend on the cells computed
    with it, and only the cells the corners' widths and angles fall between are computed (the
    whole table took about 0.7 s per process, most of it for widths no corner has)."""
    global _TABLE, _DONE
    if _TABLE is None:
        _TABLE = np.full((len(TILTS), len(WIDTHS), HARMONICS), np.nan)
        _DONE = np.zeros((len(TILTS), len(WIDTHS)), bool)
    cells = np.asarray(cells, int).reshape(-1, 2)
    for t in np.unique(cells[:, 0]):
        w = np.unique(cells[cells[:, 0] == t, 1])
        w = w[~_DONE[t, w]]
        if len(w):
            f = np.fft.rfft(_phase_bias(WIDTHS[w], TILTS[t]), axis=-1) / PHASES
            _TABLE[t, w] = 2.0 * np.abs(f[:, 1:HARMONICS + 1]) ** 2       # mean square of 2 Re(f_m e^{i m phi})
            _DONE[t, w] = True
    return _TABLE


def _table() -> np.ndarray:
    """(len(TILTS), len(WIDTHS), HARMONICS) power P_m of each harmonic m = 1 .. HARMONICS of b."""
    ti, wi = np.meshgrid(np.arange(len(TILTS)), np.arange(len(WIDTHS)), indexing="ij")
    return _fill(np.stack([ti.ravel(), wi.ravel()], -1))


def _powers(sigma, alpha):
    """(n, HARMONICS) P_m at widths sigma and angles alpha (rad, to the nearer axis): log P bilinear
    in (alpha, log width) (P falls by orders of magnitude over the widths)."""
    x = np.interp(np.log(np.clip(sigma, WIDTHS[0], WIDTHS[-1])), np.log(WIDTHS), np.arange(len(WIDTHS)))
    y = np.interp(np.clip(alpha, 0.0, TILTS[-1]), TILTS, np.arange(len(TILTS)))
    x0 = np.minimum(np.floor(x).astype(int), len(WIDTHS) - 2)
    y0 = np.minimum(np.floor(y).astype(int), len(TILTS) - 2)
    tab = np.log(_fill([np.stack([y0 + a, x0 + b], -1) for a in (0, 1) for b in (0, 1)]) + 1e-300)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return np.exp((1 - fy) * ((1 - fx) * tab[y0, x0] + fx * tab[y0, x0 + 1])
                  + fy * ((1 - fx) * tab[y0 + 1, x0] + fx * tab[y0 + 1, x0 + 1]))


@functools.lru_cache(maxsize=None)
def row_weights(rows: int) -> np.ndarray:
    """(rows,) weights of the rows j (centred on the corner) in the edge's fitted offset at the
    corner: the model fits each edge's offset, angle and curvature, so the offset at the corner is
    the value at j = 0 of the least-squares quadratic through the rows' offsets (uniform weights
    for fewer than 3 rows)."""
    j = np.arange(rows) - (rows - 1) / 2.0
    if rows < 3:
        return np.full(rows, 1.0 / rows)
    X = np.stack([np.ones_like(j), j, j ** 2], -1)
    return np.linalg.solve(X.T @ X, X.T)[0]


def edge_offset_var(sigma, alpha, rows):
    """(n,) variance (px^2) of an edge's fitted offset over its unknown sub-pixel phase: width sigma,
    alpha its angle to the nearer pixel axis (rad), rows the pixel rows (or columns) it crosses
    inside the window: sum_m P_m |D_m|^2 with D_m = sum_j w_j exp(2 pi i m j tan(alpha)), w the row
    weights (row_weights)."""
    alpha = np.asarray(alpha, float)
    P = _powers(np.asarray(sigma, float), alpha)
    L = np.maximum(np.round(np.asarray(rows, float)), 1).astype(int)
    if not len(L):
        return np.zeros(0)
    top = int(L.max())
    W = np.zeros((len(L), top))              # each corner's row weights, padded with zeros
    J = np.zeros((len(L), top))
    for ell in np.unique(L):
        sel = L == ell
        W[sel, :ell] = row_weights(int(ell))
        J[sel, :ell] = np.arange(ell) - (ell - 1) / 2.0
    m = np.arange(1, HARMONICS + 1)
    ph = 2 * np.pi * np.tan(alpha)[:, None, None] * m[None, :, None] * J[:, None, :]      # (n, M, rows)
    D2 = (np.cos(ph) * W[:, None]).sum(-1) ** 2 + (np.sin(ph) * W[:, None]).sum(-1) ** 2
    return (P * D2).sum(-1)


def lock_covariance(phi1, phi2, sigma, rows1, rows2):
    """(n, 2, 2) covariance (px^2) of the corner from the two edges' pixel locking: normals at angles
    phi1, phi2, common width sigma, rows_k the pixel rows edge k crosses in the window."""
    out = []
    for phi, rows in ((phi1, rows1), (phi2, rows2)):
        a = np.mod(np.asarray(phi, float), np.pi / 2)                # the normal's angle to the nearer axis
        a = np.minimum(a, np.pi / 2 - a)
        out.append(edge_offset_var(sigma, a, rows))
    N = np.stack([np.stack([np.cos(phi1), np.sin(phi1)], -1), np.stack([np.cos(phi2), np.sin(phi2)], -1)], 1)
    det = N[:, 0, 0] * N[:, 1, 1] - N[:, 0, 1] * N[:, 1, 0]
    Ni = np.linalg.inv(np.where((np.abs(det) > 1e-6)[:, None, None], N, np.eye(2)))
    D = np.zeros((len(det), 2, 2))
    D[:, 0, 0], D[:, 1, 1] = out
    return Ni @ D @ Ni.transpose(0, 2, 1)
