"""Real fisheye images (../shared/data/ocamcalib), corners from harness.detect: the central calibrator
on data nobody here made, compared with a public OCamCalib port on the same corners."""
import json

import cv2
import numpy as np
import pandas as pd
import pytest

import calib
import lens_models as lm
from calib.gauge import gauge_fixed
from calib.synthetic import synthetic_set
from common.tables import board_to_camera
from lens_models.examples import example_lens
from tests.conftest import REAL_BOARDS

pytestmark = pytest.mark.slow


def _detect(real_sets, prefix, inner, square_mm):
    """A real set's corners from `hhcal detect` (conftest.real_sets: detected blind once per run with
    these inner corners and squares, the same tables tests/test_detect.py checks)."""
    assert REAL_BOARDS[prefix] == (inner, square_mm)
    return real_sets[prefix][1]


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


@pytest.fixture(scope="module")
def fisheye1(real_sets):
    return _detect(real_sets, "Fisheye1_", (8, 6), 32.5)


def test_fisheye1_central_fit_converges_and_is_optimal_against_the_peer(shared, fisheye1):
    size = (1032, 778)
    corners = fisheye1
    res = calib.calibrate(corners, "ocam", size)
    f = res.fit
    assert f["converged"] and corners["pose"].nunique() == 15      # README: the board in 15/15 images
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


def test_fisheye1_board_shear_is_the_gap_to_the_peer(fisheye1):
    """The Fisheye1 board is not a perfect grid: fitted with the board's Y scale and shear (calib.problem),
    its shear is k = -0.0030 +- 0.0001 (the same from corners found py-OCamCalib's way, and from corners
    re-refined by point symmetry), and the per-point RMS falls from 0.393 to 0.304 px at order 4 and to
    0.273 at order 5: 0.228 in py-OCamCalib's metric over all 15 views, under the 0.2413 it publishes."""
    res4 = calib.calibrate(fisheye1, "ocam", (1032, 778), order=4)
    res = calib.calibrate(fisheye1, "ocam", (1032, 778), order=5, board_affine=True)
    b = res.fit["board"]
    print(f"\nFisheye1 with the board's scale and shear fitted (order 5): rms {res.fit['rms_point']:.4f} px per "
          f"point (order 4 without: {res4.fit['rms_point']:.4f}), {_per_image_mean(res.residuals):.4f} in "
          f"py-OCamCalib's metric; board Y scale {b['scale_y']:.5f} +- {b['std_scale_y']:.5f}, shear "
          f"{b['shear']:.5f} +- {b['std_shear']:.5f}")
    assert res.fit["converged"]
    assert abs(b["shear"]) > 10 * b["std_shear"]
    assert res.fit["rms_point"] < 0.8 * res4.fit["rms_point"]
    assert _per_image_mean(res.residuals) < 0.2413


def test_fisheye1_ame_verdict_does_not_claim_a_pupil_past_the_noise(fisheye1):
    """Issue 14: the printed board's shear (the test above: k = -0.003, tens of its std) and what the
    model cannot follow leave Fisheye1's AME residual far above the detector's own noise, while a
    nested F-test assumes that the larger model fits to the noise. So with the residual above 2x the
    corners' median sigma_px (calib.pupil.fit_limit) the verdict says the test does not apply, not
    "measured"; the report's verdict (reports.report) says the same."""
    from calib.pupil import fit_limit, fit_limit_text
    from reports.report import pupil_observability

    res = calib.calibrate(fisheye1, "ame", (1032, 778))
    lim = fit_limit(res.residuals)
    v = res.fit["verdict"]
    print(f"\nFisheye1 AME: {fit_limit_text(lim)}\n{v}")
    assert lim is not None and lim["model_limited"], "the premise: a sheared board the model cannot fit to the noise"
    assert v.startswith("pupil shift not measured") and "nested test does not apply" in v
    assert "misfit dominates: the pupil terms may be absorbing it" in v
    assert pupil_observability(res.lens, residuals=res.residuals)["verdict"] == "model_limited"


