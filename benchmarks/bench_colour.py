"""Lateral colour of the traced Fisheye-Nikkor 6 mm (issue 17 part 4): the lens's colour against
zenith, and what it does to seeded corners of an RGB render.

    python -m benchmarks.bench_colour [--scene scenes/nikkor6_colour_scene.toml] [--out reports/out/colour]
                                      [--no-render] [--seed 0]

1. The lens (the scene's lens file, colour = "rgb": R, G, B at the C, d, F lines, indices from nd
   and vd by lens_models/glass.py): meridional chief-ray image heights per channel at 0-110 deg on
   the fixed image plane of the d line; lateral colour C - F (and C - d, F - d) in um and px;
   per wavelength the paraxial EFL and BFL (the axial colour). colour_lateral.csv + .png.
   --rules: C - F again with each glass's index from optiland's Abbe-number models (its Buchdahl
   and polynomial fits to catalogue glasses; optiland is a test-only dependency), traced by
   replacing nd in the prescription (a second path through the rule), to show how much of the
   number is the Cauchy law's and how much the prescription's nd and vd. colour_rules.csv.
2. The render (the scene, cached in OUT/dataset; skipped with --no-render): seeded detection of
   the averaged image (the detector's default) from the d-line truth, and of each channel from its
   own truth (truth.csv's u_R ... v_B); per 10-degree zenith bin the radial error (+ outward) of
   the corners against the d-line truth and against their channel's own truth, mean +- standard
   error, and the RMS per coordinate; beside them the shift the truth predicts (the channel's own
   truth minus the d line's, radial; for the averaged image the mean of the three).
   colour_corners.csv + .png, colour.md + colour.json (all tables).
3. --timing: seconds per image of the RGB render against the same lens without colour (one
   channel), the scene's first pose, median of 3 after a first render each, in the same run.
Progress on stderr.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from lens_models.chief_ray_table import meridional
from lens_models.glass import D_NM

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("mean", "R", "G", "B")


def _say(msg):
    print(f"bench-colour: {msg}", file=sys.stderr, flush=True)


def lateral_table(lens, fields_deg) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Chief-ray image heights per channel at fields_deg, the lateral colour, and the paraxial facts."""
    out = {"field_deg": fields_deg}
    facts = []
    for c, m in lens.channel_lenses():
        w = m.w_of_field(np.radians(fields_deg))
        h, _, _, ok = meridional(m.nominal_system, w)
        out[f"h_{c}_mm"] = np.where(ok, h, np.nan)
        p = m.prescription
        facts.append({"channel": c, "wavelength_nm": p.wavelength_nm or D_NM, "efl_mm": p.efl(),
                      "bfl_mm": p.bfl()})
    df = pd.DataFrame(out)
    pitch = lens.pitch
    for a, b in (("R", "B"), ("R", "G"), ("B", "G")):
        d = df[f"h_{a}_mm"] - df[f"h_{b}_mm"]
        df[f"{a}_minus_{b}_um"] = 1000.0 * d
        df[f"{a}_minus_{b}_px"] = d / pitch
    return df, pd.DataFrame(facts)


def rule_table(lens, fields_deg) -> pd.DataFrame:
    """C - F image height (um) at fields_deg with the glasses' indices from other dispersion rules."""
    from dataclasses import replace

    from optiland.materials import AbbeMaterial

    from lens_models.glass import C_NM, F_NM, index
    from lens_models.traced import TracedModel

    design = lens.prescription.at_wavelength(None)
    out = {"field_deg": fields_deg}
    for rule in ("cauchy", "buchdahl", "polynomial"):
        h = {}
        for nm in (C_NM, F_NM):
            n = [1.0 if s.nd == 1.0 else index(s.nd, s.vd, nm) if rule == "cauchy"
                 else float(np.squeeze(AbbeMaterial(s.nd, s.vd, model=rule).n(nm / 1000.0))) for s in design.surfaces]
            presc = replace(design, surfaces=tuple(replace(s, nd=x) for s, x in zip(design.surfaces, n)))
            shift = design.paraxial_image_z() - presc.paraxial_image_z()      # the d line's image plane
            m = TracedModel(lens.image_size, lens.center, lens.max_zenith_deg, presc, lens.pitch, shift)
            h[nm], _, _, _ = meridional(m.nominal_system, m.w_of_field(np.radians(fields_deg)))
        out[f"C_minus_F_um_{rule}"] = 1000.0 * (h[C_NM] - h[F_NM])
    return pd.DataFrame(out)


