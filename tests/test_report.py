"""reports.report: every file written, summary.json consistent with the tables, the pupil
verdict on clear-cut numbers, one-line errors on bad input."""
import json

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import lens_models as lm
import lens_models.examples  # noqa: F401  (lm.examples)
from reports import CompareError
from reports import report as R
from calib.pupil import classify, fit_limit, search_bound_text

GRID = 48


def synthetic_residuals(lens, truth, rng, n=500, noise=0.05):
    """Corners seen through the truth (plus noise) against the same points projected by `lens`."""
    P = lm.examples.points_in_view(truth, n, rng, dist=(500.0, 6000.0))
    qt, ok = truth.project(P)
    qo = qt + rng.normal(0.0, noise, qt.shape)
    qm, ok2 = lens.project(P)
    k = ok & ok2
    df = pd.DataFrame({"pose": 0, "corner": np.arange(k.sum()), "X": P[k, 0], "Y": P[k, 1], "Z": P[k, 2],
                       "u": qo[k, 0], "v": qo[k, 1]})
    df["du"], df["dv"] = qo[k, 0] - qm[k, 0], qo[k, 1] - qm[k, 1]
    return df


def ocam_fitted_to(truth, rng):
    """A central ocam lens fitted to the truth's ray directions by plain least squares."""
    q = lm.examples.pixels_in_view(truth, 600, rng)
    d_true = truth.unproject(q).direction
    start = lm.OcamModel(truth.image_size, truth.center, truth.affine, truth.poly, truth.max_zenith_deg, check=False)
    sol = least_squares(lambda p: (start.with_params(p).unproject(q).direction - d_true).ravel(), start.params,
                        x_scale="jac")
    m = start.with_params(sol.x, check=True)
    m.fit = {"model": "ocam", "rms_coord": 0.0, "std": {}}
    return m


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(7)
    truth = lm.resolve("pancam_strong@0.25")
    ocam = ocam_fitted_to(truth, rng)
    ame = truth.with_params(truth.params * (1 + 1e-4 * rng.normal(size=truth.params.size)))
    ame.fit = {"model": "ame", "n_points": 500, "rho_s_curve": {"rho_s": [170.0, 175.0, 180.0], "rms_coord": [0.2, 0.05, 0.3]},
               "std": {k: abs(v) * 1e-4 + 1e-7 for k, v in truth.param_dict().items() if k != "z_a"}}
    results = {"ocam": (ocam, None, synthetic_residuals(ocam, truth, rng)),
               "ame": (ame, None, synthetic_residuals(ame, truth, rng))}
    return truth, results


@pytest.fixture(scope="module")
def written(case, tmp_path_factory):
    truth, results = case
    out = tmp_path_factory.mktemp("report")
    s = R.write_report(out, truth=truth, results=results, timings={"calibrate_s": 1.5}, versions={"hhcal": "test"},
                       grid=GRID)
    return out, s


def strict_json(path):
    def refuse(x):
        raise ValueError(f"non-strict JSON constant {x}")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_every_file_is_written(written):
    out, _ = written
    for f in R.REPORT_FILES:
        assert (out / f).stat().st_size > 0, f
    md = (out / "report.md").read_text()
    pngs = [line.split("](")[1].rstrip(")") for line in md.splitlines() if line.startswith("![")]
    assert {"residuals_vs_zenith.png", "residuals_sensor.png", "radial_curves.png", "ray_error_vs_zenith.png",
            "reproj_error_vs_zenith.png", "pupil.png", "rho_s_curve.png", "ocam_ray_error_map.png",
            "ame_ray_error_map.png"} <= set(pngs)
    for f in pngs:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    for label in ("ocam", "ame"):
        for t in ("ray_error_bins", "residuals_vs_zenith", "regions", "radial_curves"):
            assert (out / f"{label}_{t}.csv").exists()
    assert (out / "ame_params.csv").exists() and (out / "ame_pupil.csv").exists()
    assert not (out / "ocam_params.csv").exists()                 # not the truth's family


def _zenith_deg(d):
    return np.degrees(np.arctan2(np.hypot(d[:, 0], d[:, 1]), d[:, 2]))


