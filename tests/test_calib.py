"""Calibrators against known truth: exact recovery, the statistical limit, and the central model's failure.

Synthetic corners are lens_models projections of generated board poses (calib.synthetic),
on lenses scaled down so the whole file runs in well under a minute or two.
"""
import numpy as np
import pytest

import calib
import lens_models as lm
from calib.gauge import gauge_fixed
from calib.synthetic import corners_for, generate_poses, synthetic_set
from common.tables import board_to_camera
from lens_models.examples import example_lens

SMALL_PINHOLE = dict(zenith_deg=(0, 35), distance_mm=(1500, 4000))


def _pinhole():
    return lm.PinholeModel((640, 480), (322.3, 241.1), 406.4, 405.0, [-0.21, 0.061, 3.1e-4, -2.2e-4, -0.0071], 40.0)


def _ame_truth():
    """pancam_strong scaled to 512 px with the gauge z_a = 0 (SPEC 2.2) and an off-centre, sheared sensor."""
    b = lm.resolve("pancam_strong@0.25")
    return lm.AmeModel(b.image_size, (256.3, 254.9), (1.002, 0.0015, 0.0), b.poly, b.rho_s, b.hh, 0.0, b.b2, b.c2,
                       b.max_zenith_deg, name="ame_truth")


def _searched(m, res):
    """The model's parameters, then the configuration values the calibrator searched (AME's rho_s)."""
    return np.append(m.params, [v for k, v in m.config().items() if k in res.param_names])


def _fitted_vector(res):
    return _searched(res.lens, res)


def _truth_vector(truth, res):
    """The truth in the calibrators' affine gauge (calib.gauge) where the model has an affine."""
    return _searched(gauge_fixed(truth) if "affine" in truth.param_groups() else truth, res)


# --- perfect corners -------------------------------------------------------------------------

CASES = {
    "ocam": (lambda: example_lens("ocam"), 20, {}),
    "kb": (lambda: example_lens("kb"), 20, {}),
    "ame": (_ame_truth, 30, {"mode": "near_far"}),
    "pinhole": (_pinhole, 20, SMALL_PINHOLE),
}


@pytest.mark.parametrize("name", list(CASES))
def test_perfect_corners_recover_every_parameter(name):
    make, count, kw = CASES[name]
    truth = make()
    _, corners = synthetic_set(truth, count, 11, **kw)
    res = calib.calibrate(corners, name, truth.image_size)
    assert res.fit["converged"] and res.fit["rms_coord"] < 1e-6
    fit, ref = _fitted_vector(res), _truth_vector(truth, res)
    scale = np.where(ref != 0, np.abs(ref), 1.0)
    rel = np.abs(fit - ref) / scale
    worst = int(np.argmax(rel))
    assert rel.max() < 1e-6, f"{res.param_names[worst]}: fit {fit[worst]!r}, truth {ref[worst]!r}"


def _printed(truth, poses, corners, s=0.002, k=-0.003):
    """Perfect corners of the truth for a board printed with Y scale 1 + s and shear k (calib.problem)."""
    printed = corners.assign(X=corners["X"] + k * corners["Y"], Y=(1 + s) * corners["Y"])
    q, ok = truth.project(board_to_camera(poses, printed))
    assert ok.all()
    return corners.assign(u=q[:, 0], v=q[:, 1]).drop(columns="zenith_deg")


@pytest.mark.parametrize("name", ["ame", "kb", "pinhole"])       # ocam: tests/test_calib_real.py
def test_board_affine_recovers_a_sheared_target_exactly(name):
    """The board's Y scale and shear, shared by all views, fitted beside every family's intrinsics:
    perfect corners of a board printed sheared give back the truth and both board terms exactly,
    while the plain fit stays far above the exact-recovery bound (1e-6 px): nothing absorbs them."""
    make, count, kw = CASES[name]
    truth = make()
    poses, corners = synthetic_set(truth, count, 11, **kw)
    s, k = 0.002, -0.003
    corners = _printed(truth, poses, corners, s, k)
    opts = {"nested": False} if name == "ame" else {}
    plain = calib.calibrate(corners, name, truth.image_size, **opts)
    res = calib.calibrate(corners, name, truth.image_size, board_affine=True, **opts)
    assert plain.fit["rms_coord"] > 1e-3
    assert res.fit["converged"] and res.fit["rms_coord"] < 1e-6
    assert abs(res.fit["board"]["scale_y"] - (1 + s)) < 1e-9 and abs(res.fit["board"]["shear"] - k) < 1e-9
    fit, ref = _fitted_vector(res), _truth_vector(truth, res)
    rel = np.abs(fit - ref) / np.where(ref != 0, np.abs(ref), 1.0)
    worst = int(np.argmax(rel))
    assert rel.max() < 1e-6, f"{res.param_names[worst]}: fit {fit[worst]!r}, truth {ref[worst]!r}"


# --- the statistical limit ---------------------------------------------------------------------

