"""Real fisheye images (../shared/data/ocamcalib), corners from harness.detect: the central calibrator
on data nobody here made, compared with a public OCamCalib port on the same corners."""
import json

import numpy as np
import pytest

import calib
import lens_models as lm
from calib.gauge import gauge_fixed
from harness.detect import detect_images

pytestmark = pytest.mark.slow


def _detect(shared, prefix, inner, square_mm):
    paths = sorted((shared / "data" / "ocamcalib").glob(f"{prefix}*.jpg"))
    corners, _ = detect_images(paths, inner=inner, square_mm=square_mm)
    return corners


def _peer_lens(shared, size):
    """py-OCamCalib's Fisheye1 result in SPEC 2.1 terms: its stretch [[c, d], [e, 1]] acts on (u, v),
    its polynomial points +z with a0 > 0; rescaled so the affine's top-left is 1, then gauge e = 0."""
    j = json.loads((shared / "data" / "ocamcalib" / "py_ocamcalib_fisheye1.json").read_text())
    S = np.array(j["stretch_matrix"])
    s0 = S[0, 0]
    a = np.array(j["taylor_coefficient"])
    poly = -a * s0 ** (1.0 - np.arange(a.size))
    A = S / s0
    return gauge_fixed(lm.OcamModel(size, j["distortion_center"], (A[1, 1], A[1, 0], A[0, 1]), poly, 100.0))


def _per_image_mean(res):
    """py-OCamCalib's 'rms_overall': the mean over images of each image's mean |reprojection error|."""
    r = res.assign(e=np.hypot(res["du"], res["dv"]))
    return float(r.groupby("pose")["e"].mean().mean())


def test_fisheye1_central_fit_converges_and_is_optimal_against_the_peer(shared):
    size = (1032, 778)
    corners = _detect(shared, "Fisheye1_", (8, 6), 32.5)
    res = calib.calibrate(corners, "ocam", size)
    f = res.fit
    assert f["converged"] and corners["pose"].nunique() >= 12
    peer = _peer_lens(shared, size)
    _, peer_resid = calib.fit_poses(peer, corners)
    ours_ssr = float(np.sum(res.residuals[["du", "dv"]].to_numpy() ** 2))
    peer_ssr = float(np.sum(peer_resid[["du", "dv"]].to_numpy() ** 2))
    # rays of the two calibrations over the image, where both are valid and Z < 80 deg
    u, v = np.meshgrid(np.arange(0, size[0], 8.0), np.arange(0, size[1], 8.0))
    q = np.stack([u.ravel(), v.ravel()], -1)
    ra, rb = res.lens.unproject(q), peer.unproject(q)
    ok = ra.valid & rb.valid & (np.degrees(np.arccos(np.clip(rb.direction[:, 2], -1, 1))) < 80)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ra.direction[ok], rb.direction[ok]), -1, 1)))
    print(f"\nFisheye1: {corners['pose'].nunique()} views, ours rms {f['rms_point']:.4f} px per point, "
          f"{_per_image_mean(res.residuals):.4f} in py-OCamCalib's metric (it reports 0.2413 on its own corners); "
          f"its intrinsics on our corners: {np.sqrt(peer_ssr / len(corners)):.4f} per point, "
          f"{_per_image_mean(peer_resid):.4f} in its metric; rays differ by median {np.median(ang):.3f}, "
          f"max {ang.max():.3f} deg (Z < 80)")
    assert ours_ssr <= peer_ssr
    assert np.max(ang) < 0.3


def test_fisheye2_central_fit(shared):
    corners = _detect(shared, "Fisheye2_", (8, 6), 117.0)
    res = calib.calibrate(corners, "ocam", (748, 480))
    print(f"\nFisheye2: {corners['pose'].nunique()} views, rms {res.fit['rms_point']:.4f} px per point, "
          f"{_per_image_mean(res.residuals):.4f} mean per image")
    assert res.fit["converged"] and res.fit["rms_point"] < 0.3
