"""The hhcal command line (SPEC 8): one command, subcommands that wrap the stages.

Each stage lives in its own module with `add_arguments(parser)` and `run(args)`; this file
dispatches, and is the one error path: user mistakes (HhcalError), bad argument values (the
limits below) and OS errors (a read-only folder, a folder where a file is needed, a full disk)
become one line on stderr and exit status 2, never a traceback. Warnings raised while a command
runs are held back: one line each after a success, dropped after an error (the error is the
one line). Before a stage runs, its output paths are checked (common.outputs): an output that
is one of its inputs or a data set's own file is refused.

Only the chosen subcommand's module is imported: one stage that fails to import (a module
being moved) does not take the others down.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import sys
import warnings
from pathlib import Path

from common.errors import HhcalError

# subcommand -> (module or tuple of candidate modules, the first importable wins; one-line help)
STAGES = {
    "lens": ("harness.lens_cli", "inspect, convert and scale lens files"),
    "render": ("harness.render", "render a chessboard data set through a lens (SPEC 5)"),
    "detect": ("harness.detect", "detect chessboard corners in a data set or image folder (SPEC 6)"),
    "calibrate": ("calib.cli", "fit a lens model to a corners table"),
    "compare": ("reports.compare", "compare a calibration with its truth lens (SPEC 7)"),
    "bench": ("harness.bench", "render -> detect -> calibrate -> compare -> report"),
    "ablate": ("harness.sweep.cli", "parameter sweeps (pupil shift, order, noise)"),
    "crossval": ("harness.crossval_cli", "cross-validate a calibration: fold fits' difference against its prediction"),
    "report": ("harness.realset_cli", "real-set report: residuals, uncertainty maps, cross-validation, panorama"),
}


class ArgumentError(HhcalError):
    """A command-line value outside what the stage can use."""


# --- argument limits: dest -> (test, what it must be); checked for any stage that has the dest ---

def _finite(x):
    return isinstance(x, (int, float)) and math.isfinite(x)


ARG_LIMITS = {
    "scale": (lambda x: _finite(x) and x > 0, "a finite number > 0"),
    "seed_offset_px": (lambda x: _finite(x) and 0 <= x <= 10,
                       "in [0, 10] px (seeded refinement starts near the truth)"),
    "seed": (lambda x: not isinstance(x, int) or x >= 0, "an integer >= 0"),
    "pupil_bound_mm": (lambda x: _finite(x) and x > 0, "a finite number of mm > 0"),
    "rho_s": (lambda x: _finite(x) and x > 0, "a finite number of px > 0"),
    "f_scale": (lambda x: _finite(x) and x > 0, "a finite number of px > 0"),
    "max_iter": (lambda x: x >= 1, "at least 1"),
    "max_cells": (lambda x: x >= 1, "at least 1"),
    "workers": (lambda x: x >= 1, "at least 1"),
    "order": (lambda x: 1 <= x <= 20, "in 1..20"),
    "grid": (lambda x: x >= 2, "at least 2"),
    "square_mm": (lambda x: _finite(x) and x > 0, "a finite number of mm > 0"),
    "inner": (lambda v: all(x >= 2 for x in v), "two integers >= 2"),
    "image_size": (lambda v: all(x >= 8 for x in v), "two integers >= 8 (W H in px)"),
}


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def check_arguments(args) -> None:
    for dest, (ok, what) in ARG_LIMITS.items():
        v = getattr(args, dest, None)
        if v is not None and not ok(v):
            shown = " ".join(map(str, v)) if isinstance(v, (list, tuple)) else v
            raise ArgumentError(f"{_flag(dest)} {shown}: must be {what}")


# --- outputs: per stage, which arguments are inputs, output files, output folders, name parts ---

def _detect_images_csv(args):
    if getattr(args, "out", None) is None:
        return None
    out = Path(args.out)
    return out.with_name(out.stem + "_images.csv")


# render and calibrate check their own outputs (they derive them: render_dataset, calib.cli)
OUTPUTS = {
    "lens": {"inputs": ("lens",), "files": ("out",)},
    "detect": {"inputs": ("dir",), "files": ("out", _detect_images_csv), "dirs": ("report_dir",)},
    "compare": {"inputs": ("result", "truth", "held_out"), "dirs": ("out",), "names": ("label",)},
    "bench": {"inputs": ("config",), "dirs": ("out",)},
    "ablate": {"inputs": ("sweep",), "dirs": ("out",)},
}


def check_dataset_inputs(inputs) -> None:
    """A data set given as an input is verified against its manifest before the stage reads any
    of it (blind detection reads only its images, yet a damaged one must be refused, by name)."""
    from harness.dataset import looks_like_dataset, verify_dataset

    for p in inputs:
        if isinstance(p, (str, Path)) and looks_like_dataset(p):
            verify_dataset(p)


def check_outputs(command: str, args) -> None:
    from common.outputs import check_name, check_output_dir, check_output_files

    spec = OUTPUTS.get(command)
    if not spec:
        return
    get = lambda k: k(args) if callable(k) else getattr(args, k, None)  # noqa: E731
    inputs = [get(k) for k in spec.get("inputs", ())]
    check_dataset_inputs(inputs)
    check_output_files([get(k) for k in spec.get("files", ())], inputs)
    for k in spec.get("dirs", ()):
        check_output_dir(get(k), inputs)
    for k in spec.get("names", ()):
        check_name(get(k), _flag(k))


# --- parser and dispatch --------------------------------------------------------------------

def _chosen(argv) -> str | None:
    """The subcommand named in argv (the first word that is one), or None."""
    for a in argv:
        if a in STAGES:
            return a
        if not a.startswith("-"):
            return None
    return None


def _module(mods) -> str | None:
    for mod in (mods,) if isinstance(mods, str) else mods:
        try:
            if importlib.util.find_spec(mod) is not None:
                return mod
        except ImportError:      # a parent package that is not there
            continue
    return None


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (its default prints the whole usage block above it)."""

    def error(self, message):
        print(f"{self.prog}: error: {message.splitlines()[0]} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def build_parser(only: str | None = None, every: bool = False):
    """The parser with the arguments of subcommand `only` (every: of all of them)."""
    parser = _Parser(prog="hhcal", description="hyper-hemispherical lens calibration harness")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (mods, help_) in STAGES.items():
        mod = _module(mods)
        if mod is None:
            continue
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=mod)
        if every or name == only:
            importlib.import_module(mod).add_arguments(p)
    return parser


def _os_error_line(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else ""
    if exc.filename2 is not None:
        where = f"{where} -> {exc.filename2}"
    why = exc.strerror or type(exc).__name__
    if isinstance(exc, FileNotFoundError):
        why = "no such file or folder"
    return f"{where}: {why}" if where else f"{why} ({exc})"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_chosen(argv))
    args = parser.parse_args(argv)
    caught = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            check_arguments(args)
            check_outputs(args.command, args)
            rc = importlib.import_module(args._module).run(args)
    except HhcalError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"hhcal {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hhcal {args.command}: error: {_os_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hhcal {args.command}: interrupted", file=sys.stderr)
        return 130
    seen = set()
    for w in caught:
        line = f"hhcal {args.command}: warning: {w.category.__name__}: {str(w.message).splitlines()[0] if str(w.message) else ''}"
        if line not in seen:
            seen.add(line)
            print(line, file=sys.stderr)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
