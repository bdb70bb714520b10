"""ame: Simioni et al. 2024, section 3.3.

The central fit first; AME intrinsics refined from it with the pupil shift added (bounded to
the lens size); then the hyper-hemispherical polynomial extension; alternating extrinsic /
intrinsic refinement; a final joint refinement. z_a = 0 (gauge, SPEC 2.2). rho_s by an outer
1-D search (calib.fit.ame_search: every grid point a joint fit, Brent in the best cell, then a
joint LM with rho_s free inside the best grid cell), its curve kept. The same final fit
without the pupil terms gives the nested model for the pupil test (calib.pupil).
"""
from __future__ import annotations

import numpy as np

from lens_models import AmeModel, point_zenith_deg

from ..checks import CalibError
from ..problem import BundleProblem
from ..pupil import fit_limit, nested_test, pupil_summary, search_bound_text, verdict
from ..result import finalize
from . import ocam
from .ame_search import AmeSearch
from .stages import WORK_ZENITH, Fit, board_terms, carry, central_start, declared, say

DEFAULT_ORDER = 4
RHO_S = "rho_s"          # the configuration value the outer search chooses (AmeModel.config())


def ame_from_central(x_central, central_names, template, board=()):
    """AME vector (the template's parameters, board terms, poses) from a central ocam fit: the
    central parameters by name, the pupil, hh and z_a slots 0."""
    return carry(x_central, tuple(central_names), template.param_names + tuple(board))


def _template(central_model, rho_s=1.0):
    """An AmeModel of the central fit's order, its other slots 0 (names, groups, gauge)."""
    m = central_model
    return AmeModel(m.image_size, m.center, m.affine, m.poly, rho_s, (0, 0), 0, 0, 0, WORK_ZENITH, check=False)


