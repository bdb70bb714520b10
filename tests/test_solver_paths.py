"""The calibrator's fast paths (issue 19) against a slower, independent way to the same numbers.

Random synthetic problems (seeded); every check compares a fast path with a reference that
does not share its shortcut: per-candidate loops, per-view Python sums, dense least squares.
"""
import numpy as np
import pytest

import lens_models as lm
from calib import init_central as ic
from calib.problem import observations_from_table
from calib.synthetic import synthetic_set
from lens_models.chief_ray_table import ChiefTable
from lens_models.examples import raytable_from


@pytest.fixture(scope="module", params=[11, 12])
def problem(request):
    """A small random problem: pancam_like at a random scale, 8 views with noise."""
    rng = np.random.default_rng(request.param)
    lens = lm.resolve(f"pancam_like@{rng.uniform(0.2, 0.4):.3f}")
    _, corners = synthetic_set(lens, 8, int(rng.integers(1 << 30)), noise_px=0.1)
    obs = observations_from_table(corners)
    return lens, obs, rng


def test_candidate_batch_equals_one_at_a_time(problem):
    """A batch of centre candidates gives each candidate's numbers bit for bit, as alone."""
    lens, obs, rng = problem
    c0 = (np.array(lens.image_size) - 1) / 2
    centers = c0 + rng.normal(scale=0.05 * lens.image_size[0], size=(7, 2))
    batch = ic._candidates(obs.view, obs.Xb, obs.uv, centers, 4, obs.n_views)
    for c, got in zip(centers, batch):
        alone = ic.linear_init(obs.view, obs.Xb, obs.uv, c, 4, obs.n_views)
        assert (got is None) == (alone is None)
        if got is not None:
            r = got.result()
            for a, b in zip((r.center, r.poly, r.rvecs, r.tvecs, r.error_rad, r.sign),
                            (alone.center, alone.poly, alone.rvecs, alone.tvecs, alone.error_rad, alone.sign)):
                assert np.array_equal(a, b)


def test_batch_sums_equal_per_view_python_sums(problem):
    """_Batch.gram / total against explicit sums over each candidate's and view's rows."""
    _, obs, rng = problem
    C, n, K = 3, obs.view.size, obs.n_views
    A = rng.normal(size=(C, n, 4)) * np.exp(rng.normal(size=(C, n, 1)))
    b = ic._Batch(obs.view, K, C)
    G, T = b.gram(A), b.total(A[..., 0])
    for c in range(C):
        for k in range(K):
            rows = A[c, obs.view == k]
            np.testing.assert_allclose(G[c, k], rows.T @ rows, rtol=1e-13, atol=1e-13 * np.abs(rows).max() ** 2)
            np.testing.assert_allclose(T[c, k], rows[:, 0].sum(), rtol=1e-13, atol=1e-13 * np.abs(rows).max())


def test_linear_init_solves_the_stacked_least_squares(problem):
    """The polynomial and t3 (Schur complement on the per-view t3) equal a dense lstsq of all rows."""
    lens, obs, rng = problem
    center = (np.array(lens.image_size) - 1) / 2 + rng.normal(scale=2.0, size=2)
    init = ic.linear_init(obs.view, obs.Xb, obs.uv, center, 4, obs.n_views)
    assert init is not None
    x, y = obs.uv[:, 0] - center[0], obs.uv[:, 1] - center[1]
    rho = np.hypot(x, y)
    b = ic._Batch(obs.view, obs.n_views, 1)
    M = ic._partial_extrinsics(b, obs.view, obs.Xb, x[None], y[None])
    E1, E2 = ic._poly_rows(obs.view, obs.Xb, x[None], y[None], rho[None], M, init.sign[None], 4, np.array([rho.max()]))
    r1, b1, r2, b2 = E1[..., :-1], E1[..., -1], E2[..., :-1], E2[..., -1]
    n, K, p = obs.view.size, obs.n_views, 4
    dense = np.zeros((2 * n, p + K))
    onehot = np.eye(K)[obs.view]
    dense[:n, :p], dense[:n, p:] = r1[0, :, :p], r1[0, :, p:] * onehot
    dense[n:, :p], dense[n:, p:] = r2[0, :, :p], r2[0, :, p:] * onehot
    sol = np.linalg.lstsq(dense, np.concatenate([b1[0], b2[0]]), rcond=None)[0]
    a = sol[:p] / rho.max() ** np.array([0, 2, 3, 4])
    np.testing.assert_allclose(init.poly[[0, 2, 3, 4]], a, rtol=1e-7)
    np.testing.assert_allclose(init.tvecs[:, 2], sol[p:], rtol=1e-7)


