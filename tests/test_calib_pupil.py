"""Is the pupil shift observable? AME's pupil figures and the nested no-pupil test (issue 8).

pancam_strong scaled to 512 px, corner noise 0.05 px. Near-and-far poses: each line of sight
seen at 0.4-0.7 m and again at 3-6 m (SPEC 11). The 20-trial checks hold rho_s at the truth's
value (the spread and the reported std are then both conditional on rho_s) to stay fast; the
single full-pipeline checks search rho_s.
"""
import numpy as np
import pytest

import calib
import lens_models as lm
from calib.gauge import gauge_fixed
from calib.synthetic import corners_for, generate_poses, synthetic_set
from lens_models.examples import example_lens

NOISE = 0.05
NEAR_FAR = {"mode": "near_far"}
NARROW = {"distance_mm": (1500.0, 3500.0)}


def _strong():
    b = lm.resolve("pancam_strong@0.25")
    return lm.AmeModel(b.image_size, (256.3, 254.9), (1.002, 0.0015, 0.0), b.poly, b.rho_s, b.hh, 0.0, b.b2, b.c2,
                       b.max_zenith_deg, name="strong")


@pytest.fixture(scope="module")
def near_far_fit():
    truth = _strong()
    _, corners = synthetic_set(truth, 40, 21, noise_px=NOISE, **NEAR_FAR)
    return truth, calib.calibrate(corners, "ame", truth.image_size)


def test_near_far_rejects_no_pupil_and_recovers_c2(near_far_fit):
    truth, res = near_far_fit
    f = res.fit
    print("\n" + f["verdict"])
    assert f["nested"]["p_value"] < 0.01 and f["nested"]["reject"]
    c2, s = f["pupil"]["c2"], f["pupil"]["std_c2"]
    assert abs(c2 - gauge_fixed(truth).c2) < 3 * s
    assert f["verdict"].startswith("pupil shift measured")
    assert set(f["pupil"]["corr_c2"]) == {"a0", "a2", "a3", "a4", "h3", "h4"}
    assert len(f["rho_s_curve"]["rho_s"]) == len(f["rho_s_curve"]["rms_coord"]) >= 3
    assert res.nested.fit["rms_coord"] > f["rms_coord"]


def test_narrow_distance_range_leaves_pupil_poorly_constrained(near_far_fit):
    truth, res_nf = near_far_fit
    _, corners = synthetic_set(truth, 40, 21, noise_px=NOISE, **NARROW)
    res = calib.calibrate(corners, "ame", truth.image_size)
    print("\n" + res.fit["verdict"])
    assert res.fit["pupil"]["std_c2"] > 3 * res_nf.fit["pupil"]["std_c2"]
    assert res.fit["verdict"].startswith("pupil shift not constrained")


def _trials(truth, n_trials, seed, **opts):
    poses = generate_poses(truth, 30, np.random.default_rng(seed), **NEAR_FAR)
    for k in range(n_trials):
        corners = corners_for(truth, poses, np.random.default_rng(seed * 100 + k), NOISE)
        yield calib.calibrate(corners, "ame", truth.image_size, **opts)


def test_c2_std_matches_its_spread_over_20_trials():
    """c2 (issue 8) and, from the same trials, every other AME intrinsic (issue 5)."""
    truth = _strong()
    ref = gauge_fixed(truth)
    vals, stds, names = [], [], None
    for res in _trials(truth, 20, 4, rho_s=truth.rho_s, nested=False):
        names = [n for n in res.param_names if n in res.std]
        idx = [res.param_names.index(n) for n in names]
        vals.append(res.lens.params[idx])
        stds.append([res.std[n] for n in names])
    ratio = np.sqrt(np.mean((np.array(vals) - ref.params[idx]) ** 2, axis=0)) / np.mean(stds, axis=0)
    print("\nAME spread / reported std over 20 trials:", dict(zip(names, np.round(ratio, 3))))
    assert abs(ratio[names.index("c2")] - 1) < 0.3
    assert np.all(np.abs(ratio - 1) < 0.3), dict(zip(names, ratio))


def test_central_truth_false_alarms_controlled():
    truth = example_lens("ocam").scaled(0.5)
    rho_s = 0.7 * truth.rho_max
    flags, verdicts = [], []
    for res in _trials(truth, 20, 6, rho_s=rho_s):
        flags.append(res.fit["nested"]["reject"])
        verdicts.append(res.fit["verdict"])
    print(f"\ncentral truth: no-pupil rejected at 1% in {sum(flags)} of 20 trials; e.g. {verdicts[0]}")
    assert sum(flags) <= 1
    # the verdict follows the test: a shift "measured" or "detected" exactly when the no-pupil model is rejected
    assert [v.startswith(("pupil shift measured", "pupil shift detected")) for v in verdicts] == flags


def test_ame_variants_hold_their_terms_at_zero():
    truth = _strong()
    _, corners = synthetic_set(truth, 12, 5, noise_px=NOISE, **NEAR_FAR)
    no_pupil = calib.calibrate(corners, "ame", truth.image_size, pupil=False)
    assert no_pupil.lens.b2 == 0 and no_pupil.lens.c2 == 0 and "pupil" not in no_pupil.fit
    no_hh = calib.calibrate(corners, "ame", truth.image_size, hh=False)
    assert np.all(no_hh.lens.hh == 0) and "nested" in no_hh.fit and "h3" not in no_hh.std
