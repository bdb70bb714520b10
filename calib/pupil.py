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
- "not_constrained": not rejected, and that bound is above 1 mm: the data cannot tell.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

PUPIL = ("b2", "c2")
FIGURE_KEYS = ("c2", "std_c2", "b2", "std_b2", "rel_std_c2", "rho_s_px", "edge_rho_px", "r_o_edge_mm",
               "std_r_o_edge_mm", "z_o_edge_mm", "std_z_o_edge_mm")
TEST_KEYS = ("test", "statistic", "p_value", "rms_no_pupil", "source")     # prefixed test_ in a verdict record
VERDICTS = ("measured", "poorly_constrained", "central", "not_constrained")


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
             th: PupilThresholds = PupilThresholds()) -> str:
    """One of VERDICTS (see the module doc)."""
    rel = std_c2 / abs(c2) if c2 != 0 else math.inf
    if not np.isfinite(std_c2):
        return "not_constrained"
    if p_value < th.alpha:
        return "measured" if rel <= th.max_rel_std else "poorly_constrained"
    return "central" if 3.0 * std_edge_mm <= th.min_shift_mm else "not_constrained"


def verdict_text(p: dict) -> str:
    """The one-line verdict of a record with the figures, test_* keys, thresholds and verdict."""
    c2 = f"c2 = {p['c2']:.4g} +- {p['std_c2']:.2g} mm/px^2"
    edge = f"r_o at the edge = {p['r_o_edge_mm']:.3g} +- {p['std_r_o_edge_mm']:.2g} mm"
    test = f"{p['test_test']} p = {p['test_p_value']:.3g}"
    th = p["thresholds"]
    v = p["verdict"]
    if v == "measured":
        return f"pupil shift measured: {c2} ({edge}; no-pupil model rejected, {test})"
    if v == "poorly_constrained":
        return (f"pupil shift detected but poorly constrained: {c2} ({100 * p['rel_std_c2']:.0f}% relative std; "
                f"{test}): use boards at more distances")
    if v == "central":
        return (f"no pupil shift detected ({test}); the data bound it: |r_o| at the edge < "
                f"{3 * p['std_r_o_edge_mm']:.2g} mm (3 sigma), consistent with a central lens")
    return (f"pupil shift not constrained by this data set: use boards at more distances ({c2}, {test}; "
            f"3-sigma edge bound {3 * p['std_r_o_edge_mm']:.2g} mm > {th['min_shift_mm']:g} mm)")


def verdict_record(figures: dict, test: dict, th: PupilThresholds = PupilThresholds()) -> dict:
    """The verdict record: the figures, test_* keys, thresholds, verdict and verdict_text."""
    out = {**{k: figures[k] for k in FIGURE_KEYS}, **{f"test_{k}": test[k] for k in TEST_KEYS},
           "thresholds": asdict(th)}
    out["verdict"] = classify(figures["c2"], figures["std_c2"], test["p_value"], figures["std_r_o_edge_mm"], th)
    out["verdict_text"] = verdict_text(out)
    return out


def verdict(figures: dict, nested: dict | None, alpha: float, tol_mm: float) -> str:
    """The calibrator's one-line verdict ([fit] verdict): figures from pupil_summary, nested from
    nested_test (None when it did not run), alpha and the 3-sigma edge bound tol_mm."""
    th = PupilThresholds(alpha=alpha, min_shift_mm=tol_mm)
    return verdict_record(figures, pupil_test({"nested": nested}, figures), th)["verdict_text"]
