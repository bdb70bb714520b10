"""Projection uncertainty (calib.uncertainty, issue 18) against independent references: the linear
difference operator against the nonlinear projection difference (finite perturbations), and the
predicted 1-sigma against the spread of refits on fresh noise (Monte Carlo)."""
import warnings

import numpy as np
import pytest

import calib
import lens_models as lm
from calib import uncertainty as U
from calib.synthetic import corners_for, generate_poses
from lens_models.examples import example_lens

NOISE_PX = 0.1
INNER, SQUARE = (7, 5), 60.0


def _fit(truth, model, n_views, seed, **kw):
    rng = np.random.default_rng(seed)
    poses = generate_poses(truth, n_views, rng, inner=INNER, square_mm=SQUARE, distance_mm=(400.0, 1200.0))
    c = corners_for(truth, poses, rng, NOISE_PX, inner=INNER, square_mm=SQUARE).drop(columns="zenith_deg")
    return calib.calibrate(c, model, truth.image_size, **kw), poses, rng


CASES = {
    "ocam": (lambda: example_lens("ocam").scaled(0.25), "ocam", {"center_search": False}),
    "ame": (lambda: lm.resolve("pancam_like@0.125"), "ame", {"rho_s": 87.5, "nested": False, "center_search": False}),
}


@pytest.mark.parametrize("case,distance", [("ocam", np.inf), ("ame", 1000.0), ("ame", np.inf)])
def test_linear_difference_is_the_limit_of_the_fitted_projection_difference(case, distance):
    """B = A with its parameters moved by eps dp (dp one draw of the fit's covariance): the nonlinear
    difference (frame change fitted by Gauss-Newton) approaches M eps dp with an error of order eps^2."""
    make, model, kw = CASES[case]
    truth = make()
    res, _, _ = _fit(truth, model, 8, 3, **kw)
    lens = res.lens
    cov, names = U.fit_covariance(res)
    w, V = np.linalg.eigh(cov)
    dp = V @ (np.sqrt(np.maximum(w, 0)) * np.random.default_rng(0).standard_normal(w.size))
    q, _ = U.pixel_grid(lens, 8, float(res.residuals["zenith_deg"].max()))
    rigid = U.rigid_alignment(lens, lens, distance)
    assert rigid == (case == "ame" and np.isfinite(distance))
    M = U.difference_operator(lens, names, q, distance, rigid)
    err, size = [], []
    for eps in (0.25, 0.0625):
        b = lens.with_params(lens.params + eps * dp[:lens.params.size])
        diff, _, _ = U.projection_difference(lens, b, q, distance, rigid=rigid)
        lin = M @ (eps * dp)
        ok = np.isfinite(diff).all(axis=1)
        assert ok.mean() > 0.99
        err.append(np.max(np.abs(diff[ok] - lin[ok])))
        size.append(np.max(np.abs(lin[ok])))
    assert err[1] < 0.02 * size[1] and err[1] < err[0] / 10     # second order: 16x smaller for a 4x smaller step


def test_a_lens_differs_from_itself_by_nothing_and_the_frame_change_is_identity():
    lens = lm.resolve("pancam_like@0.125")
    q, _ = U.pixel_grid(lens, 8)
    diff, R, t = U.projection_difference(lens, lens, q, 1000.0)
    assert np.nanmax(np.abs(diff)) < 1e-9 and np.allclose(R, np.eye(3), atol=1e-12) and np.allclose(t, 0, atol=1e-9)


def test_board_terms_are_marginalised_and_unknown_names_refused():
    truth = example_lens("ocam").scaled(0.25)
    rng = np.random.default_rng(1)
    poses = generate_poses(truth, 8, rng, inner=INNER, square_mm=SQUARE, distance_mm=(400.0, 1200.0))
    c = corners_for(truth, poses, rng, NOISE_PX, inner=INNER, square_mm=SQUARE).drop(columns="zenith_deg")
    res = calib.calibrate(c, "ocam", truth.image_size, board_affine=True, center_search=False)
    assert res.param_names[-2:] == ("board_sy", "board_shear")
    P = res.lens.unproject(np.array([[100.0, 90.0]])).point_at(np.array([1000.0]))
    _, _, _, J = U.param_jacobian(res.lens, res.param_names, P)
    assert np.all(J[..., -2:] == 0) and np.any(J[..., :-2] != 0)
    with pytest.raises(U.UncertaintyError, match="nope"):
        U.param_jacobian(res.lens, res.param_names + ("nope",), P)


def test_rho_s_column_by_central_difference_matches_a_wider_step():
    """AME's rho_s is configuration: its column is a central difference; a 10x wider one agrees."""
    lens = lm.resolve("pancam_like@0.125")
    q, _ = U.pixel_grid(lens, 16)
    P = lens.unproject(q).point_at(np.full(len(q), 1000.0))
    _, ok, _, J = U.param_jacobian(lens, lens.param_names + ("rho_s",), P)
    h = 1e-4 * lens.rho_s
    up = lens.with_params(lens.params, rho_s=lens.rho_s + h).project(P)[0]
    dn = lens.with_params(lens.params, rho_s=lens.rho_s - h).project(P)[0]
    ref = (up - dn) / (2 * h)
    assert np.max(np.abs(J[ok, :, -1] - ref[ok])) < 1e-4 * max(np.max(np.abs(ref[ok])), 1e-9)
    assert np.max(np.abs(ref[ok])) > 0.01                   # pixels beyond rho_s do move with it


