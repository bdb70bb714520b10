"""`hhcal ablate`: parameter sweeps over the study pipeline, in parallel, resumable, content-addressed.

    hhcal ablate --sweep SWEEP.toml --out DIR [--workers N] [--scheduler ADDRESS] [--max-cells K]

A sweep file (TOML, strict keys) names a base study and a [factors] table of lists, crossed:

    name = "pupil shift vs central order"      # optional, free text (also `description`)
    lens = "pancam_like"                       # built-in name, "name@scale" or a lens file
    scene = "ci_small.toml"                    # scene file (relative to this file) or shipped name
    seeds = [1, 2]                             # every cell runs once per seed (poses and noise follow it)
    models = ["ocam", "ame"]                   # optional: study keys of harness.pipeline
    corners = "truth"                          # any factor may also be given here as a constant
    noise_px = 0.1
    held_out_every = 0
    [scene_overrides]                          # optional: dotted scene keys, fixed for every cell
    "poses.tilt_deg" = [0.0, 40.0]
    [calib]                                    # optional: fixed calib.calibrate options per model
    ame = { rho_s_grid = 7 }
    [factors]                                  # lists of levels, crossed in this order
    shift_scale = [0.0, 1.0, 2.0]              # multiplies the truth's b2, c2
    central_order = [4, 6]                     # polynomial order of the central fit (and AME's f_N)

Several crossed designs in one file: instead of [factors], a list of parts, each with a name,
its own constants (factors fixed for that part) and its own [parts.factors]; top-level
constants are shared by every part (a factor may be fixed at one level only). A cell two parts
share runs once and appears in both parts' rows:

    [[parts]]
    name = "shift_and_order"
    pose_mode = "near_far"
    [parts.factors]
    shift_scale = [0.0, 1.0]
    [[parts]]
    name = "observability"
    [parts.factors]
    distance_mm = [[1500.0, 3500.0], [500.0, 6000.0]]

The lens is a built-in name, "name@scale" or a lens file relative to the sweep file; without
one, the scene's lens. The scene's render.image_scale scales it (also for corners = "truth").

Factors (FACTORS below): shift_scale, central_order, ame_variant ("both", "pupil": pupil shift
without the hyper-hemispherical polynomial, "hh": the two-region polynomial without the pupil),
rho_s ("optimised": the calibrator's search; "fixed": at the truth's rho_s; or a number in px),
noise_px, corners ("truth": exact projections + noise, no rendering; "seeded"; "blind"), spp,
n_poses, distance_mm (a level is one range [lo, hi] or a list of ranges), pose_mode ("uniform"
or "near_far"), lens, held_out_every, tilt_deg (a range).

Distance and pose mode (issue 8): a uniform scene draws every board in the hull of the level's
ranges; a near_far scene puts one board per range on each line of sight, and a single range
[lo, hi] is split into a near and a far third in log distance ([lo, lo k], [hi / k, hi] with
k = (hi / lo)^(1/3)), so both modes span the same distances. `distance_spread` = hi / lo over all
ranges is the table's measure of it. With near_far, n_poses must be a multiple of the number of
ranges.

Work unit ("cell"): one factor combination at one seed. Its id is a hash of the complete study
config (truth lens parameters, the normalised scene, every study key and calib option), so
results are content-addressed: DIR/cells/<id>/ holds the cell's study (cell.json, summary.json
and the pipeline's files). A cell whose summary.json exists is never recomputed, so an
interrupted sweep continues where it stopped, and two sweeps sharing cells share the work.
After every run DIR/results.csv (one row per part, cell and seed: the part, the cell id, the
seed, every factor's effective value, distance_ranges_mm and distance_spread, corner_noise_px,
then the figures of the cell's summary.json: rms_central, rms_ame, improvement_percent, per
model rms_<m>, rms_nf_<m>, rms_hf_<m>, the ray-error percentiles angle_p50/p95/max_deg_<m>,
reproj_1m/10m_p95_px_<m>, ray_dist_p95_mm_<m>, fit_converged_<m>, and the pupil figures
pupil_c2, pupil_std_c2, pupil_std_r_o_edge_mm, pupil_test_p_value, pupil_verdict, ...; in the
sweep's order), DIR/timings.csv (kept apart: timings differ run to run) and DIR/report.md
(reports.ablation) are rebuilt atomically from the finished cells. Failed cells leave
DIR/cells/<id>/error.txt, are listed in the report, retried on the next run, and make the exit
status 1.

Execution: a local process pool (--workers, default the CPU count; 1 runs in this process), or
a Dask cluster (--scheduler tcp://host:port, dask.distributed). Workers write into DIR/cells/<id>/
directly when they share DIR's file system; when they do not, the client writes the summary
it gets back, so results.csv is complete either way (the per-cell detail files then stay with
the worker). Workers run with one BLAS thread each.
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import shutil
import sys
import time
import tomllib
import traceback
from pathlib import Path

import pandas as pd

import lens_models as lm
from common.atomic import atomic_write_text
from common.jsonfile import json_default
from common.errors import HhcalError
from common.errors import read_text

CELL_VERSION = 1            # bump when a change alters what a cell computes: invalidates every cell id
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
AME_VARIANTS = {"both": {}, "pupil": {"hh": False}, "hh": {"pupil": False}}
POSE_MODES = ("uniform", "near_far")
CORNER_SOURCES = ("truth", "seeded", "blind")


class SweepError(HhcalError):
    """A sweep file that cannot be used: one line, names the key."""


# --- factor levels: validation and canonical form -------------------------------------------------

def _num(key, v, lo=None, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepError(f"{key}: {v!r} is not a finite number")
    if integer and not isinstance(v, int):
        raise SweepError(f"{key}: {v!r} is not an integer")
    if lo is not None and v < lo:
        raise SweepError(f"{key}: {v!r} must be >= {lo}")
    return int(v) if integer else float(v)


def _choice(key, v, choices, aliases=None):
    v = (aliases or {}).get(v, v)
    if v not in choices:
        raise SweepError(f"{key}: {v!r} is not one of {', '.join(map(str, choices))}")
    return v


def _range(key, v):
    if not (isinstance(v, list) and len(v) == 2):
        raise SweepError(f"{key}: {v!r} is not a [low, high] range")
    lo, hi = (_num(key, x, lo=0) for x in v)
    if not 0 < lo <= hi:
        raise SweepError(f"{key}: {v!r} needs 0 < low <= high")
    return [lo, hi]


def _ranges(key, v):
    """One range [lo, hi] or a list of ranges -> list of ranges."""
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        return [_range(key, r) for r in v]
    return [_range(key, v)]


def _rho_s(key, v):
    if isinstance(v, str):
        return _choice(key, v, ("optimised", "fixed"), {"optimized": "optimised"})
    return _num(key, v, lo=1e-9)


def _tilt(key, v):
    if not (isinstance(v, list) and len(v) == 2):
        raise SweepError(f"{key}: {v!r} is not a [low, high] range")
    lo, hi = (_num(key, x, lo=0) for x in v)
    if not lo <= hi < 90:
        raise SweepError(f"{key}: {v!r} needs 0 <= low <= high < 90 degrees")
    return [lo, hi]


def _lens(key, v):
    if not isinstance(v, str) or not v:
        raise SweepError(f"{key}: {v!r} is not a lens name or file")
    return v


# factor -> checker(key, value) returning the canonical level
FACTORS = {
    "shift_scale": lambda k, v: _num(k, v, lo=0),
    "central_order": lambda k, v: _num(k, v, lo=2, integer=True),
    "ame_variant": lambda k, v: _choice(k, v, tuple(AME_VARIANTS), {"pupil_only": "pupil", "hh_only": "hh"}),
    "rho_s": _rho_s,
    "noise_px": lambda k, v: _num(k, v, lo=0),
    "corners": lambda k, v: _choice(k, v, CORNER_SOURCES),
    "spp": lambda k, v: _num(k, v, lo=1, integer=True),
    "n_poses": lambda k, v: _num(k, v, lo=1, integer=True),
    "distance_mm": _ranges,
    "pose_mode": lambda k, v: _choice(k, v, POSE_MODES),
    "lens": _lens,
    "held_out_every": lambda k, v: _num(k, v, lo=0, integer=True),
    "tilt_deg": _tilt,
}
# study keys that are constants only (not factors)
FIXED_KEYS = {"name", "description", "scene", "seeds", "models", "compare_seeded", "scene_overrides", "calib",
              "factors", "parts"}


# --- the sweep -------------------------------------------------------------------------------------

@dataclasses.dataclass
class Part:
    """One crossed design: its name, constant factors and factor levels (crossed, in file order)."""

    name: str
    constants: dict
    factors: dict

    @property
    def n_combinations(self) -> int:
        return math.prod(len(v) for v in self.factors.values())


@dataclasses.dataclass
class Sweep:
    """A parsed sweep: base settings, shared constants and one or more crossed parts."""

    path: str
    name: str
    description: str
    folder: str                    # the sweep file's folder: lens and scene files are relative to it
    scene: object                  # scene file path (absolute) or dict
    seeds: list
    base: dict                     # other study keys (models, compare_seeded)
    scene_overrides: dict
    calib: dict
    constants: dict                # factor -> level (given at the top level, shared by every part)
    parts: list                    # [Part]; a plain [factors] table is one part named "main"

    @property
    def n_combinations(self) -> int:
        return sum(p.n_combinations for p in self.parts)

    @property
    def factors(self) -> dict:
        """The factors of a single-part sweep."""
        return self.parts[0].factors if len(self.parts) == 1 else {}


PART_KEYS = {"name", "description", "factors"}


def _resolve_file(value: str, folder: Path) -> str:
    """A file named relative to the sweep file, if it exists there; else the value (a built-in name)."""
    p = Path(value)
    if not p.is_absolute() and (folder / p).exists():
        return str((folder / p).resolve())
    return value


def parse_sweep(text: str, path="sweep", folder: Path | None = None) -> Sweep:
    """A Sweep from TOML text; raises SweepError with a one-line reason."""
    folder = Path(folder) if folder is not None else Path(".")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(d) - FIXED_KEYS - set(FACTORS))
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(FIXED_KEYS | set(FACTORS)))})")
    try:
        return _build_sweep(d, str(path), folder)
    except SweepError as exc:
        raise SweepError(f"{path}: {exc}") from None


def _factor_table(table, where: str, constants: dict) -> dict:
    if not isinstance(table, dict):
        raise SweepError(f"{where} must be a table of lists")
    factors = {}
    for key, levels in table.items():
        if key not in FACTORS:
            raise SweepError(f"unknown factor {key!r} (known: {', '.join(FACTORS)})")
        if key in constants:
            raise SweepError(f"{key!r} is given both as a constant and as a factor")
        if not (isinstance(levels, list) and levels):
            raise SweepError(f"{where}.{key}: {levels!r} is not a non-empty list of levels")
        canon = [FACTORS[key](f"{where}.{key}", v) for v in levels]
        keys = [json.dumps(c, sort_keys=True) for c in canon]
        if len(set(keys)) != len(keys):
            raise SweepError(f"{where}.{key}: {levels!r} has duplicate levels")
        factors[key] = canon
    return factors


def _constants(d: dict) -> dict:
    return {k: FACTORS[k](k, d[k]) for k in FACTORS if k in d}


def _parts(d: dict, shared: dict) -> list:
    if "parts" in d and "factors" in d:
        raise SweepError("give either [factors] or [[parts]], not both")
    if "parts" not in d:
        return [Part("main", {}, _factor_table(d.get("factors", {}), "factors", shared))]
    if not (isinstance(d["parts"], list) and d["parts"] and all(isinstance(p, dict) for p in d["parts"])):
        raise SweepError("[[parts]] must be a list of tables")
    parts = []
    for i, p in enumerate(d["parts"]):
        unknown = sorted(set(p) - PART_KEYS - set(FACTORS))
        if unknown:
            raise SweepError(f"parts[{i}]: unknown key {unknown[0]!r} (allowed: name, description, factors, "
                             "or a factor as a constant)")
        name = p.get("name")
        if not (isinstance(name, str) and name.strip()):
            raise SweepError(f"parts[{i}] needs a name")
        if name in [q.name for q in parts]:
            raise SweepError(f"parts: two parts are named {name!r}")
        own = _constants(p)
        both = sorted(set(own) & set(shared))
        if both:
            raise SweepError(f"parts[{i}] ({name}): {both[0]!r} is already a constant of the whole sweep")
        parts.append(Part(name, own, _factor_table(p.get("factors", {}), f"parts[{i}].factors", {**shared, **own})))
    return parts


def _build_sweep(d: dict, path: str, folder: Path) -> Sweep:
    for key in ("scene", "seeds"):
        if key not in d:
            raise SweepError(f"missing key {key!r}")
    seeds = d["seeds"]
    if not (isinstance(seeds, list) and seeds):
        raise SweepError(f"seeds: {seeds!r} is not a non-empty list of integers")
    seeds = [_num("seeds", s, lo=0, integer=True) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"seeds: {seeds} has duplicates")
    constants = _constants(d)
    parts = _parts(d, constants)
    for key in ("scene_overrides", "calib"):
        if not isinstance(d.get(key, {}), dict):
            raise SweepError(f"[{key}] must be a table")
    calib_opts = d.get("calib", {})
    for model, opts in calib_opts.items():
        if not isinstance(opts, dict):
            raise SweepError(f"calib.{model} must be a table of options")
    base = {k: d[k] for k in ("models", "compare_seeded") if k in d}
    if "models" in base:
        if not (isinstance(base["models"], list) and base["models"]):
            raise SweepError(f"models: {base['models']!r} is not a non-empty list")
        base["models"] = list(base["models"])
    scene = d["scene"]
    if not isinstance(scene, str):
        raise SweepError(f"scene: {scene!r} is not a scene file name")
    for text_key in ("name", "description"):
        if not isinstance(d.get(text_key, ""), str):
            raise SweepError(f"{text_key} must be a string")
    return Sweep(path=path, name=d.get("name", Path(path).stem), description=d.get("description", ""),
                 folder=str(folder), scene=_resolve_file(scene, folder), seeds=seeds, base=base,
                 scene_overrides=dict(d.get("scene_overrides", {})), calib=copy.deepcopy(calib_opts),
                 constants=constants, parts=parts)


def load_sweep(path) -> Sweep:
    path = Path(path)
    text = read_text(path, "sweep file", SweepError)
    return parse_sweep(text, path, path.parent)


# --- cells ----------------------------------------------------------------------------------------

@dataclasses.dataclass
class Cell:
    """One factor combination at one seed: its levels, the study config and its content id."""

    index: int
    part: str                      # the part of the sweep it belongs to ("main" for a plain [factors])
    levels: dict                   # factor -> level as given (only the factors the part crosses)
    seed: int
    study: dict                    # StudyConfig fields (scene as a complete dict)
    effective: dict                # every factor's effective value, for the results table
    id: str

    def label(self) -> str:
        parts = [f"{k}={_fmt_level(v)}" for k, v in self.levels.items()]
        return " ".join(([] if self.part == "main" else [f"[{self.part}]"]) + parts + [f"seed={self.seed}"])


def _fmt_level(v) -> str:
    if isinstance(v, list):
        rs = v if v and isinstance(v[0], list) else [v]
        return "+".join(f"{r[0]:.4g}-{r[1]:.4g}" for r in rs)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _log_split(lo: float, hi: float) -> list:
    """[lo, hi] -> the near and far thirds in log distance."""
    k = (hi / lo) ** (1.0 / 3.0)
    return [[lo, lo * k], [hi / k, hi]]


def _load_base_scene(sweep: Sweep) -> dict:
    if isinstance(sweep.scene, dict):
        return copy.deepcopy(sweep.scene)
    from scenes.scene import load_scene

    return load_scene(sweep.scene).to_dict()


def apply_pose_factors(scene: dict, levels: dict) -> dict:
    """The scene with pose_mode, distance_mm, n_poses, spp and tilt_deg applied (see module doc)."""
    s = copy.deepcopy(scene)
    p = s.setdefault("poses", {})
    old_mode = p.get("mode", "uniform")
    mode = levels.get("pose_mode", old_mode)
    old_ranges = p["distance_ranges_mm"] if old_mode == "near_far" else [p["distance_mm"]]
    ranges = levels.get("distance_mm", old_ranges)
    count = levels.get("n_poses", p.get("count"))
    for k in ("distance_mm", "distance_ranges_mm", "lines", "count"):
        p.pop(k, None)
    p["mode"] = mode
    if mode == "uniform":
        p["distance_mm"] = [min(r[0] for r in ranges), max(r[1] for r in ranges)]
        p["count"] = int(count)
    else:
        if len(ranges) == 1:
            ranges = _log_split(*ranges[0])
        if count % len(ranges):
            raise SweepError(f"n_poses = {count} with pose_mode near_far and {len(ranges)} distance ranges: "
                             "not a multiple of the number of ranges")
        p["distance_ranges_mm"] = [list(r) for r in ranges]
        p["lines"] = count // len(ranges)
        p["count"] = int(count)
    if "spp" in levels:
        s.setdefault("render", {})["spp"] = levels["spp"]
    if "tilt_deg" in levels:
        p["tilt_deg"] = list(levels["tilt_deg"])
    return s


def _calib_options(sweep: Sweep, levels: dict, truth) -> dict:
    """Per-model calib options: the sweep's [calib] plus the ame_variant and rho_s levels."""
    import calib

    known = {f.name for f in dataclasses.fields(calib.Options)}
    opts = copy.deepcopy(sweep.calib)
    ame = dict(opts.get("ame", {}))
    variant = levels.get("ame_variant", "both")
    for k, v in AME_VARIANTS[variant].items():
        if k not in known:
            raise SweepError(f"ame_variant = {variant!r} needs the calibration option {k!r}, which calib.Options "
                             f"does not have (known: {', '.join(sorted(known))})")
        ame[k] = v
    rho_s = levels.get("rho_s", "optimised")
    if rho_s == "fixed":
        if getattr(truth, "rho_s", None) is None:
            raise SweepError(f"rho_s = 'fixed' fixes it at the truth's rho_s, but the truth lens {truth.name!r} "
                             "is not an ame lens: give a number in px")
        ame["rho_s"] = float(truth.rho_s)
    elif rho_s != "optimised":
        ame["rho_s"] = float(rho_s)
    if ame:
        opts["ame"] = ame
    for model, o in opts.items():
        bad = sorted(set(o) - known)
        if bad:
            raise SweepError(f"calib.{model}: unknown calibration option {bad[0]!r} (known: {', '.join(sorted(known))})")
    return opts


