"""ChArUco detection (issue 16): seconds per image of harness.detect's ChArUco detection beside
cv2.aruco's CharucoDetector alone on the same images, at 1024 and 2048 px, and the detector against
truth per 10-degree zenith bin.

    python -m benchmarks.bench_charuco [--sizes 1024 2048] [--poses 8] [--seed 16] [--reps 2] [--out DIR]

The images: scenes/charuco_rim.toml (pancam_like, a ChArUco board at 95-135 degrees, many boards
cut by the image circle's rim) rendered once per size with harness.render (cached in
DIR/data_<size>), --poses boards, seed --seed. For each image, alternated `reps` times each:
blind detection as `hhcal detect` runs it (the valid region measured from the image, then
harness.detect.charuco: markers, id checks, edge-model refinement, grid growth) and
cv2.aruco.CharucoDetector.detectBoard alone, with OpenCV's default parameters, on the same 8-bit
image: the fastest of the reps in wall-clock seconds and in this process's CPU seconds (all its
threads; the development machine is shared, so the CPU ratio is the steadier one). Image reading is
not timed. Accuracy (truth read here only): per zenith bin the visible corners, the found fraction, wrong
ids (a corner farther than 1 px from its own id's truth, or one not visible), RMS per coordinate
against truth and the median sigma_px; for OpenCV alone its corners' found fraction and wrong ids.
Writes bench_charuco.md / .json, charuco_zenith_<size>.csv and .png to DIR.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from common.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
WRONG_PX = 1.0          # a corner this far from its own id's truth carries a wrong id
BIN_LIMIT_DEG = 125.0   # the check counts the visible corners to this zenith


def rim_scene(size: int, poses: int, seed: int) -> dict:
    from scenes.scene import load_scene

    d = load_scene(ROOT / "scenes" / "charuco_rim.toml").to_dict()
    d["seed"], d["poses"]["count"] = seed, poses
    d["render"]["image_scale"] = size / 2048
    d["name"] = f"bench_charuco_{size}"
    return d


def opencv_alone(img8, board):
    """cv2.aruco.CharucoDetector with OpenCV's defaults: (ids, corners (n, 2))."""
    import cv2

    cc, ci, _, _ = cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(img8)
    if ci is None:
        return np.zeros(0, int), np.zeros((0, 2))
    return ci.ravel().astype(int), cc.reshape(-1, 2).astype(float)


def score(truth_pose, ids, uv):
    """(wrong ids, found visible) of corners `ids` at `uv` against one pose's truth."""
    t = truth_pose.set_index("corner")
    vis = t["visible"].to_numpy() == 1
    tuv = t[["u", "v"]].to_numpy()
    err = np.hypot(*(uv - tuv[ids]).T) if len(ids) else np.zeros(0)
    wrong = int(((err > WRONG_PX) | ~vis[ids]).sum())
    return wrong, int(vis[ids].sum())


