"""`make bench-detect`: seconds per image of blind detection beside cv2.findChessboardCornersSB alone,
on the same rendered images, at 1024 and 2048 px (issue 4).

    python -m benchmarks.bench_detect [--sizes 1024 2048] [--poses 6] [--reps 2] [--out DIR]
    python -m benchmarks.bench_detect --accuracy [--sizes 1024 2048] [--boards 8] [--seed 7]

--accuracy instead measures the detector against truth per 10-degree zenith bin, blind and
seeded (0.5 px offsets), on accuracy_scene(size): the scene of tests/test_detect.py (8 boards
wholly inside the image circle, centres within 115 degrees, 16 spp) rendered at each size;
--boards / --seed draw more boards of the same kind (boards that then cross the image circle's
rim are rejected by the detector: partial boards). Beside the RMS, the median sigma_px the
detector reports (the information its fit found in the pixels) and the ratios to the near-axis
bin (the first with at least 20 corners).

The images are a pancam_like data set rendered once per size with harness.render (cached in
DIR/data_<size>; boards from 0 to 120 degrees zenith, 16 spp). For each image: harness.detect's
blind detection (the valid region measured from the image, finders with fallbacks, orientation,
checks, subpixel refinement) and
cv2.findChessboardCornersSB(EXHAUSTIVE | ACCURACY) alone on the same 8-bit image, alternated,
`reps` times each; the table gives median seconds per image, the ratio, the ratio on the images
SB finds (the issue's target: at most 1.5; summed seconds over those images, and the range of the
per-image ratios), the same ratios in CPU seconds of this process (steadier than wall time on a
loaded machine; SB's threads count; a search run in another process, blind.ISOLATE, would not), and
how many boards each found, and the machine's load average while the size ran (ratios on a loaded
machine drift: compare runs at a like load, or the CPU ratios). Image reading is not timed. Prints a markdown table and writes it with a JSON copy to DIR.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import cv2

from common.atomic import atomic_write_text
from common.jsonfile import write_markdown_and_json

from harness import detect as D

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


def cell_geometry(truth, report):
    """Per row of a zenith report: median (cell height px, angle between the corner's two board
    lines deg) of the visible true corners in that bin, from the true grid (subpix.grid_axes)."""
    import numpy as np

    from harness.detect import subpix
    z, h, ang = [], [], []
    for _, t in truth.groupby("pose"):
        t = t.sort_values("corner")
        grid = t[["u", "v"]].to_numpy().reshape(t["Y"].nunique(), t["X"].nunique(), 2)
        e_i, e_j, _, _ = D.corner_axes(grid)
        cos = np.abs((e_i * e_j).sum(1)) / (np.linalg.norm(e_i, axis=1) * np.linalg.norm(e_j, axis=1))
        vis = t["visible"].to_numpy() == 1
        z.append(t["zenith_deg"].to_numpy()[vis])
        h.append(subpix._cell_height(e_i, e_j)[vis])
        ang.append(np.degrees(np.arccos(np.clip(cos, 0, 1)))[vis])
    z, h, ang = map(np.concatenate, (z, h, ang))
    out = []
    for lo, hi in zip(report["zenith_lo"], report["zenith_hi"]):
        sel = (z >= lo) & (z < hi)
        out.append((float(np.median(h[sel])), float(np.median(ang[sel]))) if sel.any() else (np.nan, np.nan))
    return out


def accuracy(size: int, out_dir: Path, boards: int = 8, seed: int | None = None) -> str:
    """Per-bin table (markdown) of blind and seeded detection against truth; CSV + PNG in out_dir."""
    from harness.dataset import load_dataset
    from harness.detect.report import write_zenith_report, zenith_report
    from harness.render import render_dataset
    from scenes.scene import load_scene

    scene = accuracy_scene(size)
    tag = f"accuracy_{size}"
    if boards != 8 or seed is not None:
        scene["poses"]["count"], scene["seed"] = boards, scene["seed"] if seed is None else seed
        tag = f"accuracy_{size}_{boards}b_s{scene['seed']}"
    ds_dir = render_dataset(None, load_scene(scene), out_dir / tag, progress=False)
    truth = load_dataset(ds_dir).truth
    reports = {}
    for mode in ("blind", "seeded"):
        corners, _ = D.detect_dataset(ds_dir, mode=mode, seed_offset_px=0.5, seed=3, quiet=False)
        reports[mode] = zenith_report(corners, truth)
        write_zenith_report(reports[mode], out_dir / f"{tag}_{mode}", f"{mode} detection, {size} px, 16 spp")
    b, s = reports["blind"], reports["seeded"]
    geo = cell_geometry(truth, b)
    lines = [f"{size} px, 16 spp, {truth['pose'].nunique()} boards, scene seed {scene['seed']} "
             "(RMS per coordinate and median reported sigma_px, px; median true cell height, px, and angle "
             "between the two lines of a corner, deg)", "",
             "| zenith (deg) | visible | blind rate | blind RMS | blind bias du, dv | blind sigma_px | seeded RMS "
             "| cell height | line angle |",
             "|---|---|---|---|---|---|---|---|---|"]
    for i in range(len(b)):
        lines.append(f"| {b.zenith_lo[i]:.0f}-{b.zenith_hi[i]:.0f} | {b.visible[i]} | {b.rate[i]:.2f} | "
                     f"{b.rms_coord[i]:.3f} | {b.bias_du[i]:+.3f}, {b.bias_dv[i]:+.3f} | {b.sigma_median[i]:.3f} | "
                     f"{s.rms_coord[i]:.3f} | {geo[i][0]:.1f} | {geo[i][1]:.0f} |")
    upto = b["zenith_hi"] <= 120
    ref = b[b["visible"] >= 20].iloc[0]
    rate = b.loc[upto, "detected"].sum() / b.loc[upto, "visible"].sum()
    lines += ["", f"To 120 degrees: blind detects {rate:.1%} of the visible corners; largest bin / near-axis bin "
              f"({ref.zenith_lo:.0f}-{ref.zenith_hi:.0f} deg): RMS {(b.loc[upto, 'rms_coord'] / ref.rms_coord).max():.2f}x, "
              f"reported sigma_px {(b.loc[upto, 'sigma_median'] / ref.sigma_median).max():.2f}x, "
              f"seeded RMS {(s.loc[upto, 'rms_coord'] / s.loc[b['visible'] >= 20, 'rms_coord'].iloc[0]).max():.2f}x"]
    return "\n".join(lines)


def _median_time(fn, reps):
    """(median wall seconds, median CPU seconds of this process, fn's result) over reps calls."""
    times, cpu, out = [], [], None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), statistics.median(cpu), out


