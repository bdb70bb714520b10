"""The issue-15 study: the traced Fisheye-Nikkor 6 mm as the truth, every model fitted to it.

    python -m benchmarks.bench_nikkor [--out reports/out/nikkor6] [--draws 5] [--orders 4 8]
    (make nikkor-bench)

For the symmetric lens (scenes/nikkor6_lens.toml) and tolerance draws of it (seeds 1..N,
lens_models.tolerance: element decentre 0.02-0.05 mm, tilt 1-3 arcmin, sensor tilt): one
`hhcal bench` study of scenes/nikkor6.toml (central ocam, kb, AME, axial at central_order =
the first order) and, for the other orders, ocam and axial again on the same corners (the
same seed, the same corners). Corners as the config says (rendered at 1024 px, 16 spp, seeded
detection), or with --corners truth --noise-px 0.3 the truth's exact chief-ray projections
with Gaussian noise (about a real detector's). "The noise" a fit is held against is known from
the truth: the added sigma, or the detected corners' RMS error against the truth.

Per lens and model: residual RMS per coordinate and ray-error p95 (deg), 1 m / 10 m
reprojection p95 (px) inside and beyond 90 degrees; the pupil verdict; for the non-central
models the fitted pupil curve z_o(zenith) - z_o(0) against the traced lens's entrance pupil
(each chief ray's point nearest the axis; for a draw, the mean over 8 azimuths) and its largest
difference over the calibrated field. Written to OUT: nikkor6.md, nikkor6.csv, nikkor6.json,
pupil_<lens>.png, the studies in OUT/<lens>/order<k>/, the draws' prescriptions and lens files
in OUT/lenses/.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.atomic import atomic_write_text
from common.jsonfile import json_default

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "scenes" / "nikkor6.toml"
SPLIT_DEG = 90.0
AZIMUTHS = 8
RENDER_TABLE_PX = 4.0


def draw_lens(nominal_file: Path, seed: int, out: Path, render_table_px: float = RENDER_TABLE_PX) -> Path:
    """A tolerance draw of the nominal lens's prescription, written as a prescription and a lens file
    (rendered through the nominal chief-ray table plus a table of the draw's corrections,
    traced.render_table_px: within 1e-4 px of the full trace, 4x faster)."""
    from lens_models import prescription, tolerance
    from lens_models.traced import TracedModel

    nominal = lm.load(nominal_file)
    presc = tolerance.draw(nominal.prescription, seed)
    out.mkdir(parents=True, exist_ok=True)
    pfile = out / f"draw{seed}.toml"
    presc.save(pfile)
    m = TracedModel(nominal.image_size, nominal.center, nominal.max_zenith_deg, prescription.load(pfile), nominal.pitch,
                    nominal.image_plane_shift_mm, nominal.sampling, nominal.f_number, nominal.focus_mm, nominal.clip,
                    name=f"nikkor6_draw{seed}", render_table_px=render_table_px)
    lfile = out / f"lens_draw{seed}.toml"
    lm.save(m, lfile)
    return lfile


def truth_pupil_curve(truth, zen_deg, min_deg=5.0):
    """The traced lens's entrance pupil: z (mm) of each chief ray's point nearest the axis against its
    zenith, averaged over AZIMUTHS azimuths (one suffices for a symmetric lens). The camera frame's
    origin is the nominal paraxial entrance pupil (lens_models.traced), so z(0) = 0 for the nominal
    lens; below min_deg a drawn lens's nearly axial chief rays have no well-defined nearest point
    (NaN there, 0 at zenith 0 for the symmetric lens)."""
    theta = np.radians(np.maximum(zen_deg, 1e-3))
    zs = []
    for phi in np.linspace(0, 2 * np.pi, AZIMUTHS, endpoint=False):
        d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
        q, ok = truth.project(d * 1e6)
        rays = truth.unproject(q)
        o, v = rays.origin, rays.direction
        dxy2 = np.sum(v[:, :2] ** 2, -1)
        s = np.where(dxy2 > 0, -np.sum(o[:, :2] * v[:, :2], -1) / np.where(dxy2 > 0, dxy2, 1.0), 0.0)
        z = o[:, 2] + s * v[:, 2]
        zs.append(np.where(ok & rays.valid, z, np.nan))
    z = np.nanmean(np.stack(zs), axis=0)
    return np.where(zen_deg >= min_deg, z, 0.0 if _symmetric(truth) else np.nan)


def _symmetric(truth) -> bool:
    try:
        return truth.meridian is not None
    except Exception:       # a decentred traced lens has no meridional table
        return False


def model_pupil_curve(m, zen_deg):
    """z_o(rho) - z_o(0) of a fitted radial model against the zenith of its rays (NaN beyond its field)."""
    rho = np.linspace(0.0, m.rho_max, 2049)
    _, zo, dr, dz = m.meridian(rho)
    zen = np.degrees(np.maximum.accumulate(np.arctan2(dr, dz)))
    return np.where(zen_deg <= zen[-1], np.interp(zen_deg, zen, zo - zo[0]), np.nan)


def split_figures(c) -> dict:
    """Residual RMS per coordinate and ray-error p95 inside / beyond SPLIT_DEG (true zenith)."""
    out = {}
    r = c.residuals
    zr = r["zenith_true"].to_numpy() if "zenith_true" in r.columns else r["zenith_deg"].to_numpy()
    px = c.ray.pixels[c.ray.pixels["in_field"]]
    for tag, mr, mp in (("in90", zr < SPLIT_DEG, px["zenith_deg"] < SPLIT_DEG),
                        ("out90", zr >= SPLIT_DEG, px["zenith_deg"] >= SPLIT_DEG)):
        du, dv = r["du"].to_numpy()[mr], r["dv"].to_numpy()[mr]
        out[f"rms_coord_{tag}_px"] = float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2)) if mr.any() else np.nan
        out[f"n_{tag}"] = int(mr.sum())
        sel = px[mp]
        for k, name in (("angle_deg", "ray_p95_deg"), ("reproj_1m_px", "reproj1m_p95_px"),
                        ("reproj_10m_px", "reproj10m_p95_px")):
            out[f"{name}_{tag}"] = float(sel[k].quantile(0.95)) if len(sel) else np.nan
    return out


def fitted_corners(study: Path, held_out_every: int):
    """The corners a study's fits saw: corners_fit.csv less the held-out poses and the rejected corners."""
    from common.tables import read_corners
    from harness.pipeline import split_held_out

    train, _ = split_held_out(read_corners(study / "corners_fit.csv"), held_out_every)
    rej = study / "corners_rejected.csv"
    if rej.is_file():
        r = read_corners(rej)
        drop = pd.MultiIndex.from_frame(train[["pose", "corner"]]).isin(pd.MultiIndex.from_frame(r[["pose", "corner"]]))
        train = train[~drop].reset_index(drop=True)
    return train


