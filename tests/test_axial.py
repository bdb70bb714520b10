"""The axial model (lens_models.axial) and its calibrator (calib.fit.axial), issue 15 part 7.

The generic model tests (tests/test_lens_models.py) cover its round trips, the finite-difference
Jacobians, the lens file and the pupil-zeroed bundle through examples.example_lens("axial").
Here: nesting with ocam, numpy against Dr.Jit, and recovery of a known truth from noisy
synthetic corners within the calibrator's own reported std (a statistical bound).
"""
from __future__ import annotations

import numpy as np
import pytest

import calib
import lens_models as lm
from calib.synthetic import corners_for, generate_poses
from lens_models.examples import example_lens, pixels_in_view
from lens_models.ops import DrJitOps
from tests.test_lens_models import assert_same_as_ocam

NOISE = 0.2
SIZE = (800, 800)
POLY = [-230.0, 0.0, 8.0e-4, -1.0e-6, 1.5e-9]


def _truth(pupil):
    return lm.AxialModel(SIZE, (401.3, 398.2), (1.0, 0.0, 0.0), POLY, pupil, 110.0, name="truth")


@pytest.fixture(scope="module")
def poses():
    """Near and far boards on shared lines of sight, placed with the central twin (ocam of the same
    polynomial: 7x faster than the axial projections near the pupil) 15 px inside the image; both
    truths below share the polynomial, so they share these poses."""
    twin = lm.OcamModel(SIZE, (401.3, 398.2), (1.0, 0.0, 0.0), POLY, 110.0)
    return generate_poses(twin, 18, np.random.default_rng(3), mode="near_far", zenith_deg=(0, 105), inner=(7, 5),
                          square_mm=40.0, near_mm=(300, 600), far_mm=(1500, 3000), margin_px=15.0)


def _set(truth, poses, seed):
    """The truth's corners of those poses with Gaussian noise of NOISE px, sigma_px saying so."""
    corners = corners_for(truth, poses, np.random.default_rng(seed), NOISE, inner=(7, 5), square_mm=40.0)
    corners["sigma_px"] = NOISE
    return corners


def test_pupil_zeroed_is_ocam_exactly(rng):
    assert_same_as_ocam(example_lens("axial").with_pupil_zeroed(), rng)


def test_rays_cross_the_axis_on_the_pupil_polynomial(rng):
    """Every ray starts on the axis at z_o = sum z_k rho^2k, rho the pixel's ideal radius (SPEC 2.1 affine
    inverted here by hand), and its direction is ocam's."""
    m = example_lens("axial")
    q = pixels_in_view(m, 2000, rng)
    c, d, e = m.affine
    du, dv = q[:, 0] - m.center[0], q[:, 1] - m.center[1]
    y = (dv - d * du) / (c - d * e)
    x = du - e * y
    rho = np.hypot(x, y)
    z = sum(zk * rho ** (2 * k) for k, zk in enumerate(m.pupil, start=1))
    rays = m.unproject(q)
    np.testing.assert_allclose(rays.origin[:, :2], 0.0, atol=1e-15)
    np.testing.assert_allclose(rays.origin[:, 2], z, rtol=1e-12, atol=1e-12)
    dz = -np.polynomial.polynomial.polyval(rho, m.poly)
    expect = np.stack([x, y, dz], -1) / np.linalg.norm(np.stack([x, y, dz], -1), axis=-1, keepdims=True)
    np.testing.assert_allclose(rays.direction, expect, atol=1e-12)
    assert np.ptp(z) > 5.0            # the example's pupil moves (mm)


def test_numpy_and_drjit_rays_agree(rng):
    pytest.importorskip("mitsuba")
    dr = pytest.importorskip("drjit")
    from drjit.llvm import Float64, UInt32

    m = example_lens("axial")
    q = pixels_in_view(m, 4000, rng)
    out = m.unproject_components(Float64(q[:, 0]), Float64(q[:, 1]), DrJitOps(Float64, UInt32))
    dr.eval(*out)
    jit = [np.array(v, dtype=np.float64) for v in out[:6]]
    ref = m.unproject_components(q[:, 0], q[:, 1])
    for a, b in zip(jit, ref[:6]):
        np.testing.assert_allclose(a, np.broadcast_to(b, a.shape), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.array(out[6], dtype=bool), ref[6])


def _z_edge_std(result, rho):
    names = list(result.param_names)
    idx = [names.index(f"z{k}") for k in range(1, 4)]
    g = np.array([rho ** (2 * k) for k in range(1, 4)])
    return float(np.sqrt(g @ result.cov[np.ix_(idx, idx)] @ g))


