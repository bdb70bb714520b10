"""Cross-validation (calib.crossval, issue 18) on synthetic corners with known noise: fold fits of an
exact model differ by what their covariances predict, a model that cannot fit differs by far more;
the command writes its table and figures, and refuses bad arguments in one line."""
import json
import warnings

import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from calib.crossval import COLUMNS, assign_folds, crossval
from calib.synthetic import synthetic_set
from lens_models.examples import example_lens

NOISE_PX = 0.1
INNER, SQUARE = (7, 5), 60.0
WELL_SAMPLED = 20            # corners per zenith bin (both folds together) for a bin to be judged


def _set(truth, n_views, seed, **pose_options):
    pose_options.setdefault("distance_mm", (400.0, 1200.0))
    _, c = synthetic_set(truth, n_views, seed, NOISE_PX, inner=INNER, square_mm=SQUARE, **pose_options)
    return c.drop(columns="zenith_deg")


def _pooled(truth, model, runs, distance, n_views=16, distance_mm=(400.0, 1200.0), **kw):
    """Repeated two-fold cross-validations on independent sets: per zenith bin, the sums of the measured
    and the predicted (expected) statistics over the runs, and the mean corner count."""
    tabs = []
    for s in range(runs):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            c = _set(truth, n_views, 1000 + s, distance_mm=distance_mm)
            cv = crossval(c, model, truth.image_size, folds=2, seed=s, distances_mm=[distance],
                          step=8, draws=100, **kw)
        tabs.append(cv.table)
    g = pd.concat(tabs).groupby("zenith_lo_deg")
    return pd.DataFrame({"runs": g.size(), "n_corners": g["n_corners"].mean(),
                         "r50": g["diff_p50_px"].sum() / g["pred_p50_px"].sum(),
                         "r95": g["diff_p95_px"].sum() / g["pred_p95_px"].sum()})


def _check_consistent(t, runs):
    well = t[(t["n_corners"] >= WELL_SAMPLED) & (t["runs"] == runs)]
    print("\n" + well.round(3).to_string())
    assert len(well) >= 5
    assert well["r50"].between(0.7, 1.4).all() and well["r95"].between(0.7, 1.4).all()


def test_folds_are_disjoint_seeded_and_balanced_over_the_field():
    truth = example_lens("ocam").scaled(0.25)
    c = _set(truth, 16, 5)
    f = assign_folds(c, 2, truth.image_size, seed=3)
    assert sorted(f) == sorted(c["pose"].unique()) and set(f.values()) == {0, 1}
    assert f == assign_folds(c, 2, truth.image_size, seed=3)
    assert f != assign_folds(c, 2, truth.image_size, seed=4)
    m = c.groupby("pose")[["u", "v"]].mean()
    r = np.hypot(m["u"] - (truth.image_size[0] - 1) / 2, m["v"] - (truth.image_size[1] - 1) / 2)
    by = {k: np.sort(r[[p for p in r.index if f[p] == k]].to_numpy()) for k in (0, 1)}
    assert by[0].size == by[1].size == 8
    # dealt in runs of two from the sorted radii: the k-th smallest of each fold are neighbours
    order = np.sort(r.to_numpy())
    assert np.all(np.abs(by[0] - by[1]) <= np.max(np.diff(order)) * 2 + 1e-9)
    with pytest.raises(Exception, match="folds"):
        assign_folds(c, 6, truth.image_size)


def test_central_exact_model_differs_by_its_predicted_uncertainty():
    """ocam truth fitted with ocam, 0.1 px noise, 24 sets of 16 views in two folds: per well-sampled
    bin, measured / predicted (expected) median and p95 within 0.7-1.4. One run's ratio scatters by a
    factor ~2 (one draw of the parameter differences); pooled over 24 runs the standard error per bin is
    0.09-0.16 (jackknife over runs), so the band is at least 2 sigma from 1 in every bin."""
    _check_consistent(_pooled(example_lens("ocam").scaled(0.25), "ocam", 24, np.inf, center_search=False), 24)


@pytest.mark.slow
def test_noncentral_exact_model_differs_by_its_predicted_uncertainty():
    """AME truth (pancam_like@0.125) fitted with AME (rho_s at the truth's), the rigid frame change at 1 m,
    16 sets of 24 views at 0.3-3 m (12 per fold), the pupil bound out of the way (a fit held on a bound
    does not scatter like a Gaussian). Measured pooled ratios 0.90-1.05. With 8 views per fold at
    0.4-1.2 m the pupil terms are too weakly determined for the linear prediction: it is then 10-40 %
    above the measured difference (ratios 0.6-0.96), the bound at 50 mm held a third of the fits."""
    _check_consistent(_pooled(lm.resolve("pancam_like@0.125"), "ame", 16, 1000.0, n_views=24,
                              distance_mm=(300.0, 3000.0), rho_s=87.5, nested=False, center_search=False,
                              pupil_bound_mm=1000.0), 16)


