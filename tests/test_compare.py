"""reports.compare against known truth: zero for identical lenses, recovered frame alignments,
analytically known errors, the pupil offset as ray distance, hand-computed tables."""
import numpy as np
import pandas as pd
import pytest

import lens_models as lm
import lens_models.examples  # noqa: F401  (lm.examples)
from common.rotations import kabsch, rodrigues_to_matrix
from reports import CompareError
from reports import align as A
from reports import stats as S

GRID = 64


class MovedLens:
    """The lens `base` seen from another camera frame: X_base = R X_moved + t."""

    def __init__(self, base, R, t):
        self.base, self.R, self.t = base, R, np.asarray(t, dtype=float)
        self.image_size, self.central, self.model_name = base.image_size, base.central, base.model_name

    def unproject(self, q):
        r = self.base.unproject(q)
        return lm.Rays((r.origin - self.t) @ self.R, r.direction @ self.R, r.valid)

    def project(self, p):
        return self.base.project(p @ self.R.T + self.t)


def pinhole_ocam(focal, size=200, center=None, max_zenith=60.0):
    """An ocam lens with f(rho) = -focal: a perfect pinhole, so angles have closed forms."""
    c = ((size - 1) / 2, (size - 1) / 2) if center is None else center
    return lm.OcamModel((size, size), c, (1.0, 0.0, 0.0), [-focal, 0.0], max_zenith)


def central_copy(m):
    """The same ame lens with the pupil shift switched off (b2 = c2 = 0)."""
    p = m.params.copy()
    n = m.poly.size
    p[5 + n + 1] = p[5 + n + 2] = 0.0
    return m.with_params(p)


@pytest.fixture(scope="module")
def strong():
    return lm.resolve("pancam_strong@0.25")


@pytest.mark.parametrize("name", ["pancam_strong@0.25", "ocam"])
def test_lens_against_itself_is_exact(name):
    m = lm.examples.example_lens("ocam") if name == "ocam" else lm.resolve(name)
    r = S.ray_error(m, m, grid=GRID)
    s = r.summary()
    assert r.alignment.mode == ("rotation" if name == "ocam" else "rigid")
    assert s["n_pixels"] > 1000
    assert s["angle_max_deg"] < 1e-9
    assert s["reproj_1m_max_px"] < 1e-7 and s["reproj_10m_max_px"] < 1e-7
    assert s["ray_dist_max_mm"] < 1e-9


@pytest.mark.parametrize("t", [(0.0, 0.0, 0.0), (1.5, -0.7, 3.0)])
@pytest.mark.parametrize("align", ["rotation", "rigid"])
def test_alignment_recovers_a_moved_frame(strong, align, t):
    R = rodrigues_to_matrix([0.01, -0.02, 0.005])
    moved = MovedLens(strong, R, t)
    r = S.ray_error(moved, strong, grid=GRID, align=align)
    assert np.abs(r.alignment.R - R).max() < 1e-10
    assert np.abs(r.alignment.t - t).max() < 1e-8
    assert abs(r.alignment.angle_deg - np.degrees(np.linalg.norm([0.01, -0.02, 0.005]))) < 1e-9
    s = r.summary()
    assert s["angle_max_deg"] < 1e-9 and s["reproj_1m_max_px"] < 1e-7 and s["ray_dist_max_mm"] < 1e-8
    # without alignment the same pair is visibly wrong
    assert S.ray_error(moved, strong, grid=GRID, align="none").summary()["angle_p50_deg"] > 0.5


def test_rigid_alignment_absorbs_the_z_a_gauge(strong):
    p = strong.params.copy()
    p[5 + strong.poly.size] = 2.0          # z_a = 2 mm: not observable, must align away
    shifted = strong.with_params(p)
    r = S.ray_error(shifted, strong, grid=GRID)
    assert np.allclose(r.alignment.t, [0, 0, -2.0], atol=1e-9)
    assert r.summary()["reproj_1m_max_px"] < 1e-7


