"""One known-truth study, end to end: render -> detect -> calibrate -> compare -> report.

`hhcal bench` runs one study from a config file; `hhcal ablate` runs one per sweep cell. Every
stage writes its files into the study folder (SPEC 5-8), so any stage can be rerun and
inspected on its own with the matching `hhcal` subcommand:

    OUT/dataset/          hhcal render   (SPEC 5; content-addressed: a warm run is a no-op)
    OUT/corners_blind.csv hhcal detect   (and corners_seeded.csv when asked for)
    OUT/detect/           detector report against truth, per zenith bin
    OUT/ocam.toml ...     hhcal calibrate (lens + [fit], .poses.csv, .residuals.csv)
    OUT/report.md, summary.json, *.png, *.csv   reports.report

A study config (TOML, strict keys), e.g. scenes/bench_default.toml:

    lens = "pancam_like"            # built-in name, "name@scale" or a lens file
    scene = "synth_default.toml"    # relative to the config file's folder
    models = ["ocam", "ame"]
    central_order = 4               # polynomial order of the central fit (and AME's f_N)
    corners = "blind"               # blind | seeded | truth (truth + noise_px; no rendering)
    compare_seeded = true           # also detect seeded, to separate detector from model error
    noise_px = 0.0                  # Gaussian noise added to the corners (px, per coordinate)
    held_out_every = 5              # every 5th pose is held out of the fit (0: none)
    shift_scale = 1.0               # multiplies the truth's pupil coefficients b2, c2
    outlier_sigma = 5.0             # corners beyond 5 robust sigma of the AME fit are dropped, refit
    [scene_overrides]               # dotted scene keys, e.g. "render.spp" = 4
    [calib]                         # extra keyword options for calib.calibrate, per model
    ame = { }
    [report]                        # reports.report.write_report options: grid, bin_deg

A plain scene file (SPEC 4) is also accepted as a config: the lens is then the scene's own
(its `lens` key), else pancam_like.
"""
from __future__ import annotations

import copy
import dataclasses
import types
import json
import platform
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.atomic import atomic_write_text
from common.jsonfile import json_default
from common.tables import write_table
from common.errors import read_text

CONFIG_KEYS = {"lens", "scene", "models", "central_order", "corners", "compare_seeded", "noise_px",
               "held_out_every", "shift_scale", "outlier_sigma", "scene_overrides", "calib", "report", "seed"}
REPORT_KEYS = {"grid", "bin_deg"}
CORNER_SOURCES = ("blind", "seeded", "truth")


class ConfigError(lm.HhcalError):
    """A bad study config: one line, names the key."""


@dataclasses.dataclass
class StudyConfig:
    lens: str | None = None                        # None: the scene's lens, else pancam_like
    scene: object = "scenes/synth_default.toml"   # path, or a scene dict
    models: tuple = ("ocam", "ame")
    central_order: int = 4
    corners: str = "blind"
    compare_seeded: bool = False
    noise_px: float = 0.0
    held_out_every: int = 5
    shift_scale: float = 1.0
    outlier_sigma: float = 5.0                     # reject corners beyond this many robust sigma (0: off)
    scene_overrides: dict = dataclasses.field(default_factory=dict)
    calib: dict = dataclasses.field(default_factory=dict)
    report: dict = dataclasses.field(default_factory=dict)   # write_report options (grid, bin_deg)
    seed: int | None = None                        # overrides the scene's seed

    def validate(self):
        self._check_types()
        if self.corners not in CORNER_SOURCES:
            raise ConfigError(f"corners = {self.corners!r}: expected one of {', '.join(CORNER_SOURCES)}")
        from calib import calibration_models

        known = calibration_models()
        bad = [m for m in self.models if m not in known]
        if bad or not self.models:
            raise ConfigError(f"models = {list(self.models)}: each must be one of {', '.join(known)}")
        if not (isinstance(self.central_order, int) and 2 <= self.central_order <= 10):
            raise ConfigError(f"central_order = {self.central_order!r}: an integer in 2..10")
        if self.noise_px < 0 or not np.isfinite(self.noise_px):
            raise ConfigError(f"noise_px = {self.noise_px!r}: must be >= 0")
        if self.held_out_every < 0 or self.held_out_every == 1:
            raise ConfigError(f"held_out_every = {self.held_out_every}: 0 (none) or >= 2")
        bad_report = sorted(set(self.report) - REPORT_KEYS)
        if bad_report:
            raise ConfigError(f"report: unknown key {bad_report[0]!r} (allowed: {', '.join(sorted(REPORT_KEYS))})")
        if not np.isfinite(self.outlier_sigma) or self.outlier_sigma < 0 or 0 < self.outlier_sigma < 3:
            raise ConfigError(f"outlier_sigma = {self.outlier_sigma!r}: 0 (off) or >= 3")
        if not np.isfinite(self.shift_scale) or self.shift_scale < 0:
            raise ConfigError(f"shift_scale = {self.shift_scale!r}: must be >= 0")
        return self

    def _check_types(self):
        """Each key's type first, so that a string where a number belongs is one line (issue 20)."""
        def need(ok, key, what):
            if not ok:
                raise ConfigError(f"{key} = {getattr(self, key)!r}: must be {what}")
        num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
        integer = lambda v: isinstance(v, int) and not isinstance(v, bool)      # noqa: E731
        for key in ("noise_px", "shift_scale", "outlier_sigma"):
            need(num(getattr(self, key)), key, "a number")
        need(integer(self.held_out_every), "held_out_every", "an integer")
        need(integer(self.central_order), "central_order", "an integer")
        need(self.seed is None or (integer(self.seed) and self.seed >= 0), "seed", "an integer >= 0")
        need(isinstance(self.compare_seeded, bool), "compare_seeded", "true or false")
        need(self.lens is None or isinstance(self.lens, str), "lens", "a lens file or built-in name")
        need(isinstance(self.models, (list, tuple)) and all(isinstance(m, str) for m in self.models), "models",
             "a list of model names")
        for key in ("scene_overrides", "calib", "report"):
            need(isinstance(getattr(self, key), dict), key, "a table")
        for model, opts in self.calib.items():
            if not isinstance(opts, dict):
                raise ConfigError(f"calib.{model} = {opts!r}: must be a table of calibrate options")


