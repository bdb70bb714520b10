"""kb: Kannala-Brandt, numerically identical to cv2.fisheye for Z > 0 (SPEC 2.3), central.

theta = atan2(r, Z) (never atan(r/Z)), so it stays valid past 90 degrees for as long as
theta_d(theta) increases.
"""
from __future__ import annotations

import numpy as np

from .base import flat_points, newton_increasing, register
from .focal import FocalModel
from .ops import NUMPY


def _theta_d(k, th, ops=NUMPY):
    t2 = th * th
    return th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _theta_d1(k, th):
    t2 = th * th
    return 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


@register("kb")
class KbModel(FocalModel):
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
    dist_key = "k"

    def __init__(self, image_size, center, fx, fy, k, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, max_zenith_deg, name, fit)
        self._set_focal(center, fx, fy, k)
        th = np.linspace(0.0, np.radians(self.max_zenith_deg), 4097)
        self.theta_max = self._monotonic_end(
            th, _theta_d1(self.k, th),
            lambda k0: (f"theta_d stops increasing at theta = {np.degrees(th[k0]):.2f} deg "
                        f"(rho = {self.fx * _theta_d(self.k, th[k0]):.1f} px)"), check)
        self.td_max = float(_theta_d(self.k, self.theta_max))

    @property
    def k(self):
        """k1..k4 (the distortion vector under its OpenCV name)."""
        return self.dist

    @property
    def k_list(self):
        return self.dist_list

    def monotonic_zenith_deg(self):
        return float(np.degrees(self.theta_max))

    @classmethod
    def init_from_points(cls, image_size, center, P, uv, max_zenith_deg):
        """A first model from camera-frame points P (n, 3) and their pixels (n, 2), the centre
        given: theta_d linear in (f, f k1, ..., f k4) by least squares; None when no f > 0 fits."""
        theta = np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2])
        rho = np.hypot(uv[:, 0] - center[0], uv[:, 1] - center[1])
        V = np.stack([theta ** (2 * i + 1) for i in range(5)], axis=1)
        c, *_ = np.linalg.lstsq(V, rho, rcond=None)
        f = c[0]
        if not (f > 0):
            return None
        return cls(image_size, center, f, f, c[1:] / f, max_zenith_deg, check=False)

    def zenith(self, rho):
        """Zenith (deg) at radius rho measured in units of fx (rho = fx * theta_d)."""
        return np.degrees(self._solve_theta(np.asarray(rho, dtype=np.float64) / self.fx)[0])

    def ifov(self, rho):
        th = np.radians(self.zenith(rho))
        return np.degrees(1.0 / (self.fx * _theta_d1(self.k, th)))

    def _solve_theta(self, td):
        shape = td.shape
        td = td.ravel()
        ok = td <= self.td_max
        k = self.k

        def fun(th, idx):
            return _theta_d(k, th) - td[idx], _theta_d1(k, th)

        th, conv = newton_increasing(fun, np.minimum(td, self.theta_max), np.zeros_like(td),
                                     np.full(td.shape, self.theta_max), 1e-15)
        return th.reshape(shape), (ok & conv).reshape(shape)

    def unproject_components(self, u, v, ops=NUMPY):
        mx = (u - float(self.center[0])) / self.fx
        my = (v - float(self.center[1])) / self.fy
        td = ops.sqrt(mx * mx + my * my)
        if ops is NUMPY:
            th, valid = self._solve_theta(np.asarray(td, dtype=np.float64))
        else:
            k = self.k_list
            th = ops.minimum(td, self.theta_max)
            for _ in range(12):
                th = th - (_theta_d(k, th) - td) / _theta_d1(k, th)
                th = ops.minimum(ops.maximum(th, 0.0), self.theta_max)
            valid = td <= self.td_max
        s = ops.sin(th)
        cphi = ops.safe_div(mx, td)
        sphi = ops.safe_div(my, td)
        zero = 0.0 * td
        return zero, zero, zero, s * cphi, s * sphi, ops.cos(th), valid

    @np.errstate(invalid="ignore", over="ignore")
    def project(self, p, jac=False):
        shape, X, Y, Z, fin = flat_points(p)
        r = np.hypot(X, Y)
        th = np.arctan2(r, Z)
        valid = fin & (th <= self.theta_max) & ((r > 0) | (Z > 0))
        td = _theta_d(self.k, th)
        pos = r > 0
        rs = np.where(pos, r, 1.0)
        Zs = np.where(pos | ~valid, 1.0, Z)
        s = np.where(pos, td / rs, 1.0 / Zs)
        u = self.fx * s * X + self.center[0]
        v = self.fy * s * Y + self.center[1]
        q = np.stack([u, v], axis=-1)
        q[~valid] = np.nan
        q = q.reshape(shape + (2,))
        if not jac:
            return q, valid.reshape(shape)
        n = X.size
        rho2 = r * r + Z * Z
        td1 = _theta_d1(self.k, th)
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(pos, td1 * Z / (rs * rs * rho2) - td / (rs * rs * rs), 0.0)
            ds = np.stack([X * a, Y * a, np.where(pos, -td1 / rho2, -1.0 / (Zs * Zs))], axis=-1)
        J_p = np.empty((n, 2, 3))
        J_p[:, 0] = self.fx * X[:, None] * ds
        J_p[:, 1] = self.fy * Y[:, None] * ds
        J_p[:, 0, 0] += self.fx * s
        J_p[:, 1, 1] += self.fy * s
        cphi = np.where(pos, X / rs, 0.0)
        sphi = np.where(pos, Y / rs, 0.0)
        J_t = self._frame_jacobian(n, s * X, s * Y)
        tp = th * th * th
        for j in range(4):
            J_t[:, 0, 4 + j] = self.fx * cphi * tp
            J_t[:, 1, 4 + j] = self.fy * sphi * tp
            tp = tp * th * th
        J_p[~valid] = np.nan
        J_t[~valid] = np.nan
        return q, valid.reshape(shape), J_p.reshape(shape + (2, 3)), J_t.reshape(shape + (2, 8))