def test_rigid_alignment_is_a_least_squares_minimum(strong):
    """Central fit of a non-central truth: the Gauss-Newton result is a stationary point of its cost."""
    p = central_copy(strong).params
    p[7] *= 1.01
    p[0] += 0.3
    result = strong.with_params(p)
    _, _, q = S.pixel_grid(strong, result, 40)
    q = q.reshape(-1, 2)
    rt, rr = strong.unproject(q), result.unproject(q)
    ok = rt.valid & rr.valid
    rt = lm.Rays(rt.origin[ok], rt.direction[ok], ok[ok])
    rr = lm.Rays(rr.origin[ok], rr.direction[ok], ok[ok])
    al = A.align_rigid(rt, rr)

    def cost(R, t):
        tot = 0.0
        for s in A.DISTANCES_MM:
            e, _ = A._line_residual(rt.origin + s * rt.direction, rr.origin @ R.T + t, rr.direction @ R.T,
                                    np.full(ok.sum(), s))
            tot += np.sum(e * e)
        return tot

    c0 = cost(al.R, al.t)
    h = 1e-6
    for i in range(6):
        dv = np.zeros(6)
        dv[i] = h
        cp = cost(rodrigues_to_matrix(dv[:3]) @ al.R, al.t + dv[3:])
        cm = cost(rodrigues_to_matrix(-dv[:3]) @ al.R, al.t - dv[3:])
        assert abs(cp - cm) / (2 * h) < 1e-6 * c0        # zero gradient (finite differences)
    assert c0 < cost(kabsch(rr.direction, rt.direction), np.zeros(3))


def test_focal_change_gives_the_closed_form_error():
    F, F2 = 150.0, 151.5
    truth, result = pinhole_ocam(F), pinhole_ocam(F2)
    r = S.ray_error(result, truth, grid=GRID)
    px = r.pixels
    assert r.alignment.angle_deg < 1e-9          # a radially symmetric error: no rotation helps
    rho = np.hypot(px.u - truth.center[0], px.v - truth.center[1])
    expected = np.degrees(np.arctan(rho / F) - np.arctan(rho / F2))
    assert np.max(np.abs(px.angle_deg - expected)) < 1e-9
    # truth point at 1 m projects at rho' = F2 tan(zenith) = rho F2 / F
    assert np.max(np.abs(px.reproj_1m_px - rho * (F2 / F - 1))) < 1e-7
    assert np.max(np.abs(px.reproj_10m_px - px.reproj_1m_px)) < 1e-7    # central pair: no parallax


def test_centre_shift_without_alignment_and_with_it():
    F, d = 150.0, 0.8
    truth = pinhole_ocam(F)
    result = pinhole_ocam(F, center=(truth.center[0] + d, truth.center[1]))
    raw = S.ray_error(result, truth, grid=GRID, align="none").pixels
    x, y = raw.u - truth.center[0], raw.v - truth.center[1]
    a, b = np.stack([x, y, np.full_like(x, F)], -1), np.stack([x - d, y, np.full_like(x, F)], -1)
    cosang = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    expected = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    assert np.max(np.abs(raw.angle_deg - expected)) < 1e-6
    aligned = S.ray_error(result, truth, grid=GRID)
    # a centre shift is nearly a rotation about the v axis: d / F on the axis, less off it (a rotation
    # by theta moves a pixel at zenith Z by F theta / cos^2 Z), so the best fit lies in (0.5, 1) d / F
    R = aligned.alignment.R
    assert abs(R[0, 2]) > 100 * max(abs(R[1, 2]), abs(R[0, 1]))
    assert 0.5 * np.degrees(d / F) < aligned.alignment.angle_deg < np.degrees(d / F)
    # and it is the least-squares optimum: better than no rotation and than the on-axis guess d / F
    rms = lambda a: np.sqrt(np.mean(np.radians(a) ** 2))  # noqa: E731
    rt, rr = truth.unproject(raw[["u", "v"]].to_numpy()), result.unproject(raw[["u", "v"]].to_numpy())
    guess = rodrigues_to_matrix([0.0, d / F, 0.0])
    assert rms(aligned.pixels.angle_deg) < rms(S.angle_deg(rr.direction @ guess.T, rt.direction))
    assert rms(aligned.pixels.angle_deg) < 0.5 * rms(raw.angle_deg)


