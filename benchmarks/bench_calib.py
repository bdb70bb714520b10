"""make bench-calib: calibrator timings against cv2.fisheye.calibrate on the same corners (issue 5).

60 synthetic poses x 54 corners of pancam_like (2048 px), 0.1 px corner noise. Timed in one
run, on one machine: our ocam fit and the full AME pipeline (rho_s search and nested
no-pupil fit included) on every corner; cv2.fisheye.calibrate and our kb on the corners
with zenith below 85 degrees (cv2's fisheye model ends at 90), and again below 75 degrees
(where cv2 still converges on this lens). Prints a markdown table with ratios to
cv2.fisheye.calibrate. Timings never go into tests; this is where they live.

    python -m benchmarks.bench_calib [--poses 60] [--repeat 3] [--scale 1.0] [--seed 1] [--profile]

--profile: the AME pipeline once on the same corners, its stage table and hot spots
(benchmarks.profile_calib) instead of the comparison.
"""
from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

import calib
import lens_models as lm
from calib.synthetic import synthetic_set

from .profile_calib import profile_ame, tables


def _best_time(fn, repeat):
    """((best wall s, best CPU s), last result): CPU seconds of this process (every thread: cv2's
    too) are the steadier figure on a shared machine."""
    wall, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return (wall, cpu), out


def cv2_fisheye(corners, image_size, f_guess):
    """cv2.fisheye.calibrate on a corners table: (rms per point, K, D).

    Started from the truth's on-axis focal length and the image centre (cv2's own default
    start leaves no undistortable point in the wide views of this lens); ours start from
    nothing but the corners, so this favours the baseline."""
    obj, img = [], []
    for _, g in corners.groupby("pose"):
        obj.append(g[["X", "Y", "Z"]].to_numpy(np.float64).reshape(-1, 1, 3))
        img.append(g[["u", "v"]].to_numpy(np.float64).reshape(-1, 1, 2))
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    w, h = image_size
    K0 = np.array([[f_guess, 0, (w - 1) / 2], [0, f_guess, (h - 1) / 2], [0, 0, 1.0]])
    rms, K, D, _, _ = cv2.fisheye.calibrate(obj, img, image_size, K0, np.zeros((4, 1)), flags=flags)
    return rms, K, D


def _restricted(corners, zmax):
    n = corners[corners["zenith_deg"] < zmax]
    return n[n.groupby("pose")["corner"].transform("size") >= 8]


def bench_corners(poses=60, scale=1.0, seed=1, noise=0.1):
    """(truth lens, corners table) of the benchmark's case."""
    lens = lm.resolve(f"pancam_like@{scale:g}") if scale != 1 else lm.resolve("pancam_like")
    print(f"bench-calib: {poses} poses of pancam_like {lens.image_size[0]} px, noise {noise} px", file=sys.stderr)
    return lens, synthetic_set(lens, poses, seed, noise_px=noise)[1]


def run_bench(poses=60, repeat=3, scale=1.0, seed=1, noise=0.1, limits=(85.0, 75.0)):
    """Rows (fit, corners, n, seconds, rms per point or None, reference seconds) and the AME result."""
    lens, corners = bench_corners(poses, scale, seed, noise)
    size = lens.image_size
    f_guess = abs(float(lens.poly[0]))
    rows, ref = [], None
    for zmax in limits:
        narrow = _restricted(corners, zmax)
        print(f"  Z < {zmax:g}: cv2.fisheye.calibrate, kb ...", file=sys.stderr)
        try:
            t_cv, (rms_cv, _, _) = _best_time(lambda: cv2_fisheye(narrow, size, f_guess), repeat)
        except cv2.error as exc:
            first = next((ln for ln in str(exc).splitlines() if ln.startswith(">")), str(exc))
            t_cv, rms_cv = None, f"failed ({first.lstrip('> ').strip()[:70]})"
        t_kb, r_kb = _best_time(lambda: calib.calibrate(narrow, "kb", size), repeat)
        rows.append(("cv2.fisheye.calibrate (kb)", f"Z < {zmax:g}", len(narrow), t_cv, rms_cv, t_cv))
        rows.append(("hhcal kb", f"Z < {zmax:g}", len(narrow), t_kb, r_kb.fit["rms_point"], t_cv))
        ref = t_cv if ref is None else ref
    print("  ocam ...", file=sys.stderr)
    t_oc, r_oc = _best_time(lambda: calib.calibrate(corners, "ocam", size), repeat)
    rows.append(("hhcal ocam (order 4)", "all", len(corners), t_oc, r_oc.fit["rms_point"], ref))
    print("  ame (full pipeline) ...", file=sys.stderr)
    t_am, r_am = _best_time(lambda: calib.calibrate(corners, "ame", size), 1)
    rows.append(("hhcal ame (rho_s search + nested test)", "all", len(corners), t_am, r_am.fit["rms_point"], ref))
    return rows, r_am


def table(rows) -> str:
    """Markdown; ratios against cv2.fisheye.calibrate on the same corners (ocam, ame: its first run that
    worked), in wall and in CPU seconds."""
    out = ["| fit | corners | n | wall s | x cv2.fisheye | CPU s | x cv2.fisheye (CPU) | rms per point (px) |",
           "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name, sel, n, t, rms, ref in rows:
        cells = []
        for i in (0, 1):
            cells.append(f"{t[i]:.3f}" if t is not None else "-")
            cells.append(f"{t[i] / ref[i]:.2f}" if (t is not None and ref) else "-")
        rs = f"{rms:.4f}" if isinstance(rms, float) else str(rms)
        out.append(f"| {name} | {sel} | {n} | {' | '.join(cells)} | {rs} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_calib", description=__doc__.splitlines()[0])
    p.add_argument("--poses", type=int, default=60)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--profile", action="store_true", help="AME's stage table and hot spots (benchmarks.profile_calib)")
    a = p.parse_args(argv)
    if a.profile:
        lens, corners = bench_corners(a.poses, a.scale, a.seed)
        rows, hot, total, res = profile_ame(corners, lens.image_size)
        print(tables(rows, hot, total))
        print(f"\nAME: rho_s = {res.fit['rho_s']:.4f} px, {res.fit['verdict']}")
        return 0
    rows, r_am = run_bench(a.poses, a.repeat, a.scale, a.seed)
    print(table(rows))
    print(f"\nAME: rho_s = {r_am.fit['rho_s']:.1f} px, {r_am.fit['verdict']}")
    print("targets: kb and ocam <= 1.00 x cv2.fisheye, full AME <= 3 x (issue 19; best of "
          f"{a.repeat} runs for the first three rows, one run for AME)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
