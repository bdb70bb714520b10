"""Blind detection on random lenses and single boards rendered by the numpy reference renderer,
for the X-junction finder (issue 16 parts 1 and 4). A quick, Mitsuba-free companion of
benchmarks/bench_detect_random.py (the project's robustness sweep).

    .venv/bin/python -m benchmarks.xgrid_random --seeds 0-19 [--label after] [--xgrid [--without-xgrid]] [--out DIR]

Each seed draws a lens (lens_models.random_lens: ocam, ame or kb, off-centre, affine, 180-270
degrees) at 640-1100 px and one board (draw_pose: 7-12 x 5-9 squares, nx + ny odd) at a random
line of sight up to 125 degrees (uniform in solid angle), 0.3-2 m, tilted up to 60 degrees, wholly
inside the image (every square and its border; drawn again until it is), rendered at 4 spp with
noise 0.01. Every fifth seed instead places the board across the image circle's rim (30-95% of
its corners visible: it must be rejected or labelled right). Blind detection
(harness.detect.blind.detect_blind, the valid region measured from the image) runs with this
tree's FINDERS (run `--label`), with `--xgrid` with the X-junction finder in its place
(finders.with_xgrid); `--without-xgrid` adds a run without it; the "before" of the issue is this
script run in a checkout of the commit before). The truth is read
only here, to score: per zenith bin the visible corners of the wholly visible boards, those found
with their own id (within 1 px of their truth), wrong ids (farther than 1 px from their own
truth), RMS per coordinate; seconds per image of findChessboardCornersSB alone and of each run.
Writes xgrid_random.csv (per corner), xgrid_bins.csv and xgrid_bins.png (found fraction per bin).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common.tables import write_table
from harness.detect import blind as B
from harness.detect.finders import FINDERS, sb, search, with_xgrid
from harness.detect.images import to_uint8
from harness.detect.region import measure_valid
from harness.numpy_render import render_reference
from lens_models import point_zenith_deg
from lens_models.random_lens import random_lens
from scenes.board import Board

BINS = np.arange(0, 140, 20)


def _perp(a):
    """Two unit vectors perpendicular to the unit vector a and to each other."""
    h = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(h, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def draw_case(seed: int, cut: bool):
    """(lens, board, R, t, corner camera points P (N, 3), truth pixels q (N, 2), visible (N,))."""
    rng = np.random.default_rng([seed, 0x16])
    lens = random_lens(seed, size_px=(640, 1100))
    zmax = min(lens.max_zenith_deg - 2.0, 125.0)
    zen = (lens.max_zenith_deg - 8, lens.max_zenith_deg + 2) if cut else (0.0, zmax)
    return (lens,) + draw_pose(lens, rng, zen, cut)


def draw_pose(lens, rng, zenith_deg, cut: bool = False, tries: int = 400):
    """A random board (7-12 x 5-9 squares, nx + ny odd) at a random line of sight in zenith_deg
    (uniform in solid angle), 0.3-2 m, a square subtending 1.2-4 degrees, tilted up to 60 degrees,
    facing the camera: wholly inside the image (every square and its border), or with cut, with
    30-95% of its corners visible. (board, R, t, P (N, 3), q (N, 2), visible (N,))."""
    sx = int(rng.integers(7, 13))
    sy = int(rng.integers(5, 10))
    if (sx + sy) % 2 == 0:                      # nx + ny odd: ids fixed by the colours (orient.py)
        sy += 1 if sy < 9 else -1
    c0, c1 = np.cos(np.radians(zenith_deg[1])), np.cos(np.radians(zenith_deg[0]))
    for _ in range(tries):
        z = np.degrees(np.arccos(rng.uniform(c0, c1)))
        az = rng.uniform(0, 2 * np.pi)
        los = np.array([np.sin(np.radians(z)) * np.cos(az), np.sin(np.radians(z)) * np.sin(az), np.cos(np.radians(z))])
        dist = rng.uniform(300.0, 2000.0)
        board = Board((sx, sy), float(dist * np.tan(np.radians(rng.uniform(1.2, 4.0)))))
        tilt, psi, roll = np.radians(rng.uniform(0, 60)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        e1, e2 = _perp(los)
        normal = np.cos(tilt) * los + np.sin(tilt) * (np.cos(psi) * e1 + np.sin(psi) * e2)
        f1, f2 = _perp(normal)
        bx = np.cos(roll) * f1 + np.sin(roll) * f2
        R = np.stack([bx, np.cross(normal, bx), normal], -1)
        t = dist * los - R @ board.centre
        P = board.corners_board() @ R.T + t
        q, ok = lens.project(P)
        vis = ok & lens.in_sensor(np.where(ok[:, None], q, 0.0))
        x0, x1, y0, y1 = board.extent                                    # the whole board with its border
        gx, gy = np.meshgrid(np.linspace(x0, x1, 15), np.linspace(y0, y1, 15))
        E = np.stack([gx.ravel(), gy.ravel(), 0 * gx.ravel()], -1) @ R.T + t
        qe, oke = lens.project(E)
        whole = oke.all() and lens.in_sensor(np.where(oke[:, None], qe, 0.0)).all() and vis.all()
        facing = np.all((P / np.linalg.norm(P, axis=1, keepdims=True)) @ normal > 0.2)
        if facing and ((cut and 0.3 < vis.mean() < 0.95) or (not cut and whole)):
            return board, R, t, P, q, vis
    raise RuntimeError(f"no pose found in {tries} draws")


def render_case(lens, board, R, t, rng, spp: int = 4, noise: float = 0.01):
    """The numpy reference render of the board with Gaussian noise, float32 in [0, 1]."""
    img = render_reference(lens, board, R, t, spp=spp)
    return np.clip(img + rng.normal(0, noise, img.shape), 0, 1).astype(np.float32)


def score(res_uv, q, vis):
    """Per corner: found with its own id, wrong id, error (px)."""
    got = np.isfinite(res_uv[:, 0])
    err = np.linalg.norm(res_uv - q, axis=1)
    own = got & vis & (err < 1.0)
    wrong = got & ~own
    return own, wrong, np.where(own, err, np.nan)


def run_case(seed: int, runs, out_rows, times):
    cut = seed % 5 == 4
    lens, board, R, t, P, q, vis = draw_case(seed, cut)
    img = render_case(lens, board, R, t, np.random.default_rng([seed, 0x17]))
    valid = measure_valid(img)
    zen = point_zenith_deg(P)
    img8 = to_uint8(img)
    t0 = time.perf_counter()
    sb(img8, board)
    times.setdefault("sb", []).append(time.perf_counter() - t0)
    for name, finders in runs:
        B.find_grid = lambda im, bd, finders=finders, valid=None: search(im, bd, finders, valid)   # noqa: E731
        t0 = time.perf_counter()
        res = B.detect_blind(img, board, valid)
        times.setdefault(name, []).append(time.perf_counter() - t0)
        own, wrong, err = score(res.uv, q, vis)
        out_rows.append(pd.DataFrame({"seed": seed, "cut": cut, "run": name, "corner": np.arange(len(q)),
                                      "zenith_deg": zen, "visible": vis, "found": own, "wrong": wrong,
                                      "err_px": err, "detector": res.detector, "reason": res.reason,
                                      "size": f"{lens.image_size[0]}x{lens.image_size[1]}",
                                      "squares_px": float(np.median(np.linalg.norm(np.diff(q.reshape(board.inner[1], board.inner[0], 2), axis=1), axis=-1)))}))
        print(f"seed {seed} {'cut' if cut else 'whole'} {name}: {int(own.sum())}/{int(vis.sum())} found, "
              f"{int(wrong.sum())} wrong, {res.detector} {res.reason[:150]}", file=sys.stderr, flush=True)


def bins(df):
    rows = []
    for run, g in df[~df["cut"]].groupby("run", sort=False):
        g = g[g["visible"]]
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            s = g[(g["zenith_deg"] >= lo) & (g["zenith_deg"] < hi)]
            if not len(s):
                continue
            e = s["err_px"].dropna()
            rows.append({"run": run, "zenith_lo": lo, "zenith_hi": hi, "visible": len(s), "found": int(s["found"].sum()),
                         "rate": s["found"].mean(), "wrong": int(s["wrong"].sum()),
                         "rms_coord": float(np.sqrt(np.mean(e ** 2) / 2)) if len(e) else np.nan})
    return pd.DataFrame(rows)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--out", default="reports/out/xgrid_random")
    ap.add_argument("--label", default="after", help="name of this tree's run (FINDERS as they are)")
    ap.add_argument("--xgrid", action="store_true", help="FINDERS with the xgrid finder in its place (finders.with_xgrid)")
    ap.add_argument("--without-xgrid", action="store_true", help="with --xgrid: also run FINDERS without it")
    a = ap.parse_args(argv)
    lo, _, hi = a.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    runs = [(a.label, with_xgrid(FINDERS) if a.xgrid else FINDERS)]
    if a.xgrid and a.without_xgrid:
        runs.insert(0, (a.label + "-without-xgrid", tuple(f for f in FINDERS if f[0] != "xgrid")))
    rows, times = [], {}
    for s in seeds:
        run_case(s, runs, rows, times)
    df = pd.concat(rows, ignore_index=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_table(df, out / "xgrid_random.csv")
    b = bins(df)
    write_table(b, out / "xgrid_bins.csv")
    print(b.to_string(index=False))
    cut = df[df["cut"]]
    for run, g in cut.groupby("run", sort=False):
        print(f"cut boards, {run}: {int(g['found'].sum())}/{int(g['visible'].sum())} visible corners found, "
              f"{int(g['wrong'].sum())} wrong ids")
    print("seconds per image: " + ", ".join(f"{k} {np.mean(v):.2f}" for k, v in times.items()))
    _plot(b, out / "xgrid_bins.png")


def _plot(b, path):
    import matplotlib.pyplot as plt

    from reports.plots import save
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for run, g in b.groupby("run", sort=False):
        ax.plot(0.5 * (g["zenith_lo"] + g["zenith_hi"]), g["rate"], "o-", label=run)
    ax.set_xlabel("zenith, deg")
    ax.set_ylabel("visible corners found")
    ax.set_ylim(0, 1.05)
    ax.legend()
    fig.tight_layout()
    save(fig, path)                     # atomic, as every figure of the project


if __name__ == "__main__":
    main()