def test_grid_search_picks_what_a_one_by_one_search_picks(problem):
    """The batched coarse-to-fine search against the search written out candidate by candidate
    (strictly smaller error replaces, grid order), on a deliberately wrong start."""
    lens, obs, rng = problem
    start = (np.array(lens.image_size) - 1) / 2 + rng.normal(scale=0.03 * lens.image_size[0], size=2)
    half = 0.1 * np.array(lens.image_size, float)
    got = ic._grid_search(obs.view, obs.Xb, obs.uv, start, half, 4, obs.n_views, 3, 5)

    best = ic.linear_init(obs.view, obs.Xb, obs.uv, start, 4, obs.n_views)
    offs = np.linspace(-1, 1, 5)
    for _ in range(3):
        base = best.center if best is not None else start
        for ox in offs:
            for oy in offs:
                cand = ic.linear_init(obs.view, obs.Xb, obs.uv, base + half * (ox, oy), 4, obs.n_views)
                if cand is not None and (best is None or cand.error_rad < best.error_rad):
                    best = cand
        half = half * 2.0 / 4
    assert np.array_equal(got.center, best.center) and got.error_rad == best.error_rad
    assert np.array_equal(got.result().rvecs, best.rvecs)


def test_sign_choice_matches_per_view_least_squares(problem):
    """r3's sign per view (both signs from one set of sums) against each sign's own dense
    per-view fit of (a0, a2, t3): a0 < 0 and the smaller residual."""
    lens, obs, rng = problem
    center = (np.array(lens.image_size) - 1) / 2 + rng.normal(scale=2.0, size=2)
    x, y = obs.uv[:, 0] - center[0], obs.uv[:, 1] - center[1]
    rho = np.hypot(x, y)
    b = ic._Batch(obs.view, obs.n_views, 1)
    M = ic._partial_extrinsics(b, obs.view, obs.Xb, x[None], y[None])
    scale = np.array([rho.max()])
    got = ic._choose_signs(b, obs.view, obs.Xb, x[None], y[None], rho[None], M, scale)[0]
    cost = np.full((2, obs.n_views), np.inf)
    for j, s in enumerate((1.0, -1.0)):
        E1, E2 = ic._poly_rows(obs.view, obs.Xb, x[None], y[None], rho[None], M, np.full((1, obs.n_views), s), 2, scale)
        r1, b1, r2, b2 = E1[..., :-1], E1[..., -1], E2[..., :-1], E2[..., -1]
        for k in range(obs.n_views):
            m = obs.view == k
            A, rhs = np.vstack([r1[0, m], r2[0, m]]), np.concatenate([b1[0, m], b2[0, m]])
            sol = np.linalg.lstsq(A, rhs, rcond=None)[0]
            if sol[0] < 0:
                cost[j, k] = np.sum((A @ sol - rhs) ** 2)
    want = np.where(cost[1] < cost[0], -1.0, 1.0)
    assert np.isfinite(cost.min(axis=0)).all()
    assert np.array_equal(got, want)


def test_extrinsics_memo_changes_no_number(problem):
    """A search of order 6 after one of order 4 on the same corners (the AME pipeline's two central
    starts) reuses the order-free part of each candidate: the same result as a cold search."""
    lens, obs, _ = problem
    args = (obs.view, obs.Xb, obs.uv, lens.image_size)
    ic._MEMO.clear()
    cold = ic.search_center(*args, 6, obs.n_views)
    ic._MEMO.clear()
    ic.search_center(*args, 4, obs.n_views)
    memo = ic._extrinsics_memo(obs.view, obs.Xb, obs.uv, obs.n_views)
    n_known = len(memo)
    warm = ic.search_center(*args, 6, obs.n_views)
    assert n_known > 50
    for a, b in zip((cold.center, cold.poly, cold.rvecs, cold.tvecs, cold.error_rad, cold.sign),
                    (warm.center, warm.poly, warm.rvecs, warm.tvecs, warm.error_rad, warm.sign)):
        assert np.array_equal(a, b)


