"""`make bench-models`: seconds of project and unproject per lens model, beside OpenCV.

For N points (default 1,000,000) on one core, times project and unproject of every
registered model (the example lenses of lens_models.examples, every term switched on, and
the built-in pancam_like) and, in the same run and on the same points, the baseline
cv2.fisheye.projectPoints with the kb example's parameters. Ratios are against that baseline,
so the table means the same on a noisy shared machine. Each figure is the best of --repeat runs.

Points lie at 0.2-20 m (log-uniform), the range of calibration boards and scenes. One more row
times the example ame lens (20 mm pupil shift) at 5 cm-20 m: points inside the caustic disc
of a moving pupil (92 mm there) need project's bracketing scan, its slow path.

    python -m benchmarks.bench_models [--n 1000000] [--repeat 3] [--out table.md]
"""
from __future__ import annotations

import os

# one core: set before numpy / OpenCV start their thread pools
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import lens_models as lm  # noqa: E402
from common.atomic import atomic_write_text
from lens_models.examples import example_lens, pixels_in_view, points_in_view  # noqa: E402


def best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def cv2_fisheye_baseline(kb, pts, repeat: int) -> float:
    import cv2

    cv2.setNumThreads(1)
    K = np.array([[kb.fx, 0.0, kb.center[0]], [0.0, kb.fy, kb.center[1]], [0.0, 0.0, 1.0]])
    D = np.asarray(kb.k, float).reshape(4, 1)
    obj = np.ascontiguousarray(pts.reshape(-1, 1, 3))
    z = np.zeros((3, 1))
    return best_time(lambda: cv2.fisheye.projectPoints(obj, z, z, K, D), repeat)


def lenses():
    out = [(name, example_lens(name)) for name in ("ocam", "ame", "kb", "pinhole", "raytable")]
    out.append(("ame (pancam_like)", lm.builtin("pancam_like")))
    return out


DIST_MM = (200.0, 20000.0)
NEAR_DIST_MM = (50.0, 20000.0)


def run_bench(n: int, repeat: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    rows = []
    kb = example_lens("kb")
    kb_pts = points_in_view(kb, n, rng, dist=DIST_MM)
    base = cv2_fisheye_baseline(kb, kb_pts, repeat)
    rows.append(("cv2.fisheye.projectPoints (kb example)", base, float("nan")))
    cases = lenses() + [("ame, points from 5 cm (slow path)", example_lens("ame"))]
    for name, m in cases:
        print(f"bench-models: {name} ...", file=sys.stderr, flush=True)
        dist = NEAR_DIST_MM if "slow path" in name else DIST_MM
        pts = kb_pts if name == "kb" else points_in_view(m, n, rng, dist=dist)
        q = pixels_in_view(m, n, rng)
        t_proj = best_time(lambda: m.project(pts), repeat)
        t_unproj = best_time(lambda: m.unproject(q), repeat)
        rows.append((name, t_proj, t_unproj))
    return base, rows


def format_table(n: int, base: float, rows) -> str:
    lines = [f"{n:,} points at 0.2-20 m, one core, best of repeats; "
             "ratio = seconds / cv2.fisheye.projectPoints seconds in the same run",
             "",
             "| model | project s | project ratio | unproject s | unproject ratio |",
             "|---|---:|---:|---:|---:|"]
    for name, tp, tu in rows:
        us = "" if np.isnan(tu) else f"{tu:.3f}"
        ur = "" if np.isnan(tu) else f"{tu / base:.2f}"
        lines.append(f"| {name} | {tp:.3f} | {tp / base:.2f} | {us} | {ur} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_models", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="number of points (default 1e6)")
    ap.add_argument("--repeat", type=int, default=3, help="repeats; the best is reported")
    ap.add_argument("--out", help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    base, rows = run_bench(args.n, args.repeat)
    table = format_table(args.n, base, rows)
    print(table)
    if args.out:
        atomic_write_text(args.out, table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