def timing(lens, scene, reps=3) -> dict:
    """Seconds per image, RGB (three passes) against one channel (the d line), same pose and seed."""
    import time

    from common.rotations import rodrigues_to_matrix
    from harness import render as hr
    from scenes.poses import generate_poses

    pose = generate_poses(scene, lens).iloc[0]
    R, t = rodrigues_to_matrix(pose[["rx", "ry", "rz"]].to_numpy(float)), pose[["tx", "ty", "tz"]].to_numpy(float)
    out = {}
    for name, m in (("one channel", lens.at_wavelength(None)), ("rgb", lens)):
        r = hr.BoardRenderer(m, scene)
        r.render(R, t, 1)
        s = []
        for k in range(reps):
            t0 = time.perf_counter()
            r.render(R, t, 2 + k)
            s.append(time.perf_counter() - t0)
        out[name] = float(np.median(s))
    return {"one_channel_s": out["one channel"], "rgb_s": out["rgb"], "ratio": out["rgb"] / out["one channel"]}


def _radial(uv, ref, center):
    r = ref - center
    n = np.linalg.norm(r, axis=-1, keepdims=True)
    return np.sum((uv - ref) * (r / np.where(n > 0, n, 1.0)), axis=-1)


def corner_rows(ds, scene, seed) -> pd.DataFrame:
    """Seeded corners of every image: the averaged image from the d-line truth, each channel from its own."""
    from harness import detect as D
    from harness.dataset import read_image

    board = D.board_from_inner(scene.board.inner, scene.board.square_mm)
    valid = D.image_circle_mask(ds.lens)
    rng = np.random.default_rng([seed, 0xC010])
    center = np.asarray(ds.lens.center)
    rows = []
    for k, path in enumerate(ds.image_paths):
        tp = ds.truth[ds.truth["pose"] == k]
        vis = (tp["visible"].to_numpy() == 1) & (ds.lens.rho_max - tp["rho_px"].to_numpy() > 3.0)
        d_uv = tp[["u", "v"]].to_numpy()
        offset = rng.uniform(-0.5, 0.5, d_uv.shape)
        own = {c: tp[[f"u_{c}", f"v_{c}"]].to_numpy() for c in "RGB"}
        own["mean"] = d_uv
        pred = {c: _radial(own[c], d_uv, center) for c in "RGB"}
        pred["mean"] = (pred["R"] + pred["G"] + pred["B"]) / 3.0
        for src in SOURCES:
            seeds = np.where(vis[:, None], own[src], np.nan)
            img = read_image(path, None if src == "mean" else src)
            res = D.detect_seeded(img, board, seeds, seeds + offset, valid=valid)
            ok = vis & np.isfinite(res.uv).all(axis=1)
            rows.append(pd.DataFrame({
                "pose": k, "corner": np.nonzero(ok)[0], "source": src, "zenith_deg": tp["zenith_deg"].to_numpy()[ok],
                "radial_vs_d_px": _radial(res.uv[ok], d_uv[ok], center),
                "radial_vs_own_px": _radial(res.uv[ok], own[src][ok], center),
                "du_own": res.uv[ok, 0] - own[src][ok, 0], "dv_own": res.uv[ok, 1] - own[src][ok, 1],
                "du_d": res.uv[ok, 0] - d_uv[ok, 0], "dv_d": res.uv[ok, 1] - d_uv[ok, 1],
                "predicted_px": pred[src][ok]}))
        _say(f"detected pose {k + 1}/{len(ds.image_paths)}")
    return pd.concat(rows, ignore_index=True)


