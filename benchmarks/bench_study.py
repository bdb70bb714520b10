"""`make bench-study`: seconds of whole studies (render cached) beside a baseline measured in the
same run: cv2.findChessboardCornersSB alone over the same images (issue 19 part 4).

    python -m benchmarks.bench_study [--configs scenes/bench_default.toml scenes/pancam_60.toml]
                                     [--out DIR] [--jobs N]

For each study config: `hhcal bench`'s run_study into DIR/<config name> (its data set is rendered
once and cached there; the rendering is reported, not counted), then SB alone (EXHAUSTIVE |
ACCURACY, the 8-bit image the finders see) on every image of its data set, serially, in the same
process. The table gives each stage's seconds from the study's summary.json (detection blind and
seeded, calibration, report), the study's seconds without the render, SB's seconds, their ratio,
and the issue's target (synth-bench <= 60 s, pancam_60 <= 180 s). --jobs sets HHCAL_DETECT_JOBS
(detection worker processes; 1: serial). Prints a markdown table and writes it with a JSON copy.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from common.jsonfile import write_markdown_and_json

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = {"bench_default": 60.0, "pancam_60": 180.0}      # issue 19 part 4, render cached
STAGES = ("detect_blind_s", "detect_seeded_s", "calibrate_ocam_s", "calibrate_ame_s", "report_s")


def sb_alone(dataset: Path) -> tuple[float, int, int]:
    """(seconds, images, boards found) of findChessboardCornersSB alone over the data set's images."""
    import cv2

    from harness import detect as D
    from harness.detect.batch import blind_inputs

    board, paths, _ = blind_inputs(dataset)
    total, found = 0.0, 0
    for p in paths:
        img8 = D.to_uint8(D.read_image(p))
        t0 = time.perf_counter()
        ok, _ = cv2.findChessboardCornersSB(img8, board.inner, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        total += time.perf_counter() - t0
        found += bool(ok)
    return total, len(paths), found


def bench_config(config: Path, out: Path) -> dict:
    from harness.pipeline import load_config, run_study

    name = config.stem
    t0 = time.perf_counter()
    summary = run_study(load_config(config), out / name)
    wall = time.perf_counter() - t0
    t = summary["timings"]
    study_s = t["total_s"] - t.get("render_s", 0.0)
    print(f"bench-study {name}: study {study_s:.1f} s without the render ({t.get('render_s', 0.0):.1f} s render); "
          "SB alone over its images ...", file=sys.stderr, flush=True)
    sb_s, n, found = sb_alone(out / name / "dataset")
    row = {"config": name, "images": n, "render_s": t.get("render_s", 0.0), "wall_s": wall,
           **{k: t.get(k) for k in STAGES}, "study_s": study_s, "sb_alone_s": sb_s, "sb_found": found,
           "ratio_to_sb": study_s / sb_s, "target_s": TARGET_S.get(name),
           "detect_jobs": os.environ.get("HHCAL_DETECT_JOBS", "default")}
    return row


def table(rows) -> str:
    def s(x):
        return "-" if x is None else f"{x:.1f}"
    lines = ["| study | images | detect blind s | detect seeded s | calibrate ocam + ame s | report s | study s (render "
             "cached) | target s | SB alone over the images s | study / SB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cal = (r["calibrate_ocam_s"] or 0.0) + (r["calibrate_ame_s"] or 0.0)
        lines.append(f"| {r['config']} | {r['images']} | {s(r['detect_blind_s'])} | {s(r['detect_seeded_s'])} | {cal:.1f} | "
                     f"{s(r['report_s'])} | {r['study_s']:.1f} | {s(r['target_s'])} | {r['sb_alone_s']:.1f} "
                     f"({r['sb_found']} found) | {r['ratio_to_sb']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_study", description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=[str(ROOT / "scenes" / "bench_default.toml")])
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_study"))
    ap.add_argument("--jobs", type=int, default=None, help="detection worker processes (HHCAL_DETECT_JOBS)")
    args = ap.parse_args(argv)
    if args.jobs is not None:
        os.environ["HHCAL_DETECT_JOBS"] = str(args.jobs)
    out = Path(args.out)
    rows = [bench_config(Path(c), out) for c in args.configs]
    text = table(rows)
    print(text)
    write_markdown_and_json(out / "bench_study", text, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