def _effective(levels: dict, study: dict, scene: dict) -> dict:
    """Every factor's value as the cell runs it (sweep level, constant, or the default).

    distance_mm is the level as the sweep gives it (so both pose modes of one level group
    together); distance_ranges_mm are the ranges the scene actually draws from."""
    p = scene["poses"]
    ranges = p["distance_ranges_mm"] if p["mode"] == "near_far" else [p["distance_mm"]]
    eff = {
        "shift_scale": study["shift_scale"], "central_order": study["central_order"],
        "ame_variant": levels.get("ame_variant", "both"), "rho_s": levels.get("rho_s", "optimised"),
        "noise_px": study["noise_px"], "corners": study["corners"], "spp": scene["render"]["spp"],
        "n_poses": p["count"], "distance_mm": levels.get("distance_mm", ranges), "pose_mode": p["mode"],
        "lens": levels.get("lens") or scene.get("lens") or "pancam_like", "held_out_every": study["held_out_every"], "tilt_deg": p["tilt_deg"],
    }
    eff["distance_ranges_mm"] = ranges
    eff["distance_spread"] = max(r[1] for r in ranges) / min(r[0] for r in ranges)
    return eff


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default)


def cell_id(study: dict, observed=None) -> str:
    """Content hash of a cell: the truth lens's parameters (as observed), the normalised scene and
    every study key. `observed`: observed_truth(study), when the caller has it already."""
    key = dict(study)
    key["lens"] = lm.to_dict(observed if observed is not None else observed_truth(study))
    return hashlib.sha256(_canonical({"cell_version": CELL_VERSION, "study": key}).encode()).hexdigest()[:16]