def test_board_affine_recovers_a_sheared_target_exactly():
    """Perfect corners of an ocam truth seen on a board printed with Y scale 1.002 and shear -0.003: the
    fit with board_affine recovers both and every intrinsic; the plain fit cannot absorb them."""
    truth = example_lens("ocam")
    poses, corners = synthetic_set(truth, 20, 11)
    s, k = 0.002, -0.003
    printed = corners.assign(X=corners["X"] + k * corners["Y"], Y=(1 + s) * corners["Y"])
    q, ok = truth.project(board_to_camera(poses, printed))
    assert ok.all()
    corners = corners.assign(u=q[:, 0], v=q[:, 1]).drop(columns="zenith_deg")
    plain = calib.calibrate(corners, "ocam", truth.image_size)
    res = calib.calibrate(corners, "ocam", truth.image_size, board_affine=True)
    assert plain.fit["rms_coord"] > 0.02             # 0.046 px: the poses and intrinsics cannot absorb it
    assert res.fit["converged"] and res.fit["rms_coord"] < 1e-6
    assert abs(res.fit["board"]["scale_y"] - (1 + s)) < 1e-9 and abs(res.fit["board"]["shear"] - k) < 1e-9
    ref = gauge_fixed(truth).params
    rel = np.abs(res.lens.params - ref) / np.where(ref != 0, np.abs(ref), 1.0)
    assert rel.max() < 1e-6, res.lens.param_names[int(np.argmax(rel))]


def test_fisheye2_central_fit(real_sets):
    corners = _detect(real_sets, "Fisheye2_", (8, 6), 117.0)
    res = calib.calibrate(corners, "ocam", (748, 480))
    print(f"\nFisheye2: {corners['pose'].nunique()} views, rms {res.fit['rms_point']:.4f} px per point, "
          f"{_per_image_mean(res.residuals):.4f} mean per image")
    assert corners["pose"].nunique() == 16                              # README: the board in 16/16 images
    assert res.fit["converged"] and res.fit["rms_point"] < 0.3


# --- Fisheye190deg: 8 views of a 7 x 6 board through a lens of about 190 degrees -------------------

@pytest.fixture(scope="module")
def fisheye190(real_sets):
    paths = real_sets["Fisheye190deg"][0]
    corners = _detect(real_sets, "Fisheye190deg", (7, 6), 30.0)
    return paths, corners, calib.calibrate(corners, "ocam", (752, 480))


def _image_circle(paths):
    """(centre, radius) of the image circle from the images alone: each pixel's brightest value over
    the set, thresholded 25 grey levels above the dark outside; the first and last bright pixel of
    every row that does not reach the image sides; a least-squares circle, trimmed at 3 sigma."""
    top = np.max([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths], axis=0).astype(float)
    dark = np.median(np.concatenate([top[:20, :20].ravel(), top[-20:, -20:].ravel()]))
    bright = top > dark + 25
    v = np.nonzero(bright[:, 1] == bright[:, -2])[0]             # rows whose circle ends inside the image
    v = v[bright[v].any(axis=1)]
    first = np.argmax(bright[v], axis=1) - 0.5
    last = bright.shape[1] - np.argmax(bright[v, ::-1], axis=1) - 0.5
    pts = np.concatenate([np.stack([first, v], -1), np.stack([last, v], -1)]).astype(float)
    for _ in range(3):
        A = np.column_stack([pts, np.ones(len(pts))])
        s = np.linalg.lstsq(A, np.sum(pts ** 2, axis=1), rcond=None)[0]
        c = s[:2] / 2
        r = np.sqrt(s[2] + c @ c)
        d = np.linalg.norm(pts - c, axis=1) - r
        pts = pts[np.abs(d) <= 3 * np.std(d) + 0.5]
    return c, r