def independent_ray_p95(result, truth, residuals, n=GRID):
    """The calibrated field and the p95 ray angle of SPEC 7 re-derived without reports.stats/align: the
    grid of n pixel centres along the longer side; the field = the 99th percentile of the corners'
    true zenith; the rigid alignment (the pair is non-central) by scipy least_squares on the documented
    cost, the point-to-ray distance of truth points at 1 m and 10 m over the distance, inside the field."""
    w, h = truth.image_size
    step = (max(w, h) - 1) / (n - 1)
    uu, vv = np.meshgrid(np.arange(0.0, w - 1 + 1e-9, step), np.arange(0.0, h - 1 + 1e-9, step))
    q = np.stack([uu.ravel(), vv.ravel()], -1)
    rt, rr = truth.unproject(q), result.unproject(q)
    ok = rt.valid & rr.valid & np.isfinite(rt.direction).all(1) & np.isfinite(rr.direction).all(1)
    ot, dt, o_r, d_r = rt.origin[ok], rt.direction[ok], rr.origin[ok], rr.direction[ok]
    field = np.quantile(_zenith_deg(truth.unproject(residuals[["u", "v"]].to_numpy()).direction), 0.99)
    inside = _zenith_deg(dt) <= field

    def cost(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        o, d = o_r[inside] @ R.T + x[3:], d_r[inside] @ R.T
        out = []
        for s in (1000.0, 10000.0):
            wv = ot[inside] + s * dt[inside] - o
            out.append((wv - np.sum(wv * d, 1)[:, None] * d) / s)
        return np.concatenate(out).ravel()

    x = least_squares(cost, np.zeros(6), x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    d = d_r @ Rotation.from_rotvec(x[:3]).as_matrix().T
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(d, dt), axis=1), np.sum(d * dt, 1)))
    return field, np.quantile(angle, 0.95)


def test_summary_keys_and_consistency_with_tables(case, written):
    truth, results = case
    out, s = written
    js = strict_json(out / "summary.json")
    for k in ("rms_central", "rms_ame", "rms_point_central", "rms_point_ame", "improvement_percent", "regions",
              "ray_error", "timings", "versions", "pupil", "table1", "interpretation", "split_zenith_deg"):
        assert k in js, k
    assert js["timings"] == {"calibrate_s": 1.5} and js["versions"] == {"hhcal": "test"}
    for label, (lens, _, res) in results.items():
        du, dv = res.du.to_numpy(), res.dv.to_numpy()          # the SPEC 7 definitions, written out here
        key = "rms_central" if label == "ocam" else "rms_ame"
        assert js[key] == pytest.approx(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2), rel=1e-12)
        assert js["rms_point_" + key[4:]] == pytest.approx(np.sqrt(np.mean(du ** 2 + dv ** 2)), rel=1e-12)
        regions = pd.read_csv(out / f"{label}_regions.csv").set_index("region")
        assert regions.loc["all", "rms_coord"] == pytest.approx(js[key], rel=1e-9)
        assert js["regions"][label]["HF"]["rms_coord"] == pytest.approx(regions.loc["HF", "rms_coord"], rel=1e-9)
        assert js["regions"][label]["NF"]["n"] + js["regions"][label]["HF"]["n"] == len(res)
        sd_x = np.sqrt(np.sum((du - du.mean()) ** 2) / (len(du) - 1))
        assert js["table1"][label]["sd_x"] == pytest.approx(sd_x, rel=1e-12)
        field, p95 = independent_ray_p95(lens, truth, res)
        assert js["ray_error"][label]["field_deg"] == pytest.approx(field, rel=1e-9)
        # two solvers of one least-squares problem: equal to their convergence (1e-10 in the
        # parameters moves the p95 angle by far less than 1e-6 of itself)
        assert js["ray_error"][label]["angle_p95_deg"] == pytest.approx(p95, rel=1e-6)
    t1 = pd.read_csv(out / "table1.csv")
    res_rows = t1[t1.kind == "residual"].set_index("key")
    assert res_rows.loc["mean_norm", "ocam"] == pytest.approx(js["table1"]["ocam"]["mean_norm"], rel=1e-9)
    assert res_rows.loc["rms_coord", "ame"] == pytest.approx(js["rms_ame"], rel=1e-9)
    params = t1[t1.kind == "param"].set_index("name")
    assert params.loc["c2", "truth"] == truth.c2
    assert params.loc["c2", "ame"] == pytest.approx(js["pupil"]["c2"], rel=1e-9)
    expected = 100 * (js["rms_central"] - js["rms_ame"]) / js["rms_central"]
    assert js["improvement_percent"] == pytest.approx(expected, rel=1e-12)
    assert js["split_zenith_deg"] == pytest.approx(results["ame"][0].zenith(results["ame"][0].rho_s))