def load_config(path) -> StudyConfig:
    """A study config file, or a plain scene file (then the lens is the scene's own)."""
    path = Path(path)
    text = read_text(path, "config file", ConfigError)
    try:
        d = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a TOML file ({exc})") from None
    if "board" in d or "poses" in d:          # a scene file
        return StudyConfig(scene=str(path)).validate()
    unknown = sorted(set(d) - CONFIG_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(CONFIG_KEYS))})")
    if "scene" in d:
        scene = Path(d["scene"])
        d["scene"] = str(scene if scene.is_absolute() else path.parent / scene)
    if "models" in d:
        d["models"] = tuple(d["models"])
    return StudyConfig(**d).validate()


# --- the truth lens and the scene of a study ------------------------------------------------
def truth_lens(cfg: StudyConfig, scene=None):
    """The study's truth lens (unscaled): the config's, else the scene's, else pancam_like."""
    spec = cfg.lens or (scene.lens if scene is not None and scene.lens else "pancam_like")
    m = lm.resolve(spec)
    if cfg.shift_scale != 1.0:
        if not m.has_pupil:
            raise ConfigError(f"shift_scale = {cfg.shift_scale}: needs a truth lens with pupil terms (ame), "
                              f"{spec!r} is {m.model_name}")
        p = m.params.copy()
        p[m.param_groups()["pupil"]] *= cfg.shift_scale
        m = m.with_params(p, check=True)
        m.name = f"{m.name} shift x{cfg.shift_scale:g}"
    return m


def scene_dict(cfg: StudyConfig) -> dict:
    if isinstance(cfg.scene, dict):
        d = copy.deepcopy(cfg.scene)
    else:
        path = Path(cfg.scene)
        text = read_text(path, "scene file", ConfigError)
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not a TOML file ({exc})") from None
    for key, value in cfg.scene_overrides.items():
        *parents, leaf = key.split(".")
        node = d
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"scene_overrides: {key!r} does not name a scene table")
        node[leaf] = value
    if cfg.seed is not None:
        d["seed"] = int(cfg.seed)
    return d


# --- corners ---------------------------------------------------------------------------------
def add_noise(corners, sigma: float, seed: int):
    """Gaussian corner noise (px per coordinate), reproducible from the seed.

    Each corner's sigma_px (the detector's uncertainty, SPEC 6) grows to hypot(sigma_px, sigma), or
    becomes sigma for truth corners without one: the uncertainty of the corners the fits see, which
    calib.pupil.fit_limit judges a fit against."""
    if sigma <= 0:
        return corners
    out = corners.copy()
    rng = np.random.default_rng([int(seed), 0x6e6f697365])
    out["u"] = out["u"] + rng.normal(0.0, sigma, len(out))
    out["v"] = out["v"] + rng.normal(0.0, sigma, len(out))
    out["sigma_px"] = np.hypot(out["sigma_px"], sigma) if "sigma_px" in out.columns else float(sigma)
    return out