def bin_table(rows: pd.DataFrame, bin_deg=10.0) -> pd.DataFrame:
    out = []
    rows = rows.assign(bin=(rows["zenith_deg"] // bin_deg * bin_deg).astype(int))
    for (src, b), g in rows.groupby(["source", "bin"]):
        n = len(g)
        se = lambda x: float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else float("nan")   # noqa: E731
        out.append({"source": src, "zenith_lo": b, "zenith_hi": b + bin_deg, "n": n,
                    "radial_vs_d_px": float(g["radial_vs_d_px"].mean()), "se_vs_d_px": se(g["radial_vs_d_px"]),
                    "radial_vs_own_px": float(g["radial_vs_own_px"].mean()), "se_vs_own_px": se(g["radial_vs_own_px"]),
                    "predicted_px": float(g["predicted_px"].mean()),
                    "rms_own_px": float(np.sqrt(np.mean(np.r_[g["du_own"], g["dv_own"]] ** 2))),
                    "rms_d_px": float(np.sqrt(np.mean(np.r_[g["du_d"], g["dv_d"]] ** 2)))})
    return pd.DataFrame(out)


def plot_lateral(df, pitch, path):
    import matplotlib.pyplot as plt

    from reports import plots

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for col, lab in (("R_minus_B", "C - F (R - B)"), ("R_minus_G", "C - d (R - G)"), ("B_minus_G", "F - d (B - G)")):
        ax.plot(df["field_deg"], df[f"{col}_px"], label=lab)
    ax.axhline(0, color="0.4", lw=0.6)
    ax.set_xlabel("field (zenith) [deg]")
    ax.set_ylabel(f"chief-ray image height difference [px at {pitch * 1000:g} um]")
    sec = ax.secondary_yaxis("right", functions=(lambda p: p * pitch * 1000, lambda u: u / (pitch * 1000)))
    sec.set_ylabel("[um]")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Lateral colour of the traced Fisheye-Nikkor 6 mm (Cauchy from nd, vd)")
    fig.tight_layout()
    return plots.save(fig, path)


def plot_corners(bins, path):
    import matplotlib.pyplot as plt

    from reports import plots

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, src in enumerate(SOURCES):
        g = bins[bins["source"] == src]
        x = (g["zenith_lo"] + g["zenith_hi"]) / 2
        col = {"mean": "black", "R": "tab:red", "G": "tab:green", "B": "tab:blue"}[src]
        ax.errorbar(x, g["radial_vs_d_px"], yerr=g["se_vs_d_px"], color=col, marker="o", ms=3, capsize=2,
                    label=f"{src}: corners - d truth")
        ax.plot(x, g["predicted_px"], color=col, ls="--", lw=0.8)
    ax.axhline(0, color="0.4", lw=0.6)
    ax.set_xlabel("zenith [deg]")
    ax.set_ylabel("radial error against the d-line truth [px] (+ outward)")
    ax.set_title("Seeded corners of the RGB render (dashed: channel truth - d truth)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return plots.save(fig, path)


def _md(df, floatfmt=".4f"):
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(format(v, floatfmt) if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "nikkor6_colour_scene.toml"))
    ap.add_argument("--out", default=str(ROOT / "reports" / "out" / "colour"))
    ap.add_argument("--no-render", action="store_true", help="the lens's table only")
    ap.add_argument("--seed", type=int, default=0, help="seed of the seeded detection's start offsets")
    ap.add_argument("--rules", action="store_true", help="C - F under optiland's dispersion rules too")
    ap.add_argument("--timing", action="store_true", help="RGB render seconds against one channel")
    a = ap.parse_args(argv)
    from common.jsonfile import write_markdown_and_json
    from common.tables import write_table
    from scenes.scene import load_scene

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(a.scene)
    lens = scene.lens_for_render(None)
    if getattr(lens, "colour", "none") != "rgb":
        raise SystemExit(f"bench-colour: {a.scene}: its lens has no colour = \"rgb\"")
    fields = np.arange(0.0, 110.0 + 1e-9, 5.0)
    lat, facts = lateral_table(lens, fields)
    write_table(lat, out / "colour_lateral.csv")
    write_table(facts, out / "colour_paraxial.csv")
    plot_lateral(lat, lens.pitch, out / "colour_lateral.png")
    sel = lat[lat["field_deg"].isin([10.0, 30.0, 60.0, 90.0, 100.0, 110.0])]
    text = ["## Lateral colour (chief rays on the d line's image plane)", "",
            _md(sel[["field_deg", "R_minus_B_um", "R_minus_B_px", "R_minus_G_px", "B_minus_G_px"]]), "",
            "Paraxial, per channel:", "", _md(facts, ".6f")]
    obj = {"lateral": lat.to_dict("records"), "paraxial": facts.to_dict("records")}
    if a.rules:
        _say("C - F under optiland's Abbe-number rules")
        rules = rule_table(lens, np.array([10.0, 30.0, 60.0, 90.0, 110.0]))
        write_table(rules, out / "colour_rules.csv")
        text += ["", "C - F (um) by dispersion rule (nd and vd the same):", "", _md(rules, ".3f")]
        obj["rules"] = rules.to_dict("records")
    if a.timing:
        _say("timing the RGB render against one channel")
        tm = timing(lens, scene)
        text += ["", f"Render time per image ({lens.image_size[0]} px, {scene.render['spp']} spp): one channel "
                 f"{tm['one_channel_s']:.3f} s, RGB {tm['rgb_s']:.3f} s, ratio {tm['ratio']:.2f}"]
        obj["timing"] = tm
    if not a.no_render:
        from harness import render as hr
        from harness.dataset import load_dataset

        _say(f"rendering {scene.count} poses x 3 channels into {out / 'dataset'} (cached)")
        ds = load_dataset(hr.render_dataset(lens, scene, out / "dataset", progress=True))
        rows = corner_rows(ds, scene, a.seed)
        bins = bin_table(rows)
        write_table(bins, out / "colour_corners.csv")
        plot_corners(bins, out / "colour_corners.png")
        text += ["", "## Seeded corners per 10-degree zenith bin (radial, px, + outward)", "", _md(bins)]
        obj["corners"] = bins.to_dict("records")
    write_markdown_and_json(out / "colour", "\n".join(text), obj)
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