def _trials(truth, model, n_poses, noise, n_trials, seed, pose_kw=None, **opts):
    """Same poses, fresh noise per trial: (first result, params (T, k), stds (T, k), names)."""
    poses = generate_poses(truth, n_poses, np.random.default_rng(seed), **(pose_kw or {}))
    out, first = [], None
    for k in range(n_trials):
        corners = corners_for(truth, poses, np.random.default_rng(seed * 1000 + k), noise)
        res = calib.calibrate(corners, model, truth.image_size, **opts)
        first = first or res
        names = [n for n in res.param_names if n in res.std]
        idx = [res.param_names.index(n) for n in names]
        out.append((_fitted_vector(res)[idx], [res.std[n] for n in names]))
    ref = _truth_vector(truth, first)[idx]
    return first, np.array([o[0] for o in out]), np.array([o[1] for o in out]), names, ref


@pytest.mark.parametrize("model", ["ocam", "kb"])
def test_noise_gives_the_expected_rms_and_honest_stds(model):
    truth = example_lens(model)
    first, P, S, names, ref = _trials(truth, model, 40, 0.1, 20, 3)
    f = first.fit
    N = 2 * f["n_points"]              # scalar residuals: two per corner
    expected = 0.1 * np.sqrt(1 - f["n_params"] / N)
    assert abs(f["rms_coord"] / expected - 1) < 0.03, (f["rms_coord"], expected)
    spread = np.sqrt(np.mean((P - ref) ** 2, axis=0))
    ratio = spread / S.mean(axis=0)
    print(f"\n{model}: spread / reported std over 20 trials:", dict(zip(names, np.round(ratio, 3))))
    assert np.all(np.abs(ratio - 1) < 0.3), dict(zip(names, ratio))


# --- the central model's failure on a strong pupil shift -------------------------------------

def _ray_error_deg(fitted, truth, max_zenith, n=80):
    """Angle between fitted and true ray directions over a pixel grid, where the truth's zenith <= max_zenith."""
    u, v = np.meshgrid(np.linspace(0, truth.image_size[0] - 1, n), np.linspace(0, truth.image_size[1] - 1, n))
    q = np.stack([u.ravel(), v.ravel()], -1)
    rt, rf = truth.unproject(q), fitted.unproject(q)
    ok = rt.valid & rf.valid
    cos = np.clip(np.einsum("ij,ij->i", rt.direction[ok], rf.direction[ok]), -1, 1)
    zen = np.degrees(np.arccos(rt.direction[ok, 2]))
    keep = zen <= max_zenith
    return zen[keep], np.degrees(np.arccos(cos))[keep]


def test_strong_pupil_central_fails_beyond_rho_s_ame_at_noise():
    truth = _ame_truth()
    noise = 0.1
    _, corners = synthetic_set(truth, 40, 5, noise_px=noise, mode="near_far")
    central = calib.calibrate(corners, "ocam", truth.image_size)
    ame = calib.calibrate(corners, "ame", truth.image_size, nested=False)
    z_s = float(truth.zenith(truth.rho_s))
    zen = central.residuals["zenith_input_deg"].to_numpy()
    bins = np.arange(0, 140, 15.0)
    lines = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (zen >= lo) & (zen < hi)
        if sel.sum() < 30:
            continue
        rc = np.sqrt(np.mean(central.residuals.loc[sel, ["du", "dv"]].to_numpy() ** 2))
        ra = np.sqrt(np.mean(ame.residuals.loc[sel, ["du", "dv"]].to_numpy() ** 2))
        lines.append((lo, hi, int(sel.sum()), rc, ra))
        assert ra < 1.2 * noise, f"AME off the noise in {lo}-{hi} deg: {ra:.3f} px"
        if lo >= z_s:
            assert rc > 2 * noise, f"central at noise beyond rho_s in {lo}-{hi} deg: {rc:.3f} px"
    zc, ec = _ray_error_deg(central.lens, truth, zen.max())
    za, ea = _ray_error_deg(ame.lens, truth, zen.max())
    hh_c, hh_a = ec[zc > z_s], ea[za > z_s]
    print(f"\nzenith bin  corners  central rms  ame rms  (px per coordinate, noise {noise})")
    for lo, hi, k, rc, ra in lines:
        print(f"{lo:5.0f}-{hi:<5.0f} {k:7d}  {rc:10.3f}  {ra:8.3f}")
    print(f"ray direction error beyond rho_s ({z_s:.1f} < Z < {zen.max():.1f} deg, the observed field): "
          f"central max {hh_c.max():.3f} deg, rms {np.sqrt(np.mean(hh_c ** 2)):.3f}; "
          f"AME max {hh_a.max():.4f} deg, rms {np.sqrt(np.mean(hh_a ** 2)):.4f}")
    assert hh_c.max() > 10 * hh_a.max()


# --- write, read, held-out poses ------------------------------------------------------------