def observed_truth(study: dict):
    """The truth lens the corners see: the study's (or the scene's) lens, shift-scaled, scaled as the
    scene renders it (exactly what harness.pipeline.run_study uses)."""
    from harness.pipeline import StudyConfig, truth_lens
    from scenes.scene import load_scene

    scene = load_scene(study["scene"])
    return scene.lens_for_render(truth_lens(StudyConfig(**_study_kwargs(study)), scene))


def _study_kwargs(study: dict) -> dict:
    kw = dict(study)
    kw["models"] = tuple(kw["models"])
    return kw


def make_study(sweep: Sweep, allv: dict, seed: int, base_scene: dict) -> dict:
    """(StudyConfig fields as a plain dict, the observed truth lens) of one cell; validated here,
    before any work."""
    from harness.pipeline import ConfigError, StudyConfig, scene_dict, truth_lens
    from scenes.scene import Scene, SceneError

    defaults = StudyConfig()
    lens = _resolve_file(allv["lens"], Path(sweep.folder)) if "lens" in allv else defaults.lens
    cfg = StudyConfig(lens=lens, scene=base_scene,  # lens None: the scene's lens
                      models=tuple(sweep.base.get("models", defaults.models)),
                      central_order=allv.get("central_order", defaults.central_order),
                      corners=allv.get("corners", defaults.corners),
                      compare_seeded=bool(sweep.base.get("compare_seeded", False)),
                      noise_px=allv.get("noise_px", defaults.noise_px),
                      held_out_every=allv.get("held_out_every", defaults.held_out_every),
                      shift_scale=allv.get("shift_scale", defaults.shift_scale),
                      scene_overrides=dict(sweep.scene_overrides), seed=seed)
    try:
        cfg.validate()
        scene = apply_pose_factors(scene_dict(cfg), allv)
        sc = Scene(scene, "scene")
        observed = sc.lens_for_render(truth_lens(cfg, sc))   # the truth as the corners see it
        sc.validate(observed)
    except (ConfigError, SceneError) as exc:
        raise SweepError(str(exc)) from None
    except lm.HhcalError as exc:
        raise SweepError(f"lens {cfg.lens!r}: {exc}") from None
    cfg.scene, cfg.scene_overrides = sc.to_dict(), {}
    cfg.calib = _calib_options(sweep, allv, observed)
    study = dataclasses.asdict(cfg)
    study["models"] = list(study["models"])
    return study, observed


