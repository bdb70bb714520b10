"""traced: a real lens design traced ray by ray, its chief rays as the truth (SPEC 3.1, issue 15).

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
  over rho (px) (chief_ray_table.py), on which the radial machinery of radial.py does unproject
  and project, on numpy and Dr.Jit alike.
- Decentred / tilted: every pixel is traced in full (numpy and Dr.Jit through the same ops):
  w from the nominal lens's table, then the fixed point w <- w + W(target) - W(hit), W the
  nominal lens's inverse map image point -> w (it converges at the rate of the perturbation,
  about 1e-3 per step for tolerance-sized errors), checked at the end. The ray's origin is the
  point of its object-space line nearest to the nominal pupil point (0, 0, z_o(rho)).

Rendering through the aperture (sampling = "aperture", issue 17): the sensor asks aperture_rays
instead of unproject_components; pupil (aperture.PupilSampler, built on first use) samples the
exit pupil of the lens clipped by its derived clear apertures, the stop scaled to f_number, the
image plane of focus_mm. unproject and project stay the chief ray's whatever the sampling.

Lateral colour (issue 17 part 4): wavelength_nm traces the whole lens (truth and render) at one
wavelength, each glass's index from its nd and vd (glass.py); colour = "rgb" keeps the truth at
the d line and renders an R, G, B image whose channels come from channel_lenses(), the same lens
at each of wavelengths_nm. Every wavelength has the d line's image plane, camera frame (its
paraxial entrance pupil) and, for aperture sampling, clear apertures.

Elsewhere: the lens file's [traced] table in traced_file.py; the optional render table of a
decentred lens in traced_render_table.py; the design's physical facts in traced_facts.py.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import aperture, chief_ray_table
from . import traced_facts
from . import traced_render_table as render_table
from .base import LensModel, file_floats, register
from .errors import LensFileError
from .ops import NUMPY
from .prescription import Prescription
from .prescription import load as load_prescription
from .trace import System, check_chief_ray
from .glass import D_NM
from .traced_file import (CHANNELS, SAMPLINGS, TABLE_KEYS, colour_settings, finite, lens_settings, positive,
                          resolve_prescription, shared_lenses_dir, to_lens_dict)
from .truth_lens import NoParams

_ITER_NUMPY = 10               # full-trace fixed-point steps in double (converges to ~1e-15 mm)
_ITER_JIT = 2                  # in the Dr.Jit kernel (float32: 1e-3 px after one step, its floor after two)
_PROJECT_NEWTON = 8


@register("traced")
class TracedModel(NoParams, LensModel):
    central = False

    def __init__(self, image_size, center, max_zenith_deg, prescription, pixel_pitch_mm, image_plane_shift_mm=0.0,
                 sampling="chief", f_number=None, focus_mm=None, clip_semi_diameters=False, name="", fit=None,
                 check=True, render_table_px=0.0, colour="none", wavelengths_nm=None, wavelength_nm=None):
        super().__init__(image_size, max_zenith_deg, name, fit)
        if isinstance(prescription, (str, Path)):
            prescription = load_prescription(prescription)
        if not isinstance(prescription, Prescription):
            raise LensFileError(f"traced.prescription must be a prescription or its path, got {type(prescription).__name__}")
        self.colour, self.wavelengths_nm, wl = colour_settings(colour, wavelengths_nm, wavelength_nm)
        self.wavelength_nm = None if wl == D_NM else wl
        self._channels = None
        design = prescription.at_wavelength(None)      # image plane, focus and camera frame: the d line's
        prescription = prescription.at_wavelength(self.wavelength_nm)
        self.prescription = prescription
        w, h = self.image_size
        self.center = np.array([(w - 1) / 2.0, (h - 1) / 2.0] if center is None else center, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(self.center)):
            raise LensFileError("center holds a non-finite value")
        self.pitch = positive(pixel_pitch_mm, "traced.pixel_pitch_mm")
        if sampling not in SAMPLINGS:
            raise LensFileError(f"traced.sampling must be \"chief\" or \"aperture\", got {sampling!r}")
        self.sampling = sampling
        self.samples_aperture = sampling == "aperture"     # the sensor asks this: aperture_rays, not unproject
        self.f_number = None if f_number is None else positive(f_number, "traced.f_number")
        self.focus_mm = None if focus_mm is None else positive(focus_mm, "traced.focus_mm")
        self.clip = bool(clip_semi_diameters)
        self.render_table_px = finite(render_table_px, "traced.render_table_px")
        if self.render_table_px < 0:
            raise LensFileError(f"traced.render_table_px must be 0 (full trace) or a node spacing > 0, got {render_table_px!r}")
        self._draw_tab = None
        shift = finite(image_plane_shift_mm, "traced.image_plane_shift_mm")
        self.image_plane_shift_mm = shift
        if self.focus_mm is not None:
            shift = design.focus_shift(self.focus_mm)
        self.shift = shift            # the one in force
        check_chief_ray(prescription, self.max_zenith_deg, self.clip)
        self.system = System(prescription, shift, self.clip)
        self.symmetric = prescription.symmetric
        self.nominal_system = self.system if self.symmetric else System(prescription.nominal(), shift, self.clip)
        self._table, self._g, self.w_end = chief_ray_table.build(
            self.nominal_system, self.image_size, self.center, self.max_zenith_deg, self.pitch, self.name, check)
        self._pupil = None

    # --- rendering through the aperture (aperture.py) -------------------------------------------
    @property
    def pupil(self) -> aperture.PupilSampler:
        """The exit-pupil sampler of this lens (built on first use): clear apertures, the stop
        scaled to f_number, the image plane of focus_mm / image_plane_shift_mm."""
        if self._pupil is None:
            design, wl = self.prescription.at_wavelength(None), self.wavelength_nm     # the d line's clear apertures
            sysm = aperture.aperture_system(design, self.shift, self.f_number).at_wavelength(wl)
            nominal = sysm if self.symmetric else aperture.aperture_system(design.nominal(), self.shift,
                                                                           self.f_number).at_wavelength(wl)
            self._pupil = aperture.PupilSampler(sysm, nominal, self._table.rho_max * self.pitch,
                                                lambda r: self._g(r) * r)
        return self._pupil

    def aperture_rays(self, u, v, s1, s2, ops=NUMPY):
        """Rays of film samples (u, v) through the exit pupil, s1, s2 uniform in [0, 1): camera-frame
        origin and direction components and the radiometric weight (0: vignetted or outside the
        image circle; 1 on the axis of a white scene). Any sampling setting: this is the render's path
        when sampling = "aperture"."""
        p = float(self.pitch)
        xs = -(u - float(self.center[0])) * p
        ys = (v - float(self.center[1])) * p
        o, d, weight = self.pupil.rays(xs, ys, s1, s2, ops)
        return o[0], o[1], o[2], d[0], d[1], d[2], weight

    def relative_illumination(self, fields_deg, n: int = 128):
        """The aperture render's expected value of a white scene at the chief rays' image heights
        of field angles fields_deg (meridional, nominal lens)."""
        w = self.w_of_field(np.radians(np.asarray(fields_deg, dtype=np.float64)))
        h, _, _, _ = chief_ray_table.meridional(self.nominal_system, w)
        return self.pupil.illumination(h, n)

    # --- lateral colour ---------------------------------------------------------------------------
    def at_wavelength(self, nm):
        """This lens (every setting but colour) traced at nm: its truth and its render that wavelength's."""
        return TracedModel(self.image_size, self.center, self.max_zenith_deg, self.prescription, self.pitch,
                           self.image_plane_shift_mm, self.sampling, self.f_number, self.focus_mm, self.clip, self.name,
                           render_table_px=self.render_table_px, wavelength_nm=nm)

    def channel_lenses(self):
        """The image channels of a render, [(name, lens)]: [("Y", self)], or with colour = "rgb" R, G, B, each
        this lens at its wavelength (harness/sensor.py renders one pass per channel)."""
        if self.colour == "none":
            return [("Y", self)]
        if self._channels is None:
            self._channels = [(c, self.at_wavelength(nm)) for c, nm in zip(CHANNELS, self.wavelengths_nm)]
        return self._channels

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

    def with_params(self, params, check=False, max_zenith_deg=None):
        self.refuse_params(params, "traced is a truth lens: it has no parameters")
        if max_zenith_deg is None or float(max_zenith_deg) == self.max_zenith_deg:
            return self
        return with_prescription(self, self.prescription, max_zenith_deg=max_zenith_deg, check=check)

    # --- unproject ------------------------------------------------------------------------------
    def unproject_components(self, u, v, ops=NUMPY):
        if self.symmetric:
            return self._table.unproject_components(u, v, ops)
        if ops is not NUMPY and self.render_table_px > 0:
            return self.table_pixels(u, v, ops)
        return self.trace_pixels(u, v, ops)

    # --- decentred lenses in a render: an optional table of their corrections (traced_render_table.py)
    def table_pixels(self, u, v, ops=NUMPY):
        """Chief rays from the nominal table plus the tabulated correction of this prescription
        (render_table_px > 0; error measured in tests/test_traced.py)."""
        if self._draw_tab is None:
            self._draw_tab = render_table.build(self)
        return render_table.pixels(self, self._draw_tab, u, v, ops)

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

    # --- physical facts (traced_facts.py) -------------------------------------------------------
    def facts(self, fields_deg=(1, 30, 60, 90, 100, 110)):
        """Paraxial and chief-ray facts of the (nominal) prescription, lens-frame z (mm)."""
        return traced_facts.facts(self, fields_deg)

    def w_of_field(self, theta):
        """Stop directions of the meridional chief rays at field angles theta (rad), nominal lens."""
        return traced_facts.w_of_field(self.nominal_system, self.w_end, theta)

    def caustic(self, w, eps=1e-6):
        """Meridional caustic (envelope) of the object-space chief rays at stop directions w, in
        the lens frame: x (mm, negative: the object side of a ray landing at +x) and z (mm)."""
        return traced_facts.caustic(self.nominal_system, w, eps)

    # --- files --------------------------------------------------------------------------------------
    def scaled(self, s):
        s = float(s)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.max_zenith_deg, self.prescription, self.pitch / s, self.image_plane_shift_mm,
                          self.sampling, self.f_number, self.focus_mm, self.clip, name, render_table_px=self.render_table_px,
                          **self._colour_args())

    def _colour_args(self):
        return {"colour": self.colour, "wavelengths_nm": self.wavelengths_nm, "wavelength_nm": self.wavelength_nm}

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
        return cls(image_size, center, **lens_settings(table, source), **common)

    def __repr__(self):
        kind = "symmetric" if self.symmetric else "decentred/tilted"
        return (f"<traced {self.name!r} {self.image_size[0]}x{self.image_size[1]}: {self.prescription.name or 'prescription'} "
                f"({kind}), pitch {self.pitch:g} mm, image plane shift {self.shift:g} mm>")


