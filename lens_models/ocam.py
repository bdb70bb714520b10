"""ocam: Scaramuzza's omnidirectional model as OCamCalib implements it (SPEC 2.1), central."""
from __future__ import annotations

import numpy as np

from .base import file_floats, need, register
from .ops import NUMPY
from .poly import horner, horner_d, powers
from .radial import RadialModel, ocam_poly


@register("ocam")
class OcamModel(RadialModel):
    central = True

    def __init__(self, image_size, center, affine, poly, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, center, affine, max_zenith_deg, name, fit, check)
        self.poly = ocam_poly(poly)
        self._finish(check)

    @property
    def param_names(self):
        return ("cx", "cy", "c", "d", "e") + tuple(f"a{i}" for i in range(self.poly.size))

    @property
    def params(self):
        return np.concatenate([self.center, self.affine, self.poly])

    def with_params(self, params, check=False, max_zenith_deg=None):
        p = np.asarray(params, dtype=np.float64)
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, p[0:2], p[2:5], p[5:], zen, self.name, None, check)

    def param_groups(self):
        return {**self._frame_groups(), "radial": slice(5, 5 + self.poly.size)}

    def fixed_mask(self):
        m = np.zeros(5 + self.poly.size, dtype=bool)
        m[4] = True         # e = 0: the affine's rotation gauge (calib.gauge)
        m[6] = True         # a1 = 0 (OCamCalib's convention)
        return m

    def rescaled_ideal(self, s, affine=None, check=True):
        """The same rays with the ideal radius divided by s (and another affine): f'(rho) = f(s rho) / s."""
        i = np.arange(self.poly.size)
        return type(self)(self.image_size, self.center, self.affine if affine is None else affine,
                          self.poly * s ** (i - 1.0), self.max_zenith_deg, self.name, None, check)

    def scaled(self, s):
        s = float(s)
        i = np.arange(self.poly.size)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.affine, self.poly * s ** (1.0 - i), self.max_zenith_deg, name)

    def meridian(self, rho, ops=NUMPY):
        f = horner(self.poly, rho)
        zero = 0.0 * rho
        return zero, zero, rho, -f

    def meridian_d(self, rho):
        f, f1 = horner_d(self.poly, rho)
        zero = np.zeros_like(rho)
        return zero, zero, rho, -f, zero, zero, np.ones_like(rho), -f1

    def dg_dradial(self, rho, r, z):
        return -r[:, None] * powers(rho, self.poly.size)

    @classmethod
    def file_keys(cls):
        return {"center", "affine", "poly"}, None, set()

    def to_file_dict(self):
        return {"center": self.center.tolist(), "affine": self.affine.tolist(), "poly": self.poly.tolist()}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center, affine = cls._read_frame(d)
        return cls(image_size, center, affine, file_floats(need(d, "poly"), "poly"), **common)
