"""raytable: a lens given as samples, the way an optical design program reports it (SPEC 2.5).

rho_i (px) -> zenith_i (deg), pupil_r_i, pupil_z_i (mm), interpolated by PCHIP (monotone,
C1). Not a calibration model: a truth that no fitted model matches exactly.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

from .base import central_unless_shifted, register, table_floats
from .errors import LensFileError
from .ops import NUMPY
from .radial import RadialModel
from .truth_lens import NoParams


class _Pchip:
    """PCHIP as per-interval cubics, evaluable with any ops back-end."""

    def __init__(self, x, y):
        self.knots = np.asarray(x, dtype=np.float64)
        ip = PchipInterpolator(self.knots, np.asarray(y, dtype=np.float64), extrapolate=True)
        c = ip.c  # (4, n-1): c[0] dx^3 + c[1] dx^2 + c[2] dx + c[3]
        self.c = [np.ascontiguousarray(c[k]) for k in range(4)]

    def __call__(self, x, ops=NUMPY):
        i = ops.interval(self.knots, x)
        dx = x - ops.gather(self.knots, i)
        c0, c1, c2, c3 = (ops.gather(ck, i) for ck in self.c)
        return ((c0 * dx + c1) * dx + c2) * dx + c3

    def with_derivative(self, x):
        i = NUMPY.interval(self.knots, x)
        dx = x - self.knots[i]
        c0, c1, c2, c3 = (ck[i] for ck in self.c)
        return ((c0 * dx + c1) * dx + c2) * dx + c3, (3.0 * c0 * dx + 2.0 * c1) * dx + c2


@register("raytable")
class RayTableModel(NoParams, RadialModel):
    def __init__(self, image_size, center, affine, rho, zenith_deg, pupil_r, pupil_z, max_zenith_deg,
                 name="", fit=None, check=True):
        super().__init__(image_size, center, affine, max_zenith_deg, name, fit, check)
        arrs = [np.asarray(a, dtype=np.float64).ravel() for a in (rho, zenith_deg, pupil_r, pupil_z)]
        n = arrs[0].size
        for key, a in zip(("rho", "zenith_deg", "pupil_r", "pupil_z"), arrs):
            if a.size != n:
                raise LensFileError(f"raytable.{key} has {a.size} samples, raytable.rho has {n}")
            if not np.all(np.isfinite(a)):
                raise LensFileError(f"raytable.{key} holds a non-finite value")
        if n < 4:
            raise LensFileError(f"raytable needs at least 4 samples, got {n}")
        self.rho_knots, self.zenith_knots, self.pupil_r_knots, self.pupil_z_knots = arrs
        if self.rho_knots[0] != 0.0:
            raise LensFileError(f"raytable.rho must start at 0, got {self.rho_knots[0]:g}")
        if np.any(np.diff(self.rho_knots) <= 0):
            k = int(np.nonzero(np.diff(self.rho_knots) <= 0)[0][0]) + 1
            raise LensFileError(f"raytable.rho is not increasing at rho = {self.rho_knots[k]:g} px")
        if self.zenith_knots[0] != 0.0:
            raise LensFileError(f"raytable.zenith_deg must start at 0, got {self.zenith_knots[0]:g}")
        if np.any(np.diff(self.zenith_knots) <= 0):
            k = int(np.nonzero(np.diff(self.zenith_knots) <= 0)[0][0]) + 1
            raise LensFileError(f"zenith map not monotonic: raytable.zenith_deg stops increasing at rho = {self.rho_knots[k]:g} px")
        if self.pupil_r_knots[0] != 0.0:
            raise LensFileError("raytable.pupil_r must be 0 on the axis (rho = 0)")
        self._zen = _Pchip(self.rho_knots, np.radians(self.zenith_knots))
        self._pr = _Pchip(self.rho_knots, self.pupil_r_knots)
        self._pz = _Pchip(self.rho_knots, self.pupil_z_knots)
        self._finish(check)
        if self.rho_max > self.rho_knots[-1] * (1 + 1e-12):
            raise LensFileError(f"raytable ends at rho = {self.rho_knots[-1]:g} px (Z = {self.zenith_knots[-1]:g} deg), "
                                f"before max_zenith_deg = {self.max_zenith_deg:g}")

    @central_unless_shifted
    def central(self):
        return np.all(self.pupil_r_knots == 0) and np.all(self.pupil_z_knots == self.pupil_z_knots[0])

    def with_params(self, params, check=False, max_zenith_deg=None):
        self.refuse_params(params, "raytable has no parameters")
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, self.center, self.affine, self.rho_knots, self.zenith_knots,
                          self.pupil_r_knots, self.pupil_z_knots, zen, self.name, None, check)

    def meridian(self, rho, ops=NUMPY):
        zen = self._zen(rho, ops)
        return self._pr(rho, ops), self._pz(rho, ops), ops.sin(zen), ops.cos(zen)

    def meridian_d(self, rho):
        zen, zen1 = self._zen.with_derivative(rho)
        pr, pr1 = self._pr.with_derivative(rho)
        pz, pz1 = self._pz.with_derivative(rho)
        s, c = np.sin(zen), np.cos(zen)
        return pr, pz, s, c, pr1, pz1, c * zen1, -s * zen1

    def project(self, p, jac=False):
        if jac:
            raise TypeError("raytable is a truth lens: it has no parameter Jacobian")
        return super().project(p)

    def scaled(self, s):
        s = float(s)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.affine, self.rho_knots * s, self.zenith_knots,
                          self.pupil_r_knots, self.pupil_z_knots, self.max_zenith_deg, name)

    @classmethod
    def file_keys(cls):
        return {"center", "affine"}, "raytable", {"rho", "zenith_deg", "pupil_r", "pupil_z"}

    def to_file_dict(self):
        return {"center": self.center.tolist(), "affine": self.affine.tolist(),
                "raytable": {"rho": self.rho_knots.tolist(), "zenith_deg": self.zenith_knots.tolist(),
                             "pupil_r": self.pupil_r_knots.tolist(), "pupil_z": self.pupil_z_knots.tolist()}}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center, affine = cls._read_frame(d)
        cols = [table_floats(table, "raytable", k) for k in ("rho", "zenith_deg", "pupil_r", "pupil_z")]
        return cls(image_size, center, affine, *cols, **common)
