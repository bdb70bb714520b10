"""The one pupil verdict: is the moving pupil measurable from this calibration set? (issue 8)

The calibrator ([fit] of an ame result), the report (summary.json "pupil") and the sweeps
(pupil_* columns) all use the functions and the key schema below.

Figures (pupil_summary from a fit's covariance, pupil_figures from a lens and its std):
c2, std_c2, b2, std_b2 (mm/px^2), rel_std_c2 = std_c2 / |c2|, rho_s_px, edge_rho_px (the
outermost observed radius, else the image circle), and with t = max(edge - rho_s, 0) the
shifts at the edge r_o_edge_mm = c2 t^2, std_r_o_edge_mm, z_o_edge_mm = b2 t^2,
std_z_o_edge_mm; from a covariance also corr_b2_c2 and corr_b2, corr_c2 (each pupil term's
correlation with the polynomial coefficients).

The test (pupil_test: test, statistic, p_value, rms_no_pupil, source). The calibrator's
nested-model test when the fit carries one: AME without the pupil shift (the two-region
polynomial alone, its own rho_s search) against full AME on the same corners. With SSR_0 and
SSR_1 the sums of squared residuals, q = 2 pupil terms and N - p residual degrees of freedom
of the full fit,

    F = ((SSR_0 - SSR_1) / q) / (SSR_1 / (N - p))  ~  F(q, N - p)  under "no pupil shift",

and the likelihood-ratio form LR = (SSR_0 - SSR_1) / sigma_1^2 ~ chi2(q) with sigma_1 from
the full fit. Without one, a Wald test on c2: p = erfc(|c2 / std(c2)| / sqrt 2).

The verdict (verdict_record, and verdict for the calibrator's one line; PupilThresholds):
- "measured": the no-pupil model is rejected (p < alpha = 0.01) and std(c2) / |c2| <= 0.25;
- "poorly_constrained": rejected, but std(c2) / |c2| > 0.25;
- "central": not rejected, and the 3-sigma bound on the radial pupil shift at the edge of the
  field, 3 std(c2) t_edge^2, is <= 1 mm: the data would have shown a shift that large;
- "not_constrained": not rejected, and that bound is above 1 mm: the data cannot tell;
- "model_limited" (before all of these): the fit does not reach the noise, so the nested test does
  not apply. The rule (fit_limit): a fit whose residual RMS per coordinate is above 2x the
  detector's own reported sigma_px (the median of the corners' sigma_px column, SPEC 6; no truth
  needed) is model-limited. An F-test of nested models assumes the larger one fits to the noise;
  past it the misfit dominates and the pupil terms may be absorbing it (a sheared board, a lens
  the model cannot follow). Without a sigma_px column there is no such check.
A rho_s that ended at a bound of its search (the calibrator's [fit] rho_s_at_bound) is said so in
the verdict's text (search_bound_text).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
from scipy import stats

PUPIL = ("b2", "c2")
FIGURE_KEYS = ("c2", "std_c2", "b2", "std_b2", "rel_std_c2", "rho_s_px", "edge_rho_px", "r_o_edge_mm",
               "std_r_o_edge_mm", "z_o_edge_mm", "std_z_o_edge_mm")
TEST_KEYS = ("test", "statistic", "p_value", "rms_no_pupil", "source")     # prefixed test_ in a verdict record
VERDICTS = ("measured", "poorly_constrained", "central", "not_constrained", "model_limited")
NOISE_FACTOR = 2.0      # residual RMS per coordinate above this x the detector's median sigma_px: model-limited


@dataclass(frozen=True)
class PupilThresholds:
    alpha: float = 0.01          # significance level of the "no pupil" test
    max_rel_std: float = 0.25    # std(c2) / |c2| above which a detected shift is poorly constrained
    min_shift_mm: float = 1.0    # 3-sigma edge bound below which "no shift" is a positive finding


# --- figures ---------------------------------------------------------------------------------------

def _figures(c2, std_c2, b2, std_b2, rho_s, edge) -> dict:
    t2 = max(edge - rho_s, 0.0) ** 2
    return {"c2": c2, "std_c2": std_c2, "b2": b2, "std_b2": std_b2,
            "rel_std_c2": std_c2 / abs(c2) if c2 != 0 else math.inf,
            "rho_s_px": rho_s, "edge_rho_px": edge,
            "r_o_edge_mm": c2 * t2, "std_r_o_edge_mm": std_c2 * t2,
            "z_o_edge_mm": b2 * t2, "std_z_o_edge_mm": std_b2 * t2}


def pupil_summary(names, intr, cov, rho_edge, rho_s) -> dict:
    """The figures of a fit (intrinsics and their covariance), with the correlations of b2 and c2."""
    names = list(names)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    poly = [k for k in names if (k.startswith("a") and k != "a1") or k in ("h3", "h4")]
    ib, ic = names.index("b2"), names.index("c2")
    out = _figures(float(intr[ic]), float(sd[ic]), float(intr[ib]), float(sd[ib]), float(rho_s), float(rho_edge))
    out["corr_b2_c2"] = float(corr[ib, ic])
    out["corr_b2"] = {k: float(corr[ib, names.index(k)]) for k in poly}
    out["corr_c2"] = {k: float(corr[ic, names.index(k)]) for k in poly}
    return out


def pupil_figures(lens, std: dict, edge_rho=None) -> dict:
    """The figures of a lens with pupil terms and the calibrator's std (NaN where it gives none).

    edge_rho: the outermost observed radius (px; default the lens's image circle)."""
    p = lens.param_dict()
    edge = float(lens.rho_max if edge_rho is None else edge_rho)
    return _figures(p["c2"], float(std.get("c2", np.nan)), p["b2"], float(std.get("b2", np.nan)),
                    lens.config()["rho_s"], edge)


# --- does the fit reach the noise? ------------------------------------------------------------------

def fit_limit(residuals, factor: float = NOISE_FACTOR) -> dict | None:
    """The residual RMS per coordinate of a residuals table (du, dv) against the median sigma_px the
    detector reported for the same corners; model_limited when rms > factor x that sigma (see the
    module doc). None when the table carries no finite, positive sigma_px."""
    if residuals is None or "sigma_px" not in residuals.columns or not len(residuals):
        return None
    s = pd.to_numeric(residuals["sigma_px"], errors="coerce").to_numpy(dtype=float)
    s = s[np.isfinite(s) & (s > 0)]
    if not s.size:
        return None
    du, dv = residuals["du"].to_numpy(dtype=float), residuals["dv"].to_numpy(dtype=float)
    rms = float(np.sqrt(np.mean(du * du + dv * dv) / 2))
    sigma = float(np.median(s))
    return {"rms_coord_px": rms, "detector_sigma_px": sigma, "ratio": rms / sigma, "factor": float(factor),
            "model_limited": bool(rms > factor * sigma),
            "rule": f"model-limited when the residual RMS per coordinate is above {factor:g}x the median sigma_px "
                    "the detector reported for the corners"}


def fit_limit_text(lim: dict, prefix: bool = True) -> str:
    """One line with both numbers and the rule (prefix: say "model-limited fit" / "fit at the noise")."""
    nums = (f"residual {lim['rms_coord_px']:.3g} px per coordinate = {lim['ratio']:.3g}x the detector's median "
            f"sigma_px {lim['detector_sigma_px']:.3g} px")
    if lim["model_limited"]:
        return f"model-limited fit: {nums}, above the {lim['factor']:g}x limit" if prefix else \
            f"{nums}, above the {lim['factor']:g}x limit"
    return f"fit at the detector noise: {nums} (model-limited above {lim['factor']:g}x)"


def search_bound_text(fit: dict) -> str | None:
    """"rho_s ended at the lower bound of its search (...)" when the calibrator recorded that its
    search ended on an end of its range ([fit] rho_s_at_bound, rho_s_bound, rho_s_search_range)."""
    fit = fit or {}
    if not fit.get("rho_s_at_bound"):
        return None
    rho, rng = fit.get("rho_s"), fit.get("rho_s_search_range")
    if rng is None or rho is None or len(rng) != 2:
        return "rho_s ended at a bound of its search"
    lo, hi = (float(x) for x in rng)
    side = "lower" if abs(rho - lo) <= abs(rho - hi) else "upper"
    return (f"rho_s ended at the {side} bound of its search ({rho:.1f} px, searched {lo:.1f}-{hi:.1f} px): "
            "an end of the range, not an optimum")


# --- tests -----------------------------------------------------------------------------------------

def nested_test(ssr_full, p_full, ssr_nested, n_resid, q=len(PUPIL)) -> dict:
    """F and likelihood-ratio tests of the pupil terms (full model nests the no-pupil one)."""
    df2 = n_resid - p_full
    s2 = ssr_full / df2
    diff = max(ssr_nested - ssr_full, 0.0)
    F = (diff / q) / s2
    lr = diff / s2
    return {"test": "nested F-test", "model": "ame without pupil shift (b2 = c2 = 0)", "ssr_full": float(ssr_full),
            "ssr_nested": float(ssr_nested), "rms_coord_full": float(np.sqrt(ssr_full / n_resid)),
            "rms_coord_nested": float(np.sqrt(ssr_nested / n_resid)),
            "residual_increase": float(np.sqrt(ssr_nested / ssr_full) - 1.0),
            "df1": int(q), "df2": int(df2), "f_stat": float(F), "p_value": float(stats.f.sf(F, q, df2)),
            "lr_stat": float(lr), "lr_p_value": float(stats.chi2.sf(lr, q))}


def wald_test(figures: dict) -> dict:
    """Wald test of c2 = 0 from its std (when the fit carries no nested-model test)."""
    s = figures["std_c2"]
    z = abs(figures["c2"]) / s if s > 0 else 0.0
    return {"test": "wald_c2", "statistic": z, "p_value": math.erfc(z / math.sqrt(2)), "rms_no_pupil": None,
            "source": "compare (Wald test on c2: no nested-model test in the result)"}


def pupil_test(fit: dict, figures: dict) -> dict:
    """The test behind the verdict (TEST_KEYS): the fit's nested F-test if it ran, else a Wald test."""
    nested = (fit or {}).get("nested")
    if isinstance(nested, dict) and nested.get("p_value") is not None:
        return {"test": nested.get("test", "nested F-test"), "statistic": nested.get("f_stat"),
                "p_value": float(nested["p_value"]), "rms_no_pupil": nested.get("rms_coord_nested"),
                "source": "calibrator" + (f" ({nested['model']})" if "model" in nested else "")}
    return wald_test(figures)


# --- the verdict -----------------------------------------------------------------------------------

def classify(c2: float, std_c2: float, p_value: float, std_edge_mm: float,
             th: PupilThresholds = PupilThresholds(), model_limited: bool = False) -> str:
    """One of VERDICTS (see the module doc)."""
    if model_limited:
        return "model_limited"
    rel = std_c2 / abs(c2) if c2 != 0 else math.inf
    if not np.isfinite(std_c2):
        return "not_constrained"
    if p_value < th.alpha:
        return "measured" if rel <= th.max_rel_std else "poorly_constrained"
    return "central" if 3.0 * std_edge_mm <= th.min_shift_mm else "not_constrained"


def shift_verdict_text(v: str, shift: str, figure: str, test: str, limit: dict | None, rel_std: float,
                       edge_symbol: str, std_edge_mm: float, rejected: str, unconstrained: str, bound: str = "") -> str:
    """The one-line verdict of class v (VERDICTS) on a pupil shift, for every model with one: shift
    names it ("pupil shift", "axial pupil shift"), figure is the shift with its std, test the test
    with its p-value, rel_std the figure's relative std, edge_symbol and std_edge_mm the shift at
    the edge of the observed field and its std; rejected and unconstrained are the details of those
    two classes; bound follows the sentence."""
    if v == "model_limited":
        return (f"pupil shift not measured: the fit is model-limited ({fit_limit_text(limit, False)}), "
                f"so the nested test does not apply; misfit dominates: the pupil terms may be absorbing it "
                f"({figure}, {test}){bound}")
    if v == "measured":
        return f"{shift} measured: {figure} ({rejected}){bound}"
    if v == "poorly_constrained":
        return (f"{shift} detected but poorly constrained: {figure} ({100 * rel_std:.0f}% relative std; "
                f"{test}): use boards at more distances{bound}")
    if v == "central":
        return (f"no {shift} detected ({test}); the data bound it: |{edge_symbol}| at the edge < "
                f"{3 * std_edge_mm:.2g} mm (3 sigma), consistent with a central lens{bound}")
    return f"{shift} not constrained by this data set: use boards at more distances ({unconstrained}){bound}"


def verdict_text(p: dict) -> str:
    """The one-line verdict of a record with the figures, test_* keys, thresholds and verdict."""
    c2 = f"c2 = {p['c2']:.4g} +- {p['std_c2']:.2g} mm/px^2"
    edge = f"r_o at the edge = {p['r_o_edge_mm']:.3g} +- {p['std_r_o_edge_mm']:.2g} mm"
    test = f"{p['test_test']} p = {p['test_p_value']:.3g}"
    bound3 = f"3-sigma edge bound {3 * p['std_r_o_edge_mm']:.2g} mm > {p['thresholds']['min_shift_mm']:g} mm"
    return shift_verdict_text(p["verdict"], "pupil shift", c2, test, p["fit_limit"], p["rel_std_c2"], "r_o",
                              p["std_r_o_edge_mm"], f"{edge}; no-pupil model rejected, {test}",
                              f"{c2}, {test}; {bound3}", f"; {p['search_bound']}" if p.get("search_bound") else "")


def verdict_record(figures: dict, test: dict, th: PupilThresholds = PupilThresholds(), limit: dict | None = None,
                   search_bound: str | None = None) -> dict:
    """The verdict record: the figures, test_* keys, thresholds, fit_limit (fit_limit(), None without
    sigma_px), model_limited, search_bound (search_bound_text()), verdict and verdict_text."""
    out = {**{k: figures[k] for k in FIGURE_KEYS}, **{f"test_{k}": test[k] for k in TEST_KEYS},
           "thresholds": asdict(th), "fit_limit": limit, "model_limited": bool(limit and limit["model_limited"]),
           "search_bound": search_bound}
    out["verdict"] = classify(figures["c2"], figures["std_c2"], test["p_value"], figures["std_r_o_edge_mm"], th,
                              out["model_limited"])
    out["verdict_text"] = verdict_text(out)
    return out


def verdict(figures: dict, nested: dict | None, alpha: float, tol_mm: float, limit: dict | None = None,
            search_bound: str | None = None) -> str:
    """The calibrator's one-line verdict ([fit] verdict): figures from pupil_summary, nested from
    nested_test (None when it did not run), alpha, the 3-sigma edge bound tol_mm, limit from
    fit_limit(result.residuals) and search_bound from search_bound_text([fit])."""
    th = PupilThresholds(alpha=alpha, min_shift_mm=tol_mm)
    return verdict_record(figures, pupil_test({"nested": nested}, figures), th, limit, search_bound)["verdict_text"]
