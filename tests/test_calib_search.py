"""AME's outer rho_s search and its nested no-pupil fit: defects found downstream (issue 5).

- The rho_s profile is not unimodal: a search that walks the grid downhill from its middle
  stops in a local minimum (seen on rendered pancam_like@0.5 corners: rho_s 299.5 px against
  the truth's 350 px, residual 0.080 px where the detector noise is 0.057 px).
- The nested (no-pupil) fit can fail at its starting point; it must then restart from the
  central fit, and when that fails too, be recorded as unavailable (never a crash, never a
  p-value from a fit that is not an optimum).
"""
import numpy as np
import pytest

import calib
from calib.fit import Options
from calib.fit.ame_search import AmeSearch
import lens_models as lm
from calib.synthetic import synthetic_set
from calib.solver import SolveResult


class _Profile(AmeSearch):
    """The search alone, on a known profile: cost(rho_s) instead of a joint fit."""

    def __init__(self, f):
        self.f, self.cache, self.opts = f, {}, Options()

    def cost(self, rho_s, ftol=None):
        self.cache.setdefault(float(rho_s), self.f(rho_s))
        return self.cache[float(rho_s)]


def test_search_finds_the_global_minimum_of_a_bumpy_profile():
    # a shallow local minimum at the grid's middle, the global one (narrow) far above it
    f = lambda r: 1.0 - 0.2 * np.exp(-((r - 300) / 15) ** 2) - 0.6 * np.exp(-((r - 352) / 12) ** 2)  # noqa: E731
    grid = np.linspace(200, 400, 9)
    s = _Profile(f)
    best, (lo, hi) = s.search(grid, len(grid) // 2)
    assert abs(best - 352) < 1.0
    assert lo < best < hi
    assert len(s.cache) >= len(grid)            # every grid point evaluated (the curve shows them)


def test_ame_rho_s_reaches_truth_and_noise_on_a_far_minimum():
    truth = lm.resolve("pancam_like@0.25")
    noise = 0.05
    _, corners = synthetic_set(truth, 16, 5, noise_px=noise, mode="near_far")   # the walk stopped at 150 px
    res = calib.calibrate(corners, "ame", truth.image_size)
    f = res.fit
    N = 2 * f["n_points"]
    assert abs(f["rho_s"] - truth.rho_s) < 2.0
    assert f["rho_s_at_bound"] is False and "rho_s_bound" not in f
    assert f["rms_coord"] < 1.1 * noise * np.sqrt(1 - f["n_params"] / N)
    assert len(f["rho_s_curve"]["rho_s"]) >= Options().rho_s_grid


def _failing_nested(monkeypatch, fail_all):
    """Make the nested (no-pupil) fit fail at its starting point: the first try, or every try."""
    real = AmeSearch.refine
    calls = []

    def refine(self, x0, rho_s, bracket, lo, hi, label):
        if not self.pupil:
            calls.append(label)
            if fail_all or len(calls) == 1:
                bad = SolveResult(np.asarray(x0, float), np.inf, np.inf, np.full(0, np.nan), None, np.zeros(0), 0, 1,
                                  False, "residuals not finite at the starting point", np.ones(len(x0), bool),
                                  self.problem(rho_s).P, 6)
                return bad, self.problem(rho_s), lo, hi
        return real(self, x0, rho_s, bracket, lo, hi, label)

    monkeypatch.setattr(AmeSearch, "refine", refine)
    return calls


@pytest.fixture(scope="module")
def small_corners():
    truth = lm.resolve("pancam_strong@0.25")
    return truth, synthetic_set(truth, 12, 5, noise_px=0.05, mode="near_far")[1]


def test_nested_fit_restarts_from_the_central_fit(monkeypatch, small_corners):
    truth, corners = small_corners
    calls = _failing_nested(monkeypatch, fail_all=False)
    res = calib.calibrate(corners, "ame", truth.image_size, rho_s=truth.rho_s)
    assert len(calls) == 2 and "central" in calls[1]
    t = res.fit["nested"]
    assert t["available"] and np.isfinite(t["p_value"]) and res.nested is not None
    assert res.nested.fit["rms_coord"] >= res.fit["rms_coord"]


def test_nested_fit_failing_is_recorded_not_crashed(monkeypatch, small_corners):
    truth, corners = small_corners
    _failing_nested(monkeypatch, fail_all=True)
    res = calib.calibrate(corners, "ame", truth.image_size, rho_s=truth.rho_s)
    t = res.fit["nested"]
    assert t["available"] is False and "starting point" in t["reason"] and "p_value" not in t
    assert res.nested is None and "nested F-test" not in res.fit["verdict"]
    assert np.all(np.isfinite(res.cov))


def test_ame_order_4_on_far_boards_reaches_the_noise():
    seed = 1
    # boards only at 1.5-3.5 m: the order-4 central fit underestimates the outer zenith, and a
    # working range capped just past it kept AME from the true solution (0.127 px at 0.05 px noise)
    truth = lm.resolve("pancam_strong@0.25")
    noise = 0.05
    _, corners = synthetic_set(truth, 24, seed, noise_px=noise, distance_mm=(1500.0, 3500.0))
    f = calib.calibrate(corners, "ame", truth.image_size, order=4, rho_s=truth.rho_s, nested=False).fit
    assert f["rms_coord"] < 1.1 * noise * np.sqrt(1 - f["n_params"] / (2 * f["n_points"]))


def test_rho_s_on_its_search_bound_is_recorded(tmp_path):
    """Boards beyond 95 deg only: the truth's rho_s (82.6 deg) lies below the search range (its grid
    spans corner radii), so the search ends on the range's lower end: a bound, not an optimum, and
    the result says so (issue 14)."""
    b = lm.resolve("pancam_strong@0.25")
    truth = lm.AmeModel(b.image_size, b.center, b.affine, b.poly, b.rho_s, b.hh, 0.0, b.b2, b.c2, b.max_zenith_deg)
    _, corners = synthetic_set(truth, 16, 5, mode="near_far", zenith_deg=(95.0, 135.0))
    res = calib.calibrate(corners, "ame", truth.image_size, nested=False, rho_s_grid=5)
    f = res.fit
    lo, hi = f["rho_s_search_range"]
    assert truth.rho_s < lo < hi
    assert f["rho_s_at_bound"] is True and f["rho_s"] == f["rho_s_bound"] == lo
    calib.write_result(res, tmp_path / "R.toml")
    back = lm.load(tmp_path / "R.toml").fit
    assert back["rho_s_at_bound"] is True and back["rho_s_bound"] == lo


def test_group_sums_equal_an_explicit_loop_and_the_dense_normal_equations():
    """calib.blocks' sparse group products (the solver's normal equations, issue 19) against a
    loop over groups and against the dense J^T W J of the same arrowhead Jacobian."""
    from calib.blocks import Groups
    from calib.solver import ArrowJacobian

    rng = np.random.default_rng(19)
    K, G, b = 7, 5, 6
    group = np.repeat(np.arange(K), rng.integers(1, 9, K))
    A, B = rng.normal(size=(group.size, G)), rng.normal(size=(group.size, b))
    grp = Groups(group, K)
    loop = np.array([A[group == k].T @ B[group == k] for k in range(K)])
    assert np.allclose(grp.gram(A, B), loop, rtol=1e-13, atol=1e-13)
    assert np.allclose(grp.total(A), [A[group == k].sum(0) for k in range(K)], rtol=1e-13, atol=1e-13)
    w, r = rng.random(group.size), rng.normal(size=group.size)
    J = ArrowJacobian(A, B, group, K)
    dense = J.tocsr().toarray()
    full = dense.T @ (w[:, None] * dense)
    Agg, Agp, App, g = J.normal(w, r)
    assert np.allclose(Agg, full[:G, :G], atol=1e-12)
    assert np.allclose(Agp, full[:G, G:], atol=1e-12)
    assert np.allclose(App, [full[G + b * k:G + b * (k + 1), G + b * k:G + b * (k + 1)] for k in range(K)], atol=1e-12)
    assert np.allclose(g, dense.T @ (w * r), atol=1e-12)