def test_central_fit_of_a_strongly_noncentral_lens_differs_far_beyond_its_prediction():
    """pancam_strong (20 mm pupil shift at the edge) seen near (0.3-0.5 m) and far (2-4 m) in the same
    directions, fitted with the central ocam: the folds differ by several times what their covariances
    (inflated by the misfit's residual) predict."""
    truth = lm.resolve("pancam_strong@0.125")
    ratios = []
    for s in range(2):
        c = _set(truth, 16, 2000 + s, mode="near_far", near_mm=(300.0, 500.0), far_mm=(2000.0, 4000.0))
        cv = crossval(c, "ocam", truth.image_size, folds=2, seed=s, distances_mm=[np.inf], step=6, center_search=False)
        t = cv.table[cv.table["n_corners"] >= WELL_SAMPLED]
        print("\n" + t[["zenith_lo_deg", "n_corners", "diff_p50_px", "pred_p50_px", "pred_p50_hi_px", "ratio_p50"]]
              .round(3).to_string())
        ratios.append(t["ratio_p50"].to_numpy())
        assert (t["diff_p50_px"] > t["pred_p50_hi_px"]).mean() > 0.5     # mostly beyond the predicted 95 % point
    assert all(np.median(r) > 3 for r in ratios)


def _hhcal(capsys, *args):
    """hhcal in this process: (exit status, stderr)."""
    from harness.cli import main

    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("cv")
    truth = example_lens("ocam").scaled(0.25)
    c = _set(truth, 12, 7)
    c.to_csv(d / "corners.csv", index=False)
    return d, truth


def test_crossval_command_writes_table_and_figures(small_set, capsys):
    d, truth = small_set
    out = d / "cv"
    rc, err = _hhcal(capsys, "crossval", d / "corners.csv", "--model", "ocam", "--image-size", *truth.image_size,
               "--distance-mm", "1000", "inf", "--out", out, "--quiet")
    assert rc == 0, err
    t = pd.read_csv(out / "crossval.csv")
    assert set(COLUMNS) <= set(t.columns) and set(t["distance_mm"]) == {1000.0, np.inf}
    assert (t["zenith_hi_deg"] > t["zenith_lo_deg"]).all() and (t["n"] > 0).all()
    assert (out / "crossval_vs_zenith.png").stat().st_size > 0 and (out / "crossval_map_rotation.png").stat().st_size > 0


@pytest.mark.parametrize("args,msg", [(["--folds", "1"], "--folds"), (["--folds", "9"], "folds"),
                                      (["--distance-mm", "-3"], "--distance-mm"), (["--distance-mm", "x"], "--distance-mm")])
def test_crossval_command_refuses_bad_arguments_in_one_line(small_set, args, msg, capsys):
    d, truth = small_set
    rc, err = _hhcal(capsys, "crossval", d / "corners.csv", "--model", "ocam", "--image-size", *truth.image_size, *args,
                     "--out", d / "bad")
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not (d / "bad").exists()


def test_report_command_writes_the_real_set_report(small_set, tmp_path, capsys):
    import cv2

    d, truth = small_set
    img = (np.random.default_rng(0).uniform(0, 255, (truth.image_size[1], truth.image_size[0], 3))).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "view.png"), img)
    corners = pd.read_csv(d / "corners.csv")
    corners.to_csv(tmp_path / "set.csv", index=False)
    pd.DataFrame({"pose": [3], "path": [str(tmp_path / "view.png")], "ok": [True]}).to_csv(tmp_path / "set_images.csv",
                                                                                         index=False)
    out = tmp_path / "report"
    rc, err = _hhcal(capsys, "report", tmp_path / "set.csv", "--model", "ocam", "--image-size", *truth.image_size,
                     "--out", out, "--quiet")
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["images"]["pose"] == 3 and np.isfinite(s["images"]["straightness_px"])
    assert s["adequacy"]["detector_sigma_px"] is None        # a table without sigma_px: not judged
    for name in ("report.md", "summary.json", "crossval.csv", "uncertainty_1m.csv", "uncertainty_inf.csv",
                 "uncertainty_1m.png", "uncertainty_inf.png", "residuals_vs_zenith.png", "residuals_per_view.csv",
                 "panorama_equirectangular.png", "perspective_board.png"):
        assert (out / name).stat().st_size > 0, name
    u = pd.read_csv(out / "uncertainty_inf.csv")
    assert (u["sigma_px"] >= u["sigma_rms_px"] - 1e-12).all() and (u["sigma_px"] > 0).all()