def split_held_out(corners, every: int):
    """(train, held): every `every`-th pose held out of the fit (0: none). A held-out view with fewer
    corners than a pose fit takes (a board mostly not found) is in neither, so the held-out set
    may end empty (run_study says so)."""
    from calib.checks import MIN_CORNERS_PER_VIEW

    if every <= 0:
        return corners, corners.iloc[0:0]
    held = (corners["pose"].to_numpy() % every) == every - 1
    test = corners[held]
    usable = test.groupby("pose")["corner"].transform("size").to_numpy() >= MIN_CORNERS_PER_VIEW
    return corners[~held].reset_index(drop=True), test[usable].reset_index(drop=True)


def _progress(msg: str, quiet: bool):
    if not quiet:
        print(f"hhcal: {msg}", file=sys.stderr, flush=True)


def versions() -> dict:
    import cv2
    import drjit
    import mitsuba
    import scipy

    out = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "opencv": cv2.__version__, "mitsuba": mitsuba.__version__, "drjit": drjit.__version__}
    try:
        import subprocess

        root = Path(__file__).resolve().parents[1]
        out["hhcal_commit"] = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                             capture_output=True, text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        out["hhcal_commit"] = "unknown"
    return out


# --- the study ---------------------------------------------------------------------------------
def run_study(cfg: StudyConfig, out_dir, *, quiet: bool = False, return_results: bool = False):
    """Run one study into out_dir; returns the summary (also written as summary.json).

    return_results: also return {model: calib.CalibResult} (with covariances), for checks."""
    from harness.render import truth_table
    from scenes.poses import generate_poses
    from scenes.scene import load_scene
    from reports.report import write_report

    import calib

    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    scene = load_scene(scene_dict(cfg))
    unscaled = truth_lens(cfg, scene)
    lens = scene.lens_for_render(unscaled)         # the truth, scaled as the scene renders it

    t0 = time.perf_counter()
    detector = {}
    if cfg.corners == "truth":
        truth = truth_table(lens, scene, generate_poses(scene, lens))
        write_table(truth, out / "truth.csv")
        detected = {"truth": truth[truth["visible"] > 0].reset_index(drop=True)}
    else:
        from harness.dataset import load_dataset
        from harness.detect import detect_dataset
        from harness.render import render_dataset

        _progress("render (cached when unchanged)", quiet)
        ds_dir = render_dataset(unscaled, scene, out / "dataset", progress=not quiet)
        ds = load_dataset(ds_dir)
        truth = ds.truth
        if ds.lens.image_size != lens.image_size:
            raise ConfigError(f"{ds_dir}: rendered at {ds.lens.image_size}, expected {lens.image_size}")
        timings["render_s"] = time.perf_counter() - t0
        detected = {}
        modes = [cfg.corners] + (["seeded"] if cfg.compare_seeded and cfg.corners != "seeded" else [])
        for mode in modes:
            t1 = time.perf_counter()
            _progress(f"detect ({mode})", quiet)
            corners, report = detect_dataset(ds_dir, mode=mode)
            write_table(corners, out / f"corners_{mode}.csv")
            write_table(report, out / f"detect_{mode}_images.csv")
            detected[mode] = corners
            detector[mode] = detector_figures(corners, truth, out / "detect" / mode)
            timings[f"detect_{mode}_s"] = time.perf_counter() - t1
    fit_corners = add_noise(detected[cfg.corners], cfg.noise_px, scene.seed)
    write_table(fit_corners, out / "corners_fit.csv")
    train, held = split_held_out(fit_corners, cfg.held_out_every)
    if cfg.held_out_every and not len(held):
        _progress(f"held-out set empty: no pose held out (every {cfg.held_out_every}th) has enough corners "
                  "for a pose fit; no held-out figures", quiet)

    from calib.fit import pipeline      # (fit, default order): a model with a default order takes one

    order = {m: (cfg.central_order if pipeline(m)[1] is not None else None) for m in cfg.models}

    def fit(model, corners):
        return calib.calibrate(corners, model, lens.image_size, order=order[model], **cfg.calib.get(model, {}))

    # outliers judged by the most flexible model (the non-central family, else the first), so every
    # model is fitted to the same corners
    judge = next((m for m in cfg.models if not lm.model_class(m).central), cfg.models[0])
    t1 = time.perf_counter()
    _progress(f"calibrate {judge} ({len(train)} corners, {train['pose'].nunique()} poses)", quiet)
    first, train, rejected = fit_rejecting_outliers(lambda c: fit(judge, c), train, cfg.outlier_sigma)
    t_judge = time.perf_counter() - t1
    outside_field = {"corners": 0}  # held-out corners beyond the fitted lens's declared circle: no ray to fit
    if len(held):       # held-out corners get the same screening, with their poses re-fitted
        def refit_poses(c):
            r = calib.fit_poses(first.lens, c)[1]
            outside_field["corners"] = r.attrs.get("outside_field", 0)
            return types.SimpleNamespace(residuals=r)

        _, held, held_rejected = fit_rejecting_outliers(refit_poses, held, cfg.outlier_sigma)
        rejected = pd.concat([rejected, held_rejected], ignore_index=True)
    if len(rejected):
        write_table(rejected, out / "corners_rejected.csv")
        _progress(f"rejected {len(rejected)} outlier corners (> {cfg.outlier_sigma:g} robust sigma under {judge})", quiet)
    results, fitted = {}, {}
    for model in cfg.models:
        if model != judge:
            t1 = time.perf_counter()
            _progress(f"calibrate {model} ({len(train)} corners, {train['pose'].nunique()} poses)", quiet)
        res = first if model == judge else fit(model, train)
        timings[f"calibrate_{model}_s"] = t_judge if model == judge else time.perf_counter() - t1
        results[model], fitted[model] = out / f"{model}.toml", res
        # a fit kept despite not converging (allow_unconverged) is written, its [fit] says so
        calib.write_result(res, results[model], force=bool(cfg.calib.get(model, {}).get("allow_unconverged")))
    outliers = {"judge": judge, "sigma": cfg.outlier_sigma, "rejected": int(len(rejected)),
                "rejected_fraction": float(len(rejected) / max(len(train) + len(held) + len(rejected), 1))}
    if cfg.corners in detector:      # the detector's error on the corners the fits kept
        detector[cfg.corners]["rms_coord_kept_px"] = _rms_against(train, truth)
    _progress("compare with truth and write the report", quiet)
    t1 = time.perf_counter()
    held_out = {m: held for m in results} if len(held) else None
    summary = write_report(out, truth=lens, results=results, held_out=held_out, timings=timings,
                           versions=versions(), **cfg.report)
    timings["report_s"] = time.perf_counter() - t1
    timings["total_s"] = time.perf_counter() - t0
    summary["timings"] = timings
    summary["detector"] = detector
    summary["outliers"] = outliers
    summary["held_out_split"] = {"every": cfg.held_out_every, "views": int(held["pose"].nunique()),
                                 "corners": int(len(held)), "outside_field": int(outside_field["corners"])}
    summary["study"] = dataclasses.asdict(cfg) | {"scene": scene.to_dict(), "lens": lens.name}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=json_default) + "\n")
    return (summary, fitted) if return_results else summary


