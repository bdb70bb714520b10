"""The sequential ray tracer of traced lenses (issue 15), written once on the ops back-ends.

Rays are tuples of components (x, y, z) of numpy arrays or Dr.Jit Floats, in lens
coordinates (z from the vertex of row 1 toward the image, mm). Each surface is met in its own
frame (prescription.frames): a quadric c (x^2 + y^2 + (1 + k) z^2) - 2 z = 0 (sphere: k = 0,
plane: c = 0), solved in closed form on the sheet that holds the vertex ((1 + k) c z < 1, the
cap nearest the vertex for a sphere), then, for even-asphere terms, refined by Newton from that
root; Snell's law with nd. A ray that misses a surface, is totally internally reflected, or
(when clipping is on) leaves a clear aperture is invalid from there on: its components keep
their last finite values and its mask is false, so no NaN ever appears.

Chief rays start at the stop centre: the stop-frame direction (wx, wy, sqrt(1 - wx^2 - wy^2))
is traced forward to the sensor and, reversed, back to object space (`System.from_stop`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import LensFileError
from .ops import NUMPY
from .prescription import Prescription, frames

_ASPH_NEWTON = 6        # Newton steps on an even asphere from its conic root


@dataclass(frozen=True)
class _Surf:
    row: int                    # 1-based row in the prescription (0: the sensor)
    c: float
    k: float
    asph: tuple
    R: tuple | None             # row-major 3x3, None for the identity
    T: tuple
    n_before: float
    n_after: float
    sd: float | None            # clip radius (None: no clipping)


def _tup(R):
    R = np.asarray(R, dtype=np.float64)
    if np.array_equal(R, np.eye(3)):
        return None
    return tuple(float(x) for x in R.ravel())


def _to_local(s: _Surf, p, d, anchor):
    """A ray given relative to the point `anchor` (lens frame) into the frame of surface s.

    Positions are carried relative to the last surface met (its T), and the offset between two
    anchors is computed here in double precision: a float32 kernel then never holds the large
    axial coordinates (~200 mm, ulp 1.5e-5 mm) of the lens frame, only local ones."""
    px = p[0] + (anchor[0] - s.T[0])
    py = p[1] + (anchor[1] - s.T[1])
    pz = p[2] + (anchor[2] - s.T[2])
    if s.R is None:
        return (px, py, pz), d
    r = s.R   # local = R^T (global - T)
    return ((r[0] * px + r[3] * py + r[6] * pz, r[1] * px + r[4] * py + r[7] * pz, r[2] * px + r[5] * py + r[8] * pz),
            (r[0] * d[0] + r[3] * d[1] + r[6] * d[2], r[1] * d[0] + r[4] * d[1] + r[7] * d[2],
             r[2] * d[0] + r[5] * d[1] + r[8] * d[2]))


def _rot(s: _Surf, v):
    if s.R is None:
        return v
    r = s.R
    return (r[0] * v[0] + r[1] * v[1] + r[2] * v[2], r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
            r[6] * v[0] + r[7] * v[1] + r[8] * v[2])


def _intersect(s: _Surf, p, d, ops):
    """Distance t > 0 along d to the surface (local frame), and whether it is hit."""
    px, py, pz = p
    dx, dy, dz = d
    c, k1 = s.c, 1.0 + s.k
    if c == 0.0:
        t = ops.safe_div(-pz, dz)
        hit = t > 0.0
    else:
        A = c * (dx * dx + dy * dy + k1 * dz * dz)
        B = c * (px * dx + py * dy + k1 * pz * dz) - dz
        C = c * (px * px + py * py + k1 * pz * pz) - 2.0 * pz
        D = B * B - A * C
        sq = ops.sqrt(ops.maximum(D, 0.0))
        q = -(B + ops.where(B >= 0.0, sq, -sq))
        t1 = ops.safe_div(C, q)
        t2 = ops.safe_div(q, A)
        ok1 = (t1 > 0.0) & (k1 * c * (pz + t1 * dz) < 1.0)
        ok2 = (t2 > 0.0) & (k1 * c * (pz + t2 * dz) < 1.0) & (A != 0.0)
        pick1 = ok1 & (~ok2 | (t1 <= t2))
        t = ops.where(pick1, t1, t2)
        hit = (D >= 0.0) & (ok1 | ok2)
    if s.asph:
        t, ok = _asphere_newton(s, p, d, t, ops)
        hit = hit & ok
    return t, hit


def _sag_terms(s: _Surf, r2, ops):
    """Asphere sag at r^2 and d sag / d(r^2); also whether the conic is defined there."""
    c, k1 = s.c, 1.0 + s.k
    arg = 1.0 - k1 * c * c * r2
    root = ops.sqrt(ops.maximum(arg, 0.0))
    sag = c * r2 / (1.0 + root)
    dsag = ops.safe_div(0.5 * c + r2 * 0.0, root) if c != 0.0 else r2 * 0.0
    pw = r2
    for j, a in enumerate(s.asph, start=1):   # A4 r^4 = A4 (r^2)^2, ...
        sag = sag + a * pw * r2
        dsag = dsag + (j + 1) * a * pw
        pw = pw * r2
    return sag, dsag, arg > 0.0


def _asphere_newton(s: _Surf, p, d, t, ops):
    px, py, pz = p
    dx, dy, dz = d
    ok = t > 0.0
    F = t * 0.0
    for _ in range(_ASPH_NEWTON):
        x, y = px + t * dx, py + t * dy
        r2 = x * x + y * y
        sag, dsag, defined = _sag_terms(s, r2, ops)
        F = pz + t * dz - sag
        dF = dz - dsag * 2.0 * (x * dx + y * dy)
        t = t - ops.safe_div(F, dF)
        ok = ok & defined
    x, y = px + t * dx, py + t * dy
    sag, _, defined = _sag_terms(s, x * x + y * y, ops)
    F = pz + t * dz - sag
    tol = 256.0 * ops.eps * (1.0 + ops.abs(t) + ops.abs(pz))    # a few ulps of the lengths involved
    return t, ok & defined & (ops.abs(F) <= tol) & (t > 0.0)


def _normal(s: _Surf, x, y, z, ops):
    c = s.c
    if s.asph:
        _, dsag, _ = _sag_terms(s, x * x + y * y, ops)
        nx, ny, nz = -2.0 * x * dsag, -2.0 * y * dsag, 1.0 + x * 0.0
    elif c == 0.0:
        return 0.0 * x, 0.0 * x, 1.0 + 0.0 * x
    else:
        nx, ny, nz = -c * x, -c * y, 1.0 - c * (1.0 + s.k) * z
    inv = 1.0 / ops.sqrt(nx * nx + ny * ny + nz * nz)
    return nx * inv, ny * inv, nz * inv


def _refract(d, N, eta: float, ops):
    """Snell's law, eta = n_from / n_to; returns the new unit direction and 'no TIR'."""
    if eta == 1.0:
        return d, True
    cos_i = -(N[0] * d[0] + N[1] * d[1] + N[2] * d[2])
    sgn = ops.where(cos_i < 0.0, -1.0, 1.0)
    cos_i = cos_i * sgn
    kk = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    a = eta * cos_i - ops.sqrt(ops.maximum(kk, 0.0))
    out = tuple(eta * d[i] + a * sgn * N[i] for i in range(3))
    inv = 1.0 / ops.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    return tuple(o * inv for o in out), kk >= 0.0


