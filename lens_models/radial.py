"""Radially symmetric lenses with an OCamCalib affine: ocam, ame, raytable.

A model of this family is its meridional ray family: for an ideal radius rho (pixels, after
the affine), a ray with origin (r_o, z_o) and direction (d_r, d_z) in the half-plane of the
pixel's azimuth. Everything else (affine, unproject, project, zenith map, IFOV, the root
finder and the implicit-function Jacobian) is written here once.

project solves, for a point at radius r and height Z,

    g(rho) = (r - r_o(rho)) d_z(rho) - (Z - z_o(rho)) d_r(rho) = 0

(SPEC 2.2; the cross product of the ray direction with origin->point), first crossing on
[0, rho_max] with the point in front of the origin.
"""
from __future__ import annotations

import numpy as np

from .base import LensModel, file_floats, flat_points, need, newton_increasing
from .errors import LensFileError
from .ops import NUMPY

_SCAN_NODES = 4097      # dense scan of the zenith map when a lens is built
_TABLE_NODES = 1025     # zenith table over [0, rho_max]
_INV_NODES = 4097       # inverse table rho(theta), uniform in theta: project's first guess
_NEAR_SCAN = 257        # bracketing scan for points close to a moving pupil
_FIXED_POINT = 2        # pupil-origin updates of the first guess (non-central lenses)
_NEWTON_FAST = 3        # unguarded Newton steps of the fast path (quadratic from ~1e-3 px)
_CHUNK = 32768          # project solves in chunks that stay in cache (2x faster at 1e6 points)
_NEAR_CHUNK = 256       # points per chunk of the near-pupil bracketing scan
_BISECT_STEPS = 60      # halvings of the scan cell where Z reaches max_zenith_deg


def ocam_poly(poly) -> np.ndarray:
    """The ocam polynomial f(rho) = a0 + a1 rho + ... (SPEC 2.1) as float64, checked: at least a0
    and a1, a0 < 0 (boresight along +z). ocam, AME and axial share it."""
    poly = np.array(poly, dtype=np.float64).ravel()
    if poly.size < 2:
        raise LensFileError("poly needs at least a0 and a1")
    if not (poly[0] < 0):
        raise LensFileError(f"poly a0 must be negative (boresight along +z, SPEC 2.1), got {poly[0]:g}")
    return poly


