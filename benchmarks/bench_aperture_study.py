"""Issue 17 part 3: the aperture-bias study on the traced Fisheye-Nikkor 6 mm.

    python -m benchmarks.bench_aperture_study [--out reports/out/aperture] [--f-numbers 2.8 5.6 11]
        [--spp 16] [--chief-spp 16] [--lines N] [--image-scale S] [--models ocam ame axial]
        [--corners blind|seeded] [--only TAG ...] [--reuse] [--quiet]

The study config (scenes/nikkor_aperture.toml: the Nikkor focused at 1 m, 1024 px at 0.023 mm;
12 lines of sight each seen by a board at 0.3 m, in focus at 0.9-1.1 m and at 4.5-5 m) is run
once per configuration with harness.pipeline.run_study, each into OUT/<tag>/: "chief" (the lens
file as it is: the chief ray per film sample, the stop's limit) and, for each f-number, the same
lens with sampling = "aperture" (written to OUT/lenses/). Same poses, same seed. A configuration
the lens code refuses (today: "aperture" is not implemented yet) is recorded with its reason, and
the study goes on with the others. Every configuration gets both corner sources and fits on the
config's own (blind), also when its study was run with another one or is read back (--reuse,
--only): benchmarks/aperture_corners.py detects the missing mode on the study's data set and
fits the models on it (into OUT/<tag>/<mode>_fits/).

Measured: each detected corner (blind, and seeded beside it) minus the chief-ray truth, computed
here from the chief-ray lens and the poses (the data set's truth.csv is checked against it), per
10-degree zenith bin, per distance class and for all boards: radial bias with its standard error,
tangential mean (zero for a symmetric lens), the spreads, the bias's share of the mean square
error and, for the aperture renders, the corner's error minus its error in the chief-ray render
(reports/aperture.py). Then each model fitted in the study (central ocam, AME, axial) compared with
the chief-ray truth (reports.compare: ray error after the frame alignment, residuals inside and
beyond 90 deg) and its fitted pupil curve against the traced entrance pupil (bench_nikkor's
curves). Written to OUT: aperture.md (tables, the README text), aperture_corners.csv,
aperture_bins.csv, aperture_models.csv, aperture_decomposition.csv, aperture.json, bias_vs_zenith_<mode>.png,
aperture_minus_chief_<mode>.png, bias_field_<mode>.png, pupil_<model>.png; aperture_summary.md (the
README table: radial bias at the rim per configuration and mode, each model's ray p95 and pupil error).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.atomic import atomic_path, atomic_write_text
from common.jsonfile import json_default

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "scenes" / "nikkor_aperture.toml"
F_NUMBERS = (11.0, 5.6, 2.8)


def _say(msg, quiet):
    if not quiet:
        print(f"bench_aperture_study: {msg}", file=sys.stderr, flush=True)


def lens_variant(base_file: Path, f_number: float, out: Path) -> Path:
    """The base lens file with sampling = "aperture" at this f-number (prescription path made absolute)."""
    from common import tomlw

    d = tomllib.loads(lm.dumps(lm.load(base_file)))
    d["traced"]["sampling"] = "aperture"
    d["traced"]["f_number"] = float(f_number)
    d["name"] = f"{d.get('name', 'traced')}_f{f_number:g}"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"lens_f{f_number:g}.toml"
    atomic_write_text(path, tomlw.dumps(d))
    return path


def configurations(cfg, f_numbers, out: Path):
    """[(tag, f_number or None, lens file, refusal or None)]: chief first, then each f-number."""
    base = Path(cfg.lens)
    rows = [("chief", None, base, None)]
    for f in f_numbers:
        path = lens_variant(base, f, out / "lenses")
        try:
            lm.load(path)
            why = None
        except lm.HhcalError as exc:
            why = str(exc).splitlines()[0]
        rows.append((f"f/{f:g}", float(f), path, why))
    return rows


def _labels(scene, focus_mm):
    return [f"{lo / 1000:.2g}-{hi / 1000:.2g} m" + (" (focus)" if focus_mm is not None and lo <= focus_mm <= hi else "")
            for lo, hi in scene.distance_ranges]


def distance_classes(scene, focus_mm):
    """pose -> label of its distance range (near_far: pose p on range p % len(ranges))."""
    ranges = scene.distance_ranges
    labels = _labels(scene, focus_mm)
    if scene.poses["mode"] != "near_far":
        return lambda p: labels[0]
    return lambda p: labels[int(p) % len(ranges)]


def chief_truth_table(chief, study: Path) -> tuple[pd.DataFrame, float]:
    """The chief-ray projections of every visible corner of the study's data set, and the largest
    difference of the data set's own truth.csv from them (px; 0 when it is the chief-ray truth)."""
    from common.tables import board_to_camera, read_poses

    ds = study / "dataset"
    truth = pd.read_csv(ds / "truth.csv")
    truth = truth[truth["visible"] > 0].reset_index(drop=True)
    P = board_to_camera(read_poses(ds / "poses.csv"), truth)
    q, ok = chief.project(P)
    q = np.where(ok[:, None], q, np.nan)
    diff = float(np.nanmax(np.hypot(q[:, 0] - truth["u"], q[:, 1] - truth["v"]))) if len(truth) else 0.0
    out = truth[["pose", "corner"]].assign(u=q[:, 0], v=q[:, 1], zenith_deg=chief.zenith_deg_of_pixel(
        np.where(ok[:, None], q, 0.0)))
    return out[ok].reset_index(drop=True), diff


