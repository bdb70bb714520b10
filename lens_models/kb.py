"""kb: Kannala-Brandt, numerically identical to cv2.fisheye for Z > 0 (SPEC 2.3), central.

theta = atan2(r, Z) (never atan(r/Z)), so it stays valid past 90 degrees for as long as
theta_d(theta) increases.
"""
from __future__ import annotations

import numpy as np

from .base import LensModel, file_floats, need, newton_increasing, register, table_float, table_floats
from .errors import LensFileError
from .ops import NUMPY


def _theta_d(k, th, ops=NUMPY):
    t2 = th * th
    return th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _theta_d1(k, th):
    t2 = th * th
    return 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


@register("kb")
class KbModel(LensModel):
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")

    def __init__(self, image_size, center, fx, fy, k, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, max_zenith_deg, name, fit)
        self.center = np.array(center, dtype=np.float64).reshape(2)
        self.fx, self.fy = float(fx), float(fy)
        if not (self.fx > 0 and self.fy > 0):
            raise LensFileError(f"kb.fx and kb.fy must be positive, got {fx}, {fy}")
        self.k = np.array(k, dtype=np.float64).reshape(4)
        self.k_list = [float(x) for x in self.k]
        zmax = np.radians(self.max_zenith_deg)
        th = np.linspace(0.0, zmax, 4097)
        bad = np.nonzero(~(_theta_d1(self.k, th) > 0))[0]
        self.problem = None
        if bad.size:
            k0 = bad[0]
            self.problem = (f"zenith map not monotonic: theta_d stops increasing at theta = {np.degrees(th[k0]):.2f} deg "
                            f"(rho = {self.fx * _theta_d(self.k, th[k0]):.1f} px), before max_zenith_deg = {self.max_zenith_deg:g}")
            if check:
                raise LensFileError(self.problem)
            zmax = th[max(k0 - 1, 0)]
        self.theta_max = float(zmax)
        self.td_max = float(_theta_d(self.k, self.theta_max))

    @property
    def params(self):
        return np.concatenate([[self.fx, self.fy], self.center, self.k])

    def with_params(self, params, check=False, max_zenith_deg=None):
        p = np.asarray(params, dtype=np.float64)
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, p[2:4], p[0], p[1], p[4:8], zen, self.name, None, check)

    def param_groups(self):
        return {"focal": slice(0, 2), "center": slice(2, 4), "radial": slice(4, 8)}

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

    def scaled(self, s):
        s = float(s)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.fx * s, self.fy * s, self.k, self.max_zenith_deg, name)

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
        p = np.asarray(p, dtype=np.float64)
        shape = p.shape[:-1]
        X, Y, Z = (p[..., i].ravel() for i in range(3))
        fin = np.isfinite(X) & np.isfinite(Y) & np.isfinite(Z)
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
        J_t = np.zeros((n, 2, 8))
        J_t[:, 0, 0] = s * X
        J_t[:, 1, 1] = s * Y
        J_t[:, 0, 2] = 1.0
        J_t[:, 1, 3] = 1.0
        tp = th * th * th
        for j in range(4):
            J_t[:, 0, 4 + j] = self.fx * cphi * tp
            J_t[:, 1, 4 + j] = self.fy * sphi * tp
            tp = tp * th * th
        J_p[~valid] = np.nan
        J_t[~valid] = np.nan
        return q, valid.reshape(shape), J_p.reshape(shape + (2, 3)), J_t.reshape(shape + (2, 8))

    @classmethod
    def file_keys(cls):
        return {"center"}, "kb", {"fx", "fy", "k"}

    def to_file_dict(self):
        return {"center": self.center.tolist(), "kb": {"fx": self.fx, "fy": self.fy, "k": self.k.tolist()}}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center = file_floats(need(d, "center"), "center", 2)
        return cls(image_size, center, table_float(table, "kb", "fx"), table_float(table, "kb", "fy"),
                   table_floats(table, "kb", "k", 4), **common)
