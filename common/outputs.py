"""Where a command may write (issue 20): never over one of its inputs, never into a data set.

Every command calls these before it writes anything, so that a wrong --out is one line and
exit status 2 instead of a destroyed input:

    from common.outputs import check_output_files, check_output_dir, check_name
    check_output_files([out, out.with_suffix(".poses.csv")], inputs=[args.corners])
    check_output_dir(args.out, inputs=[args.lens, args.scene])
    label = check_name(args.label, "--label")      # a file-name part, never a path

A data set (SPEC 5) is a folder with manifest.json of format "hhcal-dataset", or a folder a
render is writing now (its lock file). Its own files are the manifest's, the manifest itself,
everything under images/, and the lock: no other command writes there.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from .errors import HhcalError

MANIFEST = "manifest.json"
LOCK = ".hhcal-render.lock"      # written by harness.render while it renders a folder


class OutputError(HhcalError):
    """An output path that would destroy an input or a data set, or cannot be a file/folder."""


def _real(p) -> Path:
    return Path(os.path.realpath(os.fspath(p)))


def _same(a: Path, b: Path) -> bool:
    if _real(a) == _real(b):
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)     # hard links
    except OSError:
        return False


def _existing_inputs(inputs) -> list[Path]:
    """Inputs that are paths on disk (a built-in lens name such as pancam_like@0.25 is not)."""
    out = []
    for p in inputs:
        if p is None or not isinstance(p, (str, os.PathLike)):
            continue
        p = Path(p)
        if p.exists():
            out.append(p)
    return out


def is_dataset(folder) -> bool:
    """True for a data set folder: a manifest of format hhcal-dataset, or a render's lock."""
    folder = Path(folder)
    if (folder / LOCK).exists():
        return True
    try:
        man = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(man, dict) and man.get("format") == "hhcal-dataset"


def dataset_files(folder) -> set[str]:
    """The data set's own files, relative POSIX paths (manifest.json and the lock included)."""
    folder = Path(folder)
    names = {MANIFEST, LOCK}
    try:
        man = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        names |= set((man.get("files") or {}) if isinstance(man, dict) else {})
    except (OSError, ValueError, AttributeError):
        pass
    return names


def enclosing_dataset(path) -> Path | None:
    """The data set folder that holds `path` (its parent or an ancestor), or None."""
    for folder in _real(path).parents:
        if is_dataset(folder):
            return folder
    return None


def _dataset_owns(path: Path) -> Path | None:
    root = enclosing_dataset(path)
    if root is None:
        return None
    rel = _real(path).relative_to(root)
    if rel.as_posix() in dataset_files(root) or rel.parts[0] == "images":
        return root
    return None


def _check_nearest_parent(out: Path) -> None:
    """The nearest existing parent of `out` must be a folder (a file there makes mkdir fail)."""
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise OutputError(f"{out}: {parent} is a file, not a folder")


def check_output_files(outputs, inputs=()) -> None:
    """Refuse file outputs that are an input, a folder, or one of a data set's own files."""
    ins = _existing_inputs(inputs)
    for out in outputs:
        if out is None:
            continue
        out = Path(out)
        for inp in ins:
            if _same(out, inp):
                raise OutputError(f"{out}: this output is also an input ({inp}); writing it would destroy the "
                                  "input: choose another output path")
        if out.is_dir():
            raise OutputError(f"{out}: is a folder; a file path is needed here")
        root = _dataset_owns(out)
        if root is not None:
            raise OutputError(f"{out}: is a file of the data set {root}; write outputs outside the data set")
        _check_nearest_parent(out)


def check_output_dir(out, inputs=(), *, dataset_ok: bool = False) -> None:
    """Refuse an output folder that is a file, an input file's folder content, or inside a data set.

    dataset_ok: the folder may itself be a data set (hhcal render writes its own)."""
    if out is None:
        return
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: is a file; a folder is needed here")
    _check_nearest_parent(out)
    for inp in _existing_inputs(inputs):
        if inp.is_dir() and _same(out, inp) and not dataset_ok:
            raise OutputError(f"{out}: this output folder is also an input; choose another one")
    if not dataset_ok and is_dataset(out):
        raise OutputError(f"{out}: is a data set; write outputs outside it")
    if _dataset_owns(out) is not None:
        raise OutputError(f"{out}: lies inside the data set {enclosing_dataset(out)}; write outputs outside it")


def check_name(name, what: str = "name"):
    """A name used as part of a file name: no folder separators, no '..', nothing hidden."""
    if name is None:
        return None
    s = str(name)
    if not s or "/" in s or "\\" in s or s in (".", "..") or s.startswith(".") or "\0" in s:
        raise OutputError(f"{what} {s!r}: must be a plain name (no '/', no leading '.'), "
                          "it becomes part of a file name")
    return s
