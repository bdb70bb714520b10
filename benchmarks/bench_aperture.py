"""Benchmark of the traced lens rendered through its aperture (issue 17): seconds per image beside
chief-ray sampling, and the corner noise of aperture renders against spp.

    python -m benchmarks.bench_aperture [--sizes 1024 2048] [--spp 16 64 256] [--reps 2]
                                        [--noise-size 384] [--noise-spp 16 64 256] [--out DIR]

Timing: the Fisheye-Nikkor 6 mm of ../shared at the pitch that puts its 220-degree circle on the
image, sampling = "chief" and "aperture" (f/2.8, derived clear apertures), the same board and pose
(benchmarks.bench_traced.bench_render: pancam_60's board at the pose of pancam_like (ame, timed
too) nearest the axis), median of reps after a first render (compilation and the pupil table
reported apart).

Noise: ci_small's board at 4 poses to 100 degrees, 0.5-0.7 m, lens focused at 0.6 m, at
noise-size px; each image rendered with two render seeds; seeded corners (from the truth) of
both: noise per coordinate = RMS(difference) / sqrt(2), beside the detector's own sigma_px
(median) and the corners' RMS from the chief-ray truth (mean of the two seeds). spp needed for
0.02 px: from the largest spp measured, scaled as 1 / sqrt(spp). And the stop-closing check: the
same boards at f/32 against the chief-ray render (same seed, same film samples), RMS per coordinate.
Progress on stderr; the tables as markdown on stdout and CSV in --out.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from benchmarks.bench_traced import bench_render
from lens_models.prescription import load as load_prescription
from lens_models.traced import TracedModel, shared_lenses_dir

ROOT = Path(__file__).resolve().parents[1]
H110 = 11.69026            # the chief ray's image height at 110 deg (mm)


def nikkor(size, sampling, f_number=None, focus_mm=None):
    presc = load_prescription(shared_lenses_dir() / "nikkor_6mm_f2.8.toml")
    return TracedModel((size, size), None, 110.0, presc, H110 / (size / 2.0 - 4.0), sampling=sampling,
                       f_number=f_number, focus_mm=focus_mm, name=f"nikkor6_{sampling}")


def timing(sizes, spps, reps):
    rows = []
    for size in sizes:
        models = {"ame": lm.scale(lm.resolve("pancam_like"), size / 2048.0), "chief": nikkor(size, "chief"),
                  "aperture f/2.8": nikkor(size, "aperture", 2.8)}
        for spp in spps:
            print(f"bench-aperture: timing {size} px, {spp} spp ...", file=sys.stderr, flush=True)
            rd, variant = bench_render(models, spp, reps)
            chief = next(r["render_s"] for r in rd if r["lens"] == "chief")
            for r in rd:
                rows.append({"size": size, "spp": spp, "lens": r["lens"], "s_per_image": r["render_s"],
                             "ratio_to_chief": r["render_s"] / chief, "first_render_s": r["first_render_s"],
                             "variant": variant})
    return pd.DataFrame(rows)


def _scene(spp):
    from scenes.scene import load_scene

    d = load_scene(ROOT / "scenes" / "ci_small.toml").to_dict()
    d["poses"].update({"zenith_deg": [0.0, 100.0], "count": 4, "distance_mm": [500.0, 700.0]})
    d["render"].update({"image_scale": 1.0, "spp": int(spp)})
    d["lens"] = ""
    return load_scene(d)


def _corners(lens, sc, seeds):
    """Seeded corners of every pose for each render seed: {seed: (n, 2)}, sigma_px per seed, truth (n, 2)."""
    from common.rotations import rodrigues_to_matrix
    from harness import detect as D
    from harness import render as hr
    from scenes.poses import generate_poses

    poses = generate_poses(sc, lens)
    truth = hr.truth_table(lens, sc, poses)
    R = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
    t = poses[["tx", "ty", "tz"]].to_numpy()
    rend = hr.BoardRenderer(lens, sc)
    board = D.board_from_inner(sc.board.inner, sc.board.square_mm)
    valid = D.image_circle_mask(lens)
    uv = {s: [] for s in seeds}
    sig = {s: [] for s in seeds}
    ref = []
    for k in range(len(poses)):
        tp = truth[truth["pose"] == k]
        q = tp[["u", "v"]].to_numpy()
        seed_uv = np.where((tp["visible"].to_numpy() == 1)[:, None], q, np.nan)
        ref.append(seed_uv)
        for s in seeds:
            res = D.detect_seeded(rend.render(R[k], t[k], s), board, seed_uv, seed_uv, valid=valid)
            uv[s].append(res.uv)
            sig[s].append(res.sigma)
    return {s: np.concatenate(v) for s, v in uv.items()}, {s: np.concatenate(v) for s, v in sig.items()}, np.concatenate(ref)


def noise(size, spps, f_number=2.8):
    rows = []
    for spp in spps:
        print(f"bench-aperture: corner noise at f/{f_number:g}, {size} px, {spp} spp ...", file=sys.stderr, flush=True)
        lens = nikkor(size, "aperture", f_number, 600.0)
        uv, sig, ref = _corners(lens, _scene(spp), (1, 2))
        d = uv[1] - uv[2]
        ok = np.isfinite(d).all(1)
        mean = (uv[1] + uv[2]) / 2 - ref
        rows.append({"f_number": f_number, "size": size, "spp": spp, "corners": int(ok.sum()),
                     "noise_px": float(np.sqrt(np.mean(d[ok] ** 2) / 2)),
                     "sigma_px_median": float(np.nanmedian(np.concatenate([sig[1], sig[2]]))),
                     "rms_from_chief_truth_px": float(np.sqrt(np.mean(mean[ok] ** 2)))})
    t = pd.DataFrame(rows)
    last = t.iloc[-1]
    t["spp_for_0.02_px"] = float(last["spp"] * (last["noise_px"] / 0.02) ** 2)
    return t


def converge(size, spp, f_number=32.0):
    """Seeded corners of an f/32 aperture render against the chief-ray render's (same seed)."""
    print(f"bench-aperture: f/{f_number:g} against chief, {size} px, {spp} spp ...", file=sys.stderr, flush=True)
    sc = _scene(spp)
    a, _, _ = _corners(nikkor(size, "aperture", f_number, 600.0), sc, (1,))
    c, _, _ = _corners(nikkor(size, "chief", None, 600.0), sc, (1,))
    d = a[1] - c[1]
    ok = np.isfinite(d).all(1)
    return pd.DataFrame([{"f_number": f_number, "size": size, "spp": spp, "corners": int(ok.sum()),
                          "rms_vs_chief_px": float(np.sqrt(np.mean(d[ok] ** 2))), "max_px": float(np.abs(d[ok]).max())}])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1024, 2048])
    ap.add_argument("--spp", type=int, nargs="*", default=[16, 64, 256])
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--noise-size", type=int, default=384)
    ap.add_argument("--noise-spp", type=int, nargs="*", default=[16, 64, 256])
    ap.add_argument("--converge-spp", type=int, default=256)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    tables = {}
    if a.sizes and a.spp:
        tables["timing"] = timing(a.sizes, a.spp, a.reps)
    if a.noise_spp:
        tables["noise"] = noise(a.noise_size, a.noise_spp)
    if a.converge_spp:
        tables["converge"] = converge(a.noise_size, a.converge_spp)
    print(f"Aperture benchmark ({os.cpu_count()} CPU threads)\n")
    for name, t in tables.items():
        print(f"{name}:\n\n{t.to_markdown(index=False, floatfmt='.4g')}\n")
        if a.out:
            from common.atomic import atomic_write_text

            Path(a.out).mkdir(parents=True, exist_ok=True)
            atomic_write_text(Path(a.out) / f"aperture_{name}.csv", t.to_csv(index=False, float_format="%.6g"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
