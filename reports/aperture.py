"""The aperture-bias study's tables and figures (issue 17 part 3; benchmarks/bench_aperture_study.py).

Input: one row per detected corner (corner_errors): the configuration (tag, f-number; "chief"
= the chief-ray render, the stop's limit), the detection mode (blind / seeded), the board's
distance class, the chief-ray truth (u, v, zenith) and the detected-minus-truth error (du, dv)
split into its radial part e_r (along the truth's direction from the optical centre: + away
from the centre) and tangential part e_t (+ counter-clockwise in pixel coordinates).

Bias against noise, per 10-degree zenith bin (bin_table): the lens is rotationally symmetric, so
an aperture bias is radial and the same at every azimuth: the bin's mean e_r is the bias (with
its standard error sd_r / sqrt(n)), its mean e_t must vanish (a check), and the spread about the
means (sd_r, sd_t) is what varies from corner to corner: render noise, the detector's own
scatter, and the bias's change across the bin and with the board's tilt. bias_share =
(bias_r^2 + bias_t^2) / mean(du^2 + dv^2) is the part of the mean square error that the bin's
mean error vector makes (the rest is the spread: mean(du^2 + dv^2) = bias_r^2 + bias_t^2 +
var(e_r) + var(e_t)). vs_chief: the same corner's error minus its error in the chief-ray render (same poses,
same seed): the aperture's own bias with the detector's common bias taken out.

predicted_r (when the study adds it): the bias the aperture's ray bundle predicts from ray geometry
alone (bundle_bias), beside the measured one in tables and plots (dashed).

Figures: bias against zenith (one panel per distance class, a line per f-number), the bias vector
field over the image (grid-cell means of (du, dv), arrows scaled), written as PNG beside CSV.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from reports.plots import plt, save

BIN_COLUMNS = ["tag", "f_number", "mode", "distance", "zenith_lo", "zenith_hi", "n", "bias_r", "sem_r", "bias_t",
               "sem_t", "sd_r", "sd_t", "rms_coord", "bias_share", "n_vs_chief", "vs_chief_r", "vs_chief_sem_r",
               "vs_chief_sd_r"]


def corner_errors(detected: pd.DataFrame, truth: pd.DataFrame, center, distance_of_pose=None) -> pd.DataFrame:
    """Detected corners matched to the chief-ray truth (pose, corner): du, dv, e_r, e_t, rho, zenith.

    truth: pose, corner, u, v, zenith_deg (the chief-ray projections); center: the optical centre (px).
    distance_of_pose: pose -> distance-class label (optional)."""
    t = truth[["pose", "corner", "u", "v", "zenith_deg"]]
    m = detected[["pose", "corner", "u", "v"]].rename(columns={"u": "u_det", "v": "v_det"}).merge(
        t, on=["pose", "corner"], how="inner")
    m["du"], m["dv"] = m["u_det"] - m["u"], m["v_det"] - m["v"]
    x, y = m["u"] - float(center[0]), m["v"] - float(center[1])
    rho = np.hypot(x, y)
    ok = rho > 1e-9
    cx, cy = np.where(ok, x / np.where(ok, rho, 1.0), np.nan), np.where(ok, y / np.where(ok, rho, 1.0), np.nan)
    m["rho_px"] = rho
    m["e_r"] = m["du"] * cx + m["dv"] * cy
    m["e_t"] = -m["du"] * cy + m["dv"] * cx
    if distance_of_pose is not None:
        m["distance"] = m["pose"].map(distance_of_pose)
    return m.reset_index(drop=True)


def with_chief_reference(errors: pd.DataFrame, chief: pd.DataFrame) -> pd.DataFrame:
    """errors plus d_r / d_t: each corner's e_r / e_t minus the same corner's in the chief-ray render
    (same mode; NaN where the chief render's detector missed it)."""
    ref = chief[["mode", "pose", "corner", "e_r", "e_t"]].rename(columns={"e_r": "e_r_chief", "e_t": "e_t_chief"})
    m = errors.drop(columns=[c for c in ("e_r_chief", "e_t_chief", "d_r", "d_t") if c in errors]).merge(
        ref, on=["mode", "pose", "corner"], how="left")
    m["d_r"], m["d_t"] = m["e_r"] - m["e_r_chief"], m["e_t"] - m["e_t_chief"]
    return m


def _sd(x):
    return float(np.std(x, ddof=1)) if len(x) > 1 else np.nan


def bin_table(errors: pd.DataFrame, bin_deg: float = 10.0, by_distance: bool = True) -> pd.DataFrame:
    """One row per (tag, mode, distance class or "all", zenith bin): the module docstring's figures."""
    e = errors.copy()
    e["zenith_lo"] = np.floor(e["zenith_deg"] / bin_deg) * bin_deg
    groups = [e.assign(distance="all")]
    if by_distance and "distance" in e:
        groups.append(e)
    rows = []
    for part in groups:
        for (tag, mode, dist, lo), g in part.groupby(["tag", "mode", "distance", "zenith_lo"], sort=True):
            n = len(g)
            er, et = g["e_r"].to_numpy(), g["e_t"].to_numpy()
            br, bt, sr, st = float(np.mean(er)), float(np.mean(et)), _sd(er), _sd(et)
            mse = float(np.mean(g["du"] ** 2 + g["dv"] ** 2))
            d = g["d_r"].dropna().to_numpy() if "d_r" in g else np.array([])
            rows.append(dict(
                tag=tag, f_number=g["f_number"].iloc[0], mode=mode, distance=dist, zenith_lo=lo,
                zenith_hi=lo + bin_deg, n=n, bias_r=br, sem_r=sr / np.sqrt(n) if n > 1 else np.nan, bias_t=bt,
                sem_t=st / np.sqrt(n) if n > 1 else np.nan, sd_r=sr, sd_t=st, rms_coord=float(np.sqrt(mse / 2)),
                bias_share=(br ** 2 + bt ** 2) / mse if mse > 0 else np.nan, n_vs_chief=len(d),
                vs_chief_r=float(np.mean(d)) if len(d) else np.nan,
                vs_chief_sem_r=_sd(d) / np.sqrt(len(d)) if len(d) > 1 else np.nan, vs_chief_sd_r=_sd(d)))
    return pd.DataFrame(rows, columns=BIN_COLUMNS)


def plot_bias_vs_zenith(bins: pd.DataFrame, path, mode: str = "seeded", column: str = "bias_r") -> list[Path]:
    """Radial bias (mean e_r, +- its standard error) against zenith: a panel per distance class, a
    line per configuration (f-number; chief = the stop's limit)."""
    b = bins[bins["mode"] == mode]
    dists = ["all"] + sorted(d for d in b["distance"].unique() if d != "all")
    fig, axes = plt.subplots(1, len(dists), figsize=(4.2 * len(dists), 3.8), sharey=True, squeeze=False)
    sem = {"bias_r": "sem_r", "bias_t": "sem_t", "vs_chief_r": "vs_chief_sem_r"}[column]
    # one colour and place per configuration in every figure: chief, then the f-numbers from the smallest
    # aperture down, then the others (the blur control), whichever of them this table has
    ap = sorted({float(f) for f in b["f_number"].dropna()}, reverse=True)
    rank = {t: (0 if t == "chief" else 1 + ap.index(float(f)) if pd.notna(f) else 1 + len(ap))
            for t, f in b.groupby("tag")["f_number"].first().items()}
    for ax, dist in zip(axes[0], dists):
        for tag, g in sorted(b[b["distance"] == dist].groupby("tag"), key=lambda tg: (rank[tg[0]], tg[0])):
            mid = 0.5 * (g["zenith_lo"] + g["zenith_hi"])
            i = rank[tag]
            line = ax.errorbar(mid + 0.6 * (i - 1.5), g[column], yerr=g[sem], marker="o", ms=3, lw=1.2, capsize=2,
                               label=tag, color=f"C{i}")
            if "predicted_r" in g and column != "bias_t" and g["predicted_r"].notna().any():
                ax.plot(mid, g["predicted_r"], ls="--", lw=1, color=line[0].get_color(),
                        label=f"{tag}: bundle centroid")
        ax.axhline(0, color="0.3", lw=0.6)
        ax.set_title(f"boards: {dist}", fontsize=9)
        ax.set_xlabel("chief-ray zenith (deg)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel({"bias_r": "radial bias: mean e_r (px, + outward)", "bias_t": "mean e_t (px)",
                           "vs_chief_r": "e_r minus the chief render's (px)"}[column])
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(f"{mode} corners minus the chief-ray truth, per 10-degree bin (+- standard error)", fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def bias_field(errors: pd.DataFrame, image_size, cells: int = 16, min_n: int = 3) -> pd.DataFrame:
    """Grid-cell means of (du, dv) over the image (cells along the longer side; cells with >= min_n corners)."""
    w, h = image_size
    step = max(w, h) / cells
    e = errors.assign(ci=np.floor(errors["u"] / step).astype(int), cj=np.floor(errors["v"] / step).astype(int))
    g = e.groupby(["ci", "cj"]).agg(n=("du", "size"), u=("u", "mean"), v=("v", "mean"), du=("du", "mean"),
                                   dv=("dv", "mean")).reset_index()
    return g[g["n"] >= min_n].reset_index(drop=True)


def plot_bias_field(fields: dict, image_size, center, path, title: str) -> list[Path]:
    """Quiver plots of bias_field tables (one panel per label), one arrow scale for all panels."""
    w, h = image_size
    n = len(fields)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.6), squeeze=False)
    peak = max([float(np.hypot(f["du"], f["dv"]).max()) for f in fields.values() if len(f)] + [1e-6])
    scale = 0.06 * max(w, h) / peak               # the longest arrow: 6 % of the image
    for ax, (label, f) in zip(axes[0], fields.items()):
        ax.quiver(f["u"], f["v"], f["du"] * scale, f["dv"] * scale, angles="xy", scale_units="xy", scale=1,
                  width=0.004, color="tab:blue")
        ax.plot(center[0], center[1], "k+")
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
    axes[0][0].quiver([0.06 * w], [0.05 * h], [peak * scale], [0.0], angles="xy", scale_units="xy", scale=1,
                      width=0.004, color="k")
    axes[0][0].text(0.06 * w, 0.10 * h, f"{peak:.3g} px", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def markdown_bins(bins: pd.DataFrame, mode: str, tags: list, distances: list) -> str:
    """A README-style table: per zenith bin, bias_r +- sem / sd_r per configuration and distance class."""
    b = bins[bins["mode"] == mode]
    cols = [(t, d) for t in tags for d in distances if len(b[(b["tag"] == t) & (b["distance"] == d)])]
    head = "| zenith (deg) | " + " | ".join(f"{t}, {d}" for t, d in cols) + " |"
    lines = [head, "|---|" + "---:|" * len(cols)]
    for lo in sorted(b["zenith_lo"].unique()):
        cells = []
        for t, d in cols:
            r = b[(b["tag"] == t) & (b["distance"] == d) & (b["zenith_lo"] == lo)]
            pred = r["predicted_r"].iloc[0] if len(r) and "predicted_r" in r else np.nan
            cells.append("" if not len(r) else
                         f"{r['bias_r'].iloc[0]:+.3f} +- {r['sem_r'].iloc[0]:.3f} / {r['sd_r'].iloc[0]:.3f} "
                         f"(n {int(r['n'].iloc[0])})" + ("" if np.isnan(pred) else f" [bundle {pred:+.3f}]"))
        hi = float(b.loc[b["zenith_lo"] == lo, "zenith_hi"].iloc[0])
        lines.append(f"| {lo:g}-{hi:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def decomposition(bins: pd.DataFrame) -> pd.DataFrame:
    """Per (tag, mode): the detection error's mean square split into the bins' mean error vectors (the
    bias, per distance class and zenith bin) and the spread about them, as RMS per coordinate:
    rms_coord^2 = bias_rms^2 + spread_rms^2 (spread_rms: noise and whatever varies inside a bin)."""
    fine = bins[bins["distance"] != "all"]
    if not len(fine):
        fine = bins
    rows = []
    for (tag, mode), g in fine.groupby(["tag", "mode"], sort=False):
        n = g["n"].to_numpy(float)
        ms = float(np.sum(n * 2 * g["rms_coord"] ** 2) / (2 * n.sum()))
        mb = float(np.sum(n * (g["bias_r"] ** 2 + g["bias_t"] ** 2)) / (2 * n.sum()))
        d = g.dropna(subset=["vs_chief_r"])
        rows.append(dict(tag=tag, mode=mode, n=int(n.sum()), rms_coord=np.sqrt(ms), bias_rms=np.sqrt(mb),
                         spread_rms=np.sqrt(max(ms - mb, 0.0)),
                         vs_chief_rms=float(np.sqrt(np.sum(d["n_vs_chief"] * d["vs_chief_r"] ** 2) /
                                                    (2 * d["n_vs_chief"].sum()))) if len(d) else np.nan))
    return pd.DataFrame(rows)


def bundle_bias(lens, chief, zen_deg, distance_mm, k: int = 64) -> np.ndarray:
    """The corner bias the aperture's ray bundle predicts (radial, px, + outward), per zenith: for the
    pixel the chief ray of an object point X (distance_mm away, azimuth 0) lands on, the bundle of
    that pixel's aperture rays (a k x k grid over the pupil samples, weighted by their radiometric
    weight) crosses the plane through X normal to the line of sight at a weighted centroid c; the
    image of a corner at X then sits where the bundle is centred on X, -(project(c) - project(X))
    to first order. A second path to the bias: ray geometry alone, no render, no detector."""
    g = (np.arange(k) + 0.5) / k
    s1, s2 = (a.ravel() for a in np.meshgrid(g, g))
    out = []
    for z in np.radians(np.asarray(zen_deg, dtype=np.float64)):
        n = np.array([np.sin(z), 0.0, np.cos(z)])
        X = distance_mm * n
        q, ok = chief.project(X[None])
        if not ok[0]:
            out.append(np.nan)
            continue
        ox, oy, oz, dx, dy, dz, w = lens.aperture_rays(np.full(s1.size, q[0, 0]), np.full(s1.size, q[0, 1]), s1, s2)
        o, d, w = np.stack([ox, oy, oz], -1), np.stack([dx, dy, dz], -1), np.asarray(w, dtype=np.float64)
        keep = (w > 0) & (np.abs(d @ n) > 1e-9)
        P = o[keep] + (((X - o[keep]) @ n) / (d[keep] @ n))[:, None] * d[keep]
        c = (w[keep, None] * P).sum(0) / w[keep].sum()
        qc, okc = chief.project(c[None])
        r = (q[0] - chief.center) / max(float(np.hypot(*(q[0] - chief.center))), 1e-12)
        out.append(float(-(qc[0] - q[0]) @ r) if okc[0] else np.nan)
    return np.array(out)


def markdown_summary(bins: pd.DataFrame, models: pd.DataFrame, tags: list, modes: list, zenith_lo: float = 100.0) -> str:
    """The README table: a column per configuration; the radial bias (mean e_r +- its standard error,
    all boards) in the zenith bin from zenith_lo per detection mode, then per model and corner source
    the residual inside / beyond 90 deg, the ray error p95 over the calibrated field and (non-central
    models) the fitted pupil curve's largest error against the traced pupil."""
    def fmt(v, spec):
        return "" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, spec)

    lines = ["| | " + " | ".join(tags) + " |", "|---|" + "---|" * len(tags)]
    b = bins[(bins["distance"] == "all") & (bins["zenith_lo"] == zenith_lo)]
    hi = zenith_lo + (float(b["zenith_hi"].iloc[0] - b["zenith_lo"].iloc[0]) if len(b) else 10.0)
    for mode in modes:
        cells = []
        for t in tags:
            r = b[(b["tag"] == t) & (b["mode"] == mode)]
            cells.append("" if not len(r) else f"{r['bias_r'].iloc[0]:+.3f} +- {fmt(r['sem_r'].iloc[0], '.3f')} "
                                               f"(n {int(r['n'].iloc[0])})")
        lines.append(f"| {mode}: radial bias {zenith_lo:g}-{hi:g} deg, px | " + " | ".join(cells) + " |")
    if not len(models) or "corners" not in models:
        return "\n".join(lines) + "\n"
    m = models.dropna(subset=["corners"])
    rows = [("residual inside / beyond 90 deg, px", lambda r: f"{fmt(r.get('rms_coord_in90_px'), '.3f')} / "
             f"{fmt(r.get('rms_coord_out90_px'), '.3f')}"),
            ("ray p95 in the field, deg", lambda r: fmt(r.get("ray_p95_field_deg"), ".3g")),
            ("pupil curve, largest error, mm", lambda r: fmt(r.get("pupil_max_diff_mm"), ".2f"))]
    for model in m["model"].unique():
        for src in [s for s in modes if s in set(m["corners"])]:
            g = m[(m["model"] == model) & (m["corners"] == src)]
            for label, cell in rows:
                vals = [cell(g[g["tag"] == t].iloc[0].to_dict()) if (g["tag"] == t).any() else "" for t in tags]
                if any(v.strip(" /") for v in vals):
                    lines.append(f"| {model} on {src} corners: {label} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
