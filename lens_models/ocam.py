"""ocam: Scaramuzza's omnidirectional model as OCamCalib implements it (SPEC 2.1), central."""
from __future__ import annotations

import numpy as np

from .base import register
from .errors import LensFileError
from .ops import NUMPY
from .poly import horner, horner_d, powers
from .radial import RadialModel


@register("ocam")
class OcamModel(RadialModel):
    central = True

    def __init__(self, image_size, center, affine, poly, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, center, affine, max_zenith_deg, name, fit, check)
        self.poly = np.array(poly, dtype=np.float64).ravel()
        if self.poly.size < 2:
            raise LensFileError("poly needs at least a0 and a1")
        if not (self.poly[0] < 0):
            raise LensFileError(f"poly a0 must be negative (boresight along +z, SPEC 2.1), got {self.poly[0]:g}")
        self._finish(check)

    @property
    def param_names(self):
        return ("cx", "cy", "c", "d", "e") + tuple(f"a{i}" for i in range(self.poly.size))

    @property
    def params(self):
        return np.concatenate([self.center, self.affine, self.poly])

    def with_params(self, params, check=False):
        p = np.asarray(params, dtype=np.float64)
        return type(self)(self.image_size, p[0:2], p[2:5], p[5:], self.max_zenith_deg, self.name, None, check)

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

    def to_dict(self):
        return {"center": self.center.tolist(), "affine": self.affine.tolist(), "poly": self.poly.tolist()}