def _plain_bisection(model, a, b, zmax):
    for _ in range(60):
        m = 0.5 * (a + b)
        _, _, mr, mz = model.meridian(np.array(m))
        if np.arctan2(mr, mz) >= zmax:
            b = m
        else:
            a = m
    return a


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_zenith_bisection_stopped_when_frozen_equals_sixty_halvings(seed):
    """rho_max of random ocam / AME / axial / raytable / chief-ray-table lenses: the bisection that stops once frozen,
    on scalars, returns exactly the plain 60 halvings' last lower bound on 0-d arrays."""
    rng = np.random.default_rng(seed)
    base = lm.resolve(f"pancam_like@{rng.uniform(0.2, 1.0):.3f}")
    w = base.image_size[0]
    lenses = [lm.OcamModel(base.image_size, base.center, base.affine, base.poly * rng.uniform(0.9, 1.1, base.poly.size),
                           179.0, check=False),
              base.with_params(base.params * rng.uniform(0.95, 1.05, base.params.size), check=False,
                               max_zenith_deg=float(rng.uniform(100, 130))),
              lm.AxialModel(base.image_size, base.center, base.affine, base.poly, [rng.uniform(-1e-6, 1e-6) * 512 / w],
                            float(rng.uniform(100, 125)), check=False)]
    lenses.append(raytable_from(lenses[1], wobble_deg=float(rng.uniform(0, 0.5))))     # a truth lens (sin, cos)
    rho_t = np.linspace(0.0, 0.45 * w, 64)                  # a traced lens's chief-ray table (splines)
    zen_t = np.radians(130.0) * np.sin(0.5 * np.pi * rho_t / rho_t[-1]) * rng.uniform(0.98, 1.02)
    lenses.append(ChiefTable(base.image_size, base.center, float(rng.uniform(100, 120)), rho_t, zen_t,
                             rng.uniform(-5, 5) * (rho_t / rho_t[-1]) ** 2, check=False))
    checked = 0
    for m in lenses:
        zmax = np.radians(m.max_zenith_deg)
        rho = np.linspace(0.0, 2.0 * np.hypot(*m.image_size), 4097)
        zen = m.zenith(rho)
        k = int(np.argmax(zen >= m.max_zenith_deg))
        if k == 0 or m.problem is not None:
            continue
        assert m._bisect_zenith(rho[k - 1], rho[k], zmax) == _plain_bisection(m, rho[k - 1], rho[k], zmax) == m.rho_max
        checked += 1
    assert checked >= 4


def test_arrow_normal_equations_with_kept_groups_equal_the_dense_product():
    """J^T W J and J^T W r of the arrowhead Jacobian (block structure kept across evaluations, the
    problem's way) against the dense product of its CSR form, on random blocks and weights."""
    from calib.blocks import Groups
    from calib.solver import ArrowJacobian

    rng = np.random.default_rng(5)
    K, G, b = 7, 5, 6
    rows = np.sort(rng.integers(0, K, 300))
    rows[:K] = np.arange(K)
    rows.sort()
    Jg, Jb, w, r = rng.normal(size=(rows.size, G)), rng.normal(size=(rows.size, b)), rng.uniform(0.2, 1, rows.size), \
        rng.normal(size=rows.size)
    groups = Groups(rows, K)
    J = ArrowJacobian(Jg, Jb, rows, K, groups)
    for _ in range(2):                                   # the kept structure serves a second evaluation too
        Agg, Agp, App, g = J.normal(w, r)
        D = J.tocsr().toarray()
        A = D.T @ (D * w[:, None])
        np.testing.assert_allclose(Agg, A[:G, :G], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Agp, A[:G, G:], rtol=1e-12, atol=1e-12)
        for k in range(K):
            s = slice(G + k * b, G + (k + 1) * b)
            np.testing.assert_allclose(App[k], A[s, s], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g, D.T @ (w * r), rtol=1e-12, atol=1e-12)
        J = ArrowJacobian(Jg * 2.0, Jb - 1.0, rows, K, groups)
        Jg, Jb = Jg * 2.0, Jb - 1.0
