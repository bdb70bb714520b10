"""axial: the ocam central fit, then the entrance pupil along the axis freed (lens_models.axial).

1. The central ocam fit of the same order (calib.fit.ocam: linear init with centre search,
   poses-only and joint LM).
2. Its parameters carried by name into an AxialModel with the pupil terms z1..zK at 0 (the
   nested central model exactly), then one joint LM with every free slot (fixed_mask) and the
   pupil terms free. No switch radius, no outer search.
3. The nested test (calib.pupil.nested_test, q = K pupil terms): the central fit is the optimum
   of the pupil-zeroed model on the same corners, the axial fit the optimum of the full one;
   the verdict follows calib.pupil's rule (classify, fit_limit) on the axial shift at the edge of
   the observed field, z_o(rho_edge) and its std from the fit's covariance.
"""
from __future__ import annotations

import numpy as np

from lens_models import AxialModel

from ..pupil import PupilThresholds, classify, fit_limit, nested_test, shift_verdict_text
from ..problem import BundleProblem
from . import ocam
from .stages import WORK_ZENITH, Fit, board_terms, carry, central_start, declared, run_stage

DEFAULT_ORDER = 4
PUPIL_TERMS = 3          # z_o = z1 rho^2 + z2 rho^4 + z3 rho^6


def _template(central_model, n_pupil):
    m = central_model
    return AxialModel(m.image_size, m.center, m.affine, m.poly, np.zeros(n_pupil), WORK_ZENITH, check=False)


def fit(obs, image_size, order, opts) -> Fit:
    board = board_terms(opts)
    central, mc = central_start(ocam.fit, obs, image_size, order, opts)
    n_pupil = PUPIL_TERMS if opts.pupil else 0
    template = _template(mc, max(n_pupil, 1))
    names = template.param_names + board
    x0 = carry(central.res.x, tuple(central.names), names)
    free = np.concatenate([~template.fixed_mask(), np.ones(len(board), bool)])
    if not opts.pupil:
        free[template.param_groups()["pupil"]] = False
    prob = BundleProblem(obs, template.with_params, len(names), board_affine=bool(board))
    stages = list(central.stages)
    res = run_stage(prob, x0, free, True, opts, stages, "axial joint")
    rho = np.hypot(*mc.to_ideal(obs.uv[:, 0], obs.uv[:, 1]))
    out = Fit(prob, res, names, free, declared(template), stages, finish=finish)
    out.extra.update(central=central, rho_edge=float(np.max(rho)))
    return out


def pupil_figures(names, intr, cov, rho_edge) -> dict:
    """z_o at the outermost observed radius and its std (the gradient of z_o in z1..zK through
    the covariance), the pupil terms with their std."""
    names = list(names)
    idx = [i for i, n in enumerate(names) if n.startswith("z") and n[1:].isdigit()]
    k = np.array([int(names[i][1:]) for i in idx])
    grad = float(rho_edge) ** (2.0 * k)
    C = cov[np.ix_(idx, idx)]
    z_edge = float(grad @ np.asarray(intr)[idx])
    std_edge = float(np.sqrt(max(grad @ C @ grad, 0.0)))
    sd = np.sqrt(np.maximum(np.diag(C), 0.0))
    return {"terms": {names[i]: float(intr[i]) for i in idx}, "std_terms": {names[i]: float(s) for i, s in zip(idx, sd)},
            "edge_rho_px": float(rho_edge), "z_o_edge_mm": z_edge, "std_z_o_edge_mm": std_edge,
            "rel_std_z_o_edge": std_edge / abs(z_edge) if z_edge != 0 else float("inf")}


def verdict_text(v: str, fig: dict, test: dict, limit) -> str:
    edge = f"z_o at the edge = {fig['z_o_edge_mm']:.3g} +- {fig['std_z_o_edge_mm']:.2g} mm"
    t = f"nested F-test p = {test['p_value']:.3g}"
    return shift_verdict_text(v, "axial pupil shift", edge, t, limit, fig["rel_std_z_o_edge"], "z_o",
                              fig["std_z_o_edge_mm"], f"central model rejected, {t}", f"{edge}, {t}")


def finish(result, fit, obs, table, opts):
    """The central fit, the pupil figures, the nested test against it and the verdict."""
    from ..result import finalize

    f = result.lens.fit
    central = fit.extra["central"]
    result.central = finalize("ocam", central, obs, table, 0.0, opts)
    f["central_rms_coord"] = result.central.fit["rms_coord"]
    if not opts.pupil:
        return
    fig = pupil_figures(result.param_names, fit.res.x[:fit.problem.P], result.cov, fit.extra["rho_edge"])
    f["pupil"] = fig
    ssr = lambda r: float(np.sum(r.weights * r.residuals ** 2))  # noqa: E731
    n_pupil = len(fig["terms"])
    test = nested_test(ssr(fit.res), f["n_params"], ssr(central.res), fit.res.residuals.size, q=n_pupil)
    test["model"] = "ocam of the same order (the axial model with z1..zK = 0)"
    th = PupilThresholds(alpha=opts.alpha, min_shift_mm=opts.pupil_tol_mm)
    test["available"] = bool(central.res.converged and np.isfinite(central.res.cost))
    test["reject"] = bool(test["p_value"] < th.alpha)
    test["alpha"] = float(th.alpha)
    f["nested"] = test
    result.nested = result.central
    limit = fit_limit(result.residuals)
    v = classify(fig["z_o_edge_mm"], fig["std_z_o_edge_mm"], test["p_value"], fig["std_z_o_edge_mm"], th,
                 bool(limit and limit["model_limited"]))
    f["verdict_class"] = v
    f["verdict"] = verdict_text(v, fig, test, limit)
