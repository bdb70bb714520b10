"""calibrate() and fit_poses(): the entry points other stages call (SPEC 8, 9)."""
from __future__ import annotations

import time

import numpy as np

from .checks import CalibError, check_corners, check_image_size, check_model
from .fit import Options, pipeline, refit_poses
from .problem import observations_from_table
from .result import CalibResult, finalize, poses_frame, residuals_frame

ORDER_RANGE = (2, 9)


def _check_order(model, default_order, order):
    if default_order is None:
        if order is not None:
            raise CalibError(f"--order applies to the polynomial models only (ocam, ame), not {model}")
        return None
    order = default_order if order is None else order
    if not (isinstance(order, (int, np.integer)) and ORDER_RANGE[0] <= order <= ORDER_RANGE[1]):
        raise CalibError(f"polynomial order must be an integer in {ORDER_RANGE[0]}..{ORDER_RANGE[1]}, got {order!r}")
    return int(order)


def calibrate(corners, model, image_size, *, order=None, **options) -> CalibResult:
    """Fit `model` (one of calib.calibration_models()) to a corners table; options: calib.Options.

    Raises CalibError with one line on bad input, on a degenerate set, and when the fit did not
    converge (unless allow_unconverged=True, in which case fit["converged"] is false).
    """
    t0 = time.perf_counter()
    opts = Options.from_kwargs(options)
    check_model(model)
    size = check_image_size(image_size)
    fit_family, default_order = pipeline(model)
    order = _check_order(model, default_order, order)
    table = check_corners(corners, size)
    obs = observations_from_table(table)
    fit = fit_family(obs, size, order, opts)
    result = finalize(model, fit, obs, table, time.perf_counter() - t0, opts)
    if order is not None:
        result.lens.fit["order"] = order
    if fit.finish is not None:
        fit.finish(result, fit, obs, table, opts)
        result.lens.fit["seconds"] = time.perf_counter() - t0
    if not result.converged and not opts.allow_unconverged:
        f = result.fit
        raise CalibError(f"{model} fit did not converge: {f['message']} after {f['iterations']} iterations "
                         f"(rms {f['rms_coord']:.4g} px per coordinate)")
    return result


def fit_poses(lens, corners, **options):
    """Intrinsics fixed, every view's pose re-fitted: (poses_df, residuals_df) (held-out evaluation)."""
    opts = Options.from_kwargs(options)
    table = check_corners(corners, lens.image_size, min_views=1, intrinsics=False)
    # A held-out corner beyond the fitted lens's declared image circle has no ray to fit a pose
    # to: it is left out and counted (residuals.attrs["outside_field"]), not a crash of the study.
    inside = lens.unproject(table[["u", "v"]].to_numpy(np.float64)).valid
    if not inside.any():
        raise CalibError(f"none of the {len(table)} corners lies inside the lens's declared image circle "
                         f"(max zenith {lens.max_zenith_deg:g} deg)")
    if not inside.all():
        table = check_corners(table[inside], lens.image_size, min_views=1, intrinsics=False)
    obs = observations_from_table(table)
    prob, res = refit_poses(lens, obs, opts)
    if not res.converged and not opts.allow_unconverged:
        raise CalibError(f"pose fit did not converge: {res.message}")
    P = prob.points(res.x)
    residuals = residuals_frame(table, obs, lens, res.residuals, P)
    residuals.attrs["outside_field"] = int((~inside).sum())
    return poses_frame(obs, prob, res.x), residuals
