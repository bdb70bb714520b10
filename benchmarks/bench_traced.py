"""Benchmark of the traced lens (issue 15): unproject rays per second beside ame, and a
1024 x 1024, 16-spp render through it beside the ame sensor on the same scene (target <= 3x).

    python -m benchmarks.bench_traced [--rays 1000000] [--reps 3] [--spp 16] [--size 1024]

Lenses: ame = pancam_like scaled to the image size; traced = the Fisheye-Nikkor 6 mm of
../shared/data/lenses at the pitch that puts its 220-degree circle on the image (1024 px:
0.023 mm), symmetric (chief-ray table) and a tolerance draw (seed 3): full trace of every
ray, and with render_table_px = 4 (Dr.Jit: the nominal table plus a bicubic table of the draw's
corrections, built on first use: its build time is in "first call"). Unproject: numpy (float64) and Dr.Jit (llvm, float32, the sensor's path), pixels uniform
over the sensor, median of reps after a warm-up (Dr.Jit: kernel compilation reported apart).
Render: the pancam_60 board at its pose nearest the axis, same film, sampler and integrator,
the sensors alternating. Prints a markdown table of ratios (traced / ame).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import lens_models as lm
from lens_models import tolerance
from lens_models.prescription import load as load_prescription
from lens_models.traced import TracedModel, shared_lenses_dir

ROOT = Path(__file__).resolve().parents[1]
PANCAM_60 = ROOT / "scenes" / "pancam_60.toml"


def lenses(size: int):
    ame = lm.scale(lm.resolve("pancam_like"), size / 2048.0)
    presc = load_prescription(shared_lenses_dir() / "nikkor_6mm_f2.8.toml")
    pitch = 11.69026 / (size / 2.0 - 4.0)          # the 110-degree circle 4 px inside the image
    sym = TracedModel((size, size), None, 110.0, presc, pitch, name="nikkor6")
    d3 = tolerance.draw(presc, 3)
    draw = TracedModel((size, size), None, 110.0, d3, pitch, name="nikkor6_draw3")
    tab = TracedModel((size, size), None, 110.0, d3, pitch, name="nikkor6_draw3", render_table_px=4.0)
    return {"ame": ame, "traced": sym, "traced draw": draw, "traced draw, render table 4 px": tab}


def _median_time(fn, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench_unproject(models, n, reps):
    import drjit as dr
    import mitsuba as mi

    from harness import sensor as hs
    from lens_models.ops import DrJitOps

    hs.set_variant("llvm_ad_rgb")
    ops = DrJitOps(mi.Float, mi.UInt32)
    rng = np.random.default_rng(1)
    rows = []
    for name, m in models.items():
        w, h = m.image_size
        q = rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (n, 2))
        nn = n if "draw" not in name else max(n // 10, 1000)     # the numpy full trace is slower
        qn = q[:nn]
        m.unproject(qn[:1000])
        t_np = _median_time(lambda: m.unproject(qn), reps)
        u, v = mi.Float(np.ascontiguousarray(q[:, 0])), mi.Float(np.ascontiguousarray(q[:, 1]))

        def jit():
            out = m.unproject_components(u + 0.0, v + 0.0, ops)
            dr.eval(*out)
            dr.sync_thread()

        t0 = time.perf_counter()
        jit()
        warm = time.perf_counter() - t0
        t_jit = _median_time(jit, reps)
        rows.append({"lens": name, "numpy_rays_s": nn / t_np, "drjit_rays_s": n / t_jit, "drjit_first_call_s": warm})
    base = rows[0]
    for r in rows:
        r["numpy_ratio"] = base["numpy_rays_s"] / r["numpy_rays_s"]
        r["drjit_ratio"] = base["drjit_rays_s"] / r["drjit_rays_s"]
    return rows


def bench_render(models, spp, reps, base="ame"):
    """Seconds per image of each model's sensor on the same board and pose (the pancam_60 board at
    its pose nearest the axis, poses drawn with models[base]); ratio to the first model."""
    from common.rotations import rodrigues_to_matrix
    from harness import render as hr
    from scenes.poses import generate_poses
    from scenes.scene import load_scene

    sd = load_scene(PANCAM_60).to_dict()
    sd["render"]["spp"] = spp
    sc = load_scene(sd)
    poses = generate_poses(sc, models[base])
    R_all = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
    t_all = poses[["tx", "ty", "tz"]].to_numpy()
    c = np.einsum("nij,j->ni", R_all, sc.board.centre) + t_all
    k = int(np.argmin(np.arccos(np.clip(c[:, 2] / np.linalg.norm(c, axis=1), -1, 1))))
    R, t = R_all[k], t_all[k]
    rend = {name: hr.BoardRenderer(m, sc) for name, m in models.items()}
    warm = {}
    for name, r in rend.items():
        t0 = time.perf_counter()
        r.render(R, t, 1)
        warm[name] = time.perf_counter() - t0
    ts = {name: [] for name in rend}
    for rep in range(reps):
        for name, r in rend.items():
            t0 = time.perf_counter()
            r.render(R, t, 2 + rep)
            ts[name].append(time.perf_counter() - t0)
    rows = [{"lens": name, "render_s": statistics.median(v), "first_render_s": warm[name]} for name, v in ts.items()]
    for r in rows:
        r["ratio"] = r["render_s"] / rows[0]["render_s"]
    return rows, rend[base].mi.variant()


def markdown(un, rd, size, spp, variant, n) -> str:
    lines = [f"Traced-lens benchmark ({os.cpu_count()} CPU threads, Mitsuba {variant}):", "",
             f"Unproject ({n} pixels uniform over a {size}x{size} sensor; numpy float64, Dr.Jit float32; "
             "ratio = ame rays/s over the lens's; numpy always traces a draw in full, the render table is Dr.Jit's):", "",
             "| lens | numpy rays/s | ratio | Dr.Jit rays/s | ratio | Dr.Jit first call s |", "|---|---|---|---|---|---|"]
    for r in un:
        lines.append(f"| {r['lens']} | {r['numpy_rays_s']:.3g} | {r['numpy_ratio']:.2f} | {r['drjit_rays_s']:.3g} | "
                     f"{r['drjit_ratio']:.2f} | {r['drjit_first_call_s']:.2f} |")
    lines += ["", f"Render ({size}x{size}, {spp} spp, pancam_60's board at its pose nearest the axis; median, "
                  "sensors alternating; ratio = seconds over ame's, target <= 3):", "",
              "| lens | s/image | ratio | first render (compile) s |", "|---|---|---|---|"]
    for r in rd:
        lines.append(f"| {r['lens']} | {r['render_s']:.3f} | {r['ratio']:.2f} | {r['first_render_s']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--size", type=int, default=1024)
    a = ap.parse_args(argv)
    models = lenses(a.size)
    print("bench-traced: unproject ...", file=sys.stderr, flush=True)
    un = bench_unproject(models, a.rays, a.reps)
    print("bench-traced: render ...", file=sys.stderr, flush=True)
    rd, variant = bench_render(models, a.spp, a.reps)
    print(markdown(un, rd, a.size, a.spp, variant, a.rays))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
