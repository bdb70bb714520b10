"""`make bench-render`: seconds per image of the lens sensor beside Mitsuba's own perspective
sensor, on the same board, film, sampler and integrator, in the same run (issue 3).

    python -m benchmarks.bench_render [--sizes 1024 2048] [--spp 4 16 64] [--reps 3] [--no-dataset]

For every size and spp: one warm-up render per sensor (kernel compilation, reported apart),
then `reps` timed renders alternating the two sensors (so load from other processes hits both
alike); the table gives the median seconds per image and the ratio lens / perspective
(target <= 1.1). Then the whole scenes/pancam_60.toml data set is rendered into a temporary
folder (forced, so no cache hit) and timed end to end: poses, truth, 60 renders, EXR and PNG
writes, hashes. Prints a markdown table; writes it with a JSON copy and a PNG plot to
reports/out/bench_render/.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lens_models as lm
from common.atomic import atomic_path, atomic_write_text
from common.rotations import rodrigues_to_matrix

from harness import render as hr
from harness import sensor as hs
from scenes.poses import generate_poses
from scenes.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
PANCAM_60 = ROOT / "scenes" / "pancam_60.toml"


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


class PerspectiveRenderer:
    """Mitsuba's built-in perspective sensor at the camera pose, same film/sampler/board."""

    def __init__(self, mi, board, size, spp, sampler, background, R, t):
        Rt = np.asarray(R).T
        M = np.eye(4)
        M[:3, :3] = Rt
        M[:3, 3] = -Rt @ np.asarray(t)
        sensor = {"type": "perspective", "fov": 100.0, "to_world": mi.ScalarTransform4f(M.tolist()),
                  "film": hs.film_dict(size), "sampler": hs.sampler_dict(sampler, spp)}
        self.mi, self.spp = mi, spp
        self.scene = mi.load_dict(hr.scene_dict(mi, board, sensor, background))

    def render(self, seed):
        import drjit as dr

        img = np.array(self.mi.render(self.scene, seed=int(seed), spp=self.spp))
        dr.sync_thread()
        return img


def bench_sensors(sizes, spps, reps, progress=True):
    scene = load_scene(PANCAM_60)
    base = lm.resolve("pancam_like")
    rows = []
    for size in sizes:
        lens = base if size == base.image_size[0] else lm.scale(base, size / base.image_size[0])
        poses = generate_poses(scene, lens)
        # a pose with the board well inside the view of both sensors (near the axis)
        zen = np.degrees(np.arccos(np.clip((rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy()) @
                                            scene.board.centre + poses[["tx", "ty", "tz"]].to_numpy())[:, 2] /
                                           np.linalg.norm(poses[["tx", "ty", "tz"]].to_numpy(), axis=1), -1, 1)))
        k = int(np.argmin(zen))
        R = rodrigues_to_matrix(poses.loc[k, ["rx", "ry", "rz"]].to_numpy(float))
        t = poses.loc[k, ["tx", "ty", "tz"]].to_numpy(float)
        for spp in spps:
            sd = scene.to_dict()
            sd["render"]["spp"] = spp
            sc = load_scene(sd)
            lens_r = hr.BoardRenderer(lens, sc)
            persp = PerspectiveRenderer(lens_r.mi, sc.board, lens.image_size, spp, sc.render["sampler"],
                                        sc.render["background"], R, t)
            warm_lens = _timed(lambda: lens_r.render(R, t, 1))
            warm_persp = _timed(lambda: persp.render(1))
            tl, tp = [], []
            for r in range(reps):
                tl.append(_timed(lambda: lens_r.render(R, t, 2 + r)))
                tp.append(_timed(lambda: persp.render(2 + r)))
            row = {"size": size, "spp": spp, "lens_s": statistics.median(tl), "perspective_s": statistics.median(tp),
                   "warm_up_lens_s": warm_lens, "warm_up_perspective_s": warm_persp, "reps": reps,
                   "variant": lens_r.mi.variant()}
            row["ratio"] = row["lens_s"] / row["perspective_s"]
            row["msamples_per_s"] = size * size * spp / row["lens_s"] / 1e6
            rows.append(row)
            if progress:
                print(f"bench-render: {size} px {spp} spp: lens {row['lens_s']:.3f} s, perspective "
                      f"{row['perspective_s']:.3f} s, ratio {row['ratio']:.3f}", file=sys.stderr, flush=True)
    return rows


def bench_dataset(progress=True):
    with tempfile.TemporaryDirectory(prefix="hhcal-bench-render-") as tmp:
        t0 = time.perf_counter()
        out = hr.render_dataset(None, PANCAM_60, Path(tmp) / "pancam_60", progress=progress, force=True)
        total = time.perf_counter() - t0
        man = json.loads((out / "manifest.json").read_text())
    per = man["timings"]["per_pose_s"]
    return {"poses": len(per), "total_s": total, "mean_pose_s": float(np.mean(per)), "setup_s": man["timings"]["setup_s"],
            "image_size": man["image_size"], "spp": man["spp"], "measured": "all 60 poses (not extrapolated)"}


def markdown(rows, ds) -> str:
    lines = [f"Render benchmark ({os.cpu_count()} CPU threads, Mitsuba variant {rows[0]['variant']}; median of {rows[0]['reps']} timed renders "
             "after one warm-up, the two sensors alternating):", "",
             "| image | spp | lens sensor s/image | perspective s/image | ratio (target <= 1.1) | Msamples/s | first render (compile) s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']}x{r['size']} | {r['spp']} | {r['lens_s']:.3f} | {r['perspective_s']:.3f} | "
                     f"{r['ratio']:.2f} | {r['msamples_per_s']:.1f} | {r['warm_up_lens_s']:.2f} |")
    if ds:
        lines += ["", f"Whole pancam_60 data set ({ds['poses']} poses, {ds['image_size'][0]}x{ds['image_size'][1]}, "
                      f"{ds['spp']} spp, {ds['measured']}): {ds['total_s']:.1f} s end to end "
                      f"({ds['mean_pose_s']:.2f} s per pose including EXR + PNG writes; scene set-up {ds['setup_s']:.2f} s)."]
    return "\n".join(lines) + "\n"


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for size in sorted({r["size"] for r in rows}):
        rr = [r for r in rows if r["size"] == size]
        spp = [r["spp"] for r in rr]
        ax.plot(spp, [r["lens_s"] for r in rr], "o-", label=f"lens sensor {size} px")
        ax.plot(spp, [r["perspective_s"] for r in rr], "s--", label=f"perspective {size} px")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("samples per pixel")
    ax.set_ylabel("seconds per image")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_render", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048])
    p.add_argument("--spp", type=int, nargs="+", default=[4, 16, 64])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--no-dataset", action="store_true", help="skip the pancam_60 data set timing")
    p.add_argument("--out", default=str(ROOT / "reports" / "out" / "bench_render"))
    args = p.parse_args(argv)
    try:
        rows = bench_sensors(args.sizes, args.spp, args.reps)
        ds = None if args.no_dataset else bench_dataset()
    except lm.HhcalError as exc:
        print(f"bench-render: error: {exc}", file=sys.stderr)
        return 2
    text = markdown(rows, ds)
    print(text)
    out = Path(args.out)
    atomic_write_text(out / "bench_render.md", text)
    atomic_write_text(out / "bench_render.json", json.dumps({"rows": rows, "dataset": ds, "versions": hr.versions()}, indent=2) + "\n")
    plot(rows, out / "bench_render.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
