"""The sequential ray tracer of traced lenses (issue 15), written once on the ops back-ends.

Rays are tuples of components (x, y, z) of numpy arrays or Dr.Jit Floats, in lens
coordinates (z from the vertex of row 1 toward the image, mm). Each surface is met in its own
frame (placement.frames): a quadric c (x^2 + y^2 + (1 + k) z^2) - 2 z = 0 (sphere: k = 0,
plane: c = 0), solved in closed form on the sheet that holds the vertex ((1 + k) c z < 1, the
cap nearest the vertex for a sphere), then, for even-asphere terms, refined by Newton from that
root; Snell's law with nd. A ray that misses a surface, is totally internally reflected, or
(when clipping is on) leaves a clear aperture is invalid from there on: its components keep
their last finite values and its mask is false, so no NaN ever appears.

Chief rays start at the stop centre: the stop-frame direction (wx, wy, sqrt(1 - wx^2 - wy^2))
is traced forward to the sensor and, reversed, back to object space (`System.from_stop`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import LensFileError
from .ops import NUMPY
from .placement import frames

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


@dataclass(frozen=True)
class Frame:
    """A frame in the lens: x_lens = R x + T (R row-major, None for the identity)."""

    R: tuple | None
    T: tuple


LENS = Frame(None, (0.0, 0.0, 0.0))
_TRANSITIONS: dict = {}


def _mat(R):
    return np.eye(3) if R is None else np.array(R, dtype=np.float64).reshape(3, 3)


def _transition(a, b):
    """(M, c): the frame change x_b = M x_a + c (M None: the identity), computed in double.

    Rays are carried in the frame of the last surface met, so a float32 kernel never holds the
    large axial coordinates (~200 mm, ulp 1.5e-5 mm) of the lens frame, only local ones, and
    one rotation (none inside a rigid group) takes a ray from one surface to the next."""
    key = (a.R, a.T, b.R, b.T)
    hit = _TRANSITIONS.get(key)
    if hit is None:
        Ra, Rb = _mat(a.R), _mat(b.R)
        M = Rb.T @ Ra
        c = Rb.T @ (np.asarray(a.T) - np.asarray(b.T))
        hit = (None if np.array_equal(M, np.eye(3)) else tuple(float(x) for x in M.ravel()), tuple(float(x) for x in c))
        _TRANSITIONS[key] = hit
    return hit


def _apply(M, v):
    if M is None:
        return v
    return (M[0] * v[0] + M[1] * v[1] + M[2] * v[2], M[3] * v[0] + M[4] * v[1] + M[5] * v[2],
            M[6] * v[0] + M[7] * v[1] + M[8] * v[2])


def change_frame(a, b, p, d):
    """A ray (point, direction) given in frame a, expressed in frame b."""
    M, c = _transition(a, b)
    q = _apply(M, p)
    return (q[0] + c[0], q[1] + c[1], q[2] + c[2]), _apply(M, d)


def to_lens(frame, p, d=None):
    """Lens-frame point (and direction) of a ray given in `frame`."""
    q, e = change_frame(frame, LENS, p, p if d is None else d)
    return q if d is None else (q, e)


def _rot(s, v):
    return _apply(s.R, v)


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


def step(s: _Surf, p, d, valid, frame, ops, reverse: bool, why=None):
    """Meet surface s and refract. The ray comes in `frame` (the last surface met, or LENS) and
    leaves in the frame of s. `why` (numpy only) collects per-ray reasons."""
    pl, dl = change_frame(frame, s, p, d)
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
    if why is not None:
        why.append((s.row, valid & ~hit, valid & hit & ~np.asarray(inside), valid & hit & ~np.asarray(no_tir)))
    new_valid = valid & ok
    # a lost ray keeps its last finite values (the incoming ray, in the new frame)
    p = (ops.where(new_valid, x, pl[0]), ops.where(new_valid, y, pl[1]), ops.where(new_valid, z, pl[2]))
    d = tuple(ops.where(new_valid, dn[i], dl[i]) for i in range(3))
    return p, d, new_valid


class System:
    """A prescription (prescription.Prescription) compiled for tracing, with its image plane and sensor placement."""

    def __init__(self, presc, image_shift_mm: float = 0.0, clip: bool = False, apertures=None):
        """apertures (optional): a clip radius per row, the stop included (None: that row
        unclipped); given, it replaces the clip rule (aperture sampling, lens_models/aperture.py).
        The image plane and the camera frame's origin (the paraxial entrance pupil) are the design's
        at the d line whatever presc's wavelength (a sensor does not move with the colour)."""
        self.presc = presc
        self._args = (image_shift_mm, clip, None if apertures is None else tuple(apertures))
        design = presc.at_wavelength(None)
        self.image_z = design.paraxial_image_z() + float(image_shift_mm)
        fr, (Rs, Ts) = frames(presc, self.image_z)
        before, after = presc.indices()
        self.stop = presc.stop_index
        self.surfs = []
        for i, (s, (R, T)) in enumerate(zip(presc.surfaces, fr)):
            sd = float(s.semi_diameter) if (clip and s.kind != "stop") else None
            if apertures is not None:
                sd = None if apertures[i] is None else float(apertures[i])
            self.surfs.append(_Surf(i + 1, float(s.curvature), float(s.conic), tuple(float(a) for a in s.asphere), _tup(R),
                                    tuple(float(x) for x in T), float(before[i]), float(after[i]), sd))
        n_img = float(after[-1])
        self.sensor = _Surf(0, 0.0, 0.0, (), _tup(Rs), tuple(float(x) for x in Ts), n_img, n_img, None)
        st = self.surfs[self.stop]
        self.stop_surf = st
        self.z_pupil = design.entrance_pupil_z()

    def at_wavelength(self, nm) -> "System":
        """This system (image plane, clipping, clear apertures) with its glasses' indices at nm."""
        presc = self.presc.at_wavelength(nm)
        return self if presc is self.presc else System(presc, *self._args)

    # --- chief rays from the stop centre ----------------------------------------------------
    def stop_ray(self, wx, wy, ops=NUMPY):
        """The ray leaving the stop centre with stop-frame direction (wx, wy, sqrt(1 - wx^2 -
        wy^2)) toward the image, in the stop's frame: (origin, direction, valid)."""
        wz = ops.sqrt(ops.maximum(1.0 - wx * wx - wy * wy, 0.0))
        zero = wx * 0.0
        return (zero, zero, zero), (wx, wy, wz), (wx * wx + wy * wy) < 1.0

    def to_sensor(self, wx, wy, ops=NUMPY, why=None):
        """Sensor-frame point (xs, ys) where the stop ray lands, and validity."""
        p, _, valid = self.to_sensor_ray(wx, wy, ops, why)
        return p[0], p[1], valid

    def to_sensor_ray(self, wx, wy, ops=NUMPY, why=None):
        """The stop ray at the sensor, sensor frame: (point, direction, valid)."""
        p, d, valid = self.stop_ray(wx, wy, ops)
        frame = self.stop_surf
        for s in self.surfs[self.stop + 1:] + [self.sensor]:
            p, d, valid = step(s, p, d, valid, frame, ops, False, why)
            frame = s
        return p, d, valid

    def to_object(self, wx, wy, ops=NUMPY, why=None, local=False):
        """Object-space chief ray: its point on row 1 and unit direction out into the scene, lens
        frame (local=True: in row 1's frame, returned too)."""
        p, d, valid = self.stop_ray(wx, wy, ops)
        d = (-d[0], -d[1], -d[2])
        frame = self.stop_surf
        for s in reversed(self.surfs[:self.stop]):
            p, d, valid = step(s, p, d, valid, frame, ops, True, why)
            frame = s
        if local:
            return p, d, valid, frame
        p, d = to_lens(frame, p, d)
        return p, d, valid

    # --- any ray from the sensor (aperture sampling) ---------------------------------------
    def from_sensor(self, p, d, ops=NUMPY, heights=None):
        """A ray given in the sensor's frame (point on the film, direction toward the lens)
        traced back through every row, clipped where this system clips: (point, direction,
        valid) in row 1's frame, the direction out into the scene. heights (a list, numpy):
        gets each row's hit radius^2 in its own frame, rows from the last to the first."""
        valid = True
        frame = self.sensor
        for s in reversed(self.surfs):
            p, d, valid = step(s, p, d, valid, frame, ops, True)
            if heights is not None:
                heights.append(p[0] * p[0] + p[1] * p[1])
            frame = s
        return p, d, valid

    def from_object(self, p, d, ops=NUMPY):
        """A ray given in the lens frame (in front of row 1, direction toward the lens) traced
        forward through every row to the sensor: (sensor-frame point, direction, valid)."""
        valid = True
        frame = LENS
        for s in self.surfs + [self.sensor]:
            p, d, valid = step(s, p, d, valid, frame, ops, False)
            frame = s
        return p, d, valid

    def camera_ray(self, frame, p, d):
        """A ray given in `frame` as the camera frame's (point, direction), the offsets in double."""
        cam = Frame((1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0), (0.0, 0.0, self.z_pupil))   # x_lens = R x_cam + T
        return change_frame(frame, cam, p, d)

    def to_camera(self, p, d):
        """Lens frame -> camera frame (SPEC 3.1): x = X, y = -Y, z = z_pupil - Z (a rotation by pi about x)."""
        return (p[0], -p[1], self.z_pupil - p[2]), (d[0], -d[1], -d[2])

    def object_ray_camera(self, wx, wy, ops=NUMPY):
        """to_object in the camera frame, the frame offsets taken in double precision."""
        p, d, valid, frame = self.to_object(wx, wy, ops, local=True)
        p, d = self.camera_ray(frame, p, d)
        return p, d, valid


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


def chief_ray_report(presc, field_deg: float = 1.0, clip: bool = False) -> str:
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


def check_chief_ray(p, field_deg: float | None = None, clip: bool = False) -> None:
    """The meridional chief rays must cross the stop centre and reach the image up to field_deg
    (default: the design's half field, full_field_deg / 2, else 1 deg): LensFileError naming the
    surface where they are lost otherwise."""
    if field_deg is None:
        field_deg = p.full_field_deg / 2 if p.full_field_deg else 1.0
    msg = chief_ray_report(p, field_deg, clip)
    if msg:
        raise LensFileError(msg)


def lost_reason(sysm: System, wx, wy, backward: bool) -> str:
    why = []
    (sysm.to_object if backward else sysm.to_sensor)(np.atleast_1d(wx), np.atleast_1d(wy), NUMPY, why)
    return _first_failure(why)


__all__ = ["System", "Frame", "LENS", "step", "change_frame", "to_lens", "chief_ray_report", "check_chief_ray", "LensFileError"]
