"""The robustness sweep (issue 16, part 3): blind detection on random lenses and scenes that
nothing was tuned on, measured against truth per 10-degree zenith bin.

    python -m benchmarks.bench_detect_random [--seeds 0 1 ... 11] [--boards 8] [--spp 16]
                                             [--size-px 640 2048] [--model ocam|ame|kb]
                                             [--kind chessboard|charuco] [--out DIR]

Each seed is one case (harness.robustness.run_case): a random lens (lens_models.random_lens:
ocam, ame or kb, 640-2048 px, centre off by up to 10%, affine within 3%, fields of 180-270 deg,
circles inside the sensor or cut by it) and a random scene (scenes.random_scene: board size,
0.3-5 m, tilts to 60 deg, boards over the whole field, crossing the rim; --kind charuco: ChArUco
boards), rendered at --spp into DIR/cases/seed_<s> (charuco_<s>; cached: a second run only
detects) and detected blind. Pooled over the seeds
(reports.detect_robustness): per bin the detection rate of the visible corners of whole boards and
of boards cut by the rim, wrong ids, RMS per coordinate against truth beside the detector's median
sigma_px (the issue's measure), the RMS of sigma_px and RMS(err / sigma_px); then the issue's
checks with their numbers.

Writes DIR/detect_random.csv + .png (the bin table), DIR/detect_random_boards.csv (one row per
board: whole or cut, corners visible / found, wrong ids, the detector's reason), DIR/cases.csv
(each seed's lens and scene), DIR/detect_random.md (the tables and checks, also printed) and
DIR/detect_random.json (the checks); with --kind charuco the same names with _charuco. Progress
lines on stderr.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd

from common.atomic import atomic_write_text
from common.tables import write_table
from harness.robustness import pooled, run_case
from lens_models.random_lens import MODELS, SIZE_PX, describe
from reports import detect_robustness as DR
from scenes.random_scene import KINDS

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SEEDS = list(range(12))


def case_row(case) -> dict:
    d = describe(case.lens)
    s = case.scene
    return {"seed": case.seed, "model": d["model"], "width": d["image_size"][0], "height": d["image_size"][1],
            "field_deg": round(d["field_deg"], 2), "centre_off_x": round(d["centre_offset"][0], 4),
            "centre_off_y": round(d["centre_offset"][1], 4), "circle_fits": d["circle_fits"],
            "squares": f"{s.board.squares[0]}x{s.board.squares[1]}", "square_mm": s.board.square_mm,
            "distance_mm": f"{s.poses['distance_mm'][0]:g}-{s.poses['distance_mm'][1]:g}", "boards": s.count}


def checks_text(c: dict) -> str:
    return (f"Whole boards to {DR.RATE_TO_DEG:.0f} deg: {c['whole_rate_pooled']:.1%} of visible corners found (target "
            f">= {DR.MIN_RATE:.0%}: {'holds' if c['rate_ok'] else 'not met'}; lowest bin {c['whole_rate_min_bin']} deg at "
            f"{c['whole_rate_min']:.1%}). Wrong ids: {c['wrong_ids']} (target 0: "
            f"{'holds' if c['ids_ok'] else 'not met'}). RMS / median sigma_px (bins of >= {DR.MIN_RMS_CORNERS} corners): at most {c['rms_over_sigma_max']:.2f} "
            f"({c['rms_over_sigma_bin']} deg; target <= {DR.SIGMA_FACTOR}: {'holds' if c['rms_ok'] else 'not met'}; "
            f"against the RMS of sigma_px at most {c['rms_over_sigma_rms_max']:.2f}, RMS(err / sigma_px) at most "
            f"{c['z_rms_max']:.2f} ({c['z_rms_bin']} deg)). "
            f"Boards cut by the rim: {c['cut_rate']:.1%} of their visible corners found. All visible corners to "
            f"{DR.CHARUCO_TO_DEG:.0f} deg: {c['all_rate_to_charuco_deg']:.1%} found (the ChArUco target >= "
            f"{DR.CHARUCO_MIN_RATE:.0%}: {'holds' if c['charuco_rate_ok'] else 'not met'}).")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_detect_random", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=DEFAULT_SEEDS)
    ap.add_argument("--boards", type=int, default=8)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--size-px", type=int, nargs=2, default=list(SIZE_PX), metavar=("MIN", "MAX"))
    ap.add_argument("--model", choices=MODELS, default=None, help="one model for every seed (default: drawn per seed)")
    ap.add_argument("--kind", choices=KINDS, default="chessboard", help="board kind of every scene")
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_detect_random"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    cases = []
    for i, seed in enumerate(args.seeds):
        print(f"bench_detect_random: case {i + 1}/{len(args.seeds)} (seed {seed}), {time.perf_counter() - t0:.0f} s so far",
              file=sys.stderr, flush=True)
        cases.append(run_case(seed, out / "cases", boards=args.boards, spp=args.spp, size_px=tuple(args.size_px),
                              model=args.model, progress=True, kind=args.kind))
    truth, corners, report = pooled(cases)
    table = DR.bin_table(truth, corners)
    boards = DR.board_table(truth, corners, report)
    info = pd.DataFrame([case_row(c) for c in cases])
    c = DR.checks(table)
    title = f"blind detection, {len(cases)} random lenses x {args.boards} {args.kind} boards, {args.spp} spp"
    tag = "" if args.kind == "chessboard" else f"_{args.kind}"
    DR.write(table, out, f"detect_random{tag}", title)
    write_table(boards, out / f"detect_random{tag}_boards.csv")
    write_table(info, out / f"cases{tag}.csv")
    seeds = " ".join(str(s) for s in args.seeds)
    text = "\n\n".join([
        f"{title} (seeds {seeds}; sizes {args.size_px[0]}-{args.size_px[1]} px; "
        f"{time.perf_counter() - t0:.0f} s)", info.to_markdown(index=False), DR.markdown(table), checks_text(c),
        "Boards (whole / cut): found by the detector "
        f"{int(boards.loc[boards.board == 'whole', 'ok'].sum())} / {int((boards.board == 'whole').sum())} whole, "
        f"{int(boards.loc[boards.board == 'cut', 'ok'].sum())} / {int((boards.board == 'cut').sum())} cut"])
    print(text)
    atomic_write_text(out / f"detect_random{tag}.md", text + "\n")
    atomic_write_text(out / f"detect_random{tag}.json", json.dumps({"seeds": args.seeds, "boards": args.boards, "spp": args.spp,
                                                                 "kind": args.kind,
                                                            "size_px": args.size_px, **c}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
