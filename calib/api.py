"""calibrate() and fit_poses(): the entry points other stages call (SPEC 8, 9)."""
from __future__ import annotations

import time

import numpy as np

from .checks import CalibError, check_corners, check_image_size, check_model
from .pipelines import DEFAULT_ORDER, PIPELINES, Fit, Options, refit_poses
from .problem import observations_from_table
from .pupil import nested_test, pupil_summary, verdict
from .result import CalibResult, finalize, poses_frame, residuals_frame

ORDER_RANGE = (2, 9)


def _check_order(model, order):
    if model not in DEFAULT_ORDER:
        if order is not None:
            raise CalibError(f"--order applies to ocam and ame only, not {model}")
        return None
    order = DEFAULT_ORDER[model] if order is None else order
    if not (isinstance(order, (int, np.integer)) and ORDER_RANGE[0] <= order <= ORDER_RANGE[1]):
        raise CalibError(f"polynomial order must be an integer in {ORDER_RANGE[0]}..{ORDER_RANGE[1]}, got {order!r}")
    return int(order)


def calibrate(corners, model, image_size, *, order=None, **options) -> CalibResult:
    """Fit `model` (ocam | ame | kb | pinhole) to a corners table; see calib.pipelines for the options.

    Raises CalibError with one line on bad input, on a degenerate set, and when the fit did not
    converge (unless allow_unconverged=True, in which case fit["converged"] is false).
    """
    t0 = time.perf_counter()
    opts = Options.from_kwargs(options)
    check_model(model)
    size = check_image_size(image_size)
    order = _check_order(model, order)
    if opts.board_affine and model != "ocam":
        raise CalibError(f"board_affine applies to the ocam model only, not {model}")
    table = check_corners(corners, size)
    obs = observations_from_table(table)
    fit = PIPELINES[model](obs, size, order, opts)
    result = finalize(model, fit, obs, table, time.perf_counter() - t0, opts)
    if order is not None:
        result.lens.fit["order"] = order
    if model == "ame":
        _ame_extras(result, fit, obs, table, opts)
        result.lens.fit["seconds"] = time.perf_counter() - t0
    if not result.converged and not opts.allow_unconverged:
        f = result.fit
        raise CalibError(f"{model} fit did not converge: {f['message']} after {f['iterations']} iterations "
                         f"(rms {f['rms_coord']:.4g} px per coordinate)")
    return result


def _ame_extras(result, fit, obs, table, opts):
    """rho_s curve, the central fit, pupil figures, the nested test and the verdict (issue 8)."""
    ex = fit.extra
    f = result.lens.fit
    f["rho_s"] = float(ex["rho_s"])
    f["rho_s_search"] = "fixed" if opts.rho_s is not None else "every grid point a warm-started joint fit, Brent in the best grid cell, then joint LM with rho_s free"
    f["rho_s_curve"] = dict(ex["rho_s_curve"])
    central = ex["central"]
    result.central = finalize("ocam", central, obs, table, 0.0, opts)
    f["central_rms_coord"] = result.central.fit["rms_coord"]
    f["variant"] = {"pupil": bool(opts.pupil), "hh": bool(opts.hh)}
    if not opts.pupil:              # the two-region polynomial alone: no pupil figures to report
        return
    f["pupil"] = pupil_summary(result.param_names, fit.res.x[:fit.problem.P], result.cov, ex["rho_edge"], ex["rho_s"])
    test = None
    if "nested_unavailable" in ex:      # recorded, never tested with a fit that is not an optimum
        f["nested"] = {"available": False, "reason": ex["nested_unavailable"]}
    if "nested" in ex:
        nd = ex["nested"]
        nfit = Fit(nd["problem"], nd["res"], ex["nested_names"], nd["free"], nd["final_model"], nd["stages"])
        result.nested = finalize("ame", nfit, obs, table, 0.0, opts)
        result.nested.lens.fit["rho_s"] = float(nd["rho_s"])
        rho_n = nd["rho_s"]
        ssr = lambda r: float(np.sum(r.weights * r.residuals ** 2))  # noqa: E731
        test = nested_test(ssr(fit.res), f["n_params"], ssr(nd["res"]), fit.res.residuals.size)
        test["available"] = True
        test["rho_s_nested"] = float(rho_n)
        test["reject"] = bool(test["p_value"] < opts.alpha)
        test["alpha"] = float(opts.alpha)
        f["nested"] = test
        f["rho_s_curve"]["rho_s_nested"] = [float(rho_n)]
        f["rho_s_curve"]["rms_coord_nested"] = [float(test["rms_coord_nested"])]
    f["verdict"] = verdict(f["pupil"], test, opts.alpha, opts.pupil_tol_mm)


def fit_poses(lens, corners, **options):
    """Intrinsics fixed, every view's pose re-fitted: (poses_df, residuals_df) (held-out evaluation)."""
    opts = Options.from_kwargs(options)
    table = check_corners(corners, lens.image_size, min_views=1)
    obs = observations_from_table(table)
    prob, res = refit_poses(lens, obs, opts)
    if not res.converged and not opts.allow_unconverged:
        raise CalibError(f"pose fit did not converge: {res.message}")
    P = prob.points(res.x)
    return poses_frame(obs, prob, res.x), residuals_frame(table, obs, lens, res.residuals, P)