def test_recovers_an_axial_truth_within_its_std(poses):
    truth = _truth([6.0e-5, 1.0e-10, 0.0])
    corners = _set(truth, poses, 3)
    r = calib.calibrate(corners, "axial", SIZE, order=4)
    got, want = r.lens.param_dict(), truth.param_dict()
    z = {n: (got[n] - want[n]) / r.std[n] for n in r.std if r.std[n] > 0}
    assert len(z) == 11        # cx, cy, c, d, a0, a2..a4, z1..z3 (e, a1 fixed)
    # 11 parameters, Gaussian errors: one beyond 4.5 sigma has probability 1e-4
    assert max(abs(v) for v in z.values()) < 4.5, z
    # the pupil curve itself, across the observed field, within 4.5 of its propagated std
    edge = r.fit["pupil"]["edge_rho_px"]
    for rho in np.linspace(0.3, 1.0, 5) * edge:
        s = _z_edge_std(r, rho)
        assert abs(r.lens.z_o(np.array(rho)) - truth.z_o(np.array(rho))) < 4.5 * s
    # the residual is the noise (a chi-square bound: 2N - p dof, far inside +-10%)
    assert r.fit["rms_coord"] == pytest.approx(NOISE, rel=0.1)
    assert r.fit["nested"]["reject"] and r.fit["verdict_class"] == "measured", r.fit["verdict"]


def test_central_truth_is_nested_inside(poses):
    truth = _truth([0.0, 0.0, 0.0])
    corners = _set(truth, poses, 5)
    r = calib.calibrate(corners, "axial", SIZE, order=4)
    nested = r.fit["nested"]
    # the nested pair: the axial optimum is at most the central one, and the central fit is ocam's own
    assert nested["ssr_full"] <= nested["ssr_nested"]
    assert r.central.fit["model"] == "ocam" and r.fit["central_rms_coord"] == pytest.approx(nested["rms_coord_nested"])
    fig = r.fit["pupil"]
    assert abs(fig["z_o_edge_mm"]) < 4.5 * fig["std_z_o_edge_mm"]
    assert r.fit["verdict_class"] in ("central", "not_constrained"), r.fit["verdict"]


def test_lens_file_errors_are_one_line(tmp_path):
    m = example_lens("axial")
    text = lm.dumps(m)
    bad = text.replace("pupil = [", "pupil = [\"x\", ")
    with pytest.raises(lm.LensFileError, match="axial.pupil must be numbers"):
        lm.loads(bad)
    with pytest.raises(lm.LensFileError, match="missing key axial.pupil"):
        lm.loads("\n".join(line for line in text.splitlines() if not line.startswith("pupil")))


def test_pose_refit_of_a_moving_pupil_lands_on_the_true_poses(poses):
    """calib.fit_poses with the axial truth fixed, on its exact corners of near (0.3-0.6 m) and far boards:
    the poses it returns are the true ones. The central closed-form start alone (every ray through one
    point) leaves a corner of this set outside the lens's valid range, where the solver cannot start."""
    from calib.init_poses import poses_from_rays
    from calib.problem import BundleProblem, observations_from_table

    wide = _truth([6.0e-5, 1.0e-10, 0.0])
    corners = corners_for(wide, poses, None, 0.0, inner=(7, 5), square_mm=40.0)
    # the same lens declared to 1 degree beyond the outermost corner's ray, as a calibrated lens is (5 there)
    edge = float(wide.zenith_deg_of_pixel(corners[["u", "v"]].to_numpy()).max())
    truth = lm.AxialModel(SIZE, wide.center, wide.affine, POLY, wide.pupil, edge + 1.0)
    obs = observations_from_table(corners)
    rv, tv = poses_from_rays(obs.view, obs.Xb, truth.unproject(obs.uv).direction, obs.n_views)
    _, ok = truth.project(BundleProblem(obs, None, 0).points(np.hstack([rv, tv]).ravel()))
    assert not ok.all()
    got, resid = calib.fit_poses(truth, corners)
    want = poses.set_index("pose").loc[got["pose"]]
    np.testing.assert_allclose(got[["tx", "ty", "tz"]].to_numpy(), want[["tx", "ty", "tz"]].to_numpy(), atol=1e-5)
    np.testing.assert_allclose(got[["rx", "ry", "rz"]].to_numpy(), want[["rx", "ry", "rz"]].to_numpy(), atol=1e-8)
    assert np.abs(resid[["du", "dv"]].to_numpy()).max() < 1e-6