def test_report_text_comes_from_the_numbers(written):
    out, s = written
    md = (out / "report.md").read_text()
    assert f"by {abs(s['improvement_percent']):.1f}%" in md
    assert s["pupil"]["verdict_text"] in md
    hf = s["ray_error"]["ocam"]["angle_hf_max_deg"]
    assert f"off by up to {hf:.3g} deg beyond {s['split_zenith_deg']:.1f} deg" in md
    assert all("\n" not in line for line in s["interpretation"])
    assert s["pupil"]["verdict"] == "measured"                    # tiny stds on a 20 mm shift


def test_report_is_deterministic(case, written, tmp_path):
    truth, results = case
    out, _ = written
    R.write_report(tmp_path, truth=truth, results=results, timings={"calibrate_s": 1.5}, versions={"hhcal": "test"},
                   grid=GRID)
    for f in ("summary.json", "report.md", "table1.csv", "ocam_ray_error_bins.csv", "ame_pupil.csv"):
        assert (tmp_path / f).read_bytes() == (out / f).read_bytes(), f


@pytest.mark.parametrize("c2, std, p, edge_std, verdict", [
    (-1e-3, 1e-5, 1e-9, 0.01, "measured"),
    (-1e-3, 5e-4, 1e-4, 3.0, "poorly_constrained"),
    (1e-7, 1e-6, 0.6, 0.1, "central"),
    (-1e-4, 3e-4, 0.6, 2.0, "not_constrained"),
    (-1e-3, float("nan"), 0.0, float("nan"), "not_constrained"),
])
def test_verdict_on_clear_cut_numbers(c2, std, p, edge_std, verdict):
    assert classify(c2, std, p, edge_std) == verdict


def _ame_with(fit, c2=-4e-3):
    m = lm.resolve("pancam_strong@0.25")
    p = m.params.copy()
    p[m.param_names.index("c2")] = c2
    m = m.with_params(p)
    m.fit = fit
    return m


def test_pupil_observability_reads_the_nested_test():
    lens = _ame_with({"std": {"c2": 2e-3, "b2": 1e-3}, "nested": {"test": "F", "f_stat": 1.2, "p_value": 0.3}})
    p = R.pupil_observability(lens)
    assert p["test_test"] == "F" and p["test_p_value"] == 0.3 and p["test_source"] == "calibrator"
    t2 = (lens.rho_max - lens.rho_s) ** 2
    assert p["std_r_o_edge_mm"] == pytest.approx(2e-3 * t2) and p["r_o_edge_mm"] == pytest.approx(-4e-3 * t2)
    assert p["verdict"] == "not_constrained"
    assert p["verdict_text"].startswith("pupil shift not constrained by this data set: use boards at more distances")


def test_pupil_observability_falls_back_to_a_wald_test_and_scores_truth():
    truth = lm.resolve("pancam_strong@0.25")
    lens = _ame_with({"std": {"c2": 1e-4, "b2": 1e-4}}, c2=truth.c2 + 2e-4)
    p = R.pupil_observability(lens, truth)
    assert p["test_test"] == "wald_c2" and p["test_p_value"] < 1e-10
    assert p["z_c2"] == pytest.approx(2.0)
    assert p["verdict"] == "measured" and p["verdict_text"].startswith(f"pupil shift measured: c2 = {lens.c2:.4g} +- ")
    central = _ame_with({"std": {"c2": 1e-6, "b2": 1e-6}}, c2=0.0)
    pc = R.pupil_observability(central)
    assert pc["verdict"] == "central" and "consistent with a central lens" in pc["verdict_text"]
    assert R.pupil_observability(lm.examples.example_lens("ocam")) is None