def expand(sweep: Sweep) -> list[Cell]:
    """Every cell of the sweep in a fixed order: parts in file order, factors crossed in file order,
    seeds innermost. A cell two parts share appears in both (and runs once)."""
    base_scene = _load_base_scene(sweep)
    cells = []
    for part in sweep.parts:
        names = list(part.factors)
        ids = {}
        for combo in itertools.product(*(part.factors[n] for n in names)):
            levels = dict(zip(names, combo))
            allv = {**sweep.constants, **part.constants, **levels}
            for seed in sweep.seeds:
                where = " ".join(f"{k}={_fmt_level(v)}" for k, v in levels.items())
                try:
                    study, observed = make_study(sweep, allv, seed, base_scene)
                except SweepError as exc:
                    raise SweepError(f"{sweep.path}: cell {where or '(base)'}: {exc}") from None
                c = Cell(len(cells), part.name, levels, seed, study, _effective(allv, study, study["scene"]),
                         cell_id(study, observed))
                if c.id in ids:
                    raise SweepError(f"{sweep.path}: cells {ids[c.id]} and {c.label()} run the same study: "
                                     "a factor has no effect here")
                ids[c.id] = c.label()
                cells.append(c)
    return cells


# --- running one cell -------------------------------------------------------------------------------

def run_pipeline_cell(study: dict, cell_dir: str) -> dict:
    """The default cell function: harness.pipeline.run_study into cell_dir; returns the summary."""
    from harness.pipeline import StudyConfig, run_study

    return run_study(StudyConfig(**_study_kwargs(study)), cell_dir, quiet=True)


