"""The calibration core on its own: pose Jacobians, problem Jacobians, solver, gauge, bad input."""
import numpy as np
import pandas as pd
import pytest

import calib
import lens_models as lm
from calib.gauge import gauge_fixed, rotation
from calib.geometry import transform
from calib.problem import BundleProblem, observations_from_table
from calib.solver import solve
from calib.synthetic import synthetic_set
from lens_models.examples import example_lens, points_in_view


def test_pose_jacobian_matches_differences(rng):
    rv = rng.normal(0, 1.2, (4, 3))
    tv = rng.normal(0, 500, (4, 3))
    view = np.repeat(np.arange(4), 5)
    Xb = rng.uniform(-300, 300, (20, 3))
    P, D = transform(rv, tv, view, Xb, jac=True)
    h = 1e-7
    for k in range(6):
        dr, dt = np.zeros_like(rv), np.zeros_like(tv)
        (dr if k < 3 else dt)[:, k % 3] = h
        num = (transform(rv + dr, tv + dt, view, Xb) - transform(rv - dr, tv - dt, view, Xb)) / (2 * h)
        assert np.max(np.abs(num - D[:, :, k])) < 1e-5 * (1 + np.max(np.abs(num)))


@pytest.mark.parametrize("name", ["ocam", "ame", "kb", "pinhole"])
def test_problem_jacobian_matches_differences(name):
    m = example_lens(name)
    kw = dict(zenith_deg=(0, 35), distance_mm=(1500, 3000)) if name == "pinhole" else {}
    poses, corners = synthetic_set(m, 3, 7, **kw)
    prob = BundleProblem(observations_from_table(corners), lambda p: m.with_params(p), m.params.size)
    x = np.concatenate([m.params, poses[["rx", "ry", "rz", "tx", "ty", "tz"]].to_numpy().ravel()])
    r, J = prob(x)
    J = J.tocsr().toarray()
    for k in range(x.size):
        h = 1e-6 * abs(x[k]) if x[k] != 0 else 1e-7
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        num = (prob(xp, False)[0] - prob(xm, False)[0]) / (2 * h)
        assert np.max(np.abs(num - J[:, k])) < 2e-4 * (np.max(np.abs(num)) + 1e-3), (name, k)


def test_solver_bounds_and_fixed_parameters():
    # r = x - target, with x[1] fixed and x[2] bounded below the target
    target = np.array([3.0, -2.0, 5.0])

    def fun(x, with_jac=True):
        return x - target, np.eye(3)

    res = solve(fun, np.zeros(3), free=np.array([True, False, True]), upper=np.array([np.inf, np.inf, 4.0]))
    assert res.converged
    assert res.x[0] == pytest.approx(3.0, abs=1e-10)
    assert res.x[1] == 0.0 and res.x[2] == 4.0


def test_solver_reports_non_convergence():
    def fun(x, with_jac=True):      # Rosenbrock: needs more than 3 iterations
        r = np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])
        return r, np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])

    res = solve(fun, np.array([-1.2, 1.0]), max_iter=3)
    assert not res.converged and "maximum iterations" in res.message
    res = solve(fun, np.array([-1.2, 1.0]))
    assert res.converged and np.allclose(res.x, 1.0, atol=1e-8)


@pytest.mark.parametrize("name", ["ocam", "ame"])
def test_gauge_fixed_lens_projects_identically(name, rng):
    m = example_lens(name)
    g, R = gauge_fixed(m), rotation(m)
    assert g.affine[2] == 0.0
    p = points_in_view(m, 2000, rng, (100.0, 8000.0))
    q1, ok1 = m.project(p)
    q2, ok2 = g.project(p @ R.T)
    assert np.array_equal(ok1, ok2) and np.nanmax(np.abs(q1 - q2)) < 1e-9


# --- bad input: one clear reason each ---------------------------------------------------------

@pytest.fixture(scope="module")
def good_corners():
    return synthetic_set(lm.resolve("pancam_like@0.25"), 6, 3, noise_px=0.1)[1]


def _reason(corners, model="ocam", size=(512, 512), **kw):
    with pytest.raises(calib.CalibError) as exc:
        calib.calibrate(corners, model, size, **kw)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_bad_input_reasons(good_corners):
    c = good_corners
    assert "too few views" in _reason(c[c.pose < 2])
    assert "lacks column" in _reason(c.drop(columns=["v"]))
    bad = c.copy()
    bad.loc[5, "u"] = np.nan
    assert "NaN" in _reason(bad)
    one = c[c.pose == 0]
    same = pd.concat([one.assign(pose=k) for k in range(5)])
    assert "degenerate" in _reason(same)
    assert "outside" in _reason(c, size=(100, 100))
    assert "unknown model" in _reason(c, model="fisheye")
    assert "order" in _reason(c, order=12)
    assert "unknown calibration option" in _reason(c, bogus=1)
    assert "planar" in _reason(c.assign(Z=1.0))


def test_non_convergence_is_an_error_not_a_result(good_corners, tmp_path):
    msg = _reason(good_corners, max_iter=2)
    assert "did not converge" in msg
    res = calib.calibrate(good_corners, "ocam", (512, 512), max_iter=2, allow_unconverged=True)
    assert res.fit["converged"] is False
    with pytest.raises(calib.CalibError, match="did not converge"):
        calib.write_result(res, tmp_path / "r.toml")
    assert not (tmp_path / "r.toml").exists()


def test_robust_loss_resists_outliers():
    truth = example_lens("kb")
    _, corners = synthetic_set(truth, 15, 9, noise_px=0.1)
    bad = corners.sample(frac=0.03, random_state=1).index
    corners.loc[bad, "u"] += 8.0
    plain = calib.calibrate(corners, "kb", truth.image_size)
    robust = calib.calibrate(corners, "kb", truth.image_size, loss="huber", f_scale=0.3)
    std = np.array([robust.std[k] for k in ("fx", "fy", "cx", "cy")])
    z = lambda r: np.abs(r.lens.params[:4] - truth.params[:4]) / std  # noqa: E731  (errors in reported stds)
    assert robust.fit["converged"] and robust.fit["loss"] == "huber"
    assert z(robust).max() < 3 and z(plain).max() > 5


def test_fit_records_the_detector_sigma_beside_its_residual(good_corners, tmp_path):
    """A corners table with the detector's own sigma_px per corner (SPEC 5): [fit] records the residual
    RMS per coordinate beside their median, the two numbers a model-adequacy verdict compares
    (calib.pupil.fit_limit), in the result file too."""
    c = good_corners.assign(sigma_px=np.random.default_rng(4).uniform(0.01, 0.05, len(good_corners)))
    res = calib.calibrate(c, "ocam", (512, 512))
    lim = res.fit["fit_limit"]
    assert lim["detector_sigma_px"] == pytest.approx(float(np.median(c["sigma_px"])), rel=1e-12)
    assert lim["rms_coord_px"] == pytest.approx(res.fit["rms_coord"], rel=1e-9)    # the solver's own residual
    assert lim["ratio"] == pytest.approx(lim["rms_coord_px"] / lim["detector_sigma_px"], rel=1e-12)
    calib.write_result(res, tmp_path / "R.toml")
    assert lm.load(tmp_path / "R.toml").fit["fit_limit"]["detector_sigma_px"] == lim["detector_sigma_px"]
    assert "fit_limit" not in calib.calibrate(good_corners, "ocam", (512, 512)).fit