def fit(obs, image_size, order, opts) -> Fit:
    board = board_terms(opts)
    central, mc = central_start(ocam.fit, obs, image_size, order, opts)
    x_ideal, y_ideal = mc.to_ideal(obs.uv[:, 0], obs.uv[:, 1])
    rho = np.hypot(x_ideal, y_ideal)
    template = _template(mc)
    x_c = ame_from_central(central.res.x, central.names, template, board)
    work_zenith = min(WORK_ZENITH, float(np.max(mc.zenith(rho))) + 5.0)
    if opts.rho_s is not None:
        grid = np.array([float(opts.rho_s)])
        if not (0 < grid[0] < np.max(rho)):
            raise CalibError(f"rho_s = {opts.rho_s:g} px leaves no corner beyond it (outermost corner at {np.max(rho):.1f} px)")
    else:
        # rho_s keeps at least 5% of the corners (or 30) beyond it: h3, h4, b2, c2 need them
        hi_q = min(0.85, 1.0 - 30.0 / rho.size)
        grid = np.quantile(rho, np.linspace(0.3, hi_q, opts.rho_s_grid))
    start = len(grid) // 2
    full = AmeSearch(obs, template, opts, opts.pupil, board)
    P = full.P
    x_alt = _inner_start(obs, image_size, order, opts, grid[start], template, board, mc.center)
    if x_alt is not None:           # its poses may see the outermost corners at a larger zenith
        P_alt = BundleProblem(obs, None, 0).points(x_alt[P + len(board):])
        zen_alt = float(np.max(point_zenith_deg(P_alt)))
        work_zenith = min(WORK_ZENITH, max(work_zenith, zen_alt + 5.0))
    full.rho_edge, full.work_zenith = float(np.max(rho)), work_zenith
    _best_heuristic(full, grid[start], [x_c, x_alt], opts)
    searched = opts.rho_s is None
    if searched:
        rho_s, bracket = full.search(grid, start)
        say(opts, f"ame: best grid rho_s = {rho_s:.4f} px")
    else:
        rho_s, bracket = float(grid[0]), None
    res0, _, lo, hi = full.cache[rho_s]
    x0 = full.with_rho_s_slot(res0.x, rho_s) if searched else res0.x
    res, prob, lo_f, hi_f = full.refine(x0, rho_s, bracket, lo, hi,
                                        "ame final joint" + (" with rho_s free" if searched else ""))
    while searched and res.converged:
        # rho_s stopped on its bracket: the profile's minimum lies in the next grid cell
        k_lo, k_hi = np.searchsorted(grid, bracket[0]), np.searchsorted(grid, bracket[1])
        at_lo, at_hi = res.x[P] <= bracket[0] and k_lo > 0, res.x[P] >= bracket[1] and k_hi < len(grid) - 1
        if not (at_lo or at_hi):
            break
        bracket = (float(grid[k_lo - 1]) if at_lo else bracket[0], float(grid[k_hi + 1]) if at_hi else bracket[1])
        res, prob, lo_f, hi_f = full.refine(res.x, rho_s, bracket, lo, hi, "ame final joint, rho_s bracket widened")
    names = template.param_names
    all_names = names + ((RHO_S,) if searched else ()) + board
    free = full.with_rho_s_slot(full.free(), True) if searched else full.free()
    fit = Fit(prob, res, all_names, free, _final(template, searched, rho_s), central.stages + full.stages,
              lower=lo_f, upper=hi_f, finish=finish)
    rs, rms = full.curve()
    fit.extra.update(rho_s=float(res.x[P]) if searched else rho_s, rho_s_curve={"rho_s": rs, "rms_coord": rms},
                     rho_edge=full.rho_edge, central=central)
    if searched:                    # the search range: a rho_s on its end is a bound, not an optimum
        fit.extra["rho_s_search_range"] = (float(grid[0]), float(grid[-1]))
    if opts.nested and opts.pupil:
        # the same fit with b2 = c2 = 0 held, from the full solution: rho_s free again (when the
        # hh extension still depends on it), so the full model nests it exactly and the F-test
        # compares optimum against optimum
        nest = AmeSearch(obs, template, opts, False, board)
        nest.rho_edge, nest.work_zenith = full.rho_edge, work_zenith
        n_free_rho = searched and opts.hh
        rho_n = float(res.x[P]) if searched else rho_s
        nres, nprob, reason = _fit_nested(nest, res.x, x_c, rho_n, searched, n_free_rho, bracket, lo, hi)
        if reason is not None:
            say(opts, f"nested no-pupil fit unavailable: {reason}")
            fit.extra["nested_unavailable"] = reason
            return fit
        fit.extra["nested"] = {"res": nres, "problem": nprob, "rho_s": float(nres.x[P]) if n_free_rho else rho_n,
                               "free": nest.with_rho_s_slot(nest.free(), True) if n_free_rho else nest.free(),
                               "stages": nest.stages, "final_model": _final(template, n_free_rho, rho_n)}
        fit.extra["nested_names"] = names + ((RHO_S,) if n_free_rho else ()) + board
    return fit


def _final(template, rho_s_free, rho_s):
    """intr -> declared AmeModel; rho_s from the slot after the model's parameters when free."""
    P = template.params.size
    return declared(template, (lambda p: {RHO_S: p[P]}) if rho_s_free else (lambda p: {RHO_S: rho_s}))


def _inner_start(obs, image_size, order, opts, rho_s, template, board, center):
    """A second AME start: a central fit of higher order, its polynomial reduced to `order` inside rho_s.

    A central polynomial of the AME's own order has to bend to follow the hyper-hemispherical
    region too, which can pull a0 far from the inner lens (a0 off by 20% on boards at
    1.5-3.5 m, ablation cell d11bed812b161297) and leave AME in a poor basin. Two more
    orders follow that region; the inner part is then what AME's polynomial describes.
    None when that fit fails.
    """
    n, nh = order + 1, min(order + 2, 9) + 1
    try:
        hi = ocam.fit(obs, image_size, nh - 1, opts)
    except CalibError:
        return None
    if not np.isfinite(hi.res.cost):
        return None
    mh = hi.problem.make(hi.res.x[:hi.problem.P])
    rho = np.hypot(*mh.to_ideal(obs.uv[:, 0], obs.uv[:, 1]))
    # AME's f at this rho_s (polynomial, plus t^3 (h3 + h4 t) beyond it) fitted to the higher-order f
    r = np.linspace(0.0, float(np.max(rho)), 512)
    t = np.maximum(r - rho_s, 0.0)
    powers = np.r_[0, 2:n]                                   # a1 = 0
    V = np.column_stack([r[:, None] ** powers, t ** 3, t ** 4])
    c, *_ = np.linalg.lstsq(V, -mh.meridian(r)[3], rcond=None)      # f(r) of the higher-order lens
    xa = ame_from_central(hi.res.x, hi.names, template, board)     # centre, affine, board terms, poses
    g = template.param_groups()
    poly = np.zeros(n)
    poly[powers] = c[:-2]
    xa[g["radial"]] = poly
    xa[g["hh"]] = c[-2:] if opts.hh else 0.0
    return xa


