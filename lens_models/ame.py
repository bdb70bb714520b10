"""ame: the a-central model extension of Simioni et al. 2024 (SPEC 2.2), non-central.

Narrow field rho < rho_s: the ocam polynomial f_N and a fixed pupil (0, 0, z_a).
Hyper-hemispherical field, t = rho - rho_s >= 0:
    f_H = f_N + h3 t^3 + h4 t^4,  z_o = z_a + b2 t^2,  r_o = c2 t^2
which is C2 in f and C1 in the pupil at rho_s by construction.
"""
from __future__ import annotations

import numpy as np

from .base import central_unless_shifted, file_floats, need, register, table_float, table_floats
from .errors import LensFileError
from .ops import NUMPY
from .poly import horner, horner_d, powers
from .radial import RadialModel, ocam_poly

EXTRA = ("z_a", "b2", "c2", "h3", "h4")


@register("ame")
class AmeModel(RadialModel):

    def __init__(self, image_size, center, affine, poly, rho_s, hh, z_a, b2, c2, max_zenith_deg,
                 name="", fit=None, check=True):
        super().__init__(image_size, center, affine, max_zenith_deg, name, fit, check)
        self.poly = ocam_poly(poly)
        self.rho_s = float(rho_s)
        if not (self.rho_s > 0):
            raise LensFileError(f"ame.rho_s must be positive, got {rho_s}")
        self.hh = np.array(hh, dtype=np.float64).reshape(2)
        self.z_a, self.b2, self.c2 = float(z_a), float(b2), float(c2)
        self._finish(check)

    @central_unless_shifted
    def central(self):
        return self.b2 == 0 and self.c2 == 0

    @property
    def param_names(self):
        return ("cx", "cy", "c", "d", "e") + tuple(f"a{i}" for i in range(self.poly.size)) + EXTRA

    @property
    def params(self):
        return np.concatenate([self.center, self.affine, self.poly, [self.z_a, self.b2, self.c2], self.hh])

    def with_params(self, params, check=False, max_zenith_deg=None, rho_s=None):
        p = np.asarray(params, dtype=np.float64)
        n = self.poly.size
        za, b2, c2, h3, h4 = p[5 + n:10 + n]
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, p[0:2], p[2:5], p[5:5 + n], self.rho_s if rho_s is None else rho_s,
                          (h3, h4), za, b2, c2, zen, self.name, None, check)

    def param_groups(self):
        n = self.poly.size
        return {**self._frame_groups(), "radial": slice(5, 5 + n), "extra": slice(5 + n, 6 + n),   # z_a
                "pupil": slice(6 + n, 8 + n), "hh": slice(8 + n, 10 + n)}

    def fixed_mask(self):
        n = self.poly.size
        m = np.zeros(10 + n, dtype=bool)
        m[4] = True         # e = 0: the affine's rotation gauge (calib.gauge)
        m[6] = True         # a1 = 0 (OCamCalib's convention)
        m[5 + n] = True     # z_a = 0: the axial gauge (SPEC 2.2)
        return m

    def config(self):
        return {"rho_s": self.rho_s}

    def field_split_deg(self):
        return float(self.zenith(self.rho_s))

    def rescaled_ideal(self, s, affine=None, check=True):
        """The same rays with the ideal radius divided by s (and another affine): f'(rho) = f(s rho) / s."""
        i = np.arange(self.poly.size)
        h3, h4 = self.hh
        return type(self)(self.image_size, self.center, self.affine if affine is None else affine,
                          self.poly * s ** (i - 1.0), self.rho_s / s, (h3 * s ** 2, h4 * s ** 3), self.z_a,
                          self.b2 * s ** 2, self.c2 * s ** 2, self.max_zenith_deg, self.name, None, check)

    def scaled(self, s):
        s = float(s)
        i = np.arange(self.poly.size)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.affine, self.poly * s ** (1.0 - i), self.rho_s * s,
                          (self.hh[0] / s ** 2, self.hh[1] / s ** 3), self.z_a, self.b2 / s ** 2, self.c2 / s ** 2,
                          self.max_zenith_deg, name)

    def meridian(self, rho, ops=NUMPY):
        t = ops.maximum(rho - self.rho_s, 0.0)
        t2 = t * t
        f = horner(self.poly, rho) + t2 * t * (float(self.hh[0]) + float(self.hh[1]) * t)
        return self.c2 * t2, self.z_a + self.b2 * t2, rho, -f

    def meridian_d(self, rho):
        t = np.maximum(rho - self.rho_s, 0.0)
        t2 = t * t
        h3, h4 = self.hh
        fn, fn1 = horner_d(self.poly, rho)
        f = fn + t2 * t * (h3 + h4 * t)
        f1 = fn1 + t2 * (3.0 * h3 + 4.0 * h4 * t)
        return (self.c2 * t2, self.z_a + self.b2 * t2, rho, -f,
                2.0 * self.c2 * t, 2.0 * self.b2 * t, np.ones_like(rho), -f1)

    def dg_dradial(self, rho, r, z):
        t = np.maximum(rho - self.rho_s, 0.0)
        t2 = t * t
        ro = self.c2 * t2
        _, _, _, dz = self.meridian(rho)  # dz = -f_H
        lever = (r - ro)[:, None]
        cols = [-lever * powers(rho, self.poly.size),
                rho[:, None],                 # z_a
                (rho * t2)[:, None],          # b2
                (-dz * t2)[:, None],          # c2: d/dc2 of (r - c2 t^2)(-f) = f t^2
                -lever * (t2 * t)[:, None],   # h3
                -lever * (t2 * t2)[:, None]]  # h4
        return np.concatenate(cols, axis=1)

    @classmethod
    def file_keys(cls):
        return {"center", "affine", "poly"}, "ame", {"rho_s", "hh", "z_a", "b2", "c2"}

    def to_file_dict(self):
        return {"center": self.center.tolist(), "affine": self.affine.tolist(), "poly": self.poly.tolist(),
                "ame": {"rho_s": self.rho_s, "hh": self.hh.tolist(), "z_a": self.z_a, "b2": self.b2, "c2": self.c2}}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center, affine = cls._read_frame(d)
        poly = file_floats(need(d, "poly"), "poly")
        hh = table_floats(table, "ame", "hh", 2)
        vals = {k: table_float(table, "ame", k) for k in ("rho_s", "z_a", "b2", "c2")}
        return cls(image_size, center, affine, poly, vals["rho_s"], hh, vals["z_a"], vals["b2"], vals["c2"], **common)
