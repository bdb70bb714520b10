"""Where the AME pipeline's time goes (issue 19 part 1): stage table and hot spots.

Stages are timed by wrapping the pipeline's own stage functions for the duration of one run
(wall and CPU seconds: on a shared machine CPU seconds are the steadier figure); hot spots are
cProfile's own time of the functions, grouped by what they do. Timings never go into tests.

    python -m benchmarks.bench_calib --profile [--poses 60] [--seed 1]
"""
from __future__ import annotations

import contextlib
import cProfile
import pstats
import time

import calib
import calib.fit.ame as ame
import calib.fit.ame_search as ame_search
import calib.fit.ocam as ocam
from calib import geometry, init_central, solver
from lens_models.radial import RadialModel

# (label, module, attribute): nested stages are listed inside their parents and subtracted
STAGES = [
    ("central ocam fit", ame, "central_start"),
    ("second start (central fit of order + 2)", ame, "_inner_start"),
    ("  of these two: linear init + centre search", ocam, "central_init"),
    ("heuristic (the paper's sequence, each start)", ame, "_best_heuristic"),
    ("rho_s scan (grid + Brent)", ame_search.AmeSearch, "search"),
    ("  of it: Brent in the best cell", ame_search.scipy.optimize, "minimize_scalar"),
    ("final joint + nested fit", ame_search.AmeSearch, "refine"),
]

# hot spots: cumulative CPU time of these functions, less that of the second one where given
HOT = [
    ("project: root solve, fast path", RadialModel._solve_rho, RadialModel._solve_rho_guarded),
    ("project: root solve, guarded path (points near a moving pupil's caustic)", RadialModel._solve_rho_guarded),
    ("project: analytic Jacobian", RadialModel._jacobians),
    ("model construction (zenith scan, tables)", RadialModel._finish),
    ("pose transform and its Jacobian", geometry.transform),
    ("normal equations", solver._Normal.__init__),
    ("damped solve (Schur complement)", solver._Normal.solve),
    ("central linear init (centre search)", init_central.search_center),
]


@contextlib.contextmanager
def _timed(record):
    """Wrap every STAGES function to add its wall and CPU seconds to record[label]."""
    saved = []
    for label, owner, attr in STAGES:
        fn = getattr(owner, attr)
        saved.append((owner, attr, fn))

        def wrapped(*a, _fn=fn, _label=label, **k):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                w, c = record.get(_label, (0.0, 0.0))
                record[_label] = (w + time.perf_counter() - w0, c + time.process_time() - c0)

        setattr(owner, attr, wrapped)
    try:
        yield record
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)


def profile_ame(corners, image_size):
    """(stage rows [(label, wall, cpu)], hot rows [(group, cpu seconds)], total (wall, cpu), result).

    Two runs: the stage table from one without the profiler (its overhead would skew it), the
    hot spots from a second one under cProfile with a CPU clock."""
    record = {}
    with _timed(record):
        w0, c0 = time.perf_counter(), time.process_time()
        res = calib.calibrate(corners, "ame", image_size)
        total = (time.perf_counter() - w0, time.process_time() - c0)
    rows = [(label, *record.get(label, (0.0, 0.0))) for label, _, _ in STAGES]
    top = [r for r in rows if not r[0].startswith("  ")]
    rest = (total[0] - sum(r[1] for r in top), total[1] - sum(r[2] for r in top))
    rows.append(("the rest (result tables, covariance, nested test)", *rest))
    prof = cProfile.Profile(time.process_time)
    prof.enable()
    calib.calibrate(corners, "ame", image_size)
    prof.disable()
    stats = pstats.Stats(prof).stats

    def cum(fn):
        c = fn.__code__
        return stats.get((c.co_filename, c.co_firstlineno, c.co_name), (0, 0, 0, 0.0))[3]

    hot_rows = [(h[0], cum(h[1]) - (cum(h[2]) if len(h) > 2 else 0.0)) for h in HOT]
    profiled = cum(calib.calibrate)
    hot_rows.append(("everything else", profiled - sum(v for _, v in hot_rows)))
    return rows, hot_rows, total, res


def tables(rows, hot_rows, total) -> str:
    out = ["| AME stage | wall s | CPU s | CPU share |", "|---|---:|---:|---:|"]
    for label, w, c in rows:
        out.append(f"| {label.replace('  ', '- ')} | {w:.2f} | {c:.2f} | {c / total[1]:.0%} |")
    out.append(f"| total | {total[0]:.2f} | {total[1]:.2f} | 100% |")
    prof_total = sum(v for _, v in hot_rows)
    out += ["", "| hot spot (cProfile, cumulative CPU time) | CPU s | share |", "|---|---:|---:|"]
    out += [f"| {g} | {v:.2f} | {v / prof_total:.0%} |" for g, v in hot_rows]
    return "\n".join(out)
