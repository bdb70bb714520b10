"""Detector report against truth, per zenith bin (issue 4): CSV table and PNG plot.

For each bin of the corners' true zenith angle: visible corners, detected corners, detection
rate, RMS per coordinate of detected minus truth (SPEC 7: sqrt(mean(du^2 + dv^2) / 2)) and
of du and dv separately, biases (mean du, mean dv), and the median reported sigma_px when
the detections carry one. Detections match truth on (pose, corner).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from common.tables import write_table
from common.atomic import atomic_path
from common.errors import HhcalError

REPORT_COLUMNS = ["zenith_lo", "zenith_hi", "visible", "detected", "rate", "rms_coord", "rms_du", "rms_dv",
                  "bias_du", "bias_dv", "max_err", "sigma_median"]


def matched(detected: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Visible truth corners with their detection (u_det, v_det, du, dv; NaN where missed)."""
    for name, df, cols in (("truth", truth, ("pose", "corner", "u", "v", "zenith_deg")),
                           ("detections", detected, ("pose", "corner", "u", "v"))):
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise HhcalError(f"{name} table lacks column {', '.join(missing)}")
    vis = truth
    if "visible" in truth.columns:
        vis = truth[truth["visible"].astype(bool)]
    det = detected[["pose", "corner", "u", "v"] + (["sigma_px"] if "sigma_px" in detected else [])]
    det = det.rename(columns={"u": "u_det", "v": "v_det"})
    m = vis[["pose", "corner", "u", "v", "zenith_deg"]].merge(det, on=["pose", "corner"], how="left")
    m["du"] = m["u_det"] - m["u"]
    m["dv"] = m["v_det"] - m["v"]
    return m


def zenith_report(detected_df: pd.DataFrame, truth_df: pd.DataFrame, bin_deg: float = 10) -> pd.DataFrame:
    """One row per zenith bin that holds visible corners (see the module docstring)."""
    m = matched(detected_df, truth_df)
    edges = np.arange(0.0, max(180.0, float(m["zenith_deg"].max()) + bin_deg), bin_deg)
    m["bin"] = np.digitize(m["zenith_deg"], edges) - 1
    rows = []
    for b, g in m.groupby("bin"):
        hit = g.dropna(subset=["du", "dv"])
        du, dv = hit["du"].to_numpy(), hit["dv"].to_numpy()
        have = len(hit) > 0
        rows.append(dict(
            zenith_lo=edges[b], zenith_hi=edges[b] + bin_deg, visible=len(g), detected=len(hit),
            rate=len(hit) / len(g),
            rms_coord=np.sqrt(np.mean(du ** 2 + dv ** 2) / 2) if have else np.nan,
            rms_du=np.sqrt(np.mean(du ** 2)) if have else np.nan,
            rms_dv=np.sqrt(np.mean(dv ** 2)) if have else np.nan,
            bias_du=du.mean() if have else np.nan, bias_dv=dv.mean() if have else np.nan,
            max_err=np.hypot(du, dv).max() if have else np.nan,
            sigma_median=hit["sigma_px"].median() if have and "sigma_px" in hit else np.nan))
    return pd.DataFrame(rows, columns=REPORT_COLUMNS)


def plot_zenith_report(report: pd.DataFrame, path, title: str = "detector vs truth") -> None:
    """PNG: RMS per coordinate, |bias| and (right axis) detection rate per zenith bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mid = 0.5 * (report["zenith_lo"] + report["zenith_hi"])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(mid, report["rms_coord"], "o-", label="RMS per coordinate")
    ax.plot(mid, report["rms_du"], ".--", label="RMS du")
    ax.plot(mid, report["rms_dv"], ".--", label="RMS dv")
    ax.plot(mid, report["bias_du"].abs(), "x:", label="|bias du|")
    ax.plot(mid, report["bias_dv"].abs(), "+:", label="|bias dv|")
    if report["sigma_median"].notna().any():
        ax.plot(mid, report["sigma_median"], "s-", alpha=0.5, label="median reported sigma")
    ax.set_xlabel("true zenith angle (deg)")
    ax.set_ylabel("px")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.bar(mid, report["rate"], width=0.8 * (report["zenith_hi"] - report["zenith_lo"]), alpha=0.12,
            color="k", label="detection rate")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("detection rate of visible corners")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_zenith_report(report: pd.DataFrame, out_dir, title: str = "detector vs truth") -> Path:
    """out_dir/detect_zenith.csv and out_dir/detect_zenith.png."""
    out = Path(out_dir)
    write_table(report, out / "detect_zenith.csv")
    plot_zenith_report(report, out / "detect_zenith.png", title)
    return out