def test_central_lens_against_non_central_truth_measures_the_pupil_offset(strong):
    cen = central_copy(strong)
    r = S.ray_error(cen, strong, grid=GRID, align="none")
    px = r.pixels
    assert np.max(px.angle_deg) < 1e-9                 # same directions, only the origins differ
    x, y = strong.to_ideal(px.u.to_numpy(), px.v.to_numpy())
    rho = np.hypot(x, y)
    t2 = np.maximum(rho - strong.rho_s, 0) ** 2
    o = np.stack([strong.c2 * t2 * x / np.where(rho > 0, rho, 1), strong.c2 * t2 * y / np.where(rho > 0, rho, 1),
                  strong.b2 * t2], -1)
    d = strong.unproject(px[["u", "v"]].to_numpy()).direction
    expected = np.linalg.norm(o - np.sum(o * d, -1, keepdims=True) * d, axis=-1)
    assert np.max(np.abs(px.ray_dist_mm - expected)) < 1e-9
    edge = px.zenith_deg.idxmax()
    assert px.ray_dist_mm[edge] > 5.0                  # a large offset at the edge of the field
    hf = px[(px.ray_dist_mm > 1.0) & np.isfinite(px.reproj_1m_px)]
    assert len(hf) > 50
    # parallax of a fixed offset falls as 1 / distance (to first order: within 5%)
    ratio = hf.reproj_1m_px / hf.reproj_10m_px
    assert np.all(np.abs(ratio - 10) < 0.5)
    # points seen past the central lens's image circle are flagged, not turned into numbers
    assert px.reproj_1m_px.isna().sum() == r.summary()["reproj_1m_invalid"] > 0
    nf = px[px.zenith_deg < strong.zenith(strong.rho_s) - 1]
    assert nf.ray_dist_mm.max() < 1e-12 and nf.reproj_1m_px.max() < 1e-7


def test_zenith_bins_cover_the_field(strong):
    r = S.ray_error(strong, strong, grid=GRID)
    b = r.bins
    assert b.n.sum() == len(r.pixels)
    assert b.zenith_lo.iloc[0] == 0 and b.zenith_hi.iloc[-1] >= r.pixels.zenith_deg.max()
    assert r.angle_map.shape == (len(r.grid_v), len(r.grid_u))
    assert np.isnan(r.angle_map[0, 0])                 # a sensor corner outside the image circle


def test_residual_stats_hand_example():
    s = S.residual_stats([1.0, -1.0, 3.0], [0.0, 2.0, 2.0])
    assert s["n"] == 3
    assert s["rms_point"] == pytest.approx(np.sqrt(19 / 3), rel=1e-14)
    assert s["rms_coord"] == pytest.approx(np.sqrt(19 / 6), rel=1e-14)
    assert s["mean_norm"] == pytest.approx((1 + np.sqrt(5) + np.sqrt(13)) / 3, rel=1e-14)
    assert s["sd_x"] == pytest.approx(2.0, rel=1e-14)
    assert s["sd_y"] == pytest.approx(np.sqrt(4 / 3), rel=1e-14)


def test_residuals_binned_by_true_zenith_and_split_into_regions(strong, rng):
    q = lm.examples.pixels_in_view(strong, 400, rng)
    df = pd.DataFrame({"pose": 0, "corner": np.arange(400), "X": 0.0, "Y": 0.0, "Z": 0.0, "u": q[:, 0], "v": q[:, 1],
                       "du": rng.normal(0, 0.1, 400), "dv": rng.normal(0, 0.2, 400), "zenith_deg": 0.0})
    r = S.with_true_zenith(df, strong)
    assert np.allclose(r.zenith_true, strong.zenith_deg_of_pixel(q))
    bins = S.residuals_vs_zenith(r, 10.0)
    assert bins.n.sum() == 400
    split = S.split_zenith(strong)
    assert split == pytest.approx(strong.zenith(strong.rho_s))
    reg = S.region_stats(r, split).set_index("region")
    assert reg.loc["NF", "n"] == np.sum(r.zenith_true < split)
    assert reg.loc["NF", "n"] + reg.loc["HF", "n"] == 400
    assert reg.loc["all", "rms_coord"] == pytest.approx(S.residual_stats(df.du, df.dv)["rms_coord"])
    with pytest.raises(CompareError, match="lacks column"):
        S.with_true_zenith(df.drop(columns=["du"]), strong)