def step(s: _Surf, p, d, valid, anchor, ops, reverse: bool, why=None):
    """Meet surface s and refract: p is relative to `anchor` before, to s.T after (lens axes).
    `why` (numpy only) collects per-ray reasons."""
    pl, dl = _to_local(s, p, d, anchor)
    t, hit = _intersect(s, pl, dl, ops)
    x, y, z = (pl[i] + t * dl[i] for i in range(3))
    ok = hit
    inside = True
    if s.sd is not None:
        inside = x * x + y * y <= s.sd * s.sd
        ok = ok & inside
    N = _normal(s, x, y, z, ops)
    eta = s.n_after / s.n_before if reverse else s.n_before / s.n_after
    dn, no_tir = _refract(dl, N, eta, ops)
    ok = ok & no_tir
    pg, dg = _rot(s, (x, y, z)), _rot(s, dn)
    if why is not None:
        why.append((s.row, valid & ~hit, valid & hit & ~np.asarray(inside), valid & hit & ~np.asarray(no_tir)))
    new_valid = valid & ok
    # a lost ray keeps its last finite values (moved to the new anchor)
    shift = tuple(anchor[i] - s.T[i] for i in range(3))
    p = tuple(ops.where(new_valid, pg[i], p[i] + shift[i]) for i in range(3))
    d = tuple(ops.where(new_valid, dg[i], d[i]) for i in range(3))
    return p, d, new_valid