def test_cli_writes_lens_poses_residuals_and_poses_refit(tmp_path, capsys):
    from harness.cli import main

    truth = example_lens("ocam")
    _, corners = synthetic_set(truth, 12, 8, noise_px=0.1)
    path = tmp_path / "corners.csv"
    corners.to_csv(path, index=False)
    out = tmp_path / "r.toml"
    rc = main(["calibrate", str(path), "--model", "ocam", "--image-size", "1024", "768", "--out", str(out), "--quiet"])
    assert rc == 0
    lens, poses, resid = calib.read_result(out)
    assert lens.fit["converged"] and lens.fit["n_points"] == len(corners)
    assert set(lens.fit["std"]) == {"cx", "cy", "c", "d", "a0", "a2", "a3", "a4"}
    assert {"du", "dv", "zenith_deg"} <= set(resid.columns) and len(poses) == 12
    # held-out: intrinsics fixed, poses re-fitted from scratch, on fresh views
    _, fresh = synthetic_set(truth, 5, 99, noise_px=0.1)
    p2, r2 = calib.fit_poses(lens, fresh)
    rms = np.sqrt(np.mean(r2[["du", "dv"]].to_numpy() ** 2))
    assert len(p2) == 5 and rms < 0.2
    bad = main(["calibrate", str(path), "--model", "ocam", "--image-size", "64", "64", "--out", str(tmp_path / "x.toml")])
    assert bad == 2 and not (tmp_path / "x.toml").exists()
    assert "outside" in capsys.readouterr().err


def test_held_out_corners_beyond_the_declared_circle_are_left_out_and_counted():
    """A study's held-out boards may reach past the field the fit declared: those corners have no
    ray; the pose refit uses the rest and says how many it left out (it used to stop the study)."""
    truth = example_lens("ocam")
    _, fresh = synthetic_set(truth, 6, 5, noise_px=0.0)
    zen = truth.zenith_deg_of_pixel(fresh[["u", "v"]].to_numpy(float))
    limit = float(np.quantile(zen, 0.8))            # a declared circle that leaves out a fifth of them
    narrow = truth.with_params(truth.params, max_zenith_deg=limit)
    poses, resid = calib.fit_poses(narrow, fresh)
    expect_out = int((zen > limit).sum())           # counted from the truth, independently of the lens's mask
    assert expect_out > 0 and abs(resid.attrs["outside_field"] - expect_out) <= 1     # a corner on the rim
    assert len(resid) == len(fresh) - resid.attrs["outside_field"]
    assert np.sqrt(np.mean(resid[["du", "dv"]].to_numpy() ** 2)) < 1e-6     # exact corners, exact lens
    with pytest.raises(calib.CalibError, match="none of the"):
        calib.fit_poses(truth.with_params(truth.params, max_zenith_deg=float(zen.min()) * 0.5), fresh)


# --- the same optimum as OpenCV on its own models --------------------------------------------

def _views(corners):
    g = list(corners.groupby("pose"))
    obj = [d[["X", "Y", "Z"]].to_numpy(np.float64).reshape(-1, 1, 3) for _, d in g]
    img = [d[["u", "v"]].to_numpy(np.float64).reshape(-1, 1, 2) for _, d in g]
    return obj, img


def test_kb_and_pinhole_reach_opencvs_optimum():
    import cv2

    kb = example_lens("kb")
    _, corners = synthetic_set(kb, 15, 12, noise_px=0.2, zenith_deg=(0, 60))   # where cv2.fisheye converges
    ours = calib.calibrate(corners, "kb", kb.image_size)
    obj, img = _views(corners)
    K0 = np.array([[kb.fx, 0, kb.center[0]], [0, kb.fy, kb.center[1]], [0, 0, 1.0]])
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-15)
    rms_cv, *_ = cv2.fisheye.calibrate(obj, img, kb.image_size, K0, np.zeros((4, 1)), flags=flags, criteria=crit)
    assert rms_cv < 0.4               # OpenCV converged: a comparison, not a formality
    print(f"\n{ours.fit['model']}: ours {ours.fit['rms_point']:.6f} px per point, OpenCV {rms_cv:.6f}")
    assert ours.fit["rms_point"] <= rms_cv * (1 + 1e-6)

    ph = _pinhole()
    _, corners = synthetic_set(ph, 15, 12, noise_px=0.2, **SMALL_PINHOLE)
    ours = calib.calibrate(corners, "pinhole", ph.image_size)
    obj, img = _views(corners)
    obj = [o.astype(np.float32) for o in obj]
    img = [i.astype(np.float32) for i in img]
    rms_cv, *_ = cv2.calibrateCamera(obj, img, ph.image_size, None, None,
                                     criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-15))
    print(f"\n{ours.fit['model']}: ours {ours.fit['rms_point']:.6f} px per point, OpenCV {rms_cv:.6f}")
    assert ours.fit["rms_point"] <= rms_cv * (1 + 1e-6)