def from_lens_dict(size, center, tab: dict, source: str, max_zenith_deg, name="", fit=None, check=True):
    """A traced lens from the [traced] table of a lens file (traced_file.py)."""
    return TracedModel(size, center, max_zenith_deg, name=name, fit=fit, check=check, **lens_settings(tab, source))


def example(max_zenith_deg: float = 75.0, size: int = 1024, pitch_mm: float = 0.023):
    """The Fisheye-Nikkor 6 mm of ../shared as a traced lens, for tests and benchmarks.

    The generic model tests project points 30 mm from a ray's origin; that is where the chief
    rays of this lens meet their caustic at about 80 degrees (15.6 mm from the origin at 60, 27
    at 80, 76 at 110), and a point on the caustic lies on two rays at once, so the example stops
    at 75 degrees; tests/test_traced.py covers the whole field."""
    f = shared_lenses_dir() / "nikkor_6mm_f2.8.toml"
    if not f.is_file():
        raise LensFileError(f"{f}: no such prescription file (the traced example needs ../shared)")
    return TracedModel((size, size), None, max_zenith_deg, load_prescription(f), pitch_mm, name="example_traced")


def with_prescription(m: TracedModel, presc: Prescription, name=None, max_zenith_deg=None, check=True) -> TracedModel:
    """The same lens file settings with another prescription (e.g. a tolerance draw)."""
    return TracedModel(m.image_size, m.center, m.max_zenith_deg if max_zenith_deg is None else max_zenith_deg, presc,
                       m.pitch, m.image_plane_shift_mm, m.sampling, m.f_number, m.focus_mm, m.clip,
                       name=m.name if name is None else name, check=check, render_table_px=m.render_table_px,
                       **m._colour_args())


__all__ = ["TracedModel", "from_lens_dict", "to_lens_dict", "with_prescription", "resolve_prescription", "replace"]
