"""traced: a real lens design traced ray by ray, its chief rays as the truth (SPEC 3.1, issue 15).

Lens file ([traced] table; SPEC 3.1's keys plus three this module adds):

    prescription = "nikkor_6mm_f2.8.toml"   # absolute, or relative to the lens file (prescription.py)
    prescription_sha256 = "..."             # written on save; a changed prescription is refused on load
    pixel_pitch_mm = 0.0115
    image_plane_shift_mm = 0.0              # from the paraxial focus, + away from the lens
    sampling = "chief"                      # "aperture" is refused: not implemented yet
    f_number = 2.8                          # accepted and kept (used by "aperture" sampling, later)
    focus_mm = 2000.0                       # object distance from the entrance pupil in focus: sets
                                            # the image plane by a paraxial solve (overrides the shift)
    clip_semi_diameters = false             # true: chief rays clipped by the stored semi-diameters
                                            # (the shared Nikkor's are a renderer's, not clear apertures:
                                            # they clip beyond 76.5 deg, so false by default)
    render_table_px = 0.0                   # decentred lenses in a render (Dr.Jit): 0 traces every ray
                                            # in full; > 0 a bicubic table of their corrections with that
                                            # node spacing (4: within 5e-5 px of the full trace)

Camera frame (SPEC 3.1): origin on the axis at the paraxial entrance pupil, +z toward the
object, +x toward increasing u. The lens frame of the prescription (z from the vertex of row 1
toward the image) maps to it by a rotation of pi about x: x = X, y = -Y, z = z_pupil - Z. The
sensor is read rotated by pi (as a camera shows the inverted image upright): a sensor-frame
point (xs, ys) is the pixel u = cx - xs / pitch, v = cy + ys / pitch, so every ray keeps the
azimuth of its pixel, like the other models.

A chief ray is parametrised by its direction w = (wx, wy) leaving the stop centre (stop
frame). unproject solves for the w whose forward trace lands on the pixel, then traces it back
to object space; project solves for the w whose object-space ray passes through the point.

- Rotationally symmetric prescription: the meridional chief rays are traced once into a table
  over rho (px): zenith(rho) and the axis crossing z_o(rho), interpolated by cubic splines
  (r_o = 0: every chief ray of a symmetric lens crosses the axis). The radial machinery of
  radial.py does unproject and project on it, on numpy and Dr.Jit alike.
- Decentred / tilted: every pixel is traced in full (numpy and Dr.Jit through the same ops):
  w from the nominal lens's table, then the fixed point w <- w + W(target) - W(hit), W the
  nominal lens's inverse map image point -> w (it converges at the rate of the perturbation,
  about 1e-3 per step for tolerance-sized errors), checked at the end. The ray's origin is the
  point of its object-space line nearest to the nominal pupil point (0, 0, z_o(rho)).
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from . import prescription as presc_mod
from .base import LensModel, file_floats, register
from .errors import LensFileError
from .ops import NUMPY
from .prescription import Prescription
from .radial import RadialModel
from .trace import System, check_chief_ray, lost_reason

SAMPLINGS = ("chief", "aperture")
TABLE_KEYS = {"prescription", "prescription_sha256", "pixel_pitch_mm", "image_plane_shift_mm", "sampling", "f_number",
              "focus_mm", "clip_semi_diameters", "render_table_px"}
_TABLE_NODES = 1025            # rho nodes of the chief-ray table (measured error: see tests/test_traced.py)
_SCAN = 4001                   # w scan of the meridional chief rays when a lens is built
_ITER_NUMPY = 10               # full-trace fixed-point steps in double (converges to ~1e-15 mm)
_ITER_JIT = 2                  # in the Dr.Jit kernel (float32: 1e-3 px after one step, its floor after two)
_PROJECT_NEWTON = 8


class _Spline:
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


class _ChiefTable(RadialModel):
    """The meridional chief rays of a symmetric prescription as a radial lens (identity affine)."""

    calibratable = False

    def __init__(self, image_size, center, max_zenith_deg, rho, zenith_rad, z_o, name="", check=True):
        super().__init__(image_size, center, (1.0, 0.0, 0.0), max_zenith_deg, name, None, check)
        self.rho_end = float(rho[-1])
        self._zen = _Spline(rho, zenith_rad, -1)
        self._zo = _Spline(rho, z_o, +1)
        self._finish(check)

    param_names = ()

    @property
    def params(self):
        return np.zeros(0)

    def meridian(self, rho, ops=NUMPY):
        zen = self._zen(rho, ops)
        return rho * 0.0, self._zo(rho, ops), ops.sin(zen), ops.cos(zen)

    def meridian_d(self, rho):
        zen, zen1 = self._zen.with_derivative(rho)
        zo, zo1 = self._zo.with_derivative(rho)
        s, c = np.sin(zen), np.cos(zen)
        z = np.zeros_like(rho)
        return z, zo, s, c, z, zo1, c * zen1, -s * zen1


def _meridional(sysm: System, w):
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


def _w_of_h(sysm: System, h, w_lo, w_hi):
    """Invert the (increasing) meridional map w -> h on [w_lo, w_hi] (vectorised bisection + Newton)."""
    h = np.asarray(h, dtype=np.float64)
    lo = np.full(h.shape, w_lo)
    hi = np.full(h.shape, w_hi)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        hm, _, _, _ = _meridional(sysm, mid)
        below = hm < h
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    w = 0.5 * (lo + hi)
    for _ in range(4):
        e = 1e-7
        h0, _, _, _ = _meridional(sysm, w)
        h1, _, _, _ = _meridional(sysm, w + e)
        w = w - (h0 - h) * e / (h1 - h0)
    return w


@register("traced")
class TracedModel(LensModel):
    calibratable = False
    central = False

    def __init__(self, image_size, center, max_zenith_deg, prescription, pixel_pitch_mm, image_plane_shift_mm=0.0,
                 sampling="chief", f_number=None, focus_mm=None, clip_semi_diameters=False, name="", fit=None,
                 check=True, render_table_px=0.0):
        super().__init__(image_size, max_zenith_deg, name, fit)
        if isinstance(prescription, (str, Path)):
            prescription = presc_mod.load(prescription)
        if not isinstance(prescription, Prescription):
            raise LensFileError(f"traced.prescription must be a prescription or its path, got {type(prescription).__name__}")
        self.prescription = prescription
        w, h = self.image_size
        self.center = np.array([(w - 1) / 2.0, (h - 1) / 2.0] if center is None else center, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(self.center)):
            raise LensFileError("center holds a non-finite value")
        self.pitch = _positive(pixel_pitch_mm, "traced.pixel_pitch_mm")
        if sampling not in SAMPLINGS:
            raise LensFileError(f"traced.sampling must be \"chief\" or \"aperture\", got {sampling!r}")
        if sampling == "aperture":
            raise LensFileError("traced.sampling = \"aperture\" (rays over the exit pupil) is not implemented yet; "
                                "use \"chief\"")
        self.sampling = sampling
        self.f_number = None if f_number is None else _positive(f_number, "traced.f_number")
        self.focus_mm = None if focus_mm is None else _positive(focus_mm, "traced.focus_mm")
        self.clip = bool(clip_semi_diameters)
        self.render_table_px = _finite(render_table_px, "traced.render_table_px")
        if self.render_table_px < 0:
            raise LensFileError(f"traced.render_table_px must be 0 (full trace) or a node spacing > 0, got {render_table_px!r}")
        self._draw_tab = None
        shift = _finite(image_plane_shift_mm, "traced.image_plane_shift_mm")
        self.image_plane_shift_mm = shift
        if self.focus_mm is not None:
            shift = prescription.focus_shift(self.focus_mm)
        self.shift = shift            # the one in force
        check_chief_ray(prescription, self.max_zenith_deg, self.clip)
        self.system = System(prescription, shift, self.clip)
        self.symmetric = prescription.symmetric
        self.nominal_system = self.system if self.symmetric else System(prescription.nominal(), shift, self.clip)
        self._build_table(check)

    # --- the meridional table of the nominal lens ------------------------------------------
    def _build_table(self, check):
        sysm = self.nominal_system
        zmax = math.radians(self.max_zenith_deg)
        w = np.linspace(0.0, 0.999, _SCAN)
        h, zen, _, ok = _meridional(sysm, w)
        dh = np.diff(h)
        dz = np.diff(zen)
        good = ok[1:] & ok[:-1] & (dh > 0) & (dz > 0)
        k_bad = int(np.argmin(good)) if not good.all() else len(good)
        # the first cell where the chief rays stop (lost, or h / zenith no longer increasing)
        reach = zen[:k_bad + 1]
        if reach[-1] < zmax:
            wb = float(w[min(k_bad + 1, len(w) - 1)])
            if not _ok_obj(sysm, wb):
                why = f"beyond, traced back from the stop the chief ray {lost_reason(sysm, wb, 0.0, True)}"
            elif not ok[min(k_bad + 1, len(w) - 1)]:
                why = f"beyond, the chief ray {lost_reason(sysm, wb, 0.0, False)}"
            else:
                why = "beyond, the image height or the zenith stops increasing"
            raise LensFileError(f"chief rays reach only {math.degrees(reach[-1]):.3f} deg, before max_zenith_deg = "
                                f"{self.max_zenith_deg:g} ({why})")
        # table end: 1 deg past max_zenith (or as far as the rays go), then a little margin in rho
        z_end = min(zmax + math.radians(1.0), reach[-1])
        j = int(np.searchsorted(reach, z_end))
        w_end = w[min(j, k_bad)]
        h_end = float(np.interp(z_end, reach, h[:k_bad + 1]))
        rho_end = h_end / self.pitch
        rho = np.linspace(0.0, rho_end, _TABLE_NODES)
        wn = _w_of_h(sysm, rho * self.pitch, 0.0, w_end)
        hn, zn, zon, okn = _meridional(sysm, wn)
        if not okn.all():
            raise LensFileError("a chief ray of the table is lost (internal)")
        # on the axis: the limits (zenith 0, the paraxial pupil)
        wn[0], zn[0], zon[0] = 0.0, 0.0, 0.0
        self._table = _ChiefTable(self.image_size, self.center, self.max_zenith_deg, rho, zn, zon,
                                  self.name, check)
        # the nominal inverse map image height -> w, as G(h) = w / h (even in h), for the full trace
        e = 1e-7
        h1, _, _, _ = _meridional(sysm, np.array([e]))
        g = np.empty_like(wn)
        g[1:] = wn[1:] / hn[1:]
        g[0] = e / h1[0]
        self._g = _Spline(rho * self.pitch, g, +1)
        self._w_end = float(w_end)

    # --- what other code asks of radial lenses (symmetric prescriptions only) -------------------
    def _radial(self, what):
        if not self.symmetric:
            raise AttributeError(f"a decentred / tilted traced lens has no {what}")
        return getattr(self._table, what)

    rho_max = property(lambda self: self._radial("rho_max"))
    meridian = property(lambda self: self._radial("meridian"))
    meridian_d = property(lambda self: self._radial("meridian_d"))
    zenith = property(lambda self: self._radial("zenith"))
    ifov = property(lambda self: self._radial("ifov"))
    from_ideal = property(lambda self: self._radial("from_ideal"))
    to_ideal = property(lambda self: self._radial("to_ideal"))

    @property
    def affine(self):
        return np.array([1.0, 0.0, 0.0])

    param_names = ()

    @property
    def params(self):
        return np.zeros(0)

    def with_params(self, params, check=False, max_zenith_deg=None):
        if np.asarray(params).size:
            raise ValueError("traced is a truth lens: it has no parameters")
        if max_zenith_deg is None or float(max_zenith_deg) == self.max_zenith_deg:
            return self
        return with_prescription(self, self.prescription, max_zenith_deg=max_zenith_deg, check=check)

    def param_groups(self):
        return {}       # a truth lens: its prescription is not a fitted vector

    # --- unproject ------------------------------------------------------------------------------
    def unproject_components(self, u, v, ops=NUMPY):
        if self.symmetric:
            return self._table.unproject_components(u, v, ops)
        if ops is not NUMPY and self.render_table_px > 0:
            return self.table_pixels(u, v, ops)
        return self.trace_pixels(u, v, ops)

    # --- decentred lenses in a render: an optional table of their corrections -----------------------
    def _build_draw_table(self):
        """Catmull-Rom (bicubic) tables, on a uniform pixel grid of spacing render_table_px, of the
        full-trace ray minus the nominal lens's tabulated ray (origin and direction: small and
        smooth; the origin correction is normal to the ray, both origins being the points nearest
        the nominal pupil point), and of the cells whose 16 nodes the full trace reaches (nodes
        past the reach are filled from their nearest valid one)."""
        from scipy import ndimage

        h = self.render_table_px
        R = self._table.rho_end + 3.0 * h
        n = int(math.ceil(2.0 * R / h)) + 1
        ku = self.center[0] - R + h * np.arange(n)
        kv = self.center[1] - R + h * np.arange(n)
        U, V = np.meshgrid(ku, kv)
        full = self.trace_pixels(U.ravel(), V.ravel(), NUMPY, ignore_circle=True)
        nom = self._table.unproject_components(U.ravel(), V.ravel())
        ok = np.asarray(full[6]).reshape(n, n)
        if not ok.any():
            raise LensFileError("render_table_px: no node of the table could be traced")
        near = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
        tabs = []
        for k in range(6):
            c = (np.asarray(full[k]) - np.asarray(nom[k])).reshape(n, n)
            tabs.append(np.ascontiguousarray(c[near[0], near[1]].ravel()))
        # cell (i, j) uses nodes i-1..i+2, j-1..j+2: all traced?
        held = ndimage.minimum_filter(ok.astype(np.uint8), size=4, origin=(-1, -1), mode="constant", cval=0) > 0
        self._draw_tab = {"h": h, "n": n, "ku": ku, "kv": kv, "corr": tabs, "held": held.ravel().astype(np.float64)}

    def table_pixels(self, u, v, ops=NUMPY):
        """Chief rays from the nominal table plus the tabulated correction of this prescription
        (render_table_px > 0; error measured in tests/test_traced.py)."""
        if self._draw_tab is None:
            self._build_draw_table()
        t = self._draw_tab
        inv, n = 1.0 / t["h"], t["n"]
        # cell [i, i+1] with its neighbours i-1, i+2 inside the grid: i in [1, n-3]
        i = ops.uniform_interval(u, float(t["ku"][1]), inv, n - 2) + 1
        j = ops.uniform_interval(v, float(t["kv"][1]), inv, n - 2) + 1
        a = (u - ops.gather(t["ku"], i)) * inv
        b = (v - ops.gather(t["kv"], j)) * inv

        def weights(x):   # Catmull-Rom, nodes -1, 0, 1, 2
            x2 = x * x
            x3 = x2 * x
            return (0.5 * (-x3 + 2.0 * x2 - x), 0.5 * (3.0 * x3 - 5.0 * x2) + 1.0,
                    0.5 * (-3.0 * x3 + 4.0 * x2 + x), 0.5 * (x3 - x2))

        wa, wb = weights(a), weights(b)
        base = (j - 1) * n + (i - 1)             # node (i-1, j-1): unsigned offsets from there
        idx = [[base + (dj * n + di) for di in range(4)] for dj in range(4)]

        def bicubic(tab):
            acc = None
            for dj in range(4):
                row = (ops.gather(tab, idx[dj][0]) * wa[0] + ops.gather(tab, idx[dj][1]) * wa[1]
                       + ops.gather(tab, idx[dj][2]) * wa[2] + ops.gather(tab, idx[dj][3]) * wa[3])
                acc = row * wb[dj] if acc is None else acc + row * wb[dj]
            return acc

        nom = self._table.unproject_components(u, v, ops)
        o = [nom[k] + bicubic(t["corr"][k]) for k in range(3)]
        d = [nom[3 + k] + bicubic(t["corr"][3 + k]) for k in range(3)]
        inv_n = 1.0 / ops.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d = [x * inv_n for x in d]
        held = ops.gather(t["held"], base + (n + 1)) > 0.5
        inside = d[2] >= math.cos(math.radians(self.max_zenith_deg))
        in_grid = (a >= 0.0) & (a <= 1.0) & (b >= 0.0) & (b <= 1.0)
        return o[0], o[1], o[2], d[0], d[1], d[2], held & inside & in_grid

    def _w_guess(self, xs, ys, ops):
        g = self._g(ops.sqrt(xs * xs + ys * ys), ops)
        return g * xs, g * ys

    def trace_pixels(self, u, v, ops=NUMPY, iters=None, ignore_circle=False):
        """Chief rays of pixels by the full trace (any prescription), camera frame."""
        sysm = self.system
        p = float(self.pitch)
        cx, cy = float(self.center[0]), float(self.center[1])
        xs = -(u - cx) * p
        ys = (v - cy) * p
        gx, gy = self._w_guess(xs, ys, ops)
        wx, wy = gx, gy
        n = iters or (_ITER_NUMPY if ops.eps < 1e-10 else _ITER_JIT)      # double: numpy or Dr.Jit Float64
        ok = None
        for _ in range(n):
            hx, hy, ok = sysm.to_sensor(wx, wy, ops)
            ex, ey = self._w_guess(hx, hy, ops)
            wx, wy = wx + gx - ex, wy + gy - ey
            res2 = (hx - xs) * (hx - xs) + (hy - ys) * (hy - ys)
        # the residual before the last step, which contracts it ~1e4 times (the perturbation's
        # rate, measured); float32: 1e-3 px after one step, its floor (~6e-5 px) after two
        tol = (1e-9 if ops.eps < 1e-10 else 2e-2) * p      # px -> mm
        conv = ok & (res2 <= tol * tol)
        o, d, ok_o = sysm.object_ray_camera(wx, wy, ops)
        # origin: the point of the line nearest to the nominal pupil point of this pixel's radius
        rho = ops.sqrt((u - cx) * (u - cx) + (v - cy) * (v - cy))
        zref = self._table._zo(rho, ops)
        s = d[0] * (0.0 - o[0]) + d[1] * (0.0 - o[1]) + d[2] * (zref - o[2])
        ox, oy, oz = o[0] + s * d[0], o[1] + s * d[1], o[2] + s * d[2]
        inside = True if ignore_circle else d[2] >= math.cos(math.radians(self.max_zenith_deg))
        return ox, oy, oz, d[0], d[1], d[2], conv & ok_o & inside

    # --- project --------------------------------------------------------------------------------
    def project(self, p, jac=False):
        if jac:
            raise TypeError("traced is a truth lens: it has no parameter Jacobian")
        if self.symmetric:
            return self._table.project(p)
        return self._project_full(p)

    def _object_line(self, wx, wy, zref):
        """Object-space chief rays of stop directions w, camera frame, origin nearest (0, 0, zref)."""
        po, do, ok = self.system.to_object(wx, wy)
        o, d = self.system.to_camera(po, do)
        o, d = np.stack(o, -1), np.stack(d, -1)
        s = np.einsum("ij,ij->i", np.stack([-o[:, 0], -o[:, 1], zref - o[:, 2]], -1), d)
        return o + s[:, None] * d, d, ok

    def _project_full(self, p):
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"project expects (..., 3) points, got shape {p.shape}")
        shape = p.shape[:-1]
        P = p.reshape(-1, 3)
        fin = np.all(np.isfinite(P), axis=-1)
        P = np.where(fin[:, None], P, [0.0, 0.0, 1.0])
        q0, ok0 = self._table.project(P)          # the nominal lens: the first guess
        q0 = np.where(ok0[:, None], q0, self.center)
        xs = -(q0[:, 0] - self.center[0]) * self.pitch
        ys = (q0[:, 1] - self.center[1]) * self.pitch
        zref = self._table._zo(np.hypot(xs, ys) / self.pitch)
        wx, wy = self._w_guess(xs, ys, NUMPY)
        o, d, ok = self._object_line(wx, wy, zref)
        # residual: the point's offset from the line, over its distance, in a fixed basis normal to d0
        e1 = np.cross(d, [0.0, 0.0, 1.0])
        n1 = np.linalg.norm(e1, axis=-1)
        e1 = np.where(n1[:, None] > 1e-9, e1 / np.maximum(n1, 1e-300)[:, None], [1.0, 0.0, 0.0])
        e2 = np.cross(d, e1)

        def resid(wx, wy):
            o, d, ok = self._object_line(wx, wy, zref)
            v = P - o
            s = np.einsum("ij,ij->i", v, d)
            r = v - s[:, None] * d
            ss = np.where(s > 0, s, 1.0)
            return np.einsum("ij,ij->i", r, e1) / ss, np.einsum("ij,ij->i", r, e2) / ss, ok & (s > 0)

        h = 1e-7
        for _ in range(_PROJECT_NEWTON):
            r1, r2, ok = resid(wx, wy)
            a1, a2, _ = resid(wx + h, wy)
            b1, b2, _ = resid(wx, wy + h)
            j11, j21, j12, j22 = (a1 - r1) / h, (a2 - r2) / h, (b1 - r1) / h, (b2 - r2) / h
            det = j11 * j22 - j12 * j21
            det = np.where(det != 0, det, 1.0)
            wx = wx - (j22 * r1 - j12 * r2) / det
            wy = wy - (-j21 * r1 + j11 * r2) / det
        r1, r2, ok = resid(wx, wy)
        conv = ok & (np.hypot(r1, r2) < 1e-11)
        hx, hy, ok_s = self.system.to_sensor(wx, wy)
        q = np.stack([self.center[0] - hx / self.pitch, self.center[1] + hy / self.pitch], -1)
        # in front of the origin unproject gives that pixel, inside the image circle
        zq = self._table._zo(np.hypot(hx, hy) / self.pitch)
        o, dd, _ = self._object_line(wx, wy, zq)
        front = np.einsum("ij,ij->i", P - o, dd) > 0
        inside = dd[:, 2] >= math.cos(math.radians(self.max_zenith_deg))
        valid = fin & ok0 & conv & ok_s & inside & front
        q[~valid] = np.nan
        return q.reshape(shape + (2,)), valid.reshape(shape)

    # --- physical facts ---------------------------------------------------------------------------
    def facts(self, fields_deg=(1, 30, 60, 90, 100, 110)):
        """Paraxial and chief-ray facts of the (nominal) prescription, lens-frame z (mm)."""
        pr = self.prescription.nominal()
        sysm = self.nominal_system
        fields = np.asarray(fields_deg, dtype=np.float64)
        w = self.w_of_field(np.radians(fields))
        h, zen, zo_cam, ok = _meridional(sysm, w)
        pupil_z = sysm.z_pupil - zo_cam
        cx, cz = self.caustic(w)
        f = pr.efl()
        return {"efl_mm": f, "bfl_mm": pr.bfl(), "stop_z_mm": float(pr.vertices[pr.stop_index]),
                "stop_semi_diameter_mm": float(pr.surfaces[pr.stop_index].semi_diameter),
                "paraxial_image_z_mm": pr.paraxial_image_z(), "image_plane_z_mm": self.system.image_z,
                "entrance_pupil_z_mm": pr.entrance_pupil_z(), "field_deg": fields, "image_height_mm": h,
                "f_theta_mm": f * np.radians(fields), "pupil_z_mm": pupil_z, "caustic_x_mm": cx, "caustic_z_mm": cz,
                "valid": ok}

    def w_of_field(self, theta):
        """Stop directions of the meridional chief rays at field angles theta (rad), nominal lens."""
        theta = np.atleast_1d(np.asarray(theta, dtype=np.float64))
        lo = np.zeros(theta.shape)
        hi = np.full(theta.shape, self._w_end)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            _, zen, _, _ = _meridional(self.nominal_system, mid)
            below = zen < theta
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return 0.5 * (lo + hi)

    def caustic(self, w, eps=1e-6):
        """Meridional caustic (envelope) of the object-space chief rays at stop directions w, in
        the lens frame: x (mm, negative: the object side of a ray landing at +x) and z (mm)."""
        w = np.asarray(w, dtype=np.float64)

        def line(wv):
            p, d, _ = self.nominal_system.to_object(wv, 0.0 * wv)
            zc = p[2] - p[0] * d[2] / d[0]
            return zc, d[0], d[2]

        z0, ex, ez = line(w)
        za, exa, eza = line(w - eps)
        zb, exb, ezb = line(w + eps)
        dz0 = (zb - za) / (2 * eps)
        dex, dez = (exb - exa) / (2 * eps), (ezb - eza) / (2 * eps)
        # X(s) = (0, z0) + s (ex, ez); envelope: cross(A' + s e', e) = 0, cross(a, b) = a_x b_z - a_z b_x
        cross_Ae = 0.0 * ez - dz0 * ex
        cross_ee = dex * ez - dez * ex
        s = -cross_Ae / cross_ee
        return s * ex, z0 + s * ez

    # --- files --------------------------------------------------------------------------------------
    def scaled(self, s):
        s = float(s)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.max_zenith_deg, self.prescription, self.pitch / s, self.image_plane_shift_mm,
                          self.sampling, self.f_number, self.focus_mm, self.clip, name, render_table_px=self.render_table_px)

    # the lens-file schema (SPEC 3.1): the model's own keys
    @classmethod
    def file_keys(cls):
        return {"center"}, "traced", set(TABLE_KEYS)

    def to_file_dict(self):
        return to_lens_dict(self)

    to_dict = to_file_dict

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center = None
        if "center" in d:
            center = file_floats(d["center"], "center", 2)
        return from_lens_dict(image_size, center, table, source, **common)

    def __repr__(self):
        kind = "symmetric" if self.symmetric else "decentred/tilted"
        return (f"<traced {self.name!r} {self.image_size[0]}x{self.image_size[1]}: {self.prescription.name or 'prescription'} "
                f"({kind}), pitch {self.pitch:g} mm, image plane shift {self.shift:g} mm>")


def _ok_obj(sysm, w):
    _, _, ok = sysm.to_object(np.atleast_1d(w), np.zeros(1))
    return bool(ok.all())


def _finite(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise LensFileError(f"{what} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise LensFileError(f"{what} is not finite ({v!r})")
    return x


def _positive(v, what):
    x = _finite(v, what)
    if not x > 0:
        raise LensFileError(f"{what} must be positive, got {v!r}")
    return x


# --- lens-file conversion (the [traced] table; lensfile.py calls these) ---------------------------

def resolve_prescription(path_text, source: str) -> Path:
    """A prescription path from a lens file: absolute, or relative to the lens file's folder
    (to the working directory when the text did not come from a file)."""
    if not isinstance(path_text, str) or not path_text:
        raise LensFileError(f"traced.prescription must be a path, got {path_text!r}")
    p = Path(path_text)
    if p.is_absolute():
        return p
    src = Path(str(source))
    if src.is_file():
        return src.resolve().parent / p
    if str(source).startswith("builtin:"):
        from importlib import resources
        return Path(str(resources.files("lens_models").joinpath("data"))) / p
    return p.resolve()


def from_lens_dict(size, center, tab: dict, source: str, max_zenith_deg, name="", fit=None, check=True):
    for k in tab:
        if k not in TABLE_KEYS:
            raise LensFileError(f"unknown key traced.{k}")
    for k in ("prescription", "pixel_pitch_mm"):
        if k not in tab:
            raise LensFileError(f"missing key traced.{k}")
    path = resolve_prescription(tab["prescription"], source)
    presc = presc_mod.load(path)
    want = tab.get("prescription_sha256")
    if want is not None and want != presc.sha256:
        raise LensFileError(f"traced.prescription {path} has changed since this lens file was written "
                            f"(sha256 {presc.sha256[:12]}..., the file records {str(want)[:12]}...)")
    clip = tab.get("clip_semi_diameters", False)
    if not isinstance(clip, bool):
        raise LensFileError(f"traced.clip_semi_diameters must be true or false, got {clip!r}")
    sampling = tab.get("sampling", "chief")
    if not isinstance(sampling, str):
        raise LensFileError(f"traced.sampling must be a string, got {sampling!r}")
    return TracedModel(size, center, max_zenith_deg, presc, tab["pixel_pitch_mm"], tab.get("image_plane_shift_mm", 0.0),
                       sampling, tab.get("f_number"), tab.get("focus_mm"), clip, name=name, fit=fit, check=check,
                       render_table_px=tab.get("render_table_px", 0.0))


def to_lens_dict(m: TracedModel) -> dict:
    if not m.prescription.path:
        raise LensFileError("this traced lens's prescription has no file: write it first (Prescription.save) "
                            "and build the lens from that file")
    tab = {"prescription": str(Path(m.prescription.path).resolve()), "prescription_sha256": m.prescription.sha256,
           "pixel_pitch_mm": m.pitch,
           "image_plane_shift_mm": m.image_plane_shift_mm, "sampling": m.sampling}
    if m.f_number is not None:
        tab["f_number"] = m.f_number
    if m.focus_mm is not None:
        tab["focus_mm"] = m.focus_mm
    if m.clip:
        tab["clip_semi_diameters"] = True
    if m.render_table_px:
        tab["render_table_px"] = m.render_table_px
    return {"center": m.center.tolist(), "traced": tab}


def shared_lenses_dir() -> Path:
    """../shared/data/lenses beside the repository (or $HHCAL_SHARED/data/lenses)."""
    import os

    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("HHCAL_SHARED", root.parent / "shared")) / "data" / "lenses"


def example(max_zenith_deg: float = 75.0, size: int = 1024, pitch_mm: float = 0.023):
    """The Fisheye-Nikkor 6 mm of ../shared as a traced lens, for tests and benchmarks.

    The generic model tests project points 30 mm from a ray's origin; that is where the chief
    rays of this lens meet their caustic at about 80 degrees (15.6 mm from the origin at 60, 27
    at 80, 76 at 110), and a point on the caustic lies on two rays at once, so the example stops
    at 75 degrees; tests/test_traced.py covers the whole field."""
    f = shared_lenses_dir() / "nikkor_6mm_f2.8.toml"
    if not f.is_file():
        raise LensFileError(f"{f}: no such prescription file (the traced example needs ../shared)")
    return TracedModel((size, size), None, max_zenith_deg, presc_mod.load(f), pitch_mm, name="example_traced")


def with_prescription(m: TracedModel, presc: Prescription, name=None, max_zenith_deg=None, check=True) -> TracedModel:
    """The same lens file settings with another prescription (e.g. a tolerance draw)."""
    return TracedModel(m.image_size, m.center, m.max_zenith_deg if max_zenith_deg is None else max_zenith_deg, presc,
                       m.pitch, m.image_plane_shift_mm, m.sampling, m.f_number, m.focus_mm, m.clip,
                       name=m.name if name is None else name, check=check, render_table_px=m.render_table_px)


__all__ = ["TracedModel", "from_lens_dict", "to_lens_dict", "with_prescription", "resolve_prescription", "replace"]