def _refits(case, n_views, draws, seed):
    """Refits of one pose set on fresh noise: (truth, [CalibResult] of each draw)."""
    make, model, kw = CASES[case]
    truth = make()
    rng = np.random.default_rng(seed)
    poses = generate_poses(truth, n_views, rng, inner=INNER, square_mm=SQUARE, distance_mm=(400.0, 1200.0))
    fits = []
    for _ in range(draws):
        c = corners_for(truth, poses, rng, NOISE_PX, inner=INNER, square_mm=SQUARE).drop(columns="zenith_deg")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fits.append(calib.calibrate(c, model, truth.image_size, **kw))
    return truth, fits


def _monte_carlo(truth, fits, distance):
    """Per pixel, over the refits: the observed variance of the difference to the truth (frame change
    fitted) and the mean predicted variance at that distance; with the last refit (for n_eff)."""
    diffs, pred, q = [], [], None
    for res in fits:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            if q is None:
                q, zen = U.pixel_grid(truth, 6, float(res.residuals["zenith_deg"].max()))
            d, _, _ = U.projection_difference(truth, res.lens, q, distance,
                                              rigid=U.rigid_alignment(res.lens, res.lens, distance))
            u = U.projection_uncertainty(res, distance, q=q)
        diffs.append(d)
        pred.append(u["sigma_rms_px"].to_numpy() ** 2)
    d = np.array(diffs)
    ok = np.all(np.isfinite(d), axis=(0, 2))
    obs = np.var(d[:, ok], axis=0, ddof=1).sum(axis=-1) / 2
    return zen[ok], obs, np.mean(pred, axis=0)[ok], res


def _n_eff(res, distance):
    """Effective number of independent modes of the predicted difference over the grid (tr B)^2 / tr(B^2)."""
    cov, names = U.fit_covariance(res)
    q, _ = U.pixel_grid(res.lens, 6, float(res.residuals["zenith_deg"].max()))
    M = U.difference_operator(res.lens, names, q, distance, U.rigid_alignment(res.lens, res.lens, distance))
    A = np.nan_to_num(M).reshape(-1, len(names))
    w, V = np.linalg.eigh(cov)
    B = (A @ (V * np.sqrt(np.maximum(w, 0))))
    ev = np.linalg.svd(B, compute_uv=False) ** 2
    return ev.sum() ** 2 / (ev ** 2).sum()


def _check_mc(zen, obs, pred, res, distance, draws):
    ratio = np.sqrt(obs.sum() / pred.sum())
    # the observed variance, summed over the grid, from `draws` refits: relative standard error
    # sqrt(2 / (draws n_eff)) (a chi-square of draws x n_eff degrees of freedom), half that on the ratio;
    # the 20 % of issue 18 must be at least 2.6 of those sigma (a correct prediction fails 1 % of seeds)
    se = 0.5 * np.sqrt(2.0 / ((draws - 1) * _n_eff(res, distance)))
    inner = zen < np.median(zen)
    halves = [np.sqrt(obs[m].sum() / pred[m].sum()) for m in (inner, ~inner)]
    print(f"\nMC spread / predicted: {ratio:.3f} over the field, {halves[0]:.3f} / {halves[1]:.3f} in the inner / "
          f"outer half; 1 sigma of the check {se:.3f}")
    assert 2.6 * se < 0.2, f"too few draws for a 20% check at 1% false alarms: 2.6 sigma = {2.6 * se:.2f}"
    assert abs(ratio - 1) < 0.2


def test_monte_carlo_central_uncertainty_matches_refits():
    """ocam truth, 8 views, 0.1 px noise: 60 refits (about 3 s of fits)."""
    zen, obs, pred, res = _monte_carlo(*_refits("ocam", 8, 60, 11), np.inf)
    _check_mc(zen, obs, pred, res, np.inf, 60)


@pytest.fixture(scope="module")
def ame_refits():
    """AME truth (pancam_like@0.125, rho_s fixed at the truth's), 8 views: 64 refits (about 30 s of fits),
    made once and read at both distances below (the refits do not depend on the distance)."""
    return _refits("ame", 8, 64, 12)


@pytest.mark.slow
@pytest.mark.parametrize("distance", [1000.0, np.inf])
def test_monte_carlo_noncentral_uncertainty_matches_refits(ame_refits, distance):
    """AME truth (pancam_like@0.125, rho_s fixed at the truth's), 8 views: the 64 refits of ame_refits."""
    zen, obs, pred, res = _monte_carlo(*ame_refits, distance)
    _check_mc(zen, obs, pred, res, distance, 64)