def _limit_threads():
    for k in THREAD_ENV:
        os.environ[k] = "1"


def _execute(cell_fn, study: dict, cell_dir: str):
    """Runs in the worker: ('ok', summary, seconds) or ('error', one-line reason, traceback)."""
    _limit_threads()
    t0 = time.perf_counter()
    try:
        summary = cell_fn(study, cell_dir)
        return "ok", json.loads(_canonical(summary)), time.perf_counter() - t0
    except Exception as exc:             # a failed cell must not stop the sweep
        return "error", f"{type(exc).__name__}: {exc}".splitlines()[0], traceback.format_exc()


SUMMARY = "summary.json"


def is_done(cell_dir: Path) -> bool:
    return (cell_dir / SUMMARY).is_file()


def _record(cell_dir: Path, outcome) -> None:
    """After a cell: make sure its summary is there (workers on another file system), or log the error."""
    status = outcome[0]
    if status == "ok":
        if not is_done(cell_dir):
            atomic_write_text(cell_dir / SUMMARY, json.dumps(outcome[1], indent=2) + "\n")
        (cell_dir / "error.txt").unlink(missing_ok=True)
    else:
        atomic_write_text(cell_dir / "error.txt", f"{outcome[1]}\n\n{outcome[2]}")


# --- executors ------------------------------------------------------------------------------------

