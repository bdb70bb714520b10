"""Sweep files: parsing and validation into a Sweep (base settings, shared constants, crossed parts)."""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
from pathlib import Path

from common.errors import read_text
from harness.sweep.factors import FACTORS, SweepError, check_number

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


def resolve_file(value: str, folder: Path) -> str:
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
    seeds = [check_number("seeds", s, lo=0, integer=True) for s in seeds]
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
                 folder=str(folder), scene=resolve_file(scene, folder), seeds=seeds, base=base,
                 scene_overrides=dict(d.get("scene_overrides", {})), calib=copy.deepcopy(calib_opts),
                 constants=constants, parts=parts)


def load_sweep(path) -> Sweep:
    path = Path(path)
    text = read_text(path, "sweep file", SweepError)
    return parse_sweep(text, path, path.parent)