def fit_rejecting_outliers(fit, corners, k_sigma: float, max_rounds: int = 6, min_px: float = 0.5):
    """Fit, drop corners whose residual exceeds k_sigma robust standard deviations, refit.

    The robust sigma is 1.4826 * MAD of du and dv together, so a few gross misdetections
    cannot inflate it; a corner is rejected only beyond min_px as well (exact corners must not
    lose their round-off tail). A gross error drags its pose and so its good neighbours, so
    each round drops only corners beyond half the largest residual: the worst go first, and
    their neighbours are judged again after the refit. k_sigma = 0 disables rejection.
    Returns (result, kept, rejected).
    """
    res = fit(corners)
    rejected = [corners.iloc[0:0]]
    for _ in range(max_rounds if k_sigma > 0 else 0):
        r = res.residuals
        d = np.concatenate([r["du"].to_numpy(), r["dv"].to_numpy()])
        sigma = 1.4826 * np.median(np.abs(d - np.median(d)))
        worst = np.maximum(np.abs(r["du"]), np.abs(r["dv"]))
        bad = worst > max(k_sigma * sigma, min_px, 0.5 * worst.max())
        if not bad.any():
            break
        key = pd.MultiIndex.from_frame(r.loc[bad, ["pose", "corner"]])
        drop = pd.MultiIndex.from_frame(corners[["pose", "corner"]]).isin(key)
        rejected.append(corners[drop])
        corners = corners[~drop].reset_index(drop=True)
        res = fit(corners)
    return res, corners, pd.concat(rejected, ignore_index=True)


def detector_figures(corners, truth, out_dir) -> dict:
    """Detected minus truth for one detection run: the per-zenith report and headline numbers."""
    from harness.detect.report import write_zenith_report, zenith_report

    zr = zenith_report(corners, truth)
    write_zenith_report(zr, out_dir)
    n_vis = int((truth["visible"] > 0).sum())
    return {"rms_coord_px": _rms_against(corners, truth), "detected": int(len(corners)), "visible": n_vis,
            "detection_rate": float(len(corners) / n_vis) if n_vis else float("nan")}


def _rms_against(corners, truth) -> float:
    """RMS per coordinate of corners minus their truth (matched by pose and corner id)."""
    m = corners.merge(truth[["pose", "corner", "u", "v"]], on=["pose", "corner"], suffixes=("", "_true"))
    du, dv = m["u"] - m["u_true"], m["v"] - m["v_true"]
    return float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2)) if len(m) else float("nan")
