"""`hhcal ablate`: the command line of the sweeps (the sweep file format: harness.sweep)."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

from harness.sweep.cells import expand
from harness.sweep.factors import SweepError
from harness.sweep.results import clean_orphans, is_done
from harness.sweep.runner import run_sweep, write_line
from harness.sweep.spec import load_sweep

# --- command line --------------------------------------------------------------------------------

def add_arguments(p) -> None:
    p.add_argument("--sweep", required=True, help="sweep file (TOML; see harness/sweep/__init__.py)")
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
            write_line(f"{c.id}  {'done' if is_done(out / 'cells' / c.id) else 'todo'}  {c.label()}")
        write_line(f"{len(cells)} cells")
        return 0
    if args.prune:
        for name in clean_orphans(sweep, out):
            shutil.rmtree(out / "cells" / name)
            write_line(f"removed {out / 'cells' / name}", sys.stderr)
    info = run_sweep(sweep, out, workers=args.workers, scheduler=args.scheduler, max_cells=args.max_cells,
                     quiet=args.quiet)
    for line in (info.get("report") or {}).get("headline", []):
        write_line(line)
    write_line(f"report: {out / 'report.md'}")
    return 1 if info["failed"] else 0


if __name__ == "__main__":
    from harness.cli import main

    sys.exit(main(["ablate", *sys.argv[1:]]))
