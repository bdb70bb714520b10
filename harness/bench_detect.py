"""`make bench-detect`: seconds per image of blind detection beside cv2.findChessboardCornersSB alone,
on the same rendered images, at 1024 and 2048 px (issue 4).

    python -m harness.bench_detect [--sizes 1024 2048] [--poses 6] [--reps 2] [--out DIR]
    python -m harness.bench_detect --accuracy [--sizes 1024 2048]

--accuracy instead measures the detector against truth per 10-degree zenith bin, blind and
seeded (0.5 px offsets), on accuracy_scene(size): the scene of tests/test_detect.py (8 boards
wholly inside the image circle, centres within 115 degrees, 16 spp) rendered at each size.

The images are a pancam_like data set rendered once per size with harness.render (cached in
DIR/data_<size>; boards from 0 to 120 degrees zenith, 16 spp). For each image: harness.detect's
blind detection (finders with fallbacks, orientation, checks, subpixel refinement) and
cv2.findChessboardCornersSB(EXHAUSTIVE | ACCURACY) alone on the same 8-bit image, alternated,
`reps` times each; the table gives median seconds per image, the ratio, and how many boards each
found. Image reading is not timed. Prints a markdown table and writes it with a JSON copy to DIR.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import cv2

import lens_models as lm

from . import detect as D

ROOT = Path(__file__).resolve().parents[1]
SB_ONLY_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


def bench_scene(size: int, poses: int) -> dict:
    return {
        "seed": 21, "name": f"bench_detect_{size}", "lens": "pancam_like",
        "board": {"squares": [10, 7], "square_mm": 100.0},
        "poses": {"mode": "uniform", "count": poses, "zenith_deg": [0.0, 110.0], "azimuth_deg": [0.0, 360.0],
                  "distance_mm": [800.0, 1600.0], "tilt_deg": [0.0, 40.0]},
        "render": {"spp": 16, "sampler": "stratified", "variant": "llvm_ad_rgb", "image_scale": size / 2048},
    }


def accuracy_scene(size: int = 1024) -> dict:
    """The detector accuracy scene (tests/test_detect.py uses it at 1024 px): pancam_like, 8 boards
    wholly visible with centres within 115 degrees, corners to about 124 degrees, 16 spp."""
    return {
        "seed": 7, "name": f"detect_check_{size}", "lens": "pancam_like",
        "board": {"squares": [10, 7], "square_mm": 100.0},
        "poses": {"mode": "uniform", "count": 8, "zenith_deg": [0.0, 115.0], "azimuth_deg": [0.0, 360.0],
                  "distance_mm": [700.0, 1400.0], "tilt_deg": [0.0, 40.0]},
        "render": {"spp": 16, "sampler": "stratified", "variant": "llvm_ad_rgb", "image_scale": size / 2048},
    }


def accuracy(size: int, out_dir: Path) -> str:
    """Per-bin table (markdown) of blind and seeded detection against truth; CSV + PNG in out_dir."""
    from .dataset import load_dataset
    from .detect_report import write_zenith_report, zenith_report
    from .render import render_dataset
    from .scene import load_scene

    ds_dir = render_dataset(None, load_scene(accuracy_scene(size)), out_dir / f"accuracy_{size}", progress=False)
    truth = load_dataset(ds_dir).truth
    reports = {}
    for mode in ("blind", "seeded"):
        corners, _ = D.detect_dataset(ds_dir, mode=mode, seed_offset_px=0.5, seed=3, quiet=False)
        reports[mode] = zenith_report(corners, truth)
        write_zenith_report(reports[mode], out_dir / f"accuracy_{size}_{mode}", f"{mode} detection, {size} px, 16 spp")
    b, s = reports["blind"], reports["seeded"]
    lines = [f"{size} px, 16 spp, {truth['pose'].nunique()} boards (RMS per coordinate, px)", "",
             "| zenith (deg) | visible | blind rate | blind RMS | blind bias du, dv | seeded RMS |",
             "|---|---|---|---|---|---|"]
    for i in range(len(b)):
        lines.append(f"| {b.zenith_lo[i]:.0f}-{b.zenith_hi[i]:.0f} | {b.visible[i]} | {b.rate[i]:.2f} | "
                     f"{b.rms_coord[i]:.3f} | {b.bias_du[i]:+.3f}, {b.bias_dv[i]:+.3f} | {s.rms_coord[i]:.3f} |")
    return "\n".join(lines)


def _median_time(fn, reps):
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def bench_size(size: int, poses: int, reps: int, out_dir: Path) -> dict:
    from .dataset import load_dataset
    from .render import render_dataset
    from .scene import load_scene

    ds = load_dataset(render_dataset(None, load_scene(bench_scene(size, poses)), out_dir / f"data_{size}",
                                     progress=False))
    board = D._scene_board(ds.scene)
    ours, sb, found_ours, found_sb = [], [], 0, 0
    for i, path in enumerate(ds.image_paths):
        img = D.read_image(path)
        img8 = D.to_uint8(img)
        t_sb, ok_sb = _median_time(lambda: cv2.findChessboardCornersSB(img8, (board.nx, board.ny), flags=SB_ONLY_FLAGS)[0], reps)
        t_ours, res = _median_time(lambda: D.detect_blind(img, board), reps)
        sb.append(t_sb)
        ours.append(t_ours)
        found_sb += bool(ok_sb)
        found_ours += res.ok
        print(f"bench-detect {size}px [{i + 1}/{len(ds.image_paths)}]: ours {t_ours:.2f} s ({res.detector if res.ok else 'no board: ' + res.reason}), "
              f"SB alone {t_sb:.2f} s ({'found' if ok_sb else 'not found'})", file=sys.stderr, flush=True)
    n = len(ds.image_paths)
    return {"size": size, "images": n, "ours_s": statistics.mean(ours), "sb_s": statistics.mean(sb),
            "ratio": statistics.mean(ours) / statistics.mean(sb), "found_ours": found_ours, "found_sb": found_sb}


def table(rows) -> str:
    lines = ["| image | images | blind detect (s/img) | findChessboardCornersSB alone (s/img) | ratio | boards found: ours / SB |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} px | {r['images']} | {r['ours_s']:.2f} | {r['sb_s']:.2f} | {r['ratio']:.2f} | "
                     f"{r['found_ours']} / {r['found_sb']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_detect", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_detect"))
    ap.add_argument("--accuracy", action="store_true", help="per-zenith-bin accuracy against truth instead of timings")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.accuracy:
        text = "\n\n".join(accuracy(s, out) for s in args.sizes)
        print(text)
        lm.atomic_write_text(out / "accuracy.md", text + "\n")
        return 0
    rows = [bench_size(s, args.poses, args.reps, out) for s in args.sizes]
    text = table(rows)
    print(text)
    lm.atomic_write_text(out / "bench_detect.md", text + "\n")
    lm.atomic_write_text(out / "bench_detect.json", json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
