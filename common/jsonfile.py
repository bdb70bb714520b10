"""JSON for hhcal's own files: numpy scalars and arrays as numbers, NaN/inf as null, written atomically."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text


def json_default(o):
    """`default=` hook for json.dumps: numpy scalars, arrays and paths."""
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def nan_to_none(o):
    """The same structure with every non-finite float replaced by None (strict JSON)."""
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [nan_to_none(v) for v in o]
    return o


def dumps(obj, strict: bool = False, **kw) -> str:
    """JSON text; strict=True writes NaN/inf as null instead of JavaScript's NaN."""
    if strict:
        obj = nan_to_none(json.loads(json.dumps(obj, default=json_default)))
        return json.dumps(obj, allow_nan=False, **kw)
    return json.dumps(obj, default=json_default, **kw)


def write_json(obj, path, strict: bool = True) -> None:
    """Indented JSON file, written atomically (NaN/inf as null unless strict=False)."""
    atomic_write_text(path, dumps(obj, strict=strict, indent=2) + "\n")


def write_markdown_and_json(stem, text: str, obj) -> None:
    """A benchmark's table as <stem>.md and its rows as <stem>.json, both atomic."""
    from pathlib import Path
    stem = Path(stem)
    atomic_write_text(stem.with_name(stem.name + ".md"), text + "\n")
    write_json(obj, stem.with_name(stem.name + ".json"), strict=False)