def test_fisheye190_central_fit_centre_and_zenith(fisheye190):
    """Independent truth: the image circle (centre 357.6, 243.0, radius 294 px, measured from the dark
    outside). The fitted distortion centre lies about 1.2 px from it (1.0 with corrected corners). The boards do not reach past 90
    degrees, as the data README says: the outermost corners lie at 233 px, 79 % of the rim radius, and
    at 68 degrees under the fit (68.5 with corrected corners, the same at orders 4 to 7); extrapolated
    to the rim, the fit puts it at 89 degrees (order 4) where a 190-degree lens has 95."""
    paths, corners, res = fisheye190
    centre, radius = _image_circle(paths)
    lens = res.lens
    rim = float(lens.zenith(radius))
    zmax = float(res.residuals["zenith_deg"].max())
    print(f"\nFisheye190deg: {corners['pose'].nunique()} views, rms {res.fit['rms_point']:.4f} px per point; "
          f"centre ({lens.center[0]:.2f}, {lens.center[1]:.2f}) +- ({res.std['cx']:.2f}, {res.std['cy']:.2f}), "
          f"image circle ({centre[0]:.2f}, {centre[1]:.2f}) r {radius:.1f}; outermost corner "
          f"{zmax:.2f} deg, rim {rim:.1f} deg")
    assert res.fit["converged"] and corners["pose"].nunique() == 8      # README: the board in 8/8 images
    assert 290 < radius < 298
    assert np.linalg.norm(lens.center - centre) < 2.0
    # the outermost corner's zenith against a peer: OpenCV's own fisheye calibration of the same corners
    # (another model, another calibrator); 1 degree is 3 px at that radius (the circle's 95 degrees over
    # 294 px), ten times the 0.3 px per point both fits leave
    z_peer = _opencv_fisheye(corners, (752, 480))[1]
    print(f"outermost corner: {zmax:.2f} deg here, {z_peer:.2f} deg under cv2.fisheye.calibrate")
    assert abs(zmax - z_peer) < 1.0
    assert zmax < 90.0          # what the docstring says: these boards do not reach the hyper-hemisphere
    assert 85.0 < rim < 100.0


def test_fisheye190_central_fit_rms(fisheye190):
    """Better than OpenCV's own corners through the same calibrator (measured 0.42 px per point on the
    3 views findChessboardCornersSB finds, 0.80 after cv2.cornerSubPix). Measured 0.2955 px per point
    (0.3206 while the edge model's re-centred passes were warm-started, 5c02641 to 04e8fc2):
    1.08 with cornerSubPix corners (the overexposed white squares spill over the black ones, so the
    black squares do not touch), 0.325 with the edge model's
    bloom term, 0.2955 once the corners whose fitted sigma_px is above 5x their image's median
    (next to squares cut by the paper's edge) are dropped; a point-symmetry re-refinement of the
    same grids (scratch) gave 0.266."""
    paths, corners, res = fisheye190
    # the peer: OpenCV's own corners (findChessboardCornersSB with its accuracy refinement) of the same
    # images through the same calibrator; the detector exists to do better than that
    peer = _opencv_sb_corners(paths, (7, 6), 30.0)
    peer_res = calib.calibrate(peer, "ocam", (752, 480))
    print(f"\nFisheye190deg: {res.fit['rms_point']:.4f} px per point on {corners['pose'].nunique()} views; OpenCV's "
          f"SB corners: {peer_res.fit['rms_point']:.4f} px per point on the {peer['pose'].nunique()} views SB finds")
    assert peer["pose"].nunique() >= 3
    assert res.fit["rms_point"] < peer_res.fit["rms_point"]


def _opencv_sb_corners(paths, inner, square_mm):
    """Corners from cv2.findChessboardCornersSB alone, ids in OpenCV's order (a consistent planar grid
    is all a calibration needs: a mirrored labelling is a rotated board)."""
    nx, ny = inner
    rows = []
    for k, p in enumerate(paths):
        ok, c = cv2.findChessboardCornersSB(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), inner,
                                            flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if ok:
            rows += [(k, n, square_mm * (n % nx), square_mm * (n // nx), 0.0, u, v)
                     for n, (u, v) in enumerate(c.reshape(-1, 2))]
    return pd.DataFrame(rows, columns=["pose", "corner", "X", "Y", "Z", "u", "v"])


def _opencv_fisheye(corners, size):
    """cv2.fisheye.calibrate on a corners table: (rms per point, largest corner zenith in deg)."""
    obj, img = [], []
    for _, g in corners.groupby("pose"):
        obj.append(g[["X", "Y", "Z"]].to_numpy(np.float64).reshape(-1, 1, 3))
        img.append(g[["u", "v"]].to_numpy(np.float64).reshape(-1, 1, 2))
    w, h = size
    K = np.array([[w / 4, 0, w / 2], [0, w / 4, h / 2], [0, 0, 1.0]])
    rms, K, D, rv, tv = cv2.fisheye.calibrate(
        obj, img, size, K, np.zeros(4),
        flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    zen = []
    for o, r, t in zip(obj, rv, tv):
        R, _ = cv2.Rodrigues(r)
        P = o.reshape(-1, 3) @ R.T + t.reshape(1, 3)
        zen.append(np.degrees(np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2])))
    return float(rms), float(np.max(np.concatenate(zen)))
