"""Issue 17 part 3: the aperture-bias study's tables (reports/aperture.py) and a smoke run of
benchmarks/bench_aperture_study.py.

The tables are checked against known truth at statistical limits: corners drawn at random over
a lens's image with a radial bias b(zenith) and Gaussian noise; each bin must give back the bin's
mean bias within 4 standard errors, a tangential mean consistent with zero, and spreads inside
their chi-square bands; the corner-by-corner difference from a "chief" set with its own common
bias must give back b alone."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import lens_models as lm
from reports import aperture as rep

SIGMA = 0.05


def synthetic(rng, lens, n, bias_of_zenith, common=None, sigma=SIGMA):
    """Truth corners uniform over the image circle and detections = truth + radial bias + noise."""
    w, h = lens.image_size
    cx, cy = lens.center
    rmax = 0.95 * min(w, h) / 2
    r = rmax * np.sqrt(rng.random(n))
    phi = rng.uniform(0, 2 * np.pi, n)
    u, v = cx + r * np.cos(phi), cy + r * np.sin(phi)
    zen = lens.zenith_deg_of_pixel(np.stack([u, v], -1))
    b = bias_of_zenith(zen) + (0.0 if common is None else common(zen))
    du = b * np.cos(phi) + sigma * rng.standard_normal(n)
    dv = b * np.sin(phi) + sigma * rng.standard_normal(n)
    truth = pd.DataFrame({"pose": np.arange(n) // 50, "corner": np.arange(n) % 50, "u": u, "v": v, "zenith_deg": zen})
    det = truth[["pose", "corner"]].assign(u=u + du, v=v + dv)
    return truth, det


def test_bins_give_back_a_known_radial_bias_and_the_noise(rng):
    lens = lm.resolve("pancam_like@0.25")
    bias = lambda z: 0.08 * np.sin(np.radians(z)) ** 2 - 0.02        # noqa: E731  px, + outward
    truth, det = synthetic(rng, lens, 6000, bias)
    e = rep.corner_errors(det, truth, lens.center, lambda p: "near" if p % 2 else "far").assign(tag="f/2.8",
                                                                                              f_number=2.8, mode="seeded")
    bins = rep.bin_table(e)
    allb = bins[bins["distance"] == "all"]
    assert set(bins["distance"]) == {"all", "near", "far"}
    assert allb["n"].sum() == len(det) and bins[bins["distance"] != "all"]["n"].sum() == len(det)
    checked = 0
    for r in allb.itertuples():
        if r.n < 30:
            continue
        z = truth["zenith_deg"].to_numpy()
        inbin = (z >= r.zenith_lo) & (z < r.zenith_hi)
        want = float(np.mean(bias(z[inbin])))                         # the bin's mean true bias
        assert abs(r.bias_r - want) < 4 * SIGMA / np.sqrt(r.n), (r.zenith_lo, r.bias_r, want)
        assert abs(r.bias_t) < 4 * SIGMA / np.sqrt(r.n)
        lo, hi = (np.sqrt(stats.chi2.ppf(q, r.n - 1) / (r.n - 1)) for q in (1e-4, 1 - 1e-4))
        assert lo * SIGMA < r.sd_t < hi * SIGMA                          # tangential: the noise alone
        # radial spread: the noise plus the bias's own change across the bin
        spread = np.sqrt(SIGMA ** 2 + np.var(bias(z[inbin])))
        assert lo * spread * 0.98 < r.sd_r < hi * spread * 1.02
        mse = 2 * r.rms_coord ** 2
        assert abs(r.bias_share - (r.bias_r ** 2 + r.bias_t ** 2) / mse) < 1e-12
        checked += 1
    assert checked >= 5
    # the whole set: mean square = bias part + spread part; the spread is the noise, the bias part the
    # RMS of the true bias (per coordinate), to the binning's and the noise's small share
    d = rep.decomposition(bins).iloc[0]
    z = truth["zenith_deg"].to_numpy()
    assert abs(d.rms_coord ** 2 - d.bias_rms ** 2 - d.spread_rms ** 2) < 1e-12
    assert abs(d.spread_rms / SIGMA - 1) < 0.05
    assert abs(d.bias_rms - np.sqrt(np.mean(bias(z) ** 2) / 2)) < 0.05 * np.sqrt(np.mean(bias(z) ** 2) / 2)


def test_minus_chief_removes_the_detectors_common_bias(rng):
    lens = lm.resolve("pancam_like@0.25")
    aperture_bias = lambda z: 0.1 * (z / 90.0)                        # noqa: E731
    detector_bias = lambda z: -0.05 * np.cos(np.radians(z))          # noqa: E731  in both renders
    truth, det_ap = synthetic(np.random.default_rng(1), lens, 3000, aperture_bias, common=detector_bias)
    _, det_ch = synthetic(np.random.default_rng(1), lens, 3000, lambda z: 0 * z, common=detector_bias)
    det_ch = det_ch.assign(u=det_ch["u"] + rng.normal(0, SIGMA, len(det_ch)), v=det_ch["v"] + rng.normal(0, SIGMA, len(det_ch)))
    e_ap = rep.corner_errors(det_ap, truth, lens.center).assign(tag="f/2.8", f_number=2.8, mode="seeded")
    e_ch = rep.corner_errors(det_ch, truth, lens.center).assign(tag="chief", f_number=np.nan, mode="seeded")
    both = rep.with_chief_reference(pd.concat([e_ap, e_ch], ignore_index=True), e_ch)
    bins = rep.bin_table(both, by_distance=False)
    ap = bins[(bins["tag"] == "f/2.8") & (bins["n"] >= 30)]
    z = truth["zenith_deg"].to_numpy()
    for r in ap.itertuples():
        inbin = (z >= r.zenith_lo) & (z < r.zenith_hi)
        want = float(np.mean(aperture_bias(z[inbin])))
        # each difference carries the noise of both renders (2 x 0.05^2 radial: sqrt(3) SIGMA overall)
        assert abs(r.vs_chief_r - want) < 4 * np.sqrt(3) * SIGMA / np.sqrt(r.n_vs_chief)
        assert abs(r.bias_r - r.vs_chief_r - np.mean(detector_bias(z[inbin]))) < 8 * SIGMA / np.sqrt(r.n)
    assert len(ap) >= 5
    field = rep.bias_field(e_ap, lens.image_size, cells=8)
    assert field["n"].sum() <= len(e_ap) and (field["n"] >= 3).all()


@pytest.mark.slow
def test_study_smoke_renders_and_reports(tmp_path, rng):
    """The study end to end at 256 px (2 lines of sight, 4 spp, ocam, seeded): chief-ray render and
    one aperture render (f/11; recorded as refused where the lens code refuses aperture sampling);
    then read back with blind corners, which those studies lack (benchmarks/aperture_corners.py)."""
    from benchmarks.bench_aperture_study import run
    from common.tables import board_to_camera, read_corners, read_poses

    out = tmp_path / "study"
    assert run(["--out", str(out), "--image-scale", "0.25", "--lines", "2", "--chief-spp", "4", "--spp", "4",
                "--f-numbers", "11", "--models", "ocam", "--corners", "seeded", "--quiet"]) == 0
    rec = {r["tag"]: r for r in json.loads((out / "aperture.json").read_text())["configurations"]}
    assert set(rec) == {"chief", "f/11"}
    # truth.csv is the chief-ray truth, to the projection's float round-off (5e-7 px seen at 256 px)
    assert rec["chief"]["truth_csv_vs_chief_max_px"] < 1e-5
    corners = pd.read_csv(out / "aperture_corners.csv")
    # the chief render's errors again, from its own data set: its lens file, poses and corners
    study = out / "chief"
    det = read_corners(study / "corners_seeded.csv")
    truth_lens = lm.load(study / "dataset" / "lens.toml")
    tr = pd.read_csv(study / "dataset" / "truth.csv")
    m = det[["pose", "corner", "u", "v"]].merge(tr[["pose", "corner", "X", "Y", "Z"]], on=["pose", "corner"])
    q, ok = truth_lens.project(board_to_camera(read_poses(study / "dataset" / "poses.csv"), m))
    mine = corners[(corners["tag"] == "chief")].merge(m[["pose", "corner"]].assign(du2=m["u"] - q[:, 0],
                                                                                  dv2=m["v"] - q[:, 1]))
    assert len(mine) == ok.sum() > 100
    assert np.abs(mine["du"] - mine["du2"]).max() < 1e-5 and np.abs(mine["dv"] - mine["dv2"]).max() < 1e-5
    assert mine["du"].abs().max() < 2.0                    # seeded corners land on their corner
    if "refused" in rec["f/11"]:
        assert "aperture" in rec["f/11"]["refused"]
    else:
        assert rec["f/11"]["truth_csv_vs_chief_max_px"] < 1e-5     # an aperture render's truth is the chief ray
        assert (corners["tag"] == "f/11").any()
    bins = pd.read_csv(out / "aperture_bins.csv")
    assert {"chief"} <= set(bins["tag"]) and bins["n"].min() >= 1
    models = pd.read_csv(out / "aperture_models.csv")
    row = models[(models["tag"] == "chief") & (models["model"] == "ocam")].iloc[0]
    assert 0 < row["rms_coord_px"] < 1 and np.isfinite(row["ray_p95_field_deg"])
    for png in ("bias_vs_zenith_seeded.png", "bias_field_seeded.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "## seeded corners minus the chief-ray truth" in (out / "aperture.md").read_text()

    # a study's missing corner source, detected afresh on its data set, is the one run_study wrote
    # (same detector, same data set, deterministic); the models fitted on it by fits_on are run_study's
    # own fits (same corners, same outlier rule): a second path to both
    from benchmarks.aperture_corners import complete_detection, fits_on
    from harness.pipeline import load_config

    seeded_before = (study / "corners_seeded.csv").read_bytes()
    (study / "corners_seeded.csv").unlink()
    assert set(complete_detection(study, ["seeded", "seeded"], quiet=True)) == {"seeded"}
    assert (study / "corners_seeded.csv").read_bytes() == seeded_before
    assert complete_detection(study, ["seeded"], quiet=True) == {}
    cfg = load_config(Path(__file__).resolve().parents[1] / "scenes" / "nikkor_aperture.toml")
    cfg = dataclasses.replace(cfg, models=("ocam",))
    sdir = fits_on(study, cfg, "seeded", quiet=True)
    mine, theirs = lm.load(sdir / "ocam.toml"), lm.load(study / "ocam.toml")
    rays = rng.normal(size=(200, 3)) * [1, 1, 0.3] + [0, 0, 1]
    (q1, ok1), (q2, ok2) = mine.project(rays), theirs.project(rays)
    assert ok1.sum() > 100 and np.array_equal(ok1, ok2) and np.abs(q1[ok1] - q2[ok2]).max() < 1e-6
    assert fits_on(study, cfg, "blind", quiet=True) is None          # no blind corners yet: nothing to fit

    # read back with the config's own corner source (blind), which the study lacks: detected on its
    # data set and its models fitted on them (or the failure recorded); the seeded corners stay
    assert run(["--out", str(out), "--image-scale", "0.25", "--lines", "2", "--chief-spp", "4", "--f-numbers",
                "--models", "ocam", "--reuse", "--quiet"]) == 0
    rec = {r["tag"]: r for r in json.loads((out / "aperture.json").read_text())["configurations"]}["chief"]
    assert (study / "corners_seeded.csv").read_bytes() == seeded_before and set(rec["detected_here"]) == {"blind"}
    corners = pd.read_csv(out / "aperture_corners.csv")
    blind = corners[(corners["tag"] == "chief") & (corners["mode"] == "blind")]
    assert len(blind) == rec["detected_here"]["blind"]["corners"] == len(read_corners(study / "corners_blind.csv"))
    assert len(blind) > 0 and np.hypot(blind["du"], blind["dv"]).max() < 2.0      # the truth's ids
    models = pd.read_csv(out / "aperture_models.csv")
    fitted = set(models.loc[models["error"].isna() if "error" in models else models.index, "corners"])
    assert rec["fits"]["seeded"] == "study"
    if rec["fits"]["blind"] == "refit":
        assert fitted == {"seeded", "blind"} and (study / "blind_fits" / "ocam.toml").is_file()
    else:                             # at 256 px few boards are found blind: too few views to fit
        assert rec["fits"]["blind"].startswith("failed: ") and fitted == {"seeded"}
    assert "| blind: radial bias 100-110 deg, px |" in (out / "aperture_summary.md").read_text()


def test_bundle_bias_vanishes_as_the_square_of_the_aperture(tmp_path):
    """reports.aperture.bundle_bias on the traced Nikkor: the stop is centred on the chief ray, so
    the bundle centroid's offset has no term linear in the stop radius; its leading term (pupil coma)
    grows as its square: halving the f-number multiplies the predicted bias by about 4 in the
    small-stop limit (f/90 -> f/45 -> f/22), and the sign and the azimuth-free (radial) form hold."""
    from benchmarks.bench_aperture_study import lens_variant
    from reports.aperture import bundle_bias

    base = Path(__file__).resolve().parents[1] / "scenes" / "nikkor_aperture_lens.toml"
    chief = lm.load(base)
    if getattr(chief, "focus_mm", None) is None:
        pytest.fail("the study's lens must set focus_mm")
    try:
        b = {f: bundle_bias(lm.load(lens_variant(base, f, tmp_path)), chief, [60.0, 95.0], 1000.0, k=32)
             for f in (90.0, 45.0, 22.5)}
    except lm.HhcalError as exc:
        pytest.skip(f"aperture sampling refused by the lens code: {exc}")
    for small, big in ((90.0, 45.0), (45.0, 22.5)):
        ratio = b[big] / b[small]
        assert np.all((ratio > 3.0) & (ratio < 5.0)), (small, big, b[small], b[big])
    assert np.all(np.abs(b[90.0]) < 0.01)