def refit_orders(first: Path, sdir: Path, models, order, cfg, reuse):
    import calib

    sdir.mkdir(parents=True, exist_ok=True)
    if reuse and all((sdir / f"{m}.toml").is_file() for m in models):
        return
    corners = fitted_corners(first, cfg.held_out_every)
    size = tuple(json.loads((first / "summary.json").read_text())["truth"]["image_size"])
    for m in models:
        res = calib.calibrate(corners, m, size, order=int(order), **cfg.calib.get(m, {}))
        calib.write_result(res, sdir / f"{m}.toml", force=True)


def run_lens(label, lens_file, cfg0, orders, out, quiet, reuse=False):
    from calib import read_result
    from harness.pipeline import run_study
    from reports.compare import compare

    rows, curves = [], {}
    truth = None
    zen = np.linspace(0.0, 108.0, 217)
    first = out / label / f"order{orders[0]}"
    summary = None
    for order in orders:
        sdir = out / label / f"order{order}"
        t0 = time.perf_counter()
        cfg = dataclasses.replace(cfg0, lens=str(lens_file), central_order=int(order))
        if order == orders[0]:
            models = tuple(cfg0.models)
            if reuse and (sdir / "summary.json").is_file():
                summary = json.loads((sdir / "summary.json").read_text())
            else:
                summary = run_study(cfg, sdir, quiet=True)
        else:
            # the other orders on the first study's fitted corners (no second render or detection)
            models = tuple(m for m in cfg0.models if m in ("ocam", "axial"))
            refit_orders(first, sdir, models, order, cfg0, reuse)
        if not quiet:
            print(f"bench_nikkor: {label} order {order}: {', '.join(models)} in {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr, flush=True)
        if truth is None:
            truth = lm.load(lens_file)
            curves["truth"] = truth_pupil_curve(truth, zen)
        # the corners' noise against the truth: the added Gaussian's sigma (truth corners), or what the
        # detector's corners kept by the fits are off the truth by (a render: known truth, not sigma_px)
        det = (summary.get("detector") or {}).get(cfg.corners) or {}
        noise = float(cfg.noise_px) if cfg.corners == "truth" else float(np.hypot(det.get("rms_coord_kept_px", np.nan),
                                                                                  cfg.noise_px))
        for model in models:
            lens, _, resid = read_result(sdir / f"{model}.toml")
            c = compare(lens, truth, resid, label=model)
            f = lens.fit or {}
            row = {"lens": label, "model": model, "order": order if model in ("ocam", "ame", "axial") else None,
                   "rms_coord_px": float(f.get("rms_coord", np.nan)), "noise_px": noise,
                   "reaches_noise": None, **split_figures(c),
                   "ray_p95_field_deg": c.ray.summary()["angle_field_p95_deg"], "field_deg": c.ray.field_deg}
            # reaching the noise: the residual's chi-square band for 2N - p dof, 3 sigma
            n, p = int(f.get("n_points", 0)), int(f.get("n_params", 0))
            dof = max(2 * n - p, 1)
            row["reaches_noise"] = bool(row["rms_coord_px"] ** 2 * 2 * n / noise ** 2 <= dof + 3 * np.sqrt(2 * dof))
            if model in ("ame", "axial"):
                row["verdict"] = f.get("verdict")
                mc = model_pupil_curve(lens, zen)
                key = f"{model}_order{order}"
                curves[key] = mc
                inside = zen <= row["field_deg"]
                row["pupil_max_diff_mm"] = float(np.nanmax(np.abs(mc[inside] - curves["truth"][inside])))
                row["pupil_edge_fit_mm"] = float(mc[inside][~np.isnan(mc[inside])][-1])
                row["pupil_edge_truth_mm"] = float(curves["truth"][inside][-1])
            # parameter uncertainties: the fit's values and one-sigma std (nikkor6.json)
            row["params"] = {"value": lens.param_dict(), "std": dict(f.get("std") or {})}
            rows.append(row)
    return rows, zen, curves


def plot_pupil(label, zen, curves, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(zen, curves["truth"], "k-", lw=2.5, label="traced entrance pupil (chief rays' axis crossing)")
    for k, v in curves.items():
        if k != "truth":
            ax.plot(zen, v, lw=1.3, label=f"{k} fitted z_o")
    ax.set_xlabel("zenith (deg)")
    ax.set_ylabel("z_o - z_o(0) (mm, toward the object)")
    ax.set_title(f"{label}: pupil curve")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    from common.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def markdown(rows, cfg) -> str:
    cols = ["lens", "model", "order", "noise_px", "rms_coord_in90_px", "rms_coord_out90_px", "ray_p95_deg_in90", "ray_p95_deg_out90",
            "reproj1m_p95_px_in90", "reproj1m_p95_px_out90", "reproj10m_p95_px_in90", "reproj10m_p95_px_out90",
            "reaches_noise", "pupil_max_diff_mm", "pupil_edge_fit_mm", "pupil_edge_truth_mm"]
    fmt = lambda v: "" if v is None or (isinstance(v, float) and np.isnan(v)) else (f"{v:.3g}" if isinstance(v, float) else str(v))  # noqa: E731
    L = ["# The traced Fisheye-Nikkor 6 mm: every model against it (issue 15)", "",
         ("Corners: the truth's exact chief-ray projections plus Gaussian noise of "
          f"{cfg.noise_px:g} px per coordinate (no render)" if cfg.corners == "truth" else
          f"Corners: rendered at 1024 px and detected ({cfg.corners}), noise_px = {cfg.noise_px:g} added; noise_px in "
          "the table = the kept corners' RMS error against the truth") + "; boards near (0.3-0.6 m) and far (2-5 m) on shared lines of sight; every "
         f"{cfg.held_out_every}th pose held out. Split at {SPLIT_DEG:g} deg true zenith; ray errors on the calibrated "
         "field after the fitted frame alignment. reaches_noise: residual inside the 3-sigma chi-square band of the "
         "noise.", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        L.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    L += ["", "## Pupil verdicts", ""]
    for r in rows:
        if r.get("verdict"):
            L.append(f"- {r['lens']} {r['model']} order {r['order']}: {r['verdict']}")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    from harness.pipeline import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "nikkor6"))
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--draws", type=int, default=5, help="tolerance draws, seeds 1..N (0: the symmetric lens only)")
    ap.add_argument("--orders", type=int, nargs=2, default=(4, 8), metavar=("FIRST", "LAST"),
                    help="central polynomial orders (the first with every model)")
    ap.add_argument("--corners", choices=("blind", "seeded", "truth"), default=None,
                    help="corner source (default: the config's; truth = exact projections, no render)")
    ap.add_argument("--noise-px", type=float, default=None, help="Gaussian corner noise (default: the config's)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="take a study folder's results when its summary.json exists")
    a = ap.parse_args(argv)
    out = Path(a.out)
    cfg = load_config(a.config)
    if a.corners is not None:
        cfg = dataclasses.replace(cfg, corners=a.corners)
    if a.noise_px is not None:
        cfg = dataclasses.replace(cfg, noise_px=float(a.noise_px))
    cfg.validate()
    nominal = Path(cfg.lens)
    orders = list(range(a.orders[0], a.orders[1] + 1))
    lenses = [("symmetric", nominal)] + [(f"draw{s}", draw_lens(nominal, s, out / "lenses")) for s in range(1, a.draws + 1)]
    rows = []
    t0 = time.perf_counter()
    for label, lf in lenses:
        r, zen, curves = run_lens(label, lf, cfg, orders, out, a.quiet, a.reuse)
        rows += r
        plot_pupil(label, zen, curves, out / f"pupil_{label}.png")
    flat = pd.DataFrame([{k: v for k, v in r.items() if k != "params"} for r in rows])
    from common.atomic import atomic_path

    with atomic_path(out / "nikkor6.csv") as tmp:
        flat.to_csv(tmp, index=False, float_format="%.6g")
    atomic_write_text(out / "nikkor6.json", json.dumps({"rows": rows, "seconds": time.perf_counter() - t0},
                                                       indent=1, default=json_default) + "\n")
    atomic_write_text(out / "nikkor6.md", markdown(rows, cfg))
    print(markdown(rows, cfg))
    print(f"bench_nikkor: {len(lenses)} lenses in {time.perf_counter() - t0:.0f} s -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
