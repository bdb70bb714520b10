"""Is the moving pupil measurable from this calibration set? (issue 8)

The AME pupil terms (b2, c2) with their standard deviations and correlations with the
polynomial, and a nested-model test: AME without the pupil shift (the two-region polynomial
alone, its own rho_s search) against full AME on the same corners. With SSR_0 and SSR_1 the
sums of squared residuals, q = 2 pupil terms and N - p residual degrees of freedom of the
full fit,

    F = ((SSR_0 - SSR_1) / q) / (SSR_1 / (N - p))  ~  F(q, N - p)  under "no pupil shift",

and the likelihood-ratio form LR = (SSR_0 - SSR_1) / sigma_1^2 ~ chi2(q) with sigma_1 from
the full fit. A one-line verdict is generated from these numbers.
"""
from __future__ import annotations

import numpy as np
from scipy import stats

PUPIL = ("b2", "c2")


def pupil_summary(names, intr, cov, rho_edge, rho_s) -> dict:
    """b2, c2 with std, correlations with each other and with the polynomial, and the shift at the edge."""
    names = list(names)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    poly = [k for k in names if (k.startswith("a") and k != "a1") or k in ("h3", "h4")]
    ib, ic = names.index("b2"), names.index("c2")
    t2 = max(rho_edge - rho_s, 0.0) ** 2
    out = {
        "b2": float(intr[ib]), "b2_std": float(sd[ib]), "c2": float(intr[ic]), "c2_std": float(sd[ic]),
        "corr_b2_c2": float(corr[ib, ic]),
        "edge_rho_px": float(rho_edge),
        "r_edge_mm": float(intr[ic] * t2), "r_edge_std_mm": float(sd[ic] * t2),
        "z_edge_mm": float(intr[ib] * t2), "z_edge_std_mm": float(sd[ib] * t2),
        "corr_b2": {k: float(corr[ib, names.index(k)]) for k in poly},
        "corr_c2": {k: float(corr[ic, names.index(k)]) for k in poly},
    }
    return out


def nested_test(ssr_full, p_full, ssr_nested, n_resid, q=len(PUPIL)) -> dict:
    """F and likelihood-ratio tests of the pupil terms (full model nests the no-pupil one)."""
    df2 = n_resid - p_full
    s2 = ssr_full / df2
    diff = max(ssr_nested - ssr_full, 0.0)
    F = (diff / q) / s2
    lr = diff / s2
    return {"model": "ame without pupil shift (b2 = c2 = 0)", "ssr_full": float(ssr_full),
            "ssr_nested": float(ssr_nested), "rms_coord_full": float(np.sqrt(ssr_full / n_resid)),
            "rms_coord_nested": float(np.sqrt(ssr_nested / n_resid)),
            "residual_increase": float(np.sqrt(ssr_nested / ssr_full) - 1.0),
            "df1": int(q), "df2": int(df2), "f_stat": float(F), "p_value": float(stats.f.sf(F, q, df2)),
            "lr_stat": float(lr), "lr_p_value": float(stats.chi2.sf(lr, q))}


def verdict(pupil: dict, test: dict | None, alpha: float, tol_mm: float) -> str:
    """One line, from the numbers: measured, not constrained, or not detected."""
    c2, sc2 = pupil["c2"], pupil["c2_std"]
    r, sr = pupil["r_edge_mm"], pupil["r_edge_std_mm"]
    p = test["p_value"] if test else None
    ptxt = f" (nested F-test p = {p:.2g})" if p is not None else ""
    if p is not None and p < alpha:
        return (f"pupil shift measured: c2 = {c2:.4g} +- {sc2:.2g} mm/px^2, radial shift at the edge "
                f"{r:.3g} +- {sr:.2g} mm; no-pupil model rejected at {alpha:g}{ptxt}")
    if 3 * sr > tol_mm:
        return (f"pupil shift not constrained by this data set: c2 = {c2:.4g} +- {sc2:.2g} mm/px^2 "
                f"(edge shift {r:.3g} +- {sr:.2g} mm){ptxt}: use boards at more distances")
    return (f"no pupil shift detected: radial shift at the edge {r:.3g} +- {sr:.2g} mm, "
            f"below {tol_mm:g} mm at 3 sigma{ptxt}")