def study_errors(tag, f_number, study: Path, chief, modes, dist_of):
    from common.tables import read_corners
    from reports.aperture import corner_errors

    truth, diff = chief_truth_table(chief, study)
    parts = []
    for mode in modes:
        f = study / f"corners_{mode}.csv"
        if f.is_file():
            e = corner_errors(read_corners(f), truth, chief.center, dist_of)
            parts.append(e.assign(tag=tag, f_number=np.nan if f_number is None else f_number, mode=mode))
    return (pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()), diff


def predicted_bins(configs, chief, scene, focus_mm, bin_deg, quiet) -> pd.DataFrame:
    """reports.aperture.bundle_bias at each zenith bin's middle, per aperture configuration and distance
    class (its range's middle); "all" at the focus distance."""
    from reports.aperture import bundle_bias as rep_bundle_bias

    rows = []
    mids = np.arange(bin_deg / 2, float(scene.poses["zenith_deg"][1]), bin_deg)
    dists = [(lab, 0.5 * (lo + hi)) for lab, (lo, hi) in zip(_labels(scene, focus_mm), scene.distance_ranges)]
    for tag, fnum, lens_file, why in configs:
        if fnum is None or why:
            continue
        lens = scene.lens_for_render(lm.load(lens_file))
        _say(f"{tag}: bundle centroids at {len(mids)} zeniths x {len(dists)} distances", quiet)
        for lab, dmm in dists + [("all", focus_mm)]:
            for zm, b in zip(mids, rep_bundle_bias(lens, chief, mids, dmm)):
                rows.append({"tag": tag, "distance": lab, "zenith_lo": zm - bin_deg / 2, "predicted_r": b})
    return pd.DataFrame(rows, columns=["tag", "distance", "zenith_lo", "predicted_r"])


def model_rows(tag, study: Path, models, chief, zen, curves, fitted_on):
    """Each fitted model against the chief-ray truth: residuals, rays, pupil curve."""
    from benchmarks.bench_nikkor import model_pupil_curve, split_figures
    from calib import read_result
    from reports.compare import compare

    rows = []
    for model in models:
        f = study / f"{model}.toml"
        if not f.is_file():
            rows.append({"tag": tag, "model": model, "error": "no fit written"})
            continue
        lens, _, resid = read_result(f)
        c = compare(lens, chief, resid, label=model)
        fit = lens.fit or {}
        row = {"tag": tag, "model": model, "corners": fitted_on, "n_points": fit.get("n_points"),
               "rms_coord_px": float(fit.get("rms_coord", np.nan)), **split_figures(c),
               "ray_p95_field_deg": c.ray.summary()["angle_field_p95_deg"], "field_deg": c.ray.field_deg}
        if not lens.central:
            mc = model_pupil_curve(lens, zen)
            curves.setdefault(model, {})[f"{tag} ({fitted_on})"] = mc
            inside = (zen <= row["field_deg"]) & ~np.isnan(mc)
            d = mc[inside] - curves["truth"][inside]
            row["pupil_max_diff_mm"] = float(np.nanmax(np.abs(d))) if inside.any() else np.nan
            row["pupil_edge_fit_mm"] = float(mc[inside][-1]) if inside.any() else np.nan
            row["pupil_edge_truth_mm"] = float(curves["truth"][inside][-1]) if inside.any() else np.nan
            row["verdict"] = fit.get("verdict")
        rows.append(row)
    return rows


