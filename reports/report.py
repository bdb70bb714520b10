"""The synthetic-bench report: summary.json, a Table-1-like table and report.md on one page.

    write_report(out_dir, truth=L, results={"ocam": "ocam.toml", "ame": "ame.toml"},
                 held_out=corners_df, timings={...}, versions={...}) -> summary dict

A result is a calibration result file (read by calib.read_result) or an already loaded
(lens, poses, residuals) triple. Every number in report.md comes from summary.json, and
the interpretation sentences are generated from those numbers.

summary.json keys: truth, models, central_label, ame_label, rms_convention, rms_central,
rms_ame (per coordinate), rms_point_central, rms_point_ame, improvement_percent,
split_zenith_deg, regions {label: {NF, HF, all}}, table1 {label: {mean_norm, sd_x, sd_y, ...}},
ray_error {label: {angle_p50_deg, angle_p95_deg, angle_max_deg, angle_hf_max_deg, reproj_1m_p95_px,
reproj_10m_p95_px, ray_dist_p95_mm, alignment, ...}}, held_out, params, fit, pupil (c2, std_c2,
b2, std_b2, r_o_edge_mm, test_p_value, fit_limit, model_limited, search_bound, verdict, verdict_text, ...),
fit_limit {label: calib.pupil.fit_limit: the residual against the detector's sigma_px}, timings, versions,
interpretation (the sentences). NaN is written as null.

Table 1 follows the paper (Simioni et al. 2024, Table 1 and Sec. 4.2): "Average [px]" is
the mean residual norm mean(|d|) (OCamCalib's average reprojection error), "SD x" and
"SD y" are the sample standard deviations of the x (u, column) and y (v, row) residual
components. Both RMS conventions of SPEC 7 are given beside them, named.

Pupil observability (issue 8): the one verdict of calib.pupil (its figures, test and
thresholds), computed from the result lens and its [fit], scored against the truth's terms.
"""
from __future__ import annotations

import math
import platform
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd

from calib.pupil import (PUPIL, PupilThresholds, fit_limit, fit_limit_text, pupil_figures, pupil_test,
                         search_bound_text, verdict_record)
from common.atomic import atomic_write_text
from common.jsonfile import write_json

from . import CompareError, plots
from .compare import compare, load_result, resolve_truth
from .stats import DEFAULT_BIN_DEG, DEFAULT_GRID, fit_std, pupil_curves, radial_curves, split_zenith
from .write import write_csv, write_tables

REPORT_FILES = ("summary.json", "report.md", "table1.csv", "table1.md")


# --- pupil observability -------------------------------------------------------------------------

def pupil_observability(lens, truth=None, th: PupilThresholds = PupilThresholds(), residuals=None) -> dict | None:
    """The pupil verdict record of a result with pupil terms (calib.pupil), scored against the truth.

    residuals: the fit's residual table; with the detector's sigma_px in it, a model-limited fit
    (calib.pupil.fit_limit) gets the verdict that the nested test does not apply."""
    if not lens.has_pupil:
        return None
    fit = getattr(lens, "fit", None) or {}
    record = fit.get("pupil") if isinstance(fit.get("pupil"), dict) else {}
    # "the edge": the calibrator's (the outermost observed radius) when it gives one, else the image circle
    figures = pupil_figures(lens, fit_std(lens), record.get("edge_rho_px"))
    out = verdict_record(figures, pupil_test(fit, figures), th, fit_limit(residuals), search_bound_text(fit))
    tail = {k: out.pop(k) for k in ("verdict", "verdict_text")}
    corr = {k: v for k, v in record.items() if k.startswith("corr")}
    if corr:
        out["correlations"] = corr
    if isinstance(fit.get("verdict"), str):
        out["calibrator_verdict"] = fit["verdict"]
    if truth is not None and hasattr(truth, "meridian"):
        edge = figures["edge_rho_px"]
        out["truth_r_o_edge_mm"] = float(truth.meridian(np.array([min(edge, truth.rho_max)]))[0][0])
        if truth.has_pupil:
            tp = pupil_figures(truth, {}, edge)
            out["truth_c2"], out["truth_b2"] = tp["c2"], tp["b2"]
            s_c2, s_b2 = figures["std_c2"], figures["std_b2"]
            out["z_c2"] = (figures["c2"] - tp["c2"]) / s_c2 if s_c2 > 0 else math.nan
            out["z_b2"] = (figures["b2"] - tp["b2"]) / s_b2 if s_b2 > 0 else math.nan
    return out | tail