def test_param_errors_hand_example():
    truth = lm.examples.example_lens("ocam")
    delta = np.zeros(truth.params.size)
    delta[0], delta[5] = 0.3, -0.05
    result = truth.with_params(truth.params + delta)
    result.fit = {"std": {"cx": 0.1, "a0": 0.5}}
    t = S.param_errors(result, truth).set_index("param")
    assert t.loc["cx", "error"] == pytest.approx(0.3) and t.loc["cx", "z"] == pytest.approx(3.0)
    assert t.loc["a0", "error"] == pytest.approx(-0.05) and t.loc["a0", "z"] == pytest.approx(-0.1)
    assert np.isnan(t.loc["cy", "std"]) and np.isnan(t.loc["cy", "z"])
    assert t.loc["cy", "error"] == 0
    assert S.param_errors(result, lm.resolve("pancam_like@0.25")) is None      # different families


def test_radial_and_pupil_curves(strong):
    res = central_copy(strong)
    res.fit = {"std": {"c2": 1e-4, "b2": 2e-4}}
    cur = S.radial_curves({"truth": strong, "fit": pinhole_ocam(150.0)})
    inside = cur.rho_px <= strong.rho_max
    assert np.allclose(cur.truth_zenith_deg[inside], strong.zenith(cur.rho_px[inside]))
    assert cur.truth_zenith_deg[~inside].isna().all() and (~inside).any()       # beyond its image circle
    assert not cur.fit_zenith_deg.isna().any()
    pc = S.pupil_curves(res, strong, k_sigma=2.0)
    t2 = np.maximum(pc.rho_px - strong.rho_s, 0) ** 2
    assert np.allclose(pc.r_o_mm, 0) and np.allclose(pc.r_o_hi_mm, 2 * t2 * 1e-4)
    assert np.allclose(pc.z_o_lo_mm, -2 * t2 * 2e-4)
    assert np.allclose(pc.truth_r_o_mm, strong.c2 * t2) and np.allclose(pc.truth_z_o_mm, strong.b2 * t2)
    assert S.pupil_curves(pinhole_ocam(150.0)) is None


def test_wrong_image_size_is_a_one_line_error(strong):
    with pytest.raises(CompareError) as exc:
        S.ray_error(strong, lm.resolve("pancam_strong@0.5"), grid=GRID)
    assert "512x512" in str(exc.value) and "1024x1024" in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(CompareError, match="unknown alignment"):
        S.ray_error(strong, strong, grid=GRID, align="sideways")


# --- held-out poses and the command line (through calib's result files) ---------------------------

@pytest.fixture(scope="module")
def result_files(strong, tmp_path_factory):
    """A result file set as `hhcal calibrate` writes it, plus a held-out corners table."""
    from calib.synthetic import synthetic_set
    from common.tables import write_table

    d = tmp_path_factory.mktemp("result")
    lens = strong.with_params(strong.params * (1 + 1e-5 * np.arange(strong.params.size)))
    lens.fit = {"model": "ame", "rms_coord": 0.05, "std": {"cx": 0.01, "c2": 1e-4, "b2": 1e-4}}
    poses, corners = synthetic_set(strong, 3, 11, 0.05)
    res = corners.copy()
    res["du"], res["dv"] = np.random.default_rng(3).normal(0, 0.05, (2, len(res)))
    write_table(poses, d / "R.poses.csv")
    write_table(res, d / "R.residuals.csv")
    lm.save(lens, d / "R.toml")
    _, held = synthetic_set(strong, 2, 12, 0.0)
    write_table(held, d / "held.csv")
    return d, held


