"""Cells: one factor combination at one seed, its study config and its content id."""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
from pathlib import Path

import lens_models as lm
from common.jsonfile import json_default
from harness.sweep.factors import AME, AME_VARIANTS, CONFIG_FACTORS, SweepError
from harness.sweep.spec import Sweep, resolve_file

CELL_VERSION = 1            # bump when a change alters what a cell computes: invalidates every cell id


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
        parts = [f"{k}={fmt_level(v)}" for k, v in self.levels.items()]
        return " ".join(([] if self.part == "main" else [f"[{self.part}]"]) + parts + [f"seed={self.seed}"])


def fmt_level(v) -> str:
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
    """Per-model calib options: the sweep's [calib] plus the ame_variant and CONFIG_FACTORS levels."""
    import calib

    known = {f.name for f in dataclasses.fields(calib.Options)}
    opts = copy.deepcopy(sweep.calib)
    ame = dict(opts.get(AME, {}))
    variant = levels.get("ame_variant", "both")
    for k, v in AME_VARIANTS[variant].items():
        if k not in known:
            raise SweepError(f"ame_variant = {variant!r} needs the calibration option {k!r}, which calib.Options "
                             f"does not have (known: {', '.join(sorted(known))})")
        ame[k] = v
    for key in CONFIG_FACTORS:
        level = levels.get(key, "optimised")
        if level == "fixed":
            truth_config = truth.config()
            if key not in truth_config:
                raise SweepError(f"{key} = 'fixed' fixes it at the truth's value, but the truth lens {truth.name!r} "
                                 f"({truth.model_name}) has no {key}: give a number")
            ame[key] = float(truth_config[key])
        elif level != "optimised":
            ame[key] = float(level)
    if ame:
        opts[AME] = ame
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
        "ame_variant": levels.get("ame_variant", "both"), **{k: levels.get(k, "optimised") for k in CONFIG_FACTORS},
        "noise_px": study["noise_px"], "corners": study["corners"], "spp": scene["render"]["spp"],
        "n_poses": p["count"], "distance_mm": levels.get("distance_mm", ranges), "pose_mode": p["mode"],
        "lens": levels.get("lens") or scene.get("lens") or "pancam_like", "held_out_every": study["held_out_every"], "tilt_deg": p["tilt_deg"],
    }
    eff["distance_ranges_mm"] = ranges
    eff["distance_spread"] = max(r[1] for r in ranges) / min(r[0] for r in ranges)
    return eff


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default)


def cell_id(study: dict, observed=None) -> str:
    """Content hash of a cell: the truth lens's parameters (as observed), the normalised scene and
    every study key. `observed`: observed_truth(study), when the caller has it already."""
    key = dict(study)
    key["lens"] = lm.to_dict(observed if observed is not None else observed_truth(study))
    return hashlib.sha256(canonical_json({"cell_version": CELL_VERSION, "study": key}).encode()).hexdigest()[:16]


def observed_truth(study: dict):
    """The truth lens the corners see: the study's (or the scene's) lens, shift-scaled, scaled as the
    scene renders it (exactly what harness.pipeline.run_study uses)."""
    from harness.pipeline import StudyConfig, truth_lens
    from scenes.scene import load_scene

    scene = load_scene(study["scene"])
    return scene.lens_for_render(truth_lens(StudyConfig(**study_kwargs(study)), scene))


def study_kwargs(study: dict) -> dict:
    kw = dict(study)
    kw["models"] = tuple(kw["models"])
    return kw


def make_study(sweep: Sweep, allv: dict, seed: int, base_scene: dict) -> tuple[dict, lm.LensModel]:
    """(StudyConfig fields as a plain dict, the observed truth lens) of one cell; validated here,
    before any work."""
    from harness.pipeline import ConfigError, StudyConfig, scene_dict, truth_lens
    from scenes.scene import Scene, SceneError

    defaults = StudyConfig()
    lens = resolve_file(allv["lens"], Path(sweep.folder)) if "lens" in allv else defaults.lens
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
                where = " ".join(f"{k}={fmt_level(v)}" for k, v in levels.items())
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


