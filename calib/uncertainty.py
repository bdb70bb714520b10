"""Projection uncertainty of a calibration, and the projection difference between two (issue 18).

The question a user asks of a fit without truth: if the same lens were calibrated again from
other views with the same noise, how far would a point's projection move? Two calibrations
never share a camera frame exactly: each frame is defined by its own fit, through its poses,
so a change of intrinsics comes with a change of frame that no observation can see (a shifted
centre with every board rotated to match). mrcal's answer, used here both for the prediction
and for the measurement, is to compare the two projections only after the transformation
between the two camera frames that the lenses themselves imply has been fitted:

    diff(q) = pi_B(T x_A(q, D)) - q,   T = argmin sum_q |pi_B(T x_A(q, D)) - q|^2

with x_A(q, D) the point at distance D on A's ray through pixel q, the sum over a pixel grid of
the calibrated field, and T a rotation for two central lenses (or at infinity, where a
translation changes nothing) and a rigid transform otherwise: a non-central lens's frame has an
origin that matters (SPEC 2.2), and its pupil terms trade off against a translation.

Linearised about A (parameters p, the fit's covariance C of the parameters, poses already
marginalised: calib.result.CalibResult.cov is the intrinsics block of the full inverse):
pi_p(x_p(q)) = q for every p, so a perturbation dp moves the projection of a fixed point by
J_p(q) dp and the fitted frame change removes its component along the transformation's columns
G (d pi / d(omega, tau)): diff = (I - G (G^T G)^-1 G^T) J_p dp = M(q) dp, the same linear map for
one fit's uncertainty (covariance M C M^T per pixel) and for the difference of two fits
(dp = p_B - p_A, covariance M (C_A + C_B) M^T).

Parameters that are not in the lens's own vector: configuration (AME's rho_s, when the fit
freed it) enters through a central difference; the board's scale and shear (board_affine) move
no projection of a camera-frame point and are marginalised by leaving them out.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

import lens_models as lm

from common.rotations import kabsch, rodrigues_to_matrix, skew

from . import CalibError

FAR_MM = 1e9                 # "infinity": 1000 km, where a 50 mm pupil shift is 5e-8 rad
BOARD_PREFIX = "board_"      # trailing intrinsics of a board_affine fit: no lens parameter


class UncertaintyError(CalibError):
    """A fit whose covariance cannot be propagated (singular, or names the lens does not have)."""


def is_infinite(distance) -> bool:
    return not math.isfinite(float(distance))


def points_at(lens, q, distance):
    """Camera-frame points (N, 3) at `distance` mm along the lens's rays through q, and the rays' validity."""
    rays = lens.unproject(q)
    d = FAR_MM if is_infinite(distance) else float(distance)
    return rays.origin + d * rays.direction, rays.valid


def rigid_alignment(lens_a, lens_b, distance) -> bool:
    """True when the frame change between the two is fitted with a translation too."""
    return not (bool(lens_a.central) and bool(lens_b.central)) and not is_infinite(distance)


def pixel_grid(lens, step=None, max_zenith_deg=None):
    """Pixel centres on a regular grid over the sensor whose rays are valid, with their zenith.

    step: px between grid points (default: about 10,000 points over the sensor); max_zenith_deg:
    keep pixels up to this zenith (default the lens's declared image circle).
    Returns (q (N, 2), zenith_deg (N,)).
    """
    w, h = lens.image_size
    if step is None:
        step = max(1.0, round(math.sqrt(w * h / 10000.0)))
    u, v = np.meshgrid(np.arange(step / 2 - 0.5, w - 0.5, step), np.arange(step / 2 - 0.5, h - 0.5, step))
    q = np.stack([u.ravel(), v.ravel()], axis=-1)
    rays = lens.unproject(q)
    zen = lm.point_zenith_deg(rays.direction)
    zmax = lens.max_zenith_deg if max_zenith_deg is None else float(max_zenith_deg)
    keep = rays.valid & np.isfinite(zen) & (zen <= zmax)
    return q[keep], zen[keep]


# --- the lens's Jacobian in the fit's parameters ------------------------------------------------

def param_jacobian(lens, names, P):
    """Projections of camera-frame points P (N, 3) and their Jacobian in the fit's parameters.

    names: the fit's parameter names (CalibResult.param_names). Returns (q (N, 2), valid (N,),
    dq_dP (N, 2, 3), J (N, 2, len(names))); board terms get zero columns, configuration values
    (rho_s) a central difference.
    """
    q, valid, dq_dP, dq_dt = lens.project(P, jac=True)
    own = {n: i for i, n in enumerate(lens.param_names)}
    cfg = dict(lens.config())     # the model API (lens_models.base): AME's rho_s
    J = np.zeros(q.shape[:-1] + (2, len(names)))
    for k, name in enumerate(names):
        if name in own:
            J[..., k] = dq_dt[..., own[name]]
        elif name in cfg:
            v = float(cfg[name])
            h = 1e-5 * max(abs(v), 1.0)
            up = lens.with_params(lens.params, **{name: v + h}).project(P)[0]
            dn = lens.with_params(lens.params, **{name: v - h}).project(P)[0]
            J[..., k] = (up - dn) / (2 * h)
        elif not name.startswith(BOARD_PREFIX):
            raise UncertaintyError(f"parameter {name!r} of the fit is neither the lens's nor its configuration")
    return q, valid, dq_dP, J


def transform_jacobian(dq_dP, X, rigid: bool):
    """(N, 2, 3 or 6): d q / d(omega[, tau]) of X -> X + omega x X + tau, at the points X."""
    cols = [dq_dP @ -skew(X)]
    if rigid:
        cols.append(dq_dP)
    return np.concatenate(cols, axis=-1)


def difference_operator(lens, names, q, distance, rigid: bool):
    """M (N, 2, len(names)): the aligned projection difference at q per unit parameter change.

    The points at `distance` on lens's rays through q; the frame change fitted over all q (the
    module docstring). Pixels whose point the lens cannot project back get NaN rows and take no
    part in the fit.
    """
    P, ok = points_at(lens, q, distance)
    P = np.where(ok[:, None], P, 0.0)
    _, valid, dq_dP, J = param_jacobian(lens, names, P)
    ok = ok & valid & np.all(np.isfinite(J.reshape(len(q), -1)), axis=1)
    G = transform_jacobian(dq_dP[ok], P[ok], rigid).reshape(-1, 6 if rigid else 3)
    A = J[ok].reshape(G.shape[0], -1)
    coef, *_ = np.linalg.lstsq(G, A, rcond=None)
    M = np.full(J.shape, np.nan)
    M[ok] = (A - G @ coef).reshape(-1, 2, len(names))
    return M


# --- one fit's uncertainty ---------------------------------------------------------------------

def fit_covariance(result):
    """(cov, names) of a CalibResult, checked: finite, symmetric positive semi-definite."""
    cov = np.asarray(result.cov, dtype=np.float64)
    names = tuple(result.param_names)
    if cov.shape != (len(names), len(names)):
        raise UncertaintyError(f"covariance of shape {cov.shape} for {len(names)} parameters")
    if not np.all(np.isfinite(cov)):
        bad = [n for n, c in zip(names, np.diag(cov)) if not np.isfinite(c)]
        raise UncertaintyError(f"the fit's covariance is singular (undetermined: {', '.join(bad) or '?'})")
    return 0.5 * (cov + cov.T), names


def projection_covariance(M, cov):
    """(N, 2, 2) covariance of M dp for dp ~ N(0, cov)."""
    return np.einsum("nik,kl,njl->nij", M, cov, M)


def sigma_worst(S):
    """1-sigma along the worst direction of each 2x2 covariance (its largest eigenvalue's root), px."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    lam = 0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    return np.sqrt(np.maximum(lam, 0.0))


def sigma_rms(S):
    """Root mean square of the two coordinates' 1-sigma: sqrt(trace / 2), px."""
    return np.sqrt(np.maximum(0.5 * (S[..., 0, 0] + S[..., 1, 1]), 0.0))


def projection_uncertainty(result, distance, q=None, step=None, max_zenith_deg=None) -> pd.DataFrame:
    """Per pixel, the 1-sigma reprojection uncertainty of a fit at `distance` mm (np.inf: infinity).

    The pixels: q, or a grid over the calibrated field (up to max_zenith_deg, default the
    outermost corner's zenith in the fit's residuals). Columns u, v, zenith_deg, sigma_px (worst
    direction, mrcal's convention), sigma_rms_px (sqrt(trace / 2)), sigma_u_px, sigma_v_px.
    """
    lens = result.lens
    cov, names = fit_covariance(result)
    if q is None:
        if max_zenith_deg is None:
            max_zenith_deg = float(np.nanmax(result.residuals["zenith_deg"]))
        q, zen = pixel_grid(lens, step, max_zenith_deg)
    else:
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
        zen = lens.zenith_deg_of_pixel(q)
    M = difference_operator(lens, names, q, distance, rigid=not bool(lens.central) and not is_infinite(distance))
    S = projection_covariance(M, cov)
    return pd.DataFrame({"u": q[:, 0], "v": q[:, 1], "zenith_deg": zen, "sigma_px": sigma_worst(S),
                         "sigma_rms_px": sigma_rms(S), "sigma_u_px": np.sqrt(np.maximum(S[:, 0, 0], 0)),
                         "sigma_v_px": np.sqrt(np.maximum(S[:, 1, 1], 0))})


# --- the measured difference of two fits --------------------------------------------------------

def _project_ok(lens, X):
    q, valid = lens.project(X)
    return q, valid & np.all(np.isfinite(q), axis=-1)


def projection_difference(lens_a, lens_b, q, distance, rigid=None, iterations=10):
    """diff(q) = pi_B(T x_A(q, D)) - q with the implied frame change T fitted (module docstring).

    Returns (diff (N, 2) with NaN where either lens fails, R (3, 3), t (3,)). T starts from
    Kabsch's rotation between the two lenses' rays (or points, for a rigid T) through the same
    pixels and is refined by Gauss-Newton on the pixel differences.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    rigid = rigid_alignment(lens_a, lens_b, distance) if rigid is None else bool(rigid)
    Xa, ok_a = points_at(lens_a, q, distance)
    Xb, ok_b = points_at(lens_b, q, distance)
    ok = ok_a & ok_b
    if ok.sum() < 10:
        raise UncertaintyError("the two lenses share fewer than 10 valid pixels")
    if rigid:
        ca, cb = Xa[ok].mean(axis=0), Xb[ok].mean(axis=0)
        R = kabsch(Xa[ok] - ca, Xb[ok] - cb)
        t = cb - R @ ca
    else:
        R = kabsch(Xa[ok], Xb[ok])
        t = np.zeros(3)
    Xa = np.where(ok[:, None], Xa, 0.0)
    use = ok.copy()

    def cost_of(R, t):
        qb, valid = _project_ok(lens_b, Xa @ R.T + t)
        if not valid[use].all():
            return np.inf
        r = (qb - q)[use]
        return float(np.sum(r * r))

    cost = cost_of(R, t)
    if not np.isfinite(cost):           # Kabsch's start sends a pixel out of B's range: fit where B projects it
        use &= _project_ok(lens_b, Xa @ R.T + t)[1]
        cost = cost_of(R, t)
    for _ in range(iterations):
        X = Xa @ R.T + t
        qb, _, dq_dP, _ = lens_b.project(X, jac=True)
        r = (qb - q)[use].ravel()
        G = transform_jacobian(dq_dP[use], X[use], rigid).reshape(r.size, -1)
        step, *_ = np.linalg.lstsq(G, -r, rcond=None)
        for _ in range(30):             # Gauss-Newton, the step halved until the cost falls
            dR = rodrigues_to_matrix(step[:3])
            R1, t1 = dR @ R, dR @ t + (step[3:] if rigid else 0.0)
            c1 = cost_of(R1, t1)
            if c1 <= cost:
                break
            step = step / 2
        else:
            break
        R, t, done = R1, t1, cost - c1 <= 1e-14 * max(cost, 1e-300)
        cost = c1
        if done or np.max(np.abs(step)) < 1e-12:
            break
    qb, valid = _project_ok(lens_b, Xa @ R.T + t)
    diff = np.where((ok & valid)[:, None], qb - q, np.nan)
    return diff, R, t


__all__ = ["FAR_MM", "UncertaintyError", "difference_operator", "fit_covariance", "is_infinite", "param_jacobian",
           "pixel_grid", "points_at", "projection_covariance", "projection_difference", "projection_uncertainty",
           "rigid_alignment", "sigma_rms", "sigma_worst", "transform_jacobian"]
