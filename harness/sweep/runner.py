"""Running a sweep: every unfinished cell on an executor, then the tables and the report."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from common.atomic import atomic_write_text
from common.jsonfile import json_default
from harness.sweep.cells import Cell, expand
from harness.sweep.executors import run_dask, run_local, run_pipeline_cell
from harness.sweep.results import cell_record, is_done, record_outcome, sweep_info, write_plan, write_results
from harness.sweep.spec import Sweep, load_sweep

# --- the sweep run --------------------------------------------------------------------------------

def write_line(text: str, stream=None) -> None:
    """Print one line on stream (default stdout). A stream whose reader has gone (`| head -1`, a closed
    terminal) is pointed at /dev/null from then on: what is printed never stops the work."""
    stream = sys.stdout if stream is None else stream
    try:
        print(text, file=stream, flush=True)
    except OSError:                       # BrokenPipeError, EIO
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())
        except (OSError, ValueError):     # not a file descriptor (a test's capture): nothing to point
            pass


class Progress:
    """One line per finished cell on stderr: done / total, elapsed, ETA."""

    def __init__(self, total: int, already: int, enabled: bool):
        self.total, self.done, self.ran, self.enabled = total, already, 0, enabled
        self.t0 = time.perf_counter()

    def say(self, msg: str):
        if self.enabled:
            write_line(f"hhcal ablate: {msg}", sys.stderr)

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
        record_outcome(cells_dir / cell.id, outcome)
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