def run(argv=None) -> int:
    from benchmarks.aperture_corners import blur_control, complete_detection, fits_on
    from benchmarks.bench_nikkor import plot_pupil, truth_pupil_curve
    from harness.pipeline import load_config, run_study, scene_dict
    from reports import aperture as rep
    from scenes.scene import load_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "aperture"))
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--f-numbers", type=float, nargs="*", default=list(F_NUMBERS))
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the aperture renders (default 16)")
    ap.add_argument("--chief-spp", type=int, default=None, help="of the chief-ray render (default: the scene's)")
    ap.add_argument("--lines", type=int, default=None, help="lines of sight (default: the scene's)")
    ap.add_argument("--image-scale", type=float, default=None, help="render the lens scaled (quick runs)")
    ap.add_argument("--models", nargs="+", default=None, help="models to fit (default: the config's)")
    ap.add_argument("--corners", choices=("blind", "seeded"), default=None, help="corners the fits use")
    ap.add_argument("--reuse", action="store_true", help="take a configuration's study when its summary.json exists")
    ap.add_argument("--only", nargs="+", default=None, metavar="TAG",
                    help="run only these configurations (chief, f/2.8, ...); the others' finished studies are read")
    ap.add_argument("--blur-control", type=float, nargs="*", default=[], metavar="SIGMA_PX",
                    help="also detect (seeded) the chief-ray render with these Gaussian blurs (no aperture)")
    ap.add_argument("--refit-seeded", action="store_true",
                    help="also fit each study's models on its seeded corners (one corner source for all); "
                         "the config's own source (blind) is fitted in every configuration regardless")
    ap.add_argument("--no-predict", dest="predict", action="store_false",
                    help="leave out the bias the ray bundles' centroids predict (bundle_bias)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(a.config)
    over = dict(cfg.scene_overrides)
    for key, val in (("render.spp", a.chief_spp), ("poses.lines", a.lines), ("render.image_scale", a.image_scale)):
        if val is not None:
            over[key] = val
    repl = {"scene_overrides": over}
    if a.models:
        repl["models"] = tuple(a.models)
    if a.corners:
        repl["corners"] = a.corners
    cfg = dataclasses.replace(cfg, **repl).validate()
    modes = [cfg.corners] + (["seeded"] if cfg.compare_seeded and cfg.corners != "seeded" else [])

    scene = load_scene(scene_dict(cfg))
    base = lm.load(cfg.lens)
    chief = scene.lens_for_render(base)          # the chief-ray truth, as rendered
    dist_of = distance_classes(scene, getattr(base, "focus_mm", None))
    zen = np.linspace(0.0, float(scene.poses["zenith_deg"][1]), 217)
    curves = {"truth": truth_pupil_curve(chief, zen)}

    t0 = time.perf_counter()
    configs, errors, models, record = configurations(cfg, a.f_numbers, out), [], [], []
    for tag, fnum, lens_file, why in configs:
        rec = {"tag": tag, "f_number": fnum, "lens": str(lens_file)}
        if why:
            rec["refused"] = why
            _say(f"{tag}: not run: {why}", a.quiet)
            record.append(rec)
            continue
        spp = over.get("render.spp") if fnum is None else a.spp
        sc = dict(over, **({"render.spp": spp} if spp is not None else {}))
        c = dataclasses.replace(cfg, lens=str(lens_file), scene_overrides=sc)
        study = out / tag.replace("/", "")
        t1 = time.perf_counter()
        _say(f"{tag}: study into {study}", a.quiet)
        if a.only is not None and tag not in a.only and not (study / "summary.json").is_file():
            _say(f"{tag}: not in --only and no finished study: left out", a.quiet)
            continue
        try:
            if (a.reuse or (a.only is not None and tag not in a.only)) and (study / "summary.json").is_file():
                summary = json.loads((study / "summary.json").read_text())
                rec["read_back"] = True
            else:
                summary = run_study(c, study, quiet=a.quiet)
        except lm.HhcalError as exc:          # a fit that fails: the corners are still measured
            rec["failed"] = str(exc).splitlines()[0]
            summary = {}
            _say(f"{tag}: study failed: {rec['failed']}", a.quiet)
        if not (study / "dataset" / "manifest.json").is_file():
            record.append(rec)
            continue
        rec["detected_here"] = complete_detection(study, modes, a.quiet)     # the modes its study lacked
        e, diff = study_errors(tag, fnum, study, chief, modes, dist_of)
        errors.append(e)
        if "failed" not in rec:           # the corners this study's fits used (a reused study's may differ)
            fitted_on = (summary.get("study") or {}).get("corners", cfg.corners)
            models += model_rows(tag, study, cfg.models, chief, zen, curves, fitted_on)
            rec["fits"] = {fitted_on: "study"}
            for mode in modes:            # the config's corner source always, the others on --refit-seeded
                if mode != fitted_on and (mode == cfg.corners or a.refit_seeded):
                    try:
                        sdir = fits_on(study, cfg, mode, a.quiet)
                    except lm.HhcalError as exc:      # too few corners found, say: the others still count
                        rec["fits"][mode] = f"failed: {str(exc).splitlines()[0]}"
                        _say(f"{tag}: fits on {mode} corners failed: {rec['fits'][mode]}", a.quiet)
                        continue
                    if sdir is not None:
                        models += model_rows(tag, sdir, cfg.models, chief, zen, curves, mode)
                        rec["fits"][mode] = "refit"
        rec.update(seconds=time.perf_counter() - t1, spp=load_scene(study / "dataset" / "scene.toml").render["spp"],
                   truth_csv_vs_chief_max_px=diff, render_s=summary.get("timings", {}).get("render_s"),
                   detector=(summary.get("detector") or {}), study_timings=summary.get("timings", {}))
        record.append(rec)
        _say(f"{tag}: done in {rec['seconds']:.0f} s", a.quiet)

    for sigma in a.blur_control:
        if not (out / "chief" / "dataset" / "manifest.json").is_file():
            _say("blur control needs the chief study: left out", a.quiet)
            break
        t1 = time.perf_counter()
        study = blur_control(out, sigma, a.quiet)
        tag = f"chief+blur{sigma:g}"
        e, _ = study_errors(tag, None, study, chief, ["seeded"], dist_of)
        errors.append(e)
        record.append({"tag": tag, "f_number": None, "lens": str(cfg.lens), "blur_px": sigma, "spp": None,
                       "seconds": time.perf_counter() - t1, "truth_csv_vs_chief_max_px": 0.0})
    if not errors:
        raise lm.HhcalError("no configuration ran")
    err = pd.concat(errors, ignore_index=True)
    chief_err = err[err["tag"] == "chief"]
    if len(chief_err):
        err = rep.with_chief_reference(err, chief_err)
        err.loc[err["tag"] == "chief", ["d_r", "d_t"]] = np.nan       # itself: no aperture part to measure
    bins = rep.bin_table(err)
    if a.predict and base.focus_mm is not None:
        pred = predicted_bins(configs, chief, scene, float(base.focus_mm), 10.0, a.quiet)
        bins = bins.merge(pred, on=["tag", "distance", "zenith_lo"], how="left")
    mdf = pd.DataFrame(models)
    for name, df in (("aperture_corners", err), ("aperture_bins", bins), ("aperture_models", mdf),
                     ("aperture_decomposition", rep.decomposition(bins))):
        with atomic_path(out / f"{name}.csv") as tmp:
            df.to_csv(tmp, index=False, float_format="%.6g")
    tags = [r["tag"] for r in record if "seconds" in r]
    for mode in modes:
        rep.plot_bias_vs_zenith(bins, out / f"bias_vs_zenith_{mode}.png", mode)
        if len(tags) > 1:
            rep.plot_bias_vs_zenith(bins[bins["tag"] != "chief"], out / f"aperture_minus_chief_{mode}.png", mode,
                                    column="vs_chief_r")
        fields = {t: rep.bias_field(err[(err["tag"] == t) & (err["mode"] == mode)], chief.image_size) for t in tags
                  if ((err["tag"] == t) & (err["mode"] == mode)).any()}      # the blur control: seeded only
        rep.plot_bias_field(fields, chief.image_size, chief.center, out / f"bias_field_{mode}.png",
                            f"{mode} corners minus the chief-ray truth: grid-cell means, all boards")
    for model, cv in curves.items():
        if model != "truth":
            plot_pupil(f"{model} fitted on each configuration", zen, {"truth": curves["truth"], **cv},
                       out / f"pupil_{model}.png")
    dists = ["all"] + sorted(d for d in bins["distance"].unique() if d != "all")
    summary_md = rep.markdown_summary(bins, mdf, tags, modes)
    atomic_write_text(out / "aperture_summary.md", summary_md)
    md = markdown(record, bins, mdf, modes, tags, dists, cfg, scene, summary_md)
    atomic_write_text(out / "aperture.md", md)
    atomic_write_text(out / "aperture.json", json.dumps({"configurations": record, "modes": modes,
                                                          "seconds": time.perf_counter() - t0},
                                                         indent=1, default=json_default) + "\n")
    if not a.quiet:
        print(md)
    _say(f"{len(tags)} configurations in {time.perf_counter() - t0:.0f} s -> {out}", a.quiet)
    return 0


def markdown(record, bins, mdf, modes, tags, dists, cfg, scene, summary_md="") -> str:
    from reports.aperture import decomposition, markdown_bins

    w, h = scene.lens_for_render(lm.load(cfg.lens)).image_size
    L = ["# Aperture bias on the traced Fisheye-Nikkor 6 mm (issue 17 part 3)", "",
         f"{w} x {h} px, {scene.count} boards ({scene.poses.get('lines')} lines of sight x distance classes "
         f"{', '.join(d for d in dists if d != 'all')}), corners fitted: {cfg.corners}; models "
         f"{', '.join(cfg.models)} at order {cfg.central_order}.", "", "## Configurations", ""]
    for r in record:
        state = f"refused: {r['refused']}" if "refused" in r else ""
        if "seconds" in r:
            took = (f"its study {r['study_timings']['total_s']:.0f} s, read back" if r.get("read_back") and
                    "total_s" in (r.get("study_timings") or {}) else f"{r['seconds']:.0f} s")
            state = f"{r['spp']} spp, {took}; truth.csv vs chief-ray truth max {r['truth_csv_vs_chief_max_px']:.2g} px"
        if "blur_px" in r:
            state = f"the chief-ray render with a Gaussian blur of {r['blur_px']:g} px, seeded only"
        if "failed" in r:
            state += f"; fits failed: {r['failed']}"
        for mode, d in (r.get("detected_here") or {}).items():
            state += f"; {mode} corners detected here (its study had none): {d['corners']} on {d['images_ok']} " \
                     f"of {d['images']} images, {d['seconds']:.0f} s"
        if r.get("fits"):
            state += "; fits on " + ", ".join(f"{m} corners ({how})" for m, how in r["fits"].items())
        L.append(f"- {r['tag']}: {state}")
    if summary_md:
        L += ["", "## Summary: radial bias at the rim per corner source, each model against the chief-ray truth", "",
              summary_md.rstrip("\n")]
    dec = decomposition(bins)
    L += ["", "## Detection error: bias (bin means per distance class and 10-deg zenith bin) and spread, RMS per "
          "coordinate (px); vs_chief: the radial aperture part (corner minus its chief-render error, bin means)", "",
          "| configuration | mode | corners | total | bias | spread | vs_chief |", "|---|---|---:|---:|---:|---:|---:|"]
    L += [f"| {r.tag} | {r.mode} | {r.n} | {r.rms_coord:.4f} | {r.bias_rms:.4f} | {r.spread_rms:.4f} | "
          f"{'' if np.isnan(r.vs_chief_rms) else f'{r.vs_chief_rms:.4f}'} |" for r in dec.itertuples()]
    for mode in modes:
        L += ["", f"## {mode} corners minus the chief-ray truth: radial bias +- standard error / spread sd_r (px); [bundle: the bias the ray bundle's centroid predicts]", "",
              markdown_bins(bins, mode, tags, dists)]
    if len(mdf):
        cols = [c for c in ("tag", "model", "corners", "rms_coord_in90_px", "rms_coord_out90_px", "ray_p95_deg_in90",
                            "ray_p95_deg_out90", "ray_p95_field_deg", "field_deg", "pupil_max_diff_mm",
                            "pupil_edge_fit_mm", "pupil_edge_truth_mm") if c in mdf]
        fmt = lambda v: "" if v is None or (isinstance(v, float) and np.isnan(v)) else (f"{v:.3g}" if isinstance(v, float) else str(v))  # noqa: E731
        L += ["", "## Fits against the chief-ray truth", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        L += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in mdf.to_dict(orient="records")]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    raise SystemExit(run())
