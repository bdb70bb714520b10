"""axial: the ocam central model with an entrance pupil that moves along the axis over the whole field.

The affine and the polynomial f(rho) are ocam's (SPEC 2.1): a pixel's ray has direction
(rho cos phi, rho sin phi, -f(rho)). Its origin lies on the optical axis at

    z_o(rho) = z1 rho^2 + z2 rho^4 + ... + zK rho^(2K)       (mm; rho in px)

a low-order even polynomial from the axis outwards, with no switch radius (unlike AME's fixed
pupil inside rho_s). z_o(0) = 0 is the axial gauge (a shift of the pupil along the axis is a
shift of every pose: AME's z_a = 0) and holds by construction: the polynomial has no constant
term. Every ray crosses the axis, so the model is axial; with z1 = ... = zK = 0 it is the ocam
model of the same order exactly (the "pupil" group), so the nested test of calib.pupil applies
to the pair. A rotationally symmetric real lens is of this kind (its chief rays cross the axis
at the entrance pupil of their field); z_o against the field is its entrance-pupil curve.

The zenith map depends on f alone, so it is ocam's; project is RadialModel's guarded 1-D solve
of the meridional equation with the analytic Jacobians (dg_dradial below).
"""
from __future__ import annotations

import numpy as np

from .base import central_unless_shifted, file_floats, need, register, table_floats
from .errors import LensFileError
from .ops import NUMPY
from .poly import horner, horner_d, powers
from .radial import RadialModel, ocam_poly

TABLE = "axial"


@register("axial")
class AxialModel(RadialModel):

    def __init__(self, image_size, center, affine, poly, pupil, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, center, affine, max_zenith_deg, name, fit, check)
        self.poly = ocam_poly(poly)
        self.pupil = np.array(pupil, dtype=np.float64).ravel()
        if self.pupil.size < 1:
            raise LensFileError("axial.pupil needs at least one coefficient (z1 of z_o = z1 rho^2 + ...)")
        # z_o(rho) = rho^2 * q(rho^2), q's coefficients the pupil terms
        self._finish(check)

    @central_unless_shifted
    def central(self):
        return not np.any(self.pupil)

    # --- parameters -----------------------------------------------------------------------
    @property
    def param_names(self):
        return (("cx", "cy", "c", "d", "e") + tuple(f"a{i}" for i in range(self.poly.size))
                + tuple(f"z{k}" for k in range(1, self.pupil.size + 1)))

    @property
    def params(self):
        return np.concatenate([self.center, self.affine, self.poly, self.pupil])

    def with_params(self, params, check=False, max_zenith_deg=None):
        p = np.asarray(params, dtype=np.float64)
        n = self.poly.size
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, p[0:2], p[2:5], p[5:5 + n], p[5 + n:], zen, self.name, None, check)

    def param_groups(self):
        n = self.poly.size
        return {**self._frame_groups(), "radial": slice(5, 5 + n), "pupil": slice(5 + n, 5 + n + self.pupil.size)}

    def fixed_mask(self):
        m = np.zeros(5 + self.poly.size + self.pupil.size, dtype=bool)
        m[4] = True         # e = 0: the affine's rotation gauge (calib.gauge)
        m[6] = True         # a1 = 0 (OCamCalib's convention)
        return m            # z_o(0) = 0, the axial gauge, has no slot: the polynomial has no constant term

    def rescaled_ideal(self, s, affine=None, check=True):
        """The same rays with the ideal radius divided by s (and another affine): f'(rho) = f(s rho) / s,
        z_o'(rho) = z_o(s rho)."""
        i = np.arange(self.poly.size)
        k = np.arange(1, self.pupil.size + 1)
        return type(self)(self.image_size, self.center, self.affine if affine is None else affine,
                          self.poly * s ** (i - 1.0), self.pupil * s ** (2.0 * k), self.max_zenith_deg, self.name,
                          None, check)

    def scaled(self, s):
        s = float(s)
        i = np.arange(self.poly.size)
        k = np.arange(1, self.pupil.size + 1)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.affine, self.poly * s ** (1.0 - i), self.pupil / s ** (2.0 * k),
                          self.max_zenith_deg, name)

    # --- the meridional ray family ----------------------------------------------------------
    def z_o(self, rho, ops=NUMPY):
        """Axis crossing (mm) of the ray at ideal radius rho (px): z1 rho^2 + ... + zK rho^(2K)."""
        r2 = rho * rho
        return r2 * horner(self.pupil, r2)

    def meridian(self, rho, ops=NUMPY):
        f = horner(self.poly, rho)
        return 0.0 * rho, self.z_o(rho, ops), rho, -f

    def meridian_d(self, rho):
        f, f1 = horner_d(self.poly, rho)
        r2 = rho * rho
        q, q1 = horner_d(self.pupil, r2)
        zero = np.zeros_like(rho)
        # z_o = r2 q(r2): dz_o/drho = 2 rho (q + r2 q'(r2))
        return zero, r2 * q, rho, -f, zero, 2.0 * rho * (q + r2 * q1), np.ones_like(rho), -f1

    def dg_dradial(self, rho, r, z):
        # g = r d_z - (Z - z_o) d_r with d = (rho, -f): dg/da_i = -r rho^i, dg/dz_k = rho^(2k) * rho
        k = np.arange(1, self.pupil.size + 1)
        return np.concatenate([-r[:, None] * powers(rho, self.poly.size), rho[:, None] ** (2 * k + 1)], axis=1)

    def pupil_z_of_zenith(self, zenith_deg):
        """z_o (mm) against the ray's zenith (deg) over the monotonic range: the fitted pupil curve."""
        theta = np.radians(np.asarray(zenith_deg, dtype=np.float64))
        rho = self._rho_of_theta(theta)
        return np.where(theta <= self._theta_max, self.z_o(rho), np.nan)

    # --- lens file ---------------------------------------------------------------------------
    @classmethod
    def file_keys(cls):
        return {"center", "affine", "poly"}, TABLE, {"pupil"}

    def to_file_dict(self):
        return {"center": self.center.tolist(), "affine": self.affine.tolist(), "poly": self.poly.tolist(),
                TABLE: {"pupil": self.pupil.tolist()}}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center, affine = cls._read_frame(d)
        poly = file_floats(need(d, "poly"), "poly")
        return cls(image_size, center, affine, poly, table_floats(table, TABLE, "pupil"), **common)


def example():
    """An axial lens with every term on: off-centre, affine, a 120-degree ocam polynomial, and a
    pupil that moves ~12 mm toward the object between the axis and the edge of the field."""
    return AxialModel((1024, 768), (515.3, 380.9), (1.0012, 0.0021, -0.0017),
                      [-309.77, 0.0, 3.0622e-3, -9.72e-6, 2.0408e-8], [4.0e-5, 1.0e-10, 2.0e-16], 120.0,
                      name="example_axial")