def _best_heuristic(search, rho_s, starts, opts):
    """The paper's heuristic at rho_s from each start; the lowest cost is kept (and its start)."""
    best = None
    for x0 in starts:
        if x0 is None:
            continue
        res = search.heuristic(rho_s, x0)
        entry = search.cache[float(rho_s)]
        if best is None or (np.isfinite(res.cost) and res.cost < best[0][0].cost):
            best = (entry, x0)
    search.cache[float(rho_s)], search.x_central = best
    say(opts, f"ame heuristic: best of {sum(x is not None for x in starts)} starts, "
              f"rms {np.sqrt(best[0][0].ssr / best[0][0].residuals.size):.4g} px/coord")


def _fit_nested(nest, x_full, x_central, rho_n, searched, n_free_rho, bracket, lo, hi):
    """The no-pupil fit for the nested test: (res, problem, None), or (None, None, reason).

    The same fit with the pupil group held at 0, rho_s free again when the hh extension still
    depends on it, so the full model nests it exactly and the F-test compares optimum against
    optimum. Started from the full solution with the pupil terms zeroed; when that leaves a
    corner outside the valid range, from the central fit (pupil and hh 0, valid wherever the
    central fit was). A fit that neither start makes finite, or that does not converge, is
    reported unavailable rather than tested.
    """
    P, pupil = nest.P, nest.groups["pupil"]

    def start(x):
        x = x.copy()
        x[pupil] = 0.0
        if searched and not n_free_rho:           # rho_s fixed at the full fit's value
            x = np.concatenate([x[:P], x[P + 1:]])
        return x

    xc = nest.with_rho_s_slot(x_central, rho_n) if searched else x_central
    tried = []
    for label, x0 in (("full fit without pupil", start(x_full)), ("central fit", start(xc))):
        nres, nprob, _, _ = nest.refine(x0, rho_n, bracket if n_free_rho else None, lo, hi,
                                        f"ame without pupil: final joint from the {label}")
        if np.isfinite(nres.cost) and nres.converged:
            return nres, nprob, None
        tried.append(f"from the {label}: {nres.message}")
    return None, None, "the no-pupil fit failed (" + "; ".join(tried) + ")"


def finish(result, fit, obs, table, opts):
    """rho_s curve, the central fit, pupil figures, the nested test and the verdict (issue 8)."""
    ex = fit.extra
    f = result.lens.fit
    f["rho_s"] = float(ex["rho_s"])
    f["rho_s_search"] = "fixed" if opts.rho_s is not None else "every grid point a warm-started joint fit, Brent in the best grid cell, then joint LM with rho_s free"
    f["rho_s_curve"] = dict(ex["rho_s_curve"])
    if "rho_s_search_range" in ex:
        lo, hi = ex["rho_s_search_range"]
        f["rho_s_search_range"] = [lo, hi]
        f["rho_s_at_bound"] = bool(f["rho_s"] <= lo or f["rho_s"] >= hi)
        if f["rho_s_at_bound"]:
            f["rho_s_bound"] = lo if f["rho_s"] <= lo else hi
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
    f["verdict"] = verdict(f["pupil"], test, opts.alpha, opts.pupil_tol_mm, fit_limit(result.residuals),
                           search_bound_text(f))
