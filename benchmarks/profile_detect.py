"""Where blind detection's time goes, stage by stage, on the images cv2.findChessboardCornersSB finds
and on those it misses (issue 19).

    python -m benchmarks.profile_detect DATASET [DATASET ...] [--limit N] [--cpu] [--out DIR]

For every image of each rendered data set (SPEC 5; e.g. benchmarks.bench_detect's DIR/data_1024 and
the synth-bench data set), blind detection (harness.detect.detect_blind) runs once with its stages
timed (exclusive seconds: a stage's time less that of the stages it calls), and so do
cv2.findChessboardCornersSB alone (EXHAUSTIVE | ACCURACY, as bench_detect) and each board finder of
finders.FINDERS up to the first that finds the board, in this process. "search less its finders"
is the search's wall time less the finders timed here: what running the search in a forked process
costs where blind.ISOLATE is set (fork, the image's transfer), else noise, up to the noise of two
runs. Wall seconds, or with --cpu the CPU seconds of this process (OpenCV's threads included:
steadier where other work loads the machine). Image reading is not timed. Prints one markdown table per data set and SB outcome (seconds
summed over the images, share of blind detection's total) and writes them with a JSON copy to DIR.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2

from common.jsonfile import write_markdown_and_json

from harness import detect as D
from harness.detect import blind, finders, refine, region

SB_ONLY_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
STAGES = ((blind, "grey_levels", "to_uint8"), (blind, "to_uint8", "to_uint8"), (blind, "find_grid", "search less its finders"),
          (blind, "orient_grid", "orient"), (blind, "outside_image", "outside_image"),
          (blind, "refine_grid", "cornerSubPix (refine_grid)"), (refine, "refine_edge_model", "edge model"),
          (blind, "repair_edge_points", "repair_edge_points"), (blind, "is_x_junction", "is_x_junction (final)"),
          (blind, "check_rows", "check_rows"))


CLOCK = time.perf_counter   # --cpu: time.process_time (CPU seconds of this process, its threads included)


class Timer:
    """Exclusive seconds per stage: module functions replaced by timed wrappers (restore() undoes it)."""

    def __init__(self):
        self.seconds, self._stack, self._saved = defaultdict(float), [], []

    def wrap(self, module, name, label):
        fn = getattr(module, name, None)
        if fn is None:                       # a stage an older tree does not have (profiling a `git worktree` of it)
            return
        self._saved.append((module, name, fn))

        def timed(*args, **kw):
            self._stack.append(0.0)
            t0 = CLOCK()
            try:
                return fn(*args, **kw)
            finally:
                dt = CLOCK() - t0
                child = self._stack.pop()
                self.seconds[label] += dt - child
                if self._stack:
                    self._stack[-1] += dt
        setattr(module, name, timed)

    def restore(self):
        for module, name, fn in reversed(self._saved):
            setattr(module, name, fn)
        self._saved.clear()


def finder_times(img8, board, valid):
    """Seconds of each finder of FINDERS run here, up to the first that finds the board; its name."""
    out = {}
    nx, ny = board.inner
    for name, pre, finder in finders.FINDERS:
        t0 = CLOCK()
        found = finder(pre(img8) if pre else img8, board, valid)
        out[name] = CLOCK() - t0
        if found.corners is not None and len(found.corners) == nx * ny and \
                not finders.grid_fault(found.corners.reshape(ny, nx, 2)):
            return out, name
    return out, None


def profile_image(img, board):
    timer = Timer()
    timer.wrap(region, "measure_valid", "valid region")
    for module, name, label in STAGES:
        timer.wrap(module, name, label)
    t0 = CLOCK()
    try:
        res = blind.detect_blind(img, board, region.measure_valid(img))
    finally:
        timer.restore()
    total = CLOCK() - t0
    row = dict(timer.seconds)
    row["other"] = total - sum(row.values())
    img8 = D.to_uint8(img)
    valid = region.measure_valid(img)
    t0 = CLOCK()
    sb_ok = bool(cv2.findChessboardCornersSB(img8, board.inner, flags=SB_ONLY_FLAGS)[0])
    sb_s = CLOCK() - t0
    per_finder, name = finder_times(img8, board, valid)
    row["search less its finders"] -= sum(per_finder.values())
    for k, v in per_finder.items():
        row[f"finder {k}"] = v
    return row, total, sb_s, sb_ok, res, name


def table(title, rows, totals, sb) -> str:
    keys = sorted({k for r in rows for k in r}, key=lambda k: -sum(r.get(k, 0.0) for r in rows))
    total = sum(totals)
    unit = "CPU-s" if CLOCK is time.process_time else "s"
    lines = [f"{title}: {len(rows)} images; blind detection {total:.2f} {unit}, SB alone {sum(sb):.2f} {unit} "
             f"(ratio {total / max(sum(sb), 1e-12):.2f})", "", f"| stage | {'CPU seconds' if unit == 'CPU-s' else 'seconds'} | share |", "|---|---|---|"]
    for k in keys:
        s = sum(r.get(k, 0.0) for r in rows)
        lines.append(f"| {k} | {s:.2f} | {s / total:.1%} |")
    return "\n".join(lines)


def profile_dataset(directory, limit=None):
    board, paths, poses = D.batch.blind_inputs(directory)
    groups = {True: ([], [], []), False: ([], [], [])}
    records = []
    for i, (path, pose) in enumerate(zip(paths[:limit], poses)):
        img = D.read_image(path)
        row, total, sb_s, sb_ok, res, name = profile_image(img, board)
        rows, totals, sbs = groups[sb_ok]
        rows.append(row), totals.append(total), sbs.append(sb_s)
        records.append({"dataset": str(directory), "pose": pose, "sb_found": sb_ok, "total_s": total, "sb_s": sb_s,
                        "detector": res.detector if res.ok else "", "stages": row})
        print(f"profile {Path(directory).name} [{i + 1}/{len(paths[:limit])}] pose {pose}: {total:.2f} s "
              f"(SB {sb_s:.2f} s, {'found' if sb_ok else 'missed'}; {res.detector or res.reason[:60]})",
              file=sys.stderr, flush=True)
    text = []
    for ok in (True, False):
        rows, totals, sbs = groups[ok]
        if rows:
            text.append(table(f"{Path(directory).name}, images SB {'finds' if ok else 'misses'}", rows, totals, sbs))
    return "\n\n".join(text), records


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="profile_detect", description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--limit", type=int, default=None, help="only the first N images of each data set")
    ap.add_argument("--out", default="reports/out/profile_detect")
    ap.add_argument("--cpu", action="store_true", help="CPU seconds of this process instead of wall seconds "
                    "(steadier on a loaded machine; OpenCV's threads count)")
    args = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if args.cpu else time.perf_counter
    texts, records = [], []
    for d in args.datasets:
        t, r = profile_dataset(Path(d), args.limit)
        texts.append(t)
        records += r
    text = "\n\n".join(texts)
    print(text)
    write_markdown_and_json(Path(args.out) / "profile_detect", text, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