def _pool_context():
    # spawn, not fork: the parent may hold Dr.Jit / BLAS threads, and fork copies their locks
    return multiprocessing.get_context("spawn")


def _with_thread_env(fn):
    """Run fn with one BLAS thread in the environment children inherit."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    _limit_threads()
    try:
        return fn()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_local(tasks, cell_fn, workers: int, on_done):
    """tasks: [(cell, cell_dir)]; calls on_done(cell, outcome) as cells finish."""
    if workers <= 1:
        for cell, d in tasks:
            on_done(cell, _execute(cell_fn, cell.study, str(d)))
        return
    def start():
        return cf.ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context())
    pool = _with_thread_env(start)
    try:
        futs = {pool.submit(_execute, cell_fn, cell.study, str(d)): cell for cell, d in tasks}
        for fut in cf.as_completed(futs):
            on_done(futs[fut], _future_outcome(fut))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _future_outcome(fut):
    try:
        return fut.result()
    except Exception as exc:             # the worker process died (killed, out of memory)
        return "error", f"worker lost: {type(exc).__name__}: {exc}".splitlines()[0], ""


def run_dask(tasks, cell_fn, scheduler, on_done):
    """The same on a dask.distributed cluster at `scheduler` (an address, or a Client/cluster object)."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SweepError("--scheduler needs dask[distributed] (pip install 'dask[distributed]')") from None
    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, timeout=30) if own else scheduler
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    try:
        futs = {}
        for cell, d in tasks:
            f = client.submit(_execute, cell_fn, cell.study, str(d), key=f"hhcal-cell-{cell.id}", pure=False)
            futs[f] = cell
        for fut in as_completed(list(futs)):
            on_done(futs[fut], _future_outcome(fut))
    except BaseException:
        client.cancel(list(futs))
        raise
    finally:
        if own:
            client.close()


# --- the sweep run --------------------------------------------------------------------------------

class Progress:
    """One line per finished cell on stderr: done / total, elapsed, ETA."""

    def __init__(self, total: int, already: int, enabled: bool):
        self.total, self.done, self.ran, self.enabled = total, already, 0, enabled
        self.t0 = time.perf_counter()

    def say(self, msg: str):
        if self.enabled:
            print(f"hhcal ablate: {msg}", file=sys.stderr, flush=True)

    def step(self, cell: Cell, outcome):
        self.done += 1
        self.ran += 1
        el = time.perf_counter() - self.t0
        left = self.total - self.done
        eta = el / self.ran * left
        what = f"{outcome[2]:.1f} s" if outcome[0] == "ok" else f"FAILED ({outcome[1]})"
        self.say(f"[{self.done}/{self.total}] {cell.id} {cell.label()}: {what}; elapsed {_dur(el)}, ETA {_dur(eta)}")