class RadialModel(LensModel):
    """The meridional family; params start with cx, cy, c, d, e (groups "center", "affine")."""

    def __init__(self, image_size, center, affine, max_zenith_deg, name="", fit=None, check=True):
        super().__init__(image_size, max_zenith_deg, name, fit)
        self.center = np.array(center, dtype=np.float64).reshape(2)
        self.affine = np.array(affine, dtype=np.float64).reshape(3)
        c, d, e = self.affine
        self._det = c - d * e
        if not np.isfinite(self._det) or self._det <= 0:
            raise LensFileError(f"affine [c, d, e] = {self.affine.tolist()} is singular or mirrored (c - d*e = {self._det:.6g})")

    # --- the meridional ray family: subclasses ---------------------------------------------
    def meridian(self, rho, ops=NUMPY):
        """(r_o, z_o, d_r, d_z) at ideal radius rho; d = (d_r, d_z) need not be unit."""
        raise NotImplementedError

    def meridian_d(self, rho):
        """numpy only: (r_o, z_o, d_r, d_z) and their derivatives in rho (8 arrays)."""
        raise NotImplementedError

    # --- set-up: valid range and inverse table ----------------------------------------------
    def _finish(self, check: bool):
        """Find rho_max (Z = max_zenith on the increasing branch) and build the inverse table."""
        zmax = np.radians(self.max_zenith_deg)
        w, h = self.image_size
        rho_hi = 2.0 * np.hypot(w, h)
        rho = np.linspace(0.0, rho_hi, _SCAN_NODES)
        ro, zo, dr, dz, ro1, zo1, dr1, dz1 = self.meridian_d(rho)
        zen = np.arctan2(dr, dz)
        slope = (dr1 * dz - dz1 * dr)  # sign of dZ/drho
        reach = np.nonzero(zen >= zmax)[0]
        bad = np.nonzero(~(slope > 0) | ~np.isfinite(zen))[0]
        k_end = reach[0] if reach.size else len(rho)
        problem = None
        if bad.size and bad[0] < k_end:
            k = bad[0]
            problem = (f"zenith map not monotonic: Z(rho) stops increasing at rho = {rho[k]:.1f} px "
                       f"(Z = {np.degrees(zen[k]):.2f} deg), before max_zenith_deg = {self.max_zenith_deg:g}")
            k_end = max(int(k), 1)
            hi_val = rho[k_end]
        elif not reach.size:
            problem = (f"zenith map never reaches max_zenith_deg = {self.max_zenith_deg:g} "
                       f"(Z = {np.degrees(zen[-1]):.2f} deg at rho = {rho_hi:.0f} px)")
            hi_val = rho_hi
        else:
            hi_val = self._bisect_zenith(rho[k_end - 1], rho[k_end], zmax)
        if problem and check:
            raise LensFileError(problem)
        self.problem = problem
        self.rho_max = float(hi_val)
        t = np.linspace(0.0, self.rho_max, _TABLE_NODES)
        ro, zo, dr, dz = self.meridian(t)
        self._tab_rho = t
        self._tab_zen = np.maximum.accumulate(np.arctan2(dr, dz))
        self._origin0 = (float(ro[0]), float(zo[0]))
        shift = np.hypot(ro - ro[0], zo - zo[0])
        self._pupil_extent = float(np.max(shift))
        self._theta_max = float(self._tab_zen[-1])
        theta = np.linspace(0.0, self._theta_max, _INV_NODES)
        self._inv_rho = np.interp(theta, self._tab_zen, t)
        self._inv_scale = (_INV_NODES - 1) / self._theta_max if self._theta_max > 0 else 0.0
        self._near_radius = self._caustic_radius(t, shift) if self._pupil_extent > 0 else 0.0

    def _bisect_zenith(self, a, b, zmax, steps=_BISECT_STEPS):
        """`steps` halvings of [a, b] on Z(rho) >= zmax (Z(a) < zmax <= Z(b)); the last a.

        Stops once the midpoint rounds onto a or b (after that halving the bracket never changes
        again, whatever Z says: the same a as all `steps` halvings, bit for bit), which happens
        after about 43 halvings of a scan cell; the midpoints go to meridian as float64 scalars,
        not 0-d arrays (the same arithmetic, less overhead: a working model is built at every
        solver evaluation, issue 19)."""
        for _ in range(steps):
            m = 0.5 * (a + b)
            frozen = m == a or m == b
            _, _, mr, mz = self.meridian(np.float64(m))
            if np.arctan2(mr, mz) >= zmax:
                b = m
            else:
                a = m
            if frozen:
                break
        return a

    def _caustic_radius(self, t, shift):
        """Twice the largest distance from the axial origin to the caustic of the ray family.

        Along the ray at rho, g has a double root (two rays through one point) at the distance
        s_c = |O'(rho) x d^| / Z'(rho) from its origin. Outside a disc that contains every
        caustic point, every point of the field lies on exactly one ray of [0, rho_max], so
        project needs no bracketing scan there.
        """
        ro, zo, dr, dz, ro1, zo1, dr1, dz1 = self.meridian_d(t)
        n2 = dr * dr + dz * dz
        perp = np.abs(ro1 * dz - zo1 * dr) / np.sqrt(n2)
        dzen = (dr1 * dz - dz1 * dr) / n2
        with np.errstate(divide="ignore", invalid="ignore"):
            s_c = np.where(perp > 0, perp / dzen, 0.0)
        return float(2.0 * np.max(shift + s_c))

    def _rho_of_theta(self, theta):
        """Inverse zenith map by linear interpolation in a uniform-theta table (first guess)."""
        s = np.clip(theta * self._inv_scale, 0.0, _INV_NODES - 1.0)
        i = np.minimum(s.astype(np.intp), _INV_NODES - 2)
        lo = self._inv_rho[i]
        return lo + (s - i) * (self._inv_rho[i + 1] - lo)

    def monotonic_zenith_deg(self) -> float:
        return float(self.zenith(self.rho_max))

    def _frame_groups(self) -> dict:
        return {"center": slice(0, 2), "affine": slice(2, 5)}

    @staticmethod
    def _read_frame(d: dict):
        """(center, affine) of a lens file: the affine defaults to the identity [1, 0, 0]."""
        return file_floats(need(d, "center"), "center", 2), file_floats(d.get("affine", [1.0, 0.0, 0.0]), "affine", 3)

    # --- zenith map and IFOV ----------------------------------------------------------------
    def zenith(self, rho) -> np.ndarray:
        """Zenith angle (deg) of the ray at ideal radius rho (px)."""
        _, _, dr, dz = self.meridian(np.asarray(rho, dtype=np.float64))
        return np.degrees(np.arctan2(dr, dz))

    def ifov(self, rho) -> np.ndarray:
        """Instantaneous field of view dZ/drho (deg/px) at ideal radius rho."""
        _, _, dr, dz, _, _, dr1, dz1 = self.meridian_d(np.asarray(rho, dtype=np.float64))
        return np.degrees((dr1 * dz - dz1 * dr) / (dr * dr + dz * dz))

    # --- affine -----------------------------------------------------------------------------
    def to_ideal(self, u, v):
        c, d, e = self.affine
        du, dv = u - self.center[0], v - self.center[1]
        inv = 1.0 / self._det
        return (c * du - e * dv) * inv, (dv - d * du) * inv

    def from_ideal(self, x, y):
        c, d, e = self.affine
        return self.center[0] + x + e * y, self.center[1] + d * x + c * y

    # --- unproject: written once for numpy and Dr.Jit ---------------------------------------
    def unproject_components(self, u, v, ops=NUMPY):
        c, d, e = (float(a) for a in self.affine)
        inv = 1.0 / float(self._det)
        du = u - float(self.center[0])
        dv = v - float(self.center[1])
        x = (c * du - e * dv) * inv
        y = (dv - d * du) * inv
        rho = ops.sqrt(x * x + y * y)
        ro, zo, dr, dz = self.meridian(rho, ops)
        cphi = ops.safe_div(x, rho)
        sphi = ops.safe_div(y, rho)
        inv_n = 1.0 / ops.sqrt(dr * dr + dz * dz)
        dxy = dr * inv_n
        return (ro * cphi, ro * sphi, zo, dxy * cphi, dxy * sphi, dz * inv_n, rho <= self.rho_max)

    # --- project ----------------------------------------------------------------------------
    def _g(self, rho, r, z):
        ro, zo, dr, dz, ro1, zo1, dr1, dz1 = self.meridian_d(rho)
        g = (r - ro) * dz - (z - zo) * dr
        g1 = -ro1 * dz + (r - ro) * dz1 + zo1 * dr - (z - zo) * dr1
        return g, g1

    def _solve_rho(self, r, z):
        """Root of g for flat arrays r >= 0, z. Returns (rho, valid).

        Fast path for every point: a table guess (moved to the pupil origin it implies), a few
        plain Newton steps, accepted where the last step is below 1e-6 px, the root lies on
        [0, rho_max], g crosses downwards, the point is in front and outside the caustic disc
        (so the root is the only one). The rest, a small minority, take the guarded path.
        """
        r0, z0 = self._origin0
        rho = self._rho_of_theta(np.arctan2(r - r0, z - z0))
        for _ in range(_FIXED_POINT if self._near_radius > 0 else 0):
            ro, zo, _, _ = self.meridian(rho)
            rho = self._rho_of_theta(np.arctan2(r - ro, z - zo))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for _ in range(_NEWTON_FAST - 1):
                g, g1 = self._g(rho, r, z)
                rho = rho - g / g1
            g, g1 = self._g(rho, r, z)
            step = g / g1
            rho = rho - step
            ro, zo, dr, dz = self.meridian(rho)
            ok = ((np.abs(step) <= 1e-6) & (rho >= 0.0) & (rho <= self.rho_max) & (g1 < 0)
                  & ((r - ro) * dr + (z - zo) * dz > 0))
        if self._near_radius > 0:
            ok &= np.hypot(r - r0, z - z0) > self._near_radius
        rest = np.nonzero(~ok)[0]
        if rest.size:
            rho[rest], ok[rest] = self._solve_rho_guarded(r[rest], z[rest])
        return rho, ok

    def _solve_rho_guarded(self, r, z):
        """Safeguarded Newton on a bracket: [0, rho_max], or the first crossing near the pupil."""
        n = r.size
        lo = np.zeros(n)
        hi = np.full(n, self.rho_max)
        r0, z0 = self._origin0
        rho0 = self._rho_of_theta(np.arctan2(r - r0, z - z0))
        g_hi, _ = self._g(hi, r, z)
        valid = g_hi < 0             # beyond the image circle otherwise (g(0) >= 0 always)
        if self._near_radius > 0:
            near = np.hypot(r - r0, z - z0) <= self._near_radius
            if near.any():
                idx = np.nonzero(near)[0]
                lo_n, hi_n, ok_n = self._bracket_near(r[idx], z[idx])
                lo[idx], hi[idx], valid[idx] = lo_n, hi_n, ok_n
                rho0[idx] = 0.5 * (lo_n + hi_n)
        tol = 1e-13 * max(1.0, self.rho_max)

        def fun(x, idx):
            g, g1 = self._g(x, r[idx], z[idx])
            return -g, -g1

        rho, conv = newton_increasing(fun, rho0, lo, hi, tol)
        ro, zo, dr, dz = self.meridian(rho)
        front = (r - ro) * dr + (z - zo) * dz > 0
        return rho, valid & conv & front

    def _bracket_near(self, r, z):
        """First sign change of g on a dense grid, for points near a moving pupil."""
        nodes = np.linspace(0.0, self.rho_max, _NEAR_SCAN)
        ro, zo, dr, dz = self.meridian(nodes)
        # g and the front test are affine in (r, z): (n, 3) x (3, nodes) products, in chunks
        # of points whose (chunk, nodes) arrays stay in cache
        G = np.stack([dz, -dr, zo * dr - ro * dz])
        F = np.stack([dr, dz, -(ro * dr + zo * dz)])
        pts = np.column_stack([r, z, np.ones_like(r)])
        lo, hi, ok = np.empty(r.size), np.empty(r.size), np.empty(r.size, dtype=bool)
        for i in range(0, r.size, _NEAR_CHUNK):
            p = pts[i:i + _NEAR_CHUNK]
            g = p @ G
            front = p @ F > 0
            cross = (g[:, :-1] > 0) & (g[:, 1:] <= 0) & (front[:, :-1] | front[:, 1:])
            hit = cross.any(axis=1)
            k = np.argmax(cross, axis=1)
            on_axis = (g[:, 0] == 0) & front[:, 0]
            lo[i:i + _NEAR_CHUNK] = np.where(on_axis, 0.0, nodes[k])
            hi[i:i + _NEAR_CHUNK] = np.where(on_axis, 0.0, np.where(hit, nodes[k + 1], self.rho_max))
            ok[i:i + _NEAR_CHUNK] = hit | on_axis
        return lo, hi, ok

    def project(self, p, jac=False):
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"project expects (..., 3) points, got shape {p.shape}")
        shape, X, Y, Z, fin = flat_points(p)
        r = np.where(fin, np.hypot(X, Y), 0.0)
        Zs = np.where(fin, Z, 1.0)
        rho = np.empty_like(r)
        valid = np.empty(r.shape, dtype=bool)
        for i in range(0, r.size, _CHUNK):
            rho[i:i + _CHUNK], valid[i:i + _CHUNK] = self._solve_rho(r[i:i + _CHUNK], Zs[i:i + _CHUNK])
        valid &= fin
        pos = r > 0
        rs = np.where(pos, r, 1.0)
        cphi = np.where(pos, X / rs, 0.0)
        sphi = np.where(pos, Y / rs, 0.0)
        x, y = rho * cphi, rho * sphi
        u, v = self.from_ideal(x, y)
        q = np.stack([u, v], axis=-1)
        q[~valid] = np.nan
        q = q.reshape(shape + (2,))
        valid = valid.reshape(shape)
        if not jac:
            return q, valid
        J_p, J_t = self._jacobians(X, Y, Zs, r, rho, cphi, sphi, x, y)
        J_p[~valid.ravel()] = np.nan
        J_t[~valid.ravel()] = np.nan
        return q, valid, J_p.reshape(shape + (2, 3)), J_t.reshape(shape + (2, len(self.param_names)))

    def dg_dradial(self, rho, r, z):
        """(n, P - 5) partial derivatives of g in the parameters after cx, cy, c, d, e."""
        raise NotImplementedError

    def _jacobians(self, X, Y, Z, r, rho, cphi, sphi, x, y):
        n = X.size
        c, d, e = self.affine
        ro, zo, dr, dz = self.meridian(rho)
        _, g1 = self._g(rho, r, Z)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_g1 = 1.0 / g1
        # d rho / d(r, Z): implicit function theorem on g(rho; r, Z, params) = 0
        drho_dr = -dz * inv_g1
        drho_dZ = dr * inv_g1
        pos = r > 0
        rs = np.where(pos, r, 1.0)
        s = np.where(pos, rho / rs, 0.0)  # rho / r
        # on the axis: rho ~ s0 * r with s0 = d rho / d r
        s = np.where(pos, s, drho_dr)
        dx = np.empty((n, 3))
        dy = np.empty((n, 3))
        # x = rho cos(phi): d x = cos(phi) d rho + rho d cos(phi)
        dx[:, 0] = cphi * drho_dr * cphi + s * sphi * sphi
        dx[:, 1] = cphi * drho_dr * sphi - s * cphi * sphi
        dx[:, 2] = cphi * drho_dZ
        dy[:, 0] = sphi * drho_dr * cphi - s * cphi * sphi
        dy[:, 1] = sphi * drho_dr * sphi + s * cphi * cphi
        dy[:, 2] = sphi * drho_dZ
        axis = ~pos
        if axis.any():
            dx[axis] = np.stack([s[axis], 0 * s[axis], 0 * s[axis]], -1)
            dy[axis] = np.stack([0 * s[axis], s[axis], 0 * s[axis]], -1)
        J_p = np.empty((n, 2, 3))
        J_p[:, 0] = dx + e * dy
        J_p[:, 1] = d * dx + c * dy
        P = len(self.param_names)
        J_t = np.zeros((n, 2, P))
        J_t[:, 0, 0] = 1.0
        J_t[:, 1, 1] = 1.0
        J_t[:, 1, 2] = y          # dv/dc
        J_t[:, 1, 3] = x          # dv/dd
        J_t[:, 0, 4] = y          # du/de
        drho_dt = -self.dg_dradial(rho, r, Z) * inv_g1[:, None]
        dxt = cphi[:, None] * drho_dt
        dyt = sphi[:, None] * drho_dt
        J_t[:, 0, 5:] = dxt + e * dyt
        J_t[:, 1, 5:] = d * dxt + c * dyt
        return J_p, J_t
