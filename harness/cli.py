"""The hhcal command line (SPEC 8): one command, subcommands that wrap the stages.

Each stage lives in its own module with `add_arguments(parser)` and `run(args)`; this file
only dispatches. User mistakes (HhcalError, missing files) become one line on stderr and
exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from common.errors import HhcalError

# subcommand -> (module, one-line help); a module that is not importable is not offered
STAGES = {
    "lens": ("harness.lens_cli", "inspect, convert and scale lens files"),
    "render": ("harness.render", "render a chessboard data set through a lens (SPEC 5)"),
    "detect": ("harness.detect", "detect chessboard corners in a data set or image folder (SPEC 6)"),
    "calibrate": ("calib.cli", "fit a lens model to a corners table"),
    "compare": ("reports.compare", "compare a calibration with its truth lens (SPEC 7)"),
    "bench": ("harness.bench", "render -> detect -> calibrate -> compare -> report"),
    "ablate": ("harness.ablate", "parameter sweeps (pupil shift, order, noise)"),
}


def _available():
    out = {}
    for name, (mod, help_) in STAGES.items():
        spec = importlib.util.find_spec(mod)
        if spec is not None:
            out[name] = (mod, help_)
    return out


def build_parser():
    parser = argparse.ArgumentParser(prog="hhcal", description="hyper-hemispherical lens calibration harness")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (mod, help_) in _available().items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=mod)
        importlib.import_module(mod).add_arguments(p)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = importlib.import_module(args._module).run(args)
    except HhcalError as exc:
        print(f"hhcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"hhcal {args.command}: error: {exc.filename or exc}: no such file", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hhcal {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