def measure(size: int, poses: int, seed: int, reps: int, out: Path) -> dict:
    from harness import detect as D
    from harness.dataset import load_dataset
    from common.tables import write_table
    from harness.detect.report import plot_zenith_report, zenith_report
    from harness.detect.tables import result_tables
    from harness.render import render_dataset
    from scenes.scene import load_scene

    ds = load_dataset(render_dataset(None, load_scene(rim_scene(size, poses, seed)), out / f"data_{size}",
                                     progress=True))
    board = D.scene_board(ds.scene)
    ours_s, cv_s, ours_cpu, cv_cpu, results = [], [], [], [], []
    cv_wrong = cv_found = 0
    for k, path in enumerate(ds.image_paths):
        img = D.read_image(path)
        img8 = D.to_uint8(img)
        t_ours, t_cv, c_ours, c_cv = [], [], [], []
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            res = D.detect_blind(img, board, D.measure_valid(img))
            t_ours.append(time.perf_counter() - t0)
            c_ours.append(time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            ids, uv = opencv_alone(img8, board)
            t_cv.append(time.perf_counter() - t0)
            c_cv.append(time.process_time() - c0)
        ours_s.append(min(t_ours))
        cv_s.append(min(t_cv))
        ours_cpu.append(min(c_ours))
        cv_cpu.append(min(c_cv))
        results.append(res)
        w, f = score(ds.truth[ds.truth["pose"] == int(ds.poses["pose"].iloc[k])], ids, uv)
        cv_wrong += w
        cv_found += f
        print(f"bench_charuco {size} px: image {k + 1}/{len(ds.image_paths)}: ours {ours_s[-1]:.3f} s "
              f"({res.n_corners} corners), OpenCV alone {cv_s[-1]:.3f} s ({len(ids)} corners)", file=sys.stderr)
    corners, _ = result_tables(board, results, ds.image_paths)
    corners["pose"] = ds.poses["pose"].to_numpy()[corners["pose"].to_numpy(dtype=int)]
    rep = zenith_report(corners, ds.truth)
    write_table(rep, out / f"charuco_zenith_{size}.csv")
    plot_zenith_report(rep, out / f"charuco_zenith_{size}.png", f"ChArUco blind detection vs truth, {size} px")
    wrong = 0
    for k, res in enumerate(results):
        ids = np.nonzero(np.isfinite(res.uv[:, 0]))[0]
        wrong += score(ds.truth[ds.truth["pose"] == int(ds.poses["pose"].iloc[k])], ids, res.uv[ids])[0]
    vis = ds.truth[ds.truth["visible"] == 1]
    to_limit = rep[rep["zenith_lo"] < BIN_LIMIT_DEG]
    in_limit = int((vis["zenith_deg"] <= BIN_LIMIT_DEG).sum())
    m = corners.merge(vis[["pose", "corner", "zenith_deg"]], on=["pose", "corner"])
    return {"size": size, "images": len(results), "ours_s": statistics.median(ours_s),
            "opencv_s": statistics.median(cv_s), "ratio": statistics.median(ours_s) / statistics.median(cv_s),
            "ours_cpu_s": statistics.median(ours_cpu), "opencv_cpu_s": statistics.median(cv_cpu),
            "cpu_ratio": statistics.median(ours_cpu) / max(statistics.median(cv_cpu), 1e-9),
            "visible": int(len(vis)), "found": int(len(m)), "wrong_ids": wrong,
            "visible_to_limit": in_limit, "found_to_limit": int((m["zenith_deg"] <= BIN_LIMIT_DEG).sum()),
            "opencv_found": cv_found, "opencv_wrong_ids": cv_wrong,
            "bins": to_limit[["zenith_lo", "zenith_hi", "visible", "detected", "rate", "rms_coord",
                              "sigma_median"]].to_dict("records")}


def table(rows) -> str:
    lines = ["| size px | images | ours s/image | cv2 CharucoDetector alone s/image | ratio | CPU s/image ours / cv2 | "
             f"CPU ratio | visible corners | found (to {BIN_LIMIT_DEG:g} deg) | wrong ids | OpenCV alone found / wrong ids |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['size']} | {r['images']} | {r['ours_s']:.3f} | {r['opencv_s']:.3f} | {r['ratio']:.2f} | "
                     f"{r['ours_cpu_s']:.3f} / {r['opencv_cpu_s']:.3f} | {r['cpu_ratio']:.1f} | "
                     f"{r['visible']} | {r['found']} ({r['found_to_limit']} of {r['visible_to_limit']}) | "
                     f"{r['wrong_ids']} | {r['opencv_found']} / {r['opencv_wrong_ids']} |")
    for r in rows:
        lines += ["", f"{r['size']} px, per zenith bin: visible, found, rate, RMS per coordinate px, median sigma_px",
                  "", "| zenith deg | visible | found | rate | RMS px | sigma_px |", "|---|---:|---:|---:|---:|---:|"]
        for b in r["bins"]:
            lines.append(f"| {b['zenith_lo']:g}-{b['zenith_hi']:g} | {b['visible']} | {b['detected']} | "
                         f"{b['rate']:.2f} | {b['rms_coord']:.4f} | {b['sigma_median']:.4f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", type=int, default=[1024, 2048])
    p.add_argument("--poses", type=int, default=8)
    p.add_argument("--seed", type=int, default=16)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_charuco"))
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [measure(s, a.poses, a.seed, a.reps, out) for s in a.sizes]
    text = table(rows)
    print(text)
    atomic_write_text(out / "bench_charuco.md", text)
    atomic_write_text(out / "bench_charuco.json", json.dumps(rows, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
