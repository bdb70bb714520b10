"""pinhole: Brown-Conrady as OpenCV implements it (k1, k2, p1, p2, k3), Z > 0 only (SPEC 2.4)."""
from __future__ import annotations

import numpy as np

from .base import flat_points, register
from .errors import LensFileError
from .focal import FocalModel
from .ops import NUMPY


def _distort(dist, x, y):
    k1, k2, p1, p2, k3 = dist
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
    yd = y * rad + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy
    return xd, yd, r2, rad


def _distort_jac(dist, x, y, r2, rad):
    k1, k2, p1, p2, k3 = dist
    dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d rad / d r2
    a = rad + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
    d = rad + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, b, d


@register("pinhole")
class PinholeModel(FocalModel):
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    dist_key = "dist"

    def __init__(self, image_size, center, fx, fy, dist, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, max_zenith_deg, name, fit)
        if self.max_zenith_deg >= 90.0:
            raise LensFileError(f"pinhole sees only Z > 0: max_zenith_deg must be below 90, got {max_zenith_deg:g}")
        self._set_focal(center, fx, fy, dist)
        k1, k2, _, _, k3 = self.dist
        r = np.linspace(0.0, np.tan(np.radians(self.max_zenith_deg)), 4097)
        r2 = r * r
        slope = 1.0 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * 7 * k3))
        rd = lambda k0: r[k0] * (1 + r2[k0] * (k1 + r2[k0] * (k2 + r2[k0] * k3)))  # noqa: E731
        self.r_max = self._monotonic_end(
            r, slope, lambda k0: (f"radial distortion stops increasing at rho = {self.fx * rd(k0):.1f} px "
                                  f"(Z = {np.degrees(np.arctan(r[k0])):.2f} deg)"), check)

    def monotonic_zenith_deg(self):
        return float(np.degrees(np.arctan(self.r_max)))

    def zenith(self, rho):
        """Zenith (deg) at distorted radius rho (units of fx), radial terms only."""
        rho = np.asarray(rho, dtype=np.float64)
        rd = rho / self.fx
        x = rd.copy()
        for _ in range(50):
            xd, _, r2, rad = _distort([*self.dist[:2], 0.0, 0.0, self.dist[4]], x, 0 * x)
            a, _, _, _ = _distort_jac([*self.dist[:2], 0.0, 0.0, self.dist[4]], x, 0 * x, r2, rad)
            x = x - (xd - rd) / a
        return np.degrees(np.arctan(x))

    def ifov(self, rho, h=1e-3):
        rho = np.asarray(rho, dtype=np.float64)
        return (self.zenith(rho + h) - self.zenith(np.maximum(rho - h, 0))) / (rho + h - np.maximum(rho - h, 0))

    def unproject_components(self, u, v, ops=NUMPY):
        xd = (u - float(self.center[0])) / self.fx
        yd = (v - float(self.center[1])) / self.fy
        dist = self.dist_list
        x, y = xd, yd
        for it in range(30):
            fx_, fy_, r2, rad = _distort(dist, x, y)
            a, b, c, d = _distort_jac(dist, x, y, r2, rad)
            ex, ey = fx_ - xd, fy_ - yd
            inv = 1.0 / (a * d - b * c)
            sx = (d * ex - b * ey) * inv
            sy = (a * ey - c * ex) * inv
            x, y = x - sx, y - sy
            if ops is NUMPY and it >= 2 and np.nanmax(np.abs(np.concatenate([np.ravel(sx), np.ravel(sy)])), initial=0.0) < 1e-16:
                break
        fx_, fy_, r2, _ = _distort(dist, x, y)
        resid = ops.abs(fx_ - xd) + ops.abs(fy_ - yd)
        tol = 1e-10 if ops is NUMPY else 1e-5   # Dr.Jit runs in float32: converged means ~1e-7
        valid = (r2 <= self.r_max * self.r_max) & (resid < tol)
        inv_n = 1.0 / ops.sqrt(x * x + y * y + 1.0)
        zero = 0.0 * xd
        return zero, zero, zero, x * inv_n, y * inv_n, inv_n, valid

    @np.errstate(invalid="ignore", over="ignore")
    def project(self, p, jac=False):
        shape, X, Y, Z, fin = flat_points(p)
        front = fin & (Z > 0)
        Zs = np.where(front, Z, 1.0)
        x, y = X / Zs, Y / Zs    # only where Z > 0: the pinhole model has no other domain
        xd, yd, r2, rad = _distort(self.dist, x, y)
        valid = front & (r2 <= self.r_max * self.r_max)
        q = np.stack([self.fx * xd + self.center[0], self.fy * yd + self.center[1]], axis=-1)
        q[~valid] = np.nan
        q = q.reshape(shape + (2,))
        if not jac:
            return q, valid.reshape(shape)
        n = X.size
        a, b, c, d = _distort_jac(self.dist, x, y, r2, rad)
        iz = 1.0 / Zs
        J_p = np.empty((n, 2, 3))
        # d(x, y)/d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
        J_p[:, 0, 0] = self.fx * a * iz
        J_p[:, 0, 1] = self.fx * b * iz
        J_p[:, 0, 2] = -self.fx * (a * x + b * y) * iz
        J_p[:, 1, 0] = self.fy * c * iz
        J_p[:, 1, 1] = self.fy * d * iz
        J_p[:, 1, 2] = -self.fy * (c * x + d * y) * iz
        J_t = self._frame_jacobian(n, xd, yd)
        for j, pw in ((4, r2), (5, r2 * r2), (8, r2 * r2 * r2)):
            J_t[:, 0, j] = self.fx * x * pw
            J_t[:, 1, j] = self.fy * y * pw
        J_t[:, 0, 6] = self.fx * 2.0 * x * y
        J_t[:, 1, 6] = self.fy * (r2 + 2.0 * y * y)
        J_t[:, 0, 7] = self.fx * (r2 + 2.0 * x * x)
        J_t[:, 1, 7] = self.fy * 2.0 * x * y
        J_p[~valid] = np.nan
        J_t[~valid] = np.nan
        return q, valid.reshape(shape), J_p.reshape(shape + (2, 3)), J_t.reshape(shape + (2, 9))