def _dur(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run_sweep(sweep: Sweep | str | Path, out_dir, *, workers: int | None = None, scheduler=None,
              cell_fn=run_pipeline_cell, max_cells: int | None = None, quiet: bool = False,
              report: bool = True) -> dict:
    """Run every unfinished cell, then rebuild results.csv, timings.csv and report.md.

    Returns {"cells": N, "done": n finished, "failed": [ids], "ran": n run now, "results": DataFrame}.
    """
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    out = Path(out_dir)
    cells = expand(sweep)
    cells_dir = out / "cells"
    first = {}
    for c in cells:
        first.setdefault(c.id, c)                                       # first occurrence, sweep order
    unique = list(first.values())
    pending = [c for c in unique if not is_done(cells_dir / c.id)]
    todo = pending if max_cells is None else pending[:max(0, int(max_cells))]
    prog = Progress(len(unique), len(unique) - len(pending), not quiet)
    where = f"Dask scheduler {scheduler}" if scheduler is not None else f"{_workers(workers, len(todo))} local worker(s)"
    shared = f" ({len(cells) - len(unique)} shared by two parts)" if len(cells) > len(unique) else ""
    prog.say(f"{len(unique)} cells{shared} ({sweep.n_combinations} combinations x {len(sweep.seeds)} seeds), "
             f"{prog.done} already done, running {len(todo)} on {where}")
    write_plan(sweep, cells, out)
    tasks = []
    for c in todo:
        d = cells_dir / c.id
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / "cell.json", json.dumps(cell_record(c), indent=2, default=json_default) + "\n")
        tasks.append((c, d))
    failed = []

    def on_done(cell, outcome):
        _record(cells_dir / cell.id, outcome)
        if outcome[0] != "ok":
            failed.append(cell.id)
        prog.step(cell, outcome)

    try:
        if scheduler is not None:
            run_dask(tasks, cell_fn, scheduler, on_done)
        else:
            run_local(tasks, cell_fn, _workers(workers, len(tasks)), on_done)
    finally:                              # an interrupted sweep still leaves a table of what finished
        results = write_results(sweep, cells, out)
    all_failed = [c.id for c in unique if (cells_dir / c.id / "error.txt").is_file() and not is_done(cells_dir / c.id)]
    done = sum(is_done(cells_dir / c.id) for c in unique)
    info = {"cells": len(unique), "done": done, "failed": all_failed, "ran": prog.ran, "results": results,
            "seconds": time.perf_counter() - prog.t0}
    if report:
        from reports.ablation import write_ablation_report

        info["report"] = write_ablation_report(out, sweep_info(sweep, cells, all_failed), results)
    prog.say(f"{done}/{len(unique)} cells finished ({len(all_failed)} failed); results: {out / 'results.csv'}")
    return info


def _workers(workers, n_tasks) -> int:
    w = workers if workers is not None else (os.cpu_count() or 1)
    return max(1, min(int(w), max(n_tasks, 1)))


def cell_record(c: Cell) -> dict:
    return {"cell_id": c.id, "cell_version": CELL_VERSION, "part": c.part, "seed": c.seed, "levels": c.levels,
            "effective": c.effective, "study": c.study}


def sweep_info(sweep: Sweep, cells: list, failed: list) -> dict:
    return {"name": sweep.name, "description": sweep.description, "path": sweep.path, "seeds": sweep.seeds,
            "constants": sweep.constants, "n_cells": len({c.id for c in cells}), "failed": failed,
            "parts": [{"name": p.name, "constants": p.constants, "factors": p.factors,
                       "n_cells": sum(c.part == p.name for c in cells)} for p in sweep.parts],
            "models": list(cells[0].study["models"]) if cells else []}


def write_plan(sweep: Sweep, cells: list, out: Path) -> None:
    """DIR/plan.csv: every cell of the sweep with its id and levels (what the sweep will run)."""
    rows = [{"part": c.part, "cell_id": c.id, "seed": c.seed, **{k: _fmt_level(v) for k, v in c.levels.items()}}
            for c in cells]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "plan.csv", pd.DataFrame(rows).to_csv(index=False))


# --- results -----------------------------------------------------------------------------------------

RAY_KEYS = ("angle_p50_deg", "angle_p95_deg", "angle_max_deg", "angle_nf_p95_deg", "angle_hf_p95_deg",
            "reproj_1m_p95_px", "reproj_10m_p95_px", "ray_dist_p95_mm")
PUPIL_KEYS = ("c2", "std_c2", "rel_std_c2", "b2", "std_b2", "truth_c2", "truth_b2", "z_c2", "z_b2", "r_o_edge_mm",
              "std_r_o_edge_mm", "truth_r_o_edge_mm", "test_test", "test_statistic", "test_p_value",
              "test_rms_no_pupil", "verdict")
TOP_SKIP = {"central_label", "ame_label", "rms_convention"}


def _scalar(v) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def summary_row(s: dict) -> dict:
    """The figures of one summary.json as flat columns (labels of the summary's models as suffixes)."""
    row = {k: v for k, v in s.items() if k not in TOP_SKIP and _scalar(v) and not isinstance(v, str)}
    for label in s.get("models", {}):
        reg = (s.get("regions") or {}).get(label, {})
        for region in ("NF", "HF"):
            if region in reg:
                row[f"rms_{region.lower()}_{label}"] = reg[region].get("rms_coord")
        t1 = (s.get("table1") or {}).get(label, {})
        if "rms_coord" in t1:
            row[f"rms_{label}"] = t1["rms_coord"]
        ray = (s.get("ray_error") or {}).get(label, {})
        for k in RAY_KEYS:
            if k in ray:
                row[f"{k}_{label}"] = ray[k]
        held = (s.get("held_out") or {}).get(label, {})
        if "rms_coord" in held:
            row[f"held_out_rms_{label}"] = held["rms_coord"]
        fit = (s.get("fit") or {}).get(label, {})
        for k in ("converged", "iterations", "rho_s"):
            if k in fit:
                row[f"fit_{k}_{label}"] = fit[k]
    for mode, det in (s.get("detector") or {}).items():
        for k in ("rms_coord_px", "detection_rate"):
            if k in det:
                row[f"detector_{k}_{mode}"] = det[k]
    pupil = s.get("pupil") or {}
    for k in PUPIL_KEYS:
        if k in pupil and _scalar(pupil[k]):
            row[f"pupil_{k}"] = pupil[k]
    return row


