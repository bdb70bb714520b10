"""The meridional chief rays of a traced lens's nominal prescription, as a table (issue 15).

The table is over the image radius rho (px): the zenith(rho) and the axis crossing z_o(rho) of
each chief ray, interpolated by cubic splines (r_o = 0: every chief ray of a symmetric lens
crosses the axis); ChiefTable hands them to the radial machinery of radial.py, which does
unproject and project on them, on numpy and Dr.Jit alike. build() also gives the nominal
inverse map image height -> stop direction that starts the full trace of a decentred lens
(traced.py).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from .errors import LensFileError
from .ops import NUMPY
from .radial import RadialModel
from .trace import System, lost_reason
from .truth_lens import NoParams

_TABLE_NODES = 1025            # rho nodes of the chief-ray table (measured error: see tests/test_traced.py)
_SCAN = 4001                   # w scan of the meridional chief rays when a lens is built


class Spline:
    """A cubic spline on uniform knots [0, x_end], evaluable with any ops back-end; built on the
    mirrored samples (odd or even in x) so it is smooth through 0."""

    def __init__(self, x, y, parity: int):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        xm = np.concatenate([-x[:0:-1], x])
        ym = np.concatenate([parity * y[:0:-1], y])
        cs = CubicSpline(xm, ym, bc_type="not-a-knot")
        n = x.size
        self.knots = x
        self.step = float(x[1] - x[0])
        self.inv_step = 1.0 / self.step
        self.n = n
        c = cs.c[:, n - 1:]        # the intervals of [0, x_end]
        self.c = [np.ascontiguousarray(c[k]) for k in range(4)]
        self._cs = cs

    def __call__(self, x, ops=NUMPY):
        i = ops.uniform_interval(x, 0.0, self.inv_step, self.n)
        dx = x - ops.gather(self.knots, i)
        c0, c1, c2, c3 = (ops.gather(ck, i) for ck in self.c)
        return ((c0 * dx + c1) * dx + c2) * dx + c3

    def with_derivative(self, x):
        i = NUMPY.uniform_interval(x, 0.0, self.inv_step, self.n)
        dx = x - self.knots[i]
        c0, c1, c2, c3 = (ck[i] for ck in self.c)
        return ((c0 * dx + c1) * dx + c2) * dx + c3, (3.0 * c0 * dx + 2.0 * c1) * dx + c2



class ChiefTable(NoParams, RadialModel):
    """The meridional chief rays of a symmetric prescription as a radial lens (identity affine)."""

    def __init__(self, image_size, center, max_zenith_deg, rho, zenith_rad, z_o, name="", check=True):
        super().__init__(image_size, center, (1.0, 0.0, 0.0), max_zenith_deg, name, None, check)
        self.rho_end = float(rho[-1])
        self._zen = Spline(rho, zenith_rad, -1)
        self._zo = Spline(rho, z_o, +1)
        self._finish(check)

    def meridian(self, rho, ops=NUMPY):
        zen = self._zen(rho, ops)
        return rho * 0.0, self._zo(rho, ops), ops.sin(zen), ops.cos(zen)

    def meridian_d(self, rho):
        zen, zen1 = self._zen.with_derivative(rho)
        zo, zo1 = self._zo.with_derivative(rho)
        s, c = np.sin(zen), np.cos(zen)
        z = np.zeros_like(rho)
        return z, zo, s, c, z, zo1, c * zen1, -s * zen1


def meridional(sysm: System, w):
    """Exact meridional chief rays for stop directions w (along +x): sensor height h (mm,
    the image falls at xs = h > 0 for w > 0), zenith (rad), axis crossing z_o (camera frame),
    and validity."""
    w = np.asarray(w, dtype=np.float64)
    xs, _, ok_i = sysm.to_sensor(w, 0.0 * w)
    p, d, ok_o = sysm.to_object(w, 0.0 * w)
    (pc, dc) = sysm.to_camera(p, d)
    dr = -dc[0]                       # the ray goes out on the side opposite to the image
    zen = np.arctan2(dr, dc[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        zo = pc[2] - pc[0] * dc[2] / dc[0]
    return xs, zen, zo, ok_i & ok_o


def bisect_w(sysm: System, which: int, target, w_lo, w_hi, steps: int):
    """Stop directions w in [w_lo, w_hi] where the meridional chief rays' quantity `which` (0: image
    height, 1: zenith; both increase with w) reaches target: vectorised bisection, steps halvings."""
    lo = np.full(target.shape, w_lo)
    hi = np.full(target.shape, w_hi)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        below = meridional(sysm, mid)[which] < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def w_of_h(sysm: System, h, w_lo, w_hi):
    """Invert the (increasing) meridional map w -> h on [w_lo, w_hi] (vectorised bisection + Newton)."""
    h = np.asarray(h, dtype=np.float64)
    w = bisect_w(sysm, 0, h, w_lo, w_hi, 30)
    for _ in range(4):
        e = 1e-7
        h0, _, _, _ = meridional(sysm, w)
        h1, _, _, _ = meridional(sysm, w + e)
        w = w - (h0 - h) * e / (h1 - h0)
    return w


def ok_obj(sysm, w):
    _, _, ok = sysm.to_object(np.atleast_1d(w), np.zeros(1))
    return bool(ok.all())


def build(sysm: System, image_size, center, max_zenith_deg: float, pitch: float, name="", check=True):
    """The meridional table of the nominal lens sysm: (ChiefTable, G, w_end), G(h) = w / h the
    inverse map image height (mm) -> stop direction (even in h) and w_end the stop direction at
    the table's end; LensFileError where the chief rays stop before max_zenith_deg."""
    zmax = math.radians(max_zenith_deg)
    w = np.linspace(0.0, 0.999, _SCAN)
    h, zen, _, ok = meridional(sysm, w)
    dh = np.diff(h)
    dz = np.diff(zen)
    good = ok[1:] & ok[:-1] & (dh > 0) & (dz > 0)
    k_bad = int(np.argmin(good)) if not good.all() else len(good)
    # the first cell where the chief rays stop (lost, or h / zenith no longer increasing)
    reach = zen[:k_bad + 1]
    if reach[-1] < zmax:
        wb = float(w[min(k_bad + 1, len(w) - 1)])
        if not ok_obj(sysm, wb):
            why = f"beyond, traced back from the stop the chief ray {lost_reason(sysm, wb, 0.0, True)}"
        elif not ok[min(k_bad + 1, len(w) - 1)]:
            why = f"beyond, the chief ray {lost_reason(sysm, wb, 0.0, False)}"
        else:
            why = "beyond, the image height or the zenith stops increasing"
        raise LensFileError(f"chief rays reach only {math.degrees(reach[-1]):.3f} deg, before max_zenith_deg = "
                            f"{max_zenith_deg:g} ({why})")
    # table end: 1 deg past max_zenith (or as far as the rays go), then a little margin in rho
    z_end = min(zmax + math.radians(1.0), reach[-1])
    j = int(np.searchsorted(reach, z_end))
    w_end = w[min(j, k_bad)]
    h_end = float(np.interp(z_end, reach, h[:k_bad + 1]))
    rho_end = h_end / pitch
    rho = np.linspace(0.0, rho_end, _TABLE_NODES)
    wn = w_of_h(sysm, rho * pitch, 0.0, w_end)
    hn, zn, zon, okn = meridional(sysm, wn)
    if not okn.all():
        raise LensFileError("a chief ray of the table is lost (internal)")
    # on the axis: the limits (zenith 0, the paraxial pupil)
    wn[0], zn[0], zon[0] = 0.0, 0.0, 0.0
    table = ChiefTable(image_size, center, max_zenith_deg, rho, zn, zon, name, check)
    # the nominal inverse map image height -> w, as G(h) = w / h (even in h), for the full trace
    e = 1e-7
    h1, _, _, _ = meridional(sysm, np.array([e]))
    g = np.empty_like(wn)
    g[1:] = wn[1:] / hn[1:]
    g[0] = e / h1[0]
    return table, Spline(rho * pitch, g, +1), float(w_end)


__all__ = ["Spline", "ChiefTable", "meridional", "bisect_w", "w_of_h", "build"]