# --- inputs ------------------------------------------------------------------------------------

def _as_result(r):
    """(lens, poses, residuals) from a result path or an already loaded triple."""
    if isinstance(r, (str, Path)):
        return load_result(r)
    if isinstance(r, (tuple, list)) and len(r) == 3:
        return tuple(r)
    raise CompareError(f"a result must be a result file or a (lens, poses, residuals) triple, got {type(r).__name__}")


def _held_out_for(held_out, label):
    if held_out is None:
        return None
    if isinstance(held_out, dict):
        held_out = held_out.get(label)
    if isinstance(held_out, (str, Path)):
        from common.tables import read_corners

        return read_corners(held_out)
    return held_out


def default_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("hhcal", "numpy", "scipy", "pandas", "matplotlib", "mitsuba", "opencv-python-headless"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


# --- tables --------------------------------------------------------------------------------------

def table1(comparisons: dict, ame_label: str | None) -> pd.DataFrame:
    """The paper's Table 1: AME parameters beside truth (with std), residual statistics per model.

    Rows of kind "param" (AME recovered, std, truth, z) then rows of kind "residual" with one
    column per model: mean residual norm, SD x, SD y, RMS per coordinate, RMS per point, n.
    """
    rows = []
    if ame_label is not None:
        c = comparisons[ame_label]
        std = fit_std(c.lens)
        truth_vals = c.truth.param_dict() if c.params is not None else {}
        for name, val in c.lens.param_dict().items():
            s = float(std[name]) if name in std else np.nan
            tv = truth_vals.get(name, np.nan)
            rows.append({"kind": "param", "name": name, "truth": tv, "ame": val, "std": s,
                         "z": (val - tv) / s if s > 0 and np.isfinite(tv) else np.nan})
    stats = {k: c.stats for k, c in comparisons.items() if c.stats}
    names = [("mean_norm", "Average |d| [px]"), ("sd_x", "SD x (du) [px]"), ("sd_y", "SD y (dv) [px]"),
             ("rms_coord", "RMS per coordinate [px]"), ("rms_point", "RMS per point [px]"), ("n", "corners")]
    for key, title in names:
        rows.append({"kind": "residual", "name": title, "key": key, **{k: s[key] for k, s in stats.items()}})
    return pd.DataFrame(rows)


def _fmt(x, spec="{:.4g}") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return spec.format(float(x))
    return str(x)


def markdown_table(df: pd.DataFrame, cols=None, headers=None) -> str:
    cols = list(cols or df.columns)
    cell = lambda x: str(x).replace("|", "\\|")  # noqa: E731  (a literal | would split the cell)
    lines = ["| " + " | ".join(cell(h) for h in (headers or cols)) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(cell(_fmt(r.get(c))) for c in cols) + " |")
    return "\n".join(lines)


def table1_markdown(t1: pd.DataFrame, labels) -> str:
    p = t1[t1.kind == "param"]
    r = t1[t1.kind == "residual"]
    parts = []
    if len(p):
        parts.append(markdown_table(p, ["name", "truth", "ame", "std", "z"],
                                    ["parameter", "truth", "AME recovered", "std", "z = (AME - truth) / std"]))
    parts.append(markdown_table(r, ["name"] + [lb for lb in labels if lb in r.columns],
                                ["statistic"] + [lb for lb in labels if lb in r.columns]))
    return "\n\n".join(parts)


# --- summary and interpretation --------------------------------------------------------------------

def _role_labels(comparisons: dict):
    """The central result and the one with pupil terms (AME) that the summary sets against each other."""
    central = next((k for k, c in comparisons.items() if not c.lens.has_pupil and c.lens.central), None)
    # the pupil group of AME's form (the terms calib.pupil's figures read, PUPIL); an axial result
    # (pupil z1..zK) carries its own verdict in its [fit] table (calib.fit.axial) and has no such figures
    ame = next((k for k, c in comparisons.items()
                if c.lens.has_pupil and set(c.lens.param_names[c.lens.param_groups()["pupil"]]) == set(PUPIL)), None)
    return central, ame


def _ray_summary(c, split_deg) -> dict:
    s = c.ray.summary()
    px = c.ray.pixels
    if split_deg is not None:
        for region, m in (("nf", px.zenith_deg < split_deg), ("hf", px.zenith_deg >= split_deg)):
            s[f"angle_{region}_max_deg"] = float(px.angle_deg[m].max()) if m.any() else math.nan
            s[f"angle_{region}_p95_deg"] = float(px.angle_deg[m].quantile(0.95)) if m.any() else math.nan
    return s


def build_summary(comparisons: dict, truth, split_deg, pupil, timings, versions) -> dict:
    central, ame = _role_labels(comparisons)
    stat = lambda lb, k: comparisons[lb].stats.get(k, math.nan) if lb and comparisons[lb].stats else math.nan  # noqa: E731
    s = {"truth": {"name": truth.name, "model": truth.model_name, "image_size": list(truth.image_size),
                   "central": bool(truth.central)},
         "models": {k: c.lens.model_name for k, c in comparisons.items()},
         "central_label": central, "ame_label": ame,
         "rms_convention": "rms_central / rms_ame: per coordinate, sqrt(mean(du^2 + dv^2) / 2) px; "
                           "rms_point_*: per point, sqrt(mean(du^2 + dv^2)) px",
         "rms_central": stat(central, "rms_coord"), "rms_ame": stat(ame, "rms_coord"),
         "rms_point_central": stat(central, "rms_point"), "rms_point_ame": stat(ame, "rms_point")}
    rc, ra = s["rms_central"], s["rms_ame"]
    s["improvement_percent"] = 100.0 * (rc - ra) / rc if np.isfinite(rc) and np.isfinite(ra) and rc > 0 else math.nan
    s["split_zenith_deg"] = split_deg
    s["regions"] = {k: c.region_dict() for k, c in comparisons.items() if c.regions is not None}
    s["table1"] = {k: {m: c.stats[m] for m in ("mean_norm", "sd_x", "sd_y", "rms_coord", "rms_point", "n")}
                   for k, c in comparisons.items() if c.stats}
    s["ray_error"] = {k: _ray_summary(c, split_deg) for k, c in comparisons.items()}
    s["held_out"] = {k: c.held_out for k, c in comparisons.items() if c.held_out is not None}
    s["params"] = {k: c.summary()["params"] for k, c in comparisons.items() if c.params is not None}
    s["fit"] = {k: {kk: v for kk, v in (c.lens.fit or {}).items() if not isinstance(v, dict)}
                for k, c in comparisons.items() if getattr(c.lens, "fit", None)}
    s["fit_limit"] = {k: lim for k, c in comparisons.items() if (lim := fit_limit(c.residuals)) is not None}
    s["pupil"] = pupil
    s["timings"] = dict(timings or {})
    s["versions"] = dict(versions) if versions else default_versions()
    s["interpretation"] = interpret(s, {k: list(c.lens.config()) for k, c in comparisons.items()})
    return s


def interpret(s: dict, config_names: dict | None = None) -> list[str]:
    """Short sentences generated from the summary numbers (config_names: {label: the model's
    configuration values, model.config()}, whose recovered value is judged apart)."""
    config_names = config_names or {}
    out = []
    central, ame = s["central_label"], s["ame_label"]
    if central and ame and np.isfinite(s["improvement_percent"]):
        pct = s["improvement_percent"]
        verb = "lowers" if pct >= 0 else "raises"
        out.append(f"AME {verb} the residual RMS by {abs(pct):.1f}% against the central model {central} "
                   f"({s['rms_central']:.4g} -> {s['rms_ame']:.4g} px per coordinate).")
    split = s["split_zenith_deg"]
    if split is not None and central and ame and central in s["regions"] and ame in s["regions"]:
        rc, ra = s["regions"][central], s["regions"][ame]
        out.append(f"Beyond the NF/HF boundary (zenith >= {split:.1f} deg) the RMS is {rc['HF']['rms_coord']:.4g} px "
                   f"({central}) vs {ra['HF']['rms_coord']:.4g} px (AME); inside it {rc['NF']['rms_coord']:.4g} vs "
                   f"{ra['NF']['rms_coord']:.4g} px.")
    for k, r in s["ray_error"].items():
        if split is not None and np.isfinite(r.get("angle_hf_max_deg", math.nan)):
            out.append(f"The {k} model's rays are off by up to {r['angle_hf_max_deg']:.3g} deg beyond {split:.1f} deg "
                       f"zenith (up to {r['angle_nf_max_deg']:.3g} deg inside; p95 over the field "
                       f"{r['angle_p95_deg']:.3g} deg); truth points at 1 m reproject within {r['reproj_1m_p95_px']:.3g} px "
                       f"(p95), at 10 m within {r['reproj_10m_p95_px']:.3g} px.")
        else:
            out.append(f"The {k} model's rays are off by up to {r['angle_max_deg']:.3g} deg (p95 {r['angle_p95_deg']:.3g} deg); "
                       f"truth points at 1 m reproject within {r['reproj_1m_p95_px']:.3g} px (p95).")
    for k, r in s["ray_error"].items():
        f = r.get("field_deg")
        if f is not None and np.isfinite(f):
            out.append(f"Inside the calibrated field of {k} (to {f:.1f} deg zenith, where 99% of its fitted corners lie) "
                       f"the ray error p95 is {r['angle_field_p95_deg']:.3g} deg and truth points at 1 m / 10 m "
                       f"reproject within {r['reproj_1m_field_p95_px']:.3g} / {r['reproj_10m_field_p95_px']:.3g} px "
                       f"(p95); beyond it the model extrapolates.")
    for k, h in s["held_out"].items():
        out.append(f"On held-out poses (intrinsics fixed, poses re-fitted) {k} reprojects with "
                   f"{h['rms_coord']:.4g} px RMS per coordinate over {h['n']} corners.")
    for k, params in s["params"].items():
        zs = {p: v["z"] for p, v in params.items() if v["z"] is not None and np.isfinite(v["z"])}
        if zs:
            worst = max(zs, key=lambda p: abs(zs[p]))
            within = sum(abs(z) <= 3 for z in zs.values())
            out.append(f"{k}: {within} of {len(zs)} parameters with a reported std lie within 3 std of truth "
                       f"(largest |z| = {abs(zs[worst]):.2f}, {worst}).")
            for name in config_names.get(k, ()):
                c = params.get(name)
                if c and c.get("z") is not None and np.isfinite(c["z"]) and abs(c["z"]) > 3:
                    out.append(f"{k}: {name} came back at {c['recovered']:.4g} (truth {c['truth']:.4g}); coefficients "
                               f"defined relative to each lens's own {name} are not comparable, so compare the curves "
                               f"(radial_curves.png, pupil.png), not those coefficients.")
    for k, lim in s.get("fit_limit", {}).items():
        out.append(f"{k}: {fit_limit_text(lim)}.")
    if s["pupil"]:
        out.append(f"Pupil: {s['pupil']['verdict_text']}.")
    return out


# --- report.md ---------------------------------------------------------------------------------

def _figures(comparisons: dict, out: Path, split_deg) -> dict:
    """The combined figures (every model on the same axes); returns {caption: file name}."""
    figs = {}
    res = {k: c.residuals for k, c in comparisons.items() if c.residuals is not None}
    any_c = next(iter(comparisons.values()))
    if res:
        plots.residuals_vs_zenith(res, out / "residuals_vs_zenith.png", split_deg)
        figs["Residuals du, dv against zenith (paper Fig. 6a / 9a)"] = "residuals_vs_zenith.png"
        plots.residuals_on_sensor(res, any_c.truth.image_size, out / "residuals_sensor.png")
        figs["Residual size on the sensor plane (paper Fig. 6b / 9b)"] = "residuals_sensor.png"
    curves = radial_curves({"truth": any_c.truth, **{k: c.lens for k, c in comparisons.items()}})
    write_csv(curves, out / "radial_curves.csv")
    plots.radial_curves(curves, out / "radial_curves.png")
    figs["Zenith and IFOV against rho, truth beside the models (paper Fig. 8 / 11)"] = "radial_curves.png"
    bins = {k: c.ray.bins for k, c in comparisons.items()}
    plots.ray_error_vs_zenith(bins, out / "ray_error_vs_zenith.png", split_deg)
    figs["Ray angular error against zenith, after frame alignment"] = "ray_error_vs_zenith.png"
    plots.reprojection_error(bins, out / "reproj_error_vs_zenith.png", split_deg)
    figs["Reprojection error of truth points at 1 m and 10 m"] = "reproj_error_vs_zenith.png"
    for k, c in comparisons.items():
        plots.error_map(c.ray, out / f"{k}_ray_error_map.png", title=f"{k}: ray angular error [deg]")
        figs[f"{k}: ray angular error over the sensor"] = f"{k}_ray_error_map.png"
    return figs


def _ray_table(s: dict) -> str:
    rows = []
    for k, r in s["ray_error"].items():
        rows.append({"model": k, **r})
    df = pd.DataFrame(rows)
    cols = ["model", "alignment", "angle_p50_deg", "angle_p95_deg", "angle_max_deg", "angle_hf_max_deg",
            "reproj_1m_p95_px", "reproj_10m_p95_px", "ray_dist_p95_mm"]
    cols = [c for c in cols if c in df.columns]
    return markdown_table(df, cols, [c.replace("_", " ") for c in cols])


def _region_table(s: dict) -> str:
    rows = [{"model": k, "region": reg, **v} for k, regs in s["regions"].items() for reg, v in regs.items()]
    if not rows:
        return "(no residuals)"
    return markdown_table(pd.DataFrame(rows), ["model", "region", "n", "rms_coord", "rms_point", "mean_norm"],
                          ["model", "region", "corners", "RMS per coordinate [px]", "RMS per point [px]", "mean |d| [px]"])


def _pupil_section(p: dict | None, has_fig: bool) -> list[str]:
    if not p:
        return ["No AME result: no pupil figures."]
    lines = [f"**Verdict: {p['verdict_text']}**", ""]
    rows = [("c2 [mm/px^2]", p["c2"], p["std_c2"], p.get("truth_c2"), p.get("z_c2")),
            ("b2 [mm/px^2]", p["b2"], p["std_b2"], p.get("truth_b2"), p.get("z_b2")),
            (f"r_o at the edge (rho = {p['edge_rho_px']:.1f} px) [mm]", p["r_o_edge_mm"], p["std_r_o_edge_mm"],
             p.get("truth_r_o_edge_mm"), None),
            ("z_o - z_a at the edge [mm]", p["z_o_edge_mm"], p["std_z_o_edge_mm"], None, None)]
    df = pd.DataFrame(rows, columns=["quantity", "recovered", "std", "truth", "z"])
    lines += [markdown_table(df), ""]
    lines.append(f"Test for the pupil terms: {p['test_test']} (source: {p['test_source']}), statistic "
                 f"{_fmt(p['test_statistic'])}, p = {_fmt(p['test_p_value'])}; thresholds: alpha = "
                 f"{p['thresholds']['alpha']:g}, relative std of c2 <= {p['thresholds']['max_rel_std']:g}, "
                 f"3-sigma edge bound <= {p['thresholds']['min_shift_mm']:g} mm for a 'central' finding.")
    lines.append("")
    if p.get("fit_limit"):
        lim = p["fit_limit"]
        lines += [f"Does the fit reach the noise? {fit_limit_text(lim)}; rule: {lim['rule']} (then the nested "
                  "test does not apply and the verdict says so).", ""]
    if p.get("test_rms_no_pupil") is not None:
        lines.append(f"RMS without the pupil terms: {_fmt(p['test_rms_no_pupil'])} px.")
    if "corr_b2_c2" in p.get("correlations", {}):
        cc = p["correlations"].get("corr_c2", {})
        worst = max(cc, key=lambda k: abs(cc[k])) if cc else None
        lines.append(f"Correlation b2-c2: {p['correlations']['corr_b2_c2']:.3f}"
                     + (f"; strongest correlation of c2 with the polynomial: {worst} ({cc[worst]:.3f})." if worst else "."))
    if p.get("calibrator_verdict") and p["calibrator_verdict"] != p["verdict_text"]:   # other thresholds
        lines.append(f"The calibrator's own verdict: {p['calibrator_verdict']}.")
    if has_fig:
        lines += ["", "![pupil shift](pupil.png)"]
    for key, png in p.items():            # the calibrator's search of each configuration value
        if key.endswith("_curve_png"):
            lines += ["", f"![{key[:-len('_curve_png')]} search]({png})"]
    return lines


def render_markdown(s: dict, t1_md: str, figs: dict, has_pupil_fig: bool) -> str:
    t = s["truth"]
    L = [f"# hhcal report: {', '.join(f'{k} ({v})' for k, v in s['models'].items())} against truth "
         f"{t['name'] or t['model']} ({t['model']}, {t['image_size'][0]}x{t['image_size'][1]} px)", "",
         "## What the numbers say", ""]
    L += [f"- {x}" for x in s["interpretation"]]
    L += ["", "## Table 1 (paper layout)", "",
          "Average = mean residual norm; SD x, SD y = sample standard deviations of du (columns) and dv (rows); "
          "RMS conventions as in SPEC 7.", "", t1_md, ""]
    split = s["split_zenith_deg"]
    L += ["## Residuals by region", "",
          (f"NF: true zenith < {split:.2f} deg (the AME rho_s), HF beyond." if split is not None else ""), "",
          _region_table(s), "", "## Ray error against truth", "",
          "Angles after the best-fit frame alignment (rotation for central pairs, rigid otherwise); reprojection "
          "of truth points at 1 m and 10 m along the true rays; ray distance from the true pupil point to the "
          "recovered ray.", "", _ray_table(s), ""]
    if s["held_out"]:
        df = pd.DataFrame([{"model": k, **v} for k, v in s["held_out"].items()])
        L += ["## Held-out poses", "", markdown_table(df, ["model", "n_poses", "n", "rms_coord", "rms_point"],
                                                        ["model", "poses", "corners", "RMS per coordinate", "RMS per point"]), ""]
    L += ["## Pupil observability", ""] + _pupil_section(s["pupil"], has_pupil_fig) + ["", "## Figures", ""]
    for cap, f in figs.items():
        L += [f"**{cap}**", "", f"![{cap}]({f})", ""]
    L += ["## Timings and versions", ""]
    L += [f"- {k}: {_fmt(v)} s" for k, v in s["timings"].items()] or ["- (no timings given)"]
    L += [f"- {k} {v}" for k, v in s["versions"].items()]
    return "\n".join(L) + "\n"


def write_report(out_dir, *, truth, results: dict, held_out=None, timings=None, versions=None,
                 grid: int = DEFAULT_GRID, bin_deg: float = DEFAULT_BIN_DEG, split_zenith_deg=None,
                 thresholds: PupilThresholds = PupilThresholds(), progress=None) -> dict:
    """Compare every result with the truth and write summary.json, table1, report.md, figures, CSVs."""
    if not results:
        raise CompareError("write_report needs at least one result")
    truth = resolve_truth(truth)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    loaded = {k: _as_result(r) for k, r in results.items()}
    split = split_zenith_deg if split_zenith_deg is not None else split_zenith(*[v[0] for v in loaded.values()], truth)
    comparisons = {}
    for k, (lens, _, residuals) in loaded.items():
        if progress:
            progress(f"compare {k}")
        comparisons[k] = compare(lens, truth, residuals, _held_out_for(held_out, k), label=k, grid=grid,
                                 bin_deg=bin_deg, split_deg=split)
        write_tables(comparisons[k], out)
    central, ame = _role_labels(comparisons)
    pupil = pupil_observability(comparisons[ame].lens, truth, thresholds, comparisons[ame].residuals) if ame else None
    pc = pupil_curves(comparisons[ame].lens, truth) if ame else None
    if pc is not None:
        plots.pupil_curves({ame: pc}, out / "pupil.png", title="Pupil shift: recovered (band) against truth")
        lens = comparisons[ame].lens
        for name, value in lens.config().items():     # the calibrator's search of each configuration value
            curve = (lens.fit or {}).get(f"{name}_curve")
            if isinstance(curve, dict) and curve.get(name):
                plots.config_search(curve, name, out / f"{name}_curve.png", value)
                pupil[f"{name}_curve_png"] = f"{name}_curve.png"
    figs = _figures(comparisons, out, split)
    t1 = table1(comparisons, ame)
    write_csv(t1, out / "table1.csv")
    t1_md = table1_markdown(t1, list(comparisons))
    atomic_write_text(out / "table1.md", t1_md + "\n")
    s = build_summary(comparisons, truth, split, pupil, timings, versions)
    write_json(s, out / "summary.json")
    atomic_write_text(out / "report.md", render_markdown(s, t1_md, figs, pc is not None))
    return s
