"""The ablation report: figures and report.md from a sweep's results table (harness.sweep).

    write_ablation_report(out_dir, info, results_df) -> {"headline": [...], "crossings": [...], ...}

Every number comes from results.csv (one row per cell and seed). Means and sample standard
deviations are over seeds, per combination of the factors that vary in the sweep; they are
written as DIR/aggregate.csv. Figures (PNG beside the tables):

- rms_vs_<factor>.png: residual RMS per coordinate of each model against shift_scale,
  central_order, noise_px, n_poses, spp (those that vary), with the corner noise as a line;
- ray_error_vs_<factor>.png: p95 angular ray error of each model (after frame alignment);
- observability.png: the relative standard deviation of c2 and the pupil test's p-value
  against the distance spread (hi / lo), per pose mode, when those factors vary.

The shift at which the central model's error exceeds the detector noise: for each
combination of the other factors, the mean central residual RMS (per coordinate) against
shift_scale, linearly interpolated where it first rises above the noise level: the mean
corner_noise_px of the combination (results.csv: noise_px for corners = "truth", the Gaussian
sigma added per coordinate; for rendered corners the detector's RMS error against truth
combined with noise_px), or, where that is zero or unknown, the mean AME residual RMS (AME is
the truth's family, so its residual is the noise floor). When the central residual is already above the
noise at the smallest shift (the central polynomial cannot fit the two-region lens even
without a pupil shift) the crossing is reported as "<= smallest shift", and when it never
rises above it as "> largest shift". Note: a central fit's residual also sits below the
noise by the fitted fraction sqrt(1 - p/m) even when it fits perfectly.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib.ticker
import numpy as np
import pandas as pd

from common.atomic import atomic_write_text
from harness.sweep.factors import CONFIG_FACTORS, FACTORS as SWEEP_FACTORS
from reports import plots
from reports.plots import plt

# the sweep's factors (harness.sweep.factors), the lens first: a report tells lenses apart before anything else
FACTORS = ("lens", *(f for f in SWEEP_FACTORS if f != "lens"))
NUMERIC_X = ("shift_scale", "central_order", "noise_px", "n_poses", "spp")
MAX_LINES = 8
MAX_TABLE_ROWS = 60


def varying(df: pd.DataFrame, exclude=()) -> list[str]:
    """Factor columns with more than one level in the table (sweep order)."""
    return [f for f in FACTORS if f in df and f not in exclude and df[f].nunique(dropna=False) > 1]


def with_derived(df: pd.DataFrame, alpha: float = 0.01) -> pd.DataFrame:
    """Adds pupil_rejected (1.0 where the no-pupil test rejects at alpha, per cell)."""
    df = df.copy()
    if "pupil_test_p_value" in df:
        p = pd.to_numeric(df["pupil_test_p_value"], errors="coerce")
        df["pupil_rejected"] = np.where(p.notna(), (p < alpha).astype(float), np.nan)
    return df


def aggregate(df: pd.DataFrame) -> pd.DataFrame:
    """Mean, std and count over seeds per combination of the varying factors (numeric columns)."""
    df = with_derived(df)
    keys = varying(df)
    num = [c for c in df.columns if c not in FACTORS and c not in ("cell_id", "seed", "distance_spread", "distance_ranges_mm")
           and pd.api.types.is_numeric_dtype(df[c]) and not pd.api.types.is_bool_dtype(df[c])]
    if not len(df):
        return pd.DataFrame()
    g = df.groupby(keys, sort=False, dropna=False) if keys else df.groupby(np.zeros(len(df)), sort=False)
    mean = g[num].mean()
    std = g[num].std(ddof=1).add_suffix("_std")
    out = pd.concat([mean, std], axis=1)
    out.insert(0, "n_seeds", g.size())
    for col in ("distance_ranges_mm", "distance_spread"):
        if col in df:
            out.insert(0, col, g[col].first())
    return out.reset_index() if keys else out.reset_index(drop=True)


def _labels(df: pd.DataFrame, models) -> list[str]:
    return [m for m in models if f"rms_{m}" in df.columns]


# --- the crossing shift ---------------------------------------------------------------------------

def _interp_crossing(x: np.ndarray, y: np.ndarray, level: float):
    """(value, status): the first x where y rises above level, linear between the bracketing levels."""
    above = y > level
    if above[0]:
        return float(x[0]), "already above at the smallest shift"
    k = np.flatnonzero(above)
    if not k.size:
        return math.nan, "not reached"
    i = int(k[0])
    x0, x1, y0, y1 = x[i - 1], x[i], y[i - 1], y[i]
    return float(x0 + (level - y0) * (x1 - x0) / (y1 - y0)), "crossed"


def crossing_shifts(df: pd.DataFrame) -> list[dict]:
    """The shift scale where the mean central residual first exceeds the noise, per other-factor group."""
    if "shift_scale" not in df or df["shift_scale"].nunique() < 2 or "rms_central" not in df:
        return []
    others = varying(df, exclude=("shift_scale",))
    groups = df.groupby(others, sort=False, dropna=False) if others else [((), df)]
    out = []
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        m = g.groupby("shift_scale", sort=True)[["rms_central", "rms_ame"]].mean()
        noise = float(g["corner_noise_px"].mean()) if "corner_noise_px" in g else math.nan
        source = "corner noise"
        if not (np.isfinite(noise) and noise > 0):
            noise, source = float(m["rms_ame"].mean()), "mean AME residual"
        x, y = m.index.to_numpy(float), m["rms_central"].to_numpy(float)
        value, status = _interp_crossing(x, y, noise)
        out.append({**dict(zip(others, key)), "noise_level_px": noise, "noise_source": source,
                    "rms_central_at_min_shift": float(y[0]), "rms_central_at_max_shift": float(y[-1]),
                    "crossing_shift": value, "status": status,
                    "monotonic": bool(np.all(np.diff(y) > 0))})
    return out


# --- figures --------------------------------------------------------------------------------------

HUE_PRIORITY = ("lens", "central_order", "shift_scale", "pose_mode", "noise_px", "ame_variant", *CONFIG_FACTORS, "n_poses",
                "distance_mm")


def _line_groups(agg: pd.DataFrame, x: str, df: pd.DataFrame, per_group: int = 1, prefer=HUE_PRIORITY,
                 exclude=()):
    """(group columns, [(label, frame)]) for lines against x: the varying factors in `prefer` order,
    the last dropped (averaged over) until at most MAX_LINES lines remain."""
    others = varying(df, exclude=(x, *exclude))
    others.sort(key=lambda f: prefer.index(f) if f in prefer else len(prefer) + FACTORS.index(f))
    while others and agg.groupby(others, sort=False, dropna=False).ngroups * per_group > MAX_LINES:
        others = others[:-1]
    if not others:
        return others, [("", agg)]
    items = []
    for key, g in agg.groupby(others, sort=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        items.append((", ".join(f"{k}={v}" for k, v in zip(others, key)), g))
    return others, items


def _averaged_note(df, x, others, exclude=()) -> str:
    averaged = [f for f in varying(df, exclude=(x, *exclude)) if f not in others]
    return f"\n(mean over {', '.join(averaged)})" if averaged else ""


def _mean_over(agg: pd.DataFrame, x: str, cols: list) -> pd.DataFrame:
    """Mean (and root-mean-square of the per-cell std) over rows sharing x."""
    g = agg.groupby(x, sort=True)
    m = g[cols].mean()
    for c in cols:
        if f"{c}_std" in agg:
            m[f"{c}_std"] = np.sqrt(g[f"{c}_std"].apply(lambda s: np.nanmean(np.square(s)) if s.notna().any()
                                                         else np.nan))
    return m


def _hue(j: int):
    return plt.get_cmap("tab10")(j % 10)


def metric_vs(df: pd.DataFrame, agg: pd.DataFrame, x: str, metrics: dict, path, ylabel: str, title: str,
              hline=None, logy=False) -> str | None:
    """metrics: {column: model label}; one panel per model, one line per combination of the other
    varying factors (mean over seeds, error bars: std over seeds)."""
    metrics = {c: lb for c, lb in metrics.items() if c in agg}
    if not metrics:
        return None
    others, items = _line_groups(agg, x, df)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 4.6), sharey=True, squeeze=False)
    for ax, (col, lb) in zip(axes[0], metrics.items()):
        for j, (glabel, g) in enumerate(items):
            m = _mean_over(g, x, [col])
            err = m.get(f"{col}_std")
            ax.errorbar(m.index, m[col], yerr=None if err is None else err.fillna(0), marker="os^vD<>p"[j % 8], ms=4,
                        capsize=3, color=_hue(j), alpha=0.9, label=glabel or lb)
        if hline is not None:
            ax.axhline(hline[0], color="0.3", ls=":", lw=1, label=hline[1])
        if logy:
            ax.set_yscale("log")
        ax.set_title(lb, fontsize=10)
        ax.set_xlabel(x)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel(ylabel)
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(title + _averaged_note(df, x, others).replace("\n", " "), fontsize=10)
    fig.tight_layout()
    plots.save(fig, path)
    return Path(path).name


def observability_plot(df: pd.DataFrame, agg: pd.DataFrame, path) -> str | None:
    """1-sigma radial pupil shift at the edge, and how often the no-pupil model is rejected,
    against the distance spread, per pose mode."""
    if "pupil_std_r_o_edge_mm" not in agg or not ({"distance_mm", "pose_mode"} & set(varying(df))):
        return None
    prefer = ("pose_mode", "shift_scale", "noise_px", "n_poses")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    panels = [(axes[0], agg, "pupil_std_r_o_edge_mm", "std of the radial pupil shift at the edge [mm]", ()),
              (axes[1], agg[agg["shift_scale"] > 0] if "shift_scale" in agg else agg, "pupil_rejected",
               "fraction of seeds rejecting 'no pupil' (p < 0.01)", ())]
    notes = []
    for ax, a, col, ylabel, excl in panels:
        if col not in a or not len(a):
            continue
        others, items = _line_groups(a, "distance_spread", df, prefer=prefer, exclude=("distance_mm",))
        for j, (glabel, g) in enumerate(items):
            m = _mean_over(g, "distance_spread", [col])
            ax.plot(m.index, m[col], marker="os^vD<>p"[j % 8], label=glabel or "all", color=_hue(j),
                    ls="-" if "near_far" in glabel else "--")
        ax.set_ylabel(ylabel)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("distance spread: farthest / nearest board distance")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        notes.append(_averaged_note(df, "distance_spread", others, exclude=("distance_mm",)).strip())
    axes[0].set_yscale("log")
    axes[1].set_ylim(-0.05, 1.05)
    fig.suptitle("Pupil observability against the distance spread of the boards " + (notes[0] if notes else ""),
                 fontsize=10)
    fig.tight_layout()
    plots.save(fig, path)
    return Path(path).name


def figures(df: pd.DataFrame, agg: pd.DataFrame, out: Path, models, prefix: str = "") -> dict:
    """{caption: file} for every figure the table supports."""
    labels = _labels(df, models)
    figs = {}
    noise = df["corner_noise_px"].mean() if "corner_noise_px" in df else math.nan
    hline = (float(noise), f"corner noise {noise:.3g} px") if np.isfinite(noise) and noise > 0 else None
    for x in NUMERIC_X:
        if x not in varying(df):
            continue
        f = metric_vs(df, agg, x, {f"rms_{m}": m for m in labels}, out / f"{prefix}rms_vs_{x}.png",
                      "residual RMS per coordinate [px]", f"Residual RMS against {x}",
                      hline=None if x == "noise_px" else hline)
        if f:
            figs[f"Residual RMS against {x}"] = f
        f = metric_vs(df, agg, x, {f"angle_p95_deg_{m}": m for m in labels}, out / f"{prefix}ray_error_vs_{x}.png",
                      "ray angular error p95 [deg]", f"Ray error (p95 over the field) against {x}", logy=True)
        if f:
            figs[f"Ray error against {x}"] = f
    f = observability_plot(df, agg, out / f"{prefix}observability.png")
    if f:
        figs["Pupil observability against the distance spread"] = f
    return figs


# --- report.md ------------------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "nan" if not np.isfinite(v) else f"{v:.4g}"
    return str(v)


def md_table(df: pd.DataFrame, cols: list) -> list[str]:
    cols = [c for c in cols if c in df]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in df[cols].itertuples(index=False)]
    return lines


def _level(v) -> str:
    """A factor level as the sweep file reads (ranges as lo-hi, several joined by +)."""
    if isinstance(v, list):
        rs = v if v and isinstance(v[0], list) else [v]
        return "+".join(f"{r[0]:g}-{r[1]:g}" for r in rs)
    return f"{v:g}" if isinstance(v, float) else str(v)


def _crossing_text(c: dict) -> str:
    where = ", ".join(f"{k}={v}" for k, v in c.items() if k in FACTORS) or "all cells"
    lvl = f"{c['noise_level_px']:.3g} px ({c['noise_source']})"
    if c["status"] == "crossed":
        return f"{where}: central residual exceeds the noise {lvl} at shift scale {c['crossing_shift']:.3g}"
    if c["status"].startswith("already"):
        return (f"{where}: central residual already above the noise {lvl} at shift scale {c['crossing_shift']:g} "
                f"({c['rms_central_at_min_shift']:.3g} px): crossing <= {c['crossing_shift']:g}")
    return f"{where}: central residual stays below the noise {lvl} up to the largest shift ({c['rms_central_at_max_shift']:.3g} px)"


def part_section(part: dict, df: pd.DataFrame, agg: pd.DataFrame, crossings: list, figs: dict, models,
                 h: str = "##") -> list[str]:
    """The markdown of one part of the sweep (its factors, crossings, table, verdicts, figures)."""
    labels = _labels(df, models)
    L = [f"{h} Factors", ""]
    for k, v in part["factors"].items():
        L.append(f"- {k}: {', '.join(_level(x) for x in v)}")
    for k, v in part.get("constants", {}).items():
        L.append(f"- {k} = {_level(v)} (constant of this part)")
    L.append("")
    if crossings:
        L += [f"{h} Where the central model stops being good enough", "",
              "Shift scale (multiplier of the truth's b2, c2) at which the mean central residual RMS per "
              "coordinate first exceeds the corner noise (linear interpolation between sweep levels):", ""]
        L += [f"- {_crossing_text(c)}" for c in crossings]
        mono = [c for c in crossings if not c["monotonic"]]
        L += ["", f"The central residual grows strictly with the shift in {len(crossings) - len(mono)} of "
              f"{len(crossings)} groups.", ""]
    cols = varying(df) + ["n_seeds"] + [f"rms_{m}" for m in labels] + ["improvement_percent"] + \
        [f"angle_p95_deg_{m}" for m in labels] + [f"reproj_10m_p95_px_{m}" for m in labels] + \
        ["pupil_std_r_o_edge_mm", "pupil_rejected"]
    if len(agg):
        L += [f"{h} Results (mean over seeds)", "",
              "RMS per coordinate, sqrt(mean(du^2 + dv^2) / 2) px; ray error after best-fit frame alignment; "
              "pupil_std_r_o_edge_mm: AME's 1-sigma radial pupil shift at the edge; pupil_rejected: fraction of "
              "seeds where the no-pupil model is rejected at 1%. Every cell and seed in results.csv, means and "
              "stds in aggregate.csv.", ""]
        L += md_table(agg.head(MAX_TABLE_ROWS), cols)
        if len(agg) > MAX_TABLE_ROWS:
            L.append(f"\n({len(agg) - MAX_TABLE_ROWS} more rows in aggregate.csv)")
        L.append("")
    unconv = [f"{m}: {int((df[c] == False).sum())}" for m in labels  # noqa: E712
              if (c := f"fit_converged_{m}") in df and (df[c] == False).any()]  # noqa: E712
    if unconv:
        L += [f"Fits that stopped on their iteration budget (kept, fit_converged_<model> = false): "
              f"{', '.join(unconv)} of {len(df)} rows.", ""]
    if "pupil_verdict" in df and df["pupil_verdict"].notna().any():
        L += [f"{h} Pupil verdicts", ""]
        keys = varying(df)
        groups = df.groupby(keys, sort=False, dropna=False) if keys else [((), df)]
        for key, g in groups:
            key = key if isinstance(key, tuple) else (key,)
            counts = ", ".join(f"{k} x{n}" for k, n in g["pupil_verdict"].value_counts().sort_index().items())
            L.append(f"- {', '.join(f'{k}={v}' for k, v in zip(keys, key)) or 'all cells'}: {counts}")
        L.append("")
    if figs:
        L += [f"{h} Figures", ""]
        for cap, f in figs.items():
            L += [f"**{cap}**", "", f"![{cap}]({f})", ""]
    return L


def headline(crossings: list, n_done: int, info: dict) -> list[str]:
    out = [f"{n_done}/{info['n_cells']} cells finished, {len(info['failed'])} failed"]
    out += [(f"[{c['part']}] " if len(info["parts"]) > 1 else "") + _crossing_text(c) for c in crossings]
    return out


def write_ablation_report(out_dir, info: dict, df: pd.DataFrame) -> dict:
    """aggregate.csv, crossing.csv, the figures and report.md, per part; returns the key numbers."""
    out = Path(out_dir)
    multi = len(info["parts"]) > 1
    L = [f"# Ablation: {info['name']}", ""]
    if info.get("description"):
        L += [info["description"], ""]
    n_done = df["cell_id"].nunique() if len(df) else 0
    L += [f"Sweep file: `{info['path']}`. {n_done} of {info['n_cells']} cells finished "
          f"({len(info['failed'])} failed), seeds {info['seeds']}.", ""]
    if info["constants"]:
        L += ["Constants of the whole sweep: " + ", ".join(f"{k} = {_level(v)}" for k, v in info["constants"].items())
              + ".", ""]
    aggs, crossings, figs_all = [], [], []
    for part in info["parts"]:
        sub = df[df["part"] == part["name"]] if len(df) else df
        agg = aggregate(sub)
        cr = crossing_shifts(sub) if len(sub) else []
        prefix = f"{part['name']}_" if multi else ""
        figs = figures(sub, agg, out, info.get("models", []), prefix) if len(sub) else {}
        if multi:
            L += [f"## Part: {part['name']} ({len(sub)} of {part['n_cells']} cells)", ""]
        L += part_section(part, sub, agg, cr, figs, info.get("models", []), "###" if multi else "##")
        aggs.append(agg.assign(part=part["name"]) if len(agg) else agg)
        crossings += [{"part": part["name"], **c} for c in cr]
        figs_all += list(figs.values())
    if info["failed"]:
        L += ["## Failed cells", "", "Each has DIR/cells/<id>/error.txt; they are retried on the next run.", ""]
        L += [f"- {i}" for i in info["failed"]] + [""]
    agg_all = pd.concat([a for a in aggs if len(a)], ignore_index=True) if any(len(a) for a in aggs) else pd.DataFrame()
    if len(agg_all):
        agg_all = agg_all[["part"] + [c for c in agg_all.columns if c != "part"]]
    atomic_write_text(out / "aggregate.csv", agg_all.to_csv(index=False))
    atomic_write_text(out / "crossing.csv", pd.DataFrame(crossings).to_csv(index=False))
    atomic_write_text(out / "report.md", "\n".join(L) + "\n")
    return {"headline": headline(crossings, n_done, info), "crossings": crossings, "figures": figs_all}