def test_fit_limit_against_the_detectors_sigma_on_hand_numbers():
    # du = +-0.05, dv = 0: RMS per coordinate sqrt(0.05^2 / 2) = 0.0354 px; median sigma_px 0.02 (0.01 and
    # 0.9 are the tails, the median ignores them): 1.77x, inside the 2x rule; at median 0.015, 2.36x: above it
    r = pd.DataFrame({"du": [0.05, -0.05, 0.05, -0.05, 0.05], "dv": 0.0, "sigma_px": [0.01, 0.02, 0.02, 0.03, 0.9]})
    lim = fit_limit(r)
    assert lim["rms_coord_px"] == pytest.approx(0.05 / np.sqrt(2), rel=1e-12)
    assert lim["detector_sigma_px"] == 0.02 and lim["ratio"] == pytest.approx(0.05 / np.sqrt(2) / 0.02)
    assert not lim["model_limited"] and "2x" in lim["rule"]
    assert fit_limit(r.assign(sigma_px=[0.01, 0.015, 0.015, 0.02, 0.9]))["model_limited"]
    assert fit_limit(r.drop(columns="sigma_px")) is None and fit_limit(r.assign(sigma_px=np.nan)) is None


def test_a_model_limited_fit_does_not_claim_a_measured_pupil():
    """A rejected no-pupil model with a tight c2 is "measured" at the noise, but not when the residual is
    5x the detector's sigma_px: then the nested test does not apply and the verdict says why."""
    lens = _ame_with({"std": {"c2": 1e-5, "b2": 1e-5}, "nested": {"f_stat": 80.0, "p_value": 1e-30}})
    rng = np.random.default_rng(3)
    du, dv = rng.normal(0.0, 0.1, 400), rng.normal(0.0, 0.1, 400)
    at_noise = R.pupil_observability(lens, residuals=pd.DataFrame({"du": du, "dv": dv, "sigma_px": 0.1}))
    assert at_noise["verdict"] == "measured" and not at_noise["model_limited"]
    misfit = R.pupil_observability(lens, residuals=pd.DataFrame({"du": du, "dv": dv, "sigma_px": 0.02}))
    assert misfit["verdict"] == "model_limited" and misfit["model_limited"]
    assert misfit["fit_limit"]["ratio"] == pytest.approx(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2) / 0.02)
    text = misfit["verdict_text"]
    assert "measured" not in text.replace("not measured", "") and "nested test does not apply" in text
    assert "misfit dominates: the pupil terms may be absorbing it" in text and "0.02 px" in text
    assert R.pupil_observability(lens)["verdict"] == "measured"          # no sigma_px: no check


def test_a_rho_s_on_its_search_bound_is_reported():
    fit = {"std": {"c2": 1e-5, "b2": 1e-5}, "rho_s": 120.0, "rho_s_at_bound": True, "rho_s_bound": 120.0,
           "rho_s_search_range": [120.0, 300.0]}
    p = R.pupil_observability(_ame_with(fit))
    assert p["search_bound"].startswith("rho_s ended at the lower bound of its search (120.0 px, searched 120.0-300.0")
    assert p["verdict_text"].endswith(p["search_bound"])
    assert search_bound_text({**fit, "rho_s": 300.0}).startswith("rho_s ended at the upper bound")
    assert search_bound_text({**fit, "rho_s_at_bound": False}) is None


def test_bad_inputs_are_one_line_errors(case, tmp_path):
    truth, results = case
    with pytest.raises(CompareError, match="at least one result"):
        R.write_report(tmp_path, truth=truth, results={})
    with pytest.raises(CompareError, match="triple"):
        R.write_report(tmp_path, truth=truth, results={"ocam": 3.0})
    with pytest.raises(CompareError) as exc:
        R.write_report(tmp_path, truth="pancam_strong@0.5", results=results, grid=GRID)
    assert "\n" not in str(exc.value) and "1024x1024" in str(exc.value)
    with pytest.raises(lm.LensFileError):
        R.write_report(tmp_path, truth=str(tmp_path / "missing.toml"), results=results, grid=GRID)