def test_held_out_poses_of_the_true_lens_reproject_exactly(strong, result_files):
    _, held = result_files
    h = S.held_out(strong, held)
    assert h["n_poses"] == 2 and h["n"] == len(held)
    assert h["rms_coord"] < 1e-6


def test_cli_writes_the_tables_and_plots(result_files, capsys):
    from harness.cli import main

    d, _ = result_files
    out = d / "cmp"
    rc = main(["compare", str(d / "R.toml"), "--truth", "pancam_strong@0.25", "--out", str(out), "--grid", "32",
               "--held-out", str(d / "held.csv")])
    assert rc == 0
    assert "ray error p50" in capsys.readouterr().out
    for f in ("ray_error_bins.csv", "ray_error_map.png", "ray_error_vs_zenith.png", "reproj_error_vs_zenith.png",
              "residuals_vs_zenith.csv", "residuals_vs_zenith.png", "residuals_sensor.png", "regions.csv",
              "params.csv", "radial_curves.csv", "radial_curves.png", "pupil.csv", "pupil.png", "compare.json"):
        assert (out / f"ame_{f}").stat().st_size > 0, f
    import json

    js = json.loads((out / "ame_compare.json").read_text())
    assert js["held_out"]["n_poses"] == 2 and js["held_out"]["rms_coord"] > 0
    assert js["params"]["cx"]["z"] == pytest.approx(js["params"]["cx"]["error"] / 0.01)
    assert not list(out.glob(".*tmp*"))                      # no temporary files left behind


@pytest.mark.parametrize("case", ["missing_residuals", "wrong_size", "missing_result"])
def test_cli_bad_inputs_are_one_line_errors(result_files, tmp_path, capsys, case):
    import shutil

    from harness.cli import main

    d, _ = result_files
    res, truth = d / "R.toml", "pancam_strong@0.25"
    if case == "missing_residuals":
        shutil.copy(d / "R.toml", tmp_path / "R.toml")
        shutil.copy(d / "R.poses.csv", tmp_path / "R.poses.csv")
        res = tmp_path / "R.toml"
    elif case == "wrong_size":
        truth = "pancam_strong@0.5"
    else:
        res = tmp_path / "nothing.toml"
    rc = main(["compare", str(res), "--truth", truth, "--out", str(tmp_path / "out"), "--grid", "32"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("hhcal compare: error:")
    assert {"missing_residuals": "residuals", "wrong_size": "1024x1024", "missing_result": "nothing.toml"}[case] in err
    assert not (tmp_path / "out").exists()


def test_alignment_inside_the_calibrated_field_ignores_the_rim(strong):
    """A result exact up to rho_s but without the pupil shift beyond: aligned inside the field,
    the field stays exact; aligned over the whole circle, the rim's error leaks inward."""
    result = central_copy(strong)
    field = float(strong.zenith(strong.rho_s)) - 1.0
    inside = S.ray_error(result, strong, grid=GRID, field_deg=field)
    px = inside.pixels[inside.pixels["in_field"]]
    assert px["reproj_1m_px"].max() < 1e-6 and px["ray_dist_mm"].max() < 1e-6
    s = inside.summary()
    assert s["reproj_1m_field_max_px"] == pytest.approx(px["reproj_1m_px"].max())
    assert s["ray_dist_max_mm"] > 1.0 and s["reproj_1m_max_px"] > 0.1     # the rim still shows its error
    whole = S.ray_error(result, strong, grid=GRID)
    leaked = whole.pixels[whole.pixels["zenith_deg"] <= field]["reproj_1m_px"].max()
    assert leaked > 1e-3


def test_param_errors_compare_in_the_calibrators_affine_gauge():
    """A fit reports e = 0 (calib.gauge); the same lens in that gauge has zero parameter error."""
    from calib.gauge import gauge_fixed

    truth = lm.examples.example_lens("ame")           # e = -0.001
    assert truth.affine[2] != 0
    table = S.param_errors(gauge_fixed(truth), truth).set_index("param")
    assert np.all(np.abs(table["error"]) <= 1e-9 * np.maximum(1.0, np.abs(table["truth"])))