class System:
    """A prescription compiled for tracing, with its image plane and sensor placement."""

    def __init__(self, presc: Prescription, image_shift_mm: float = 0.0, clip: bool = False):
        self.presc = presc
        self.image_z = presc.paraxial_image_z() + float(image_shift_mm)
        fr, (Rs, Ts) = frames(presc, self.image_z)
        before, after = presc.indices()
        self.stop = presc.stop_index
        self.surfs = []
        for i, (s, (R, T)) in enumerate(zip(presc.surfaces, fr)):
            sd = float(s.semi_diameter) if (clip and s.kind != "stop") else None
            self.surfs.append(_Surf(i + 1, float(s.curvature), float(s.conic), tuple(float(a) for a in s.asphere), _tup(R),
                                    tuple(float(x) for x in T), float(before[i]), float(after[i]), sd))
        n_img = float(after[-1])
        self.sensor = _Surf(0, 0.0, 0.0, (), _tup(Rs), tuple(float(x) for x in Ts), n_img, n_img, None)
        st = self.surfs[self.stop]
        self.stop_surf = st
        self.z_pupil = presc.entrance_pupil_z()

    # --- chief rays from the stop centre ----------------------------------------------------
    def stop_ray(self, wx, wy, ops=NUMPY):
        """Direction (lens axes) of the ray leaving the stop centre with stop-frame transverse
        direction (wx, wy) toward the image; its origin is the stop centre, i.e. 0 relative to
        the stop's T."""
        wz = ops.sqrt(ops.maximum(1.0 - wx * wx - wy * wy, 0.0))
        zero = wx * 0.0
        return (zero, zero, zero), _rot(self.stop_surf, (wx, wy, wz)), (wx * wx + wy * wy) < 1.0

    def to_sensor(self, wx, wy, ops=NUMPY, why=None):
        """Sensor-frame point (xs, ys) where the stop ray lands, and validity."""
        p, d, valid = self.stop_ray(wx, wy, ops)
        anchor = self.stop_surf.T
        for s in self.surfs[self.stop + 1:] + [self.sensor]:
            p, d, valid = step(s, p, d, valid, anchor, ops, False, why)
            anchor = s.T
        (xs, ys, _), _ = _to_local(self.sensor, p, d, anchor)
        return xs, ys, valid

    def to_object(self, wx, wy, ops=NUMPY, why=None, relative=False):
        """Object-space chief ray: its point on row 1 and unit direction out into the scene, lens
        frame (relative=True: the point relative to row 1's T, which is returned too)."""
        p, d, valid = self.stop_ray(wx, wy, ops)
        d = (-d[0], -d[1], -d[2])
        anchor = self.stop_surf.T
        for s in reversed(self.surfs[:self.stop]):
            p, d, valid = step(s, p, d, valid, anchor, ops, True, why)
            anchor = s.T
        if relative:
            return p, d, valid, anchor
        return tuple(p[i] + anchor[i] for i in range(3)), d, valid

    def to_camera(self, p, d):
        """Lens frame -> camera frame (SPEC 3.1): x = X, y = -Y, z = z_pupil - Z (a rotation by pi about x)."""
        return (p[0], -p[1], self.z_pupil - p[2]), (d[0], -d[1], -d[2])

    def object_ray_camera(self, wx, wy, ops=NUMPY):
        """to_object in the camera frame, the origin offset taken in double precision."""
        p, d, valid, a = self.to_object(wx, wy, ops, relative=True)
        return (p[0] + a[0], -p[1] - a[1], (self.z_pupil - a[2]) - p[2]), (d[0], -d[1], -d[2]), valid


# --- diagnostics -------------------------------------------------------------------------------

def _first_failure(why) -> str:
    for row, miss, clip, tir in why:
        name = "the sensor" if row == 0 else f"surface row {row}"
        if np.any(miss):
            return f"misses {name}"
        if np.any(clip):
            return f"is clipped by the semi-diameter of {name}"
        if np.any(tir):
            return f"is totally internally reflected at {name}"
    return "is lost"


def chief_ray_report(presc: Prescription, field_deg: float = 1.0, clip: bool = False) -> str:
    """'' if the meridional chief rays reach field_deg (deg) both from object space to the stop
    centre and from there to the image, else a one-line reason naming the surface."""
    try:
        sysm = System(presc, 0.0, clip)
    except ZeroDivisionError:
        return "the paraxial trace is degenerate (an afocal or zero-power system)"
    w = np.linspace(0.0, 0.999, 2001)
    zero = 0.0 * w
    _, d, ok_o = sysm.to_object(w, zero)
    _, _, ok_i = sysm.to_sensor(w, zero)
    zen = np.degrees(np.arccos(np.clip(-d[2], -1.0, 1.0)))
    ok = ok_o & ok_i
    k = int(np.argmin(ok)) if not ok.all() else len(w)
    reached = float(np.max(zen[:k])) if k > 0 else 0.0
    if reached >= field_deg:
        return ""
    kk = min(k, len(w) - 1)
    why = []
    if not ok_o[kk]:
        sysm.to_object(w[kk:kk + 1], zero[kk:kk + 1], NUMPY, why)
        return (f"a chief ray at {field_deg:g} deg cannot reach the stop: beyond {reached:.2f} deg, traced back "
                f"from the stop centre it {_first_failure(why)}")
    sysm.to_sensor(w[kk:kk + 1], zero[kk:kk + 1], NUMPY, why)
    return (f"a chief ray at {field_deg:g} deg cannot reach the image through the stop centre: beyond "
            f"{reached:.2f} deg it {_first_failure(why)}")


def lost_reason(sysm: System, wx, wy, backward: bool) -> str:
    why = []
    (sysm.to_object if backward else sysm.to_sensor)(np.atleast_1d(wx), np.atleast_1d(wy), NUMPY, why)
    return _first_failure(why)


__all__ = ["System", "step", "chief_ray_report", "LensFileError"]