def bench_size(size: int, poses: int, reps: int, out_dir: Path) -> dict:
    from harness.dataset import load_dataset
    from harness.render import render_dataset
    from scenes.scene import load_scene

    ds = load_dataset(render_dataset(None, load_scene(bench_scene(size, poses)), out_dir / f"data_{size}",
                                     progress=False))
    load0 = os.getloadavg()[0]
    board = D.scene_board(ds.scene)
    ours, sb, cpu_ours, cpu_sb, found_ours, found_sb, sb_ok = [], [], [], [], 0, 0, []
    for i, path in enumerate(ds.image_paths):
        img = D.read_image(path)
        img8 = D.to_uint8(img)
        t_sb, c_sb, ok_sb = _median_time(lambda: cv2.findChessboardCornersSB(img8, board.inner, flags=SB_ONLY_FLAGS)[0],
                                         reps)
        t_ours, c_ours, res = _median_time(lambda: D.detect_blind(img, board, D.measure_valid(img)), reps)
        sb.append(t_sb)
        ours.append(t_ours)
        cpu_sb.append(c_sb)
        cpu_ours.append(c_ours)
        found_sb += bool(ok_sb)
        found_ours += res.ok
        sb_ok.append(bool(ok_sb))
        print(f"bench-detect {size}px [{i + 1}/{len(ds.image_paths)}]: ours {t_ours:.2f} s ({res.detector if res.ok else 'no board: ' + res.reason}), "
              f"SB alone {t_sb:.2f} s ({'found' if ok_sb else 'not found'})", file=sys.stderr, flush=True)
    n = len(ds.image_paths)
    load = os.getloadavg()[0]                     # the machine's load (1 min) after the size: timings drift with it
    on_sb = [(o, b) for o, b, k in zip(ours, sb, sb_ok) if k]      # the target: images SB finds
    cpu_on_sb = [(o, b) for o, b, k in zip(cpu_ours, cpu_sb, sb_ok) if k]
    per_image = [o / b for o, b in on_sb]
    return {"size": size, "images": n, "ours_s": statistics.mean(ours), "sb_s": statistics.mean(sb),
            "ratio": statistics.mean(ours) / statistics.mean(sb), "found_ours": found_ours, "found_sb": found_sb,
            "ratio_sb_found": (sum(o for o, _ in on_sb) / sum(b for _, b in on_sb)) if on_sb else float("nan"),
            "ratio_sb_found_range": [min(per_image), max(per_image)] if per_image else None,
            "cpu_ratio": sum(cpu_ours) / sum(cpu_sb), "load_1min": load, "load_start_1min": load0,
            "cpu_ratio_sb_found": (sum(o for o, _ in cpu_on_sb) / sum(b for _, b in cpu_on_sb)) if cpu_on_sb else float("nan")}


def table(rows) -> str:
    lines = ["| image | images | blind detect (s/img) | findChessboardCornersSB alone (s/img) | ratio | ratio on images SB "
             "finds (target <= 1.5): all, per image | CPU ratio: all, on images SB finds | boards found: ours / SB "
             "| load (1 min, start - end) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rng = r["ratio_sb_found_range"]
        span = f"{rng[0]:.2f}-{rng[1]:.2f}" if rng else "-"
        cpu = f"{r['cpu_ratio']:.2f}, {r['cpu_ratio_sb_found']:.2f}"
        lines.append(f"| {r['size']} px | {r['images']} | {r['ours_s']:.2f} | {r['sb_s']:.2f} | {r['ratio']:.2f} | "
                     f"{r['ratio_sb_found']:.2f}, {span} | {cpu} | {r['found_ours']} / {r['found_sb']} | "
                     f"{r['load_start_1min']:.1f} - {r['load_1min']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_detect", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_detect"))
    ap.add_argument("--accuracy", action="store_true", help="per-zenith-bin accuracy against truth instead of timings")
    ap.add_argument("--boards", type=int, default=8, help="--accuracy: boards in the scene (default 8: the test's scene)")
    ap.add_argument("--seed", type=int, default=None, help="--accuracy: scene seed (default: the test's, 7)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.accuracy:
        text = "\n\n".join(accuracy(s, out, args.boards, args.seed) for s in args.sizes)
        print(text)
        name = "accuracy.md" if args.boards == 8 and args.seed is None else f"accuracy_{args.boards}b_s{args.seed}.md"
        atomic_write_text(out / name, text + "\n")
        return 0
    rows = [bench_size(s, args.poses, args.reps, out) for s in args.sizes]
    text = table(rows)
    print(text)
    write_markdown_and_json(out / "bench_detect", text, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