def corner_noise(row: dict) -> float:
    """The corner error the fits see (px per coordinate): noise_px, combined with the detector's
    error against truth for rendered corners."""
    if row["corners"] == "truth":
        return float(row["noise_px"])
    det = row.get(f"detector_rms_coord_px_{row['corners']}")
    return math.hypot(det, row["noise_px"]) if det is not None and math.isfinite(det) else math.nan


def factor_columns(c: Cell) -> dict:
    e = c.effective
    row = {"part": c.part, "cell_id": c.id, "seed": c.seed}
    for k in FACTORS:
        v = e[k]
        row[k] = _fmt_level(v) if k in ("distance_mm", "tilt_deg") else v
    row["distance_ranges_mm"] = _fmt_level(e["distance_ranges_mm"])
    row["distance_spread"] = e["distance_spread"]
    return row


def read_summary(cell_dir: Path) -> dict | None:
    try:
        return json.loads((cell_dir / SUMMARY).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_results(sweep: Sweep, cells: list, out: Path) -> pd.DataFrame:
    """results.csv and timings.csv from every finished cell, in the sweep's order (atomic)."""
    rows, times, seen = [], [], set()
    for c in cells:
        s = read_summary(out / "cells" / c.id)
        if s is None:
            continue
        row = {**factor_columns(c), **summary_row(s)}
        row["corner_noise_px"] = corner_noise(row)
        rows.append(row)
        if c.id not in seen:
            seen.add(c.id)
            times.append({"cell_id": c.id, **{k: v for k, v in (s.get("timings") or {}).items() if _scalar(v)}})
    cols = list(dict.fromkeys(k for r in rows for k in r))
    df = pd.DataFrame(rows, columns=cols or ["part", "cell_id", "seed", *FACTORS])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.csv", df.to_csv(index=False))
    atomic_write_text(out / "timings.csv", pd.DataFrame(times).to_csv(index=False))
    return df


def clean_orphans(sweep: Sweep, out: Path) -> list:
    """Cell folders in DIR/cells that this sweep does not use (kept by default: other sweeps may)."""
    ids = {c.id for c in expand(sweep)}
    d = out / "cells"
    return sorted(p.name for p in d.iterdir() if p.is_dir() and p.name not in ids) if d.is_dir() else []


# --- command line --------------------------------------------------------------------------------

def add_arguments(p) -> None:
    p.add_argument("--sweep", required=True, help="sweep file (TOML; see harness/ablate.py)")
    p.add_argument("--out", required=True, help="output folder: cells/, results.csv, timings.csv, report.md")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count; 1: no pool)")
    p.add_argument("--scheduler", default=None, help="run on a Dask cluster at this address (tcp://host:port)")
    p.add_argument("--max-cells", type=int, default=None, help="run at most this many unfinished cells, then stop")
    p.add_argument("--dry-run", action="store_true", help="list the cells and which are done; run nothing")
    p.add_argument("--prune", action="store_true", help="delete cell folders in OUT/cells this sweep does not use")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise SweepError(f"--workers {args.workers}: must be at least 1")
    if args.workers is not None and args.scheduler is not None:
        raise SweepError("--workers and --scheduler exclude each other (the cluster has its own workers)")
    sweep = load_sweep(args.sweep)
    out = Path(args.out)
    if args.dry_run:
        cells = expand(sweep)
        for c in cells:
            print(f"{c.id}  {'done' if is_done(out / 'cells' / c.id) else 'todo'}  {c.label()}")
        print(f"{len(cells)} cells")
        return 0
    if args.prune:
        for name in clean_orphans(sweep, out):
            shutil.rmtree(out / "cells" / name)
            print(f"removed {out / 'cells' / name}", file=sys.stderr)
    info = run_sweep(sweep, out, workers=args.workers, scheduler=args.scheduler, max_cells=args.max_cells,
                     quiet=args.quiet)
    for line in (info.get("report") or {}).get("headline", []):
        print(line)
    print(f"report: {out / 'report.md'}")
    return 1 if info["failed"] else 0


if __name__ == "__main__":
    from harness.cli import main

    sys.exit(main(["ablate", *sys.argv[1:]]))
