"""The robustness suite nothing is tuned on (issue 16, part 3): random lenses, random scenes,
blind detection measured against truth.

Three parts:
- the generators (lens_models.random_lens, scenes.random_scene): every draw is valid by
  construction and in the issue's ranges, checked through the models' public API (project,
  unproject, in_sensor) on 60 seeds; draws are deterministic and their files reproduce them;
- the measurement (reports.detect_robustness) on synthetic detections made from exact truth
  (no render): known wrong ids, known misses and a known noise level come back;
- the rendered suite: SEEDS, one random lens (the models in turn) and BOARDS random chessboards
  each, 640-800 px images at 16 spp (at 4 spp the anti-aliasing noise is not what the detector's
  sigma_px describes: RMS 1.60x sigma_px in a bin of 115 corners), detected blind; the issue's
  checks on the pooled per-bin table; then CHARUCO_SEEDS with one ChArUco board each. A check
  today's detector does not meet is a strict xfail whose reason carries the measured numbers (it
  turns red when a detector starts to pass it). The larger sweep: benchmarks/bench_detect_random.py.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from harness.render import truth_table
from harness.robustness import pooled, run_case
from lens_models import random_lens as RL
from reports import detect_robustness as DR
from scenes.poses import generate_poses, view_angle_deg
from scenes.random_scene import DISTANCE_MM, TILT_DEG, random_scene, random_scene_dict
from scenes.scene import load_scene
from common.rotations import rodrigues_to_matrix

GEN_SEEDS = range(60)


# --- generators ----------------------------------------------------------------------------

def _axis_jacobian(m):
    """d(u, v)/d(direction x, y) at the optical axis, by central differences through project."""
    eps = 1e-4
    J = np.empty((2, 2))
    for k in range(2):
        d = np.zeros((2, 3))
        d[:, 2] = 1e6
        d[0, k], d[1, k] = eps * 1e6, -eps * 1e6
        q, ok = m.project(d)
        assert ok.all()
        J[:, k] = (q[0] - q[1]) / (2 * eps)
    return J


@pytest.mark.parametrize("seed", GEN_SEEDS)
def test_random_lens_in_the_issue_ranges_and_monotonic(seed):
    m = RL.random_lens(seed)
    d = RL.describe(m)
    w, h = m.image_size
    assert m.model_name in RL.MODELS
    assert 640 <= w <= 2048 and 1.0 <= w / h <= 1.5 + 1 / h
    assert 180.0 <= d["field_deg"] <= 270.0
    assert all(abs(x) <= 0.10 for x in d["centre_offset"]), d
    J = _axis_jacobian(m)
    A = J / J[0, 0]                     # the pixel map at the axis: the affine (kb: fy / fx on the diagonal)
    assert np.all(np.abs(A - np.eye(2)) <= 0.03 + 1e-6), A
    assert d["rim_projects"]            # the whole field projects: nothing cut by a failing model
    # the zenith of the unprojected pixels increases strictly from the axis to the rim, every azimuth
    axis, _ = m.project(np.array([0.0, 0.0, 1e6]))
    phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    zen = np.radians(m.max_zenith_deg - 0.01)
    rim, ok = m.project(1e6 * np.stack([np.sin(zen) * np.cos(phi), np.sin(zen) * np.sin(phi), np.full(24, np.cos(zen))], -1))
    assert ok.all()
    s = np.linspace(0, 1, 400)
    q = axis[None, None, :] + s[None, :, None] * (rim - axis)[:, None, :]
    rays = m.unproject(q.reshape(-1, 2))
    assert rays.valid.all()
    z = lm.point_zenith_deg(rays.direction).reshape(24, 400)
    assert (np.diff(z, axis=1) > 0).all()
    assert np.all(z[:, -1] > m.max_zenith_deg - 0.05)


def test_random_lenses_cover_models_and_both_rims():
    """Across the seeds: every model, circles inside the sensor and circles cut by its edges."""
    ds = [RL.describe(RL.random_lens(s)) for s in GEN_SEEDS]
    assert {d["model"] for d in ds} == set(RL.MODELS)
    fits = [d["circle_fits"] for d in ds]
    assert 0 < sum(fits) < len(fits)
    assert all(d["rim_share_on_sensor"] < 1 for d in ds if not d["circle_fits"])


def test_random_lens_deterministic_and_its_file_reproduces_it(rng):
    for seed in (3, 4, 5):
        a, b = RL.random_lens(seed), RL.random_lens(seed)
        assert lm.dumps(a) == lm.dumps(b)
        c = lm.loads(lm.dumps(a))
        p = rng.normal(size=(200, 3)) * [1000, 1000, 300] + [0, 0, 200]
        qa, va = a.project(p)
        qc, vc = c.project(p)
        assert (va == vc).all() and np.allclose(qa[va], qc[vc], atol=1e-9)
    assert lm.dumps(RL.random_lens(3)) != lm.dumps(RL.random_lens(4))
    with pytest.raises(lm.LensFileError):
        RL.random_lens(1, model="pinhole")


@pytest.mark.parametrize("seed", range(12))
def test_random_scene_valid_and_its_file_reproduces_it(seed):
    lens = RL.random_lens(seed, size_px=(640, 900))
    scene = random_scene(seed, lens, boards=6)
    sx, sy = scene.board.squares
    assert (sx + sy) % 2 == 1
    lo, hi = scene.poses["distance_mm"]
    assert DISTANCE_MM[0] <= lo < hi <= DISTANCE_MM[1]
    z1 = scene.poses["zenith_deg"][1]
    assert z1 == lens.max_zenith_deg if RL.describe(lens)["circle_fits"] else 0 < z1 <= lens.max_zenith_deg
    poses = generate_poses(scene, lens)
    again = generate_poses(load_scene(__import__("tomllib").loads(scene.to_toml())), lens)
    pd.testing.assert_frame_equal(poses, again)
    assert random_scene_dict(seed, lens, boards=6) == scene.to_dict()
    R = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
    t = poses[["tx", "ty", "tz"]].to_numpy()
    centre = R @ scene.board.centre + t
    tilt = np.degrees(np.arccos(np.clip(np.sum(R[:, :, 2] * centre, 1) / np.linalg.norm(centre, axis=1), -1, 1)))
    assert (tilt <= TILT_DEG[1] + 1e-6).all()
    dist = np.linalg.norm(centre, axis=1)
    assert ((dist >= lo - 1e-6) & (dist <= hi + 1e-6)).all()
    P = np.einsum("nij,kj->nki", R, scene.board.corners_board()) + t[:, None]
    assert (view_angle_deg(P, R) <= scene.poses["max_view_deg"] + 1e-9).all()


@pytest.mark.parametrize("seed", [1, 8, 10, 0])       # three lenses whose circle the sensor cuts, one inside it
def test_scene_zenith_reaches_the_sensor_edge(seed):
    """Board centres reach the largest zenith whose whole azimuth circle lies on the sensor: just
    inside it every azimuth projects onto the sensor, just beyond it (when that is inside the field)
    some azimuth falls off."""
    lens = RL.random_lens(seed)
    z1 = random_scene(seed, lens).poses["zenith_deg"][1]
    phi = np.linspace(0, 2 * np.pi, 3600, endpoint=False)

    def share_on(zd):
        z = np.radians(zd)
        q, ok = lens.project(1e6 * np.stack([np.sin(z) * np.cos(phi), np.sin(z) * np.sin(phi), np.full(phi.shape, np.cos(z))], -1))
        return (ok & lens.in_sensor(np.where(ok[:, None], q, 0.0))).mean()

    assert share_on(z1 - 0.05) == 1.0
    if RL.describe(lens)["circle_fits"]:
        assert z1 == lens.max_zenith_deg
    else:
        assert z1 < lens.max_zenith_deg - 0.1 and share_on(z1 + 0.1) < 1.0


def test_random_charuco_scene():
    lens = RL.random_lens(2, size_px=(640, 800))
    chess, charuco = random_scene(2, lens, 4), random_scene(2, lens, 4, kind="charuco")
    assert charuco.board.kind == "charuco" and "kind" not in chess.data["board"]
    assert charuco.board.marker_ratio in (0.6, 0.7, 0.75, 0.8)
    pd.testing.assert_frame_equal(generate_poses(charuco, lens),
                                  generate_poses(load_scene(__import__("tomllib").loads(charuco.to_toml())), lens))
    with pytest.raises(Exception, match="kind"):
        random_scene(2, lens, 4, kind="aprilgrid")


# --- the measurement on synthetic detections ----------------------------------------------

def _truth(seed, boards=6):
    lens = RL.random_lens(seed, size_px=(640, 900))
    scene = random_scene(seed, lens, boards=boards)
    return truth_table(lens, scene, generate_poses(scene, lens)).assign(seed=seed)


def test_measurement_of_a_sigma_that_varies_within_a_bin(rng):
    """Errors drawn per corner with its own sigma_px (lognormal, spread 0.5 in log): a detector whose
    every sigma is right. Per bin of >= 30 corners the RMS error over the RMS of sigma_px and
    RMS(err / sigma_px) are 1 within the chi-square spread (4 standard errors), while RMS over the
    median sigma_px (the issue's measure) reads exp(0.5^2) = 1.28 on average: the median of a
    skewed sigma is not the scale of the RMS error."""
    truth = pd.concat([_truth(s) for s in (1, 2, 5)], ignore_index=True)
    det = truth[truth["visible"] == 1][["seed", "pose", "corner", "u", "v"]].copy().reset_index(drop=True)
    sig = 0.03 * np.exp(0.5 * rng.standard_normal(len(det)))
    det["u"] += rng.normal(0, 1, len(det)) * sig
    det["v"] += rng.normal(0, 1, len(det)) * sig
    det["sigma_px"] = sig
    tab = DR.bin_table(truth, det)
    big = tab[tab["detected"] >= 30]
    assert len(big) >= 3
    for r in big.itertuples():
        se = 1 / np.sqrt(2 * 2 * r.detected)
        assert abs(r.z_rms - 1) < 4 * se, r
        assert abs(r.rms_over_sigma_rms - 1) < 4 * se * np.sqrt(np.exp(4 * 0.25)), r   # E sigma^4 / (E sigma^2)^2 = e
    pooled = float(np.sqrt(np.mean((big["rms_over_sigma"] ** 2 * big["detected"]).sum() / big["detected"].sum())))
    assert pooled > 1.1, big[["detected", "rms_over_sigma", "rms_over_sigma_rms", "z_rms"]]


def test_measurement_counts_known_misses_wrong_ids_and_noise(rng):
    truth = pd.concat([_truth(s) for s in (1, 2, 5)], ignore_index=True)
    vis = truth[truth["visible"] == 1].copy()
    sigma = 0.05
    det = vis[["seed", "pose", "corner", "u", "v"]].copy()
    det["u"] += rng.normal(0, sigma, len(det))
    det["v"] += rng.normal(0, sigma, len(det))
    det["sigma_px"] = sigma
    keep = rng.uniform(size=len(det)) > 0.2                    # 20% missed, at random
    det = det[keep].reset_index(drop=True)
    # three wrong ids: a detection moved onto its grid neighbour's position; one 0.7 square off its own
    sq = DR.square_px(truth.reset_index(drop=True))
    bad = []
    for i in rng.choice(len(det), 3, replace=False):
        row = det.loc[i]
        tr = truth[(truth.seed == row.seed) & (truth.pose == row.pose)].set_index("corner")
        nb = row.corner + 1 if row.corner + 1 in tr.index and np.isfinite(tr.loc[row.corner + 1, "u"]) else row.corner - 1
        det.loc[i, ["u", "v"]] = tr.loc[nb, ["u", "v"]].to_numpy(dtype=float)
        bad.append(i)
    j = next(k for k in range(len(det)) if k not in bad)
    key = truth.reset_index(drop=True)
    s_j = sq[(key.seed == det.loc[j, "seed"]) & (key.pose == det.loc[j, "pose"]) & (key.corner == det.loc[j, "corner"])].iloc[0]
    det.loc[j, "u"] += 0.7 * s_j
    lab = DR.label_detections(truth, det)
    assert set(np.nonzero(lab["wrong"].to_numpy())[0]) == set(bad) | {j}
    tab = DR.bin_table(truth, det)
    assert tab["wrong_ids"].sum() == 4
    assert tab["whole_visible"].sum() + tab["cut_visible"].sum() == len(vis)
    assert tab["whole_found"].sum() + tab["cut_found"].sum() == keep.sum() - 4
    n = tab["whole_visible"].sum() + tab["cut_visible"].sum()
    found = tab["whole_found"].sum() + tab["cut_found"].sum()
    assert abs(found / n - 0.8) < 4 * np.sqrt(0.16 / n) + 4 / n
    # RMS per coordinate of the correct ones: sigma, within the chi-square spread of each bin
    for r in tab[tab["detected"] >= 30].itertuples():
        assert abs(r.rms_coord / sigma - 1) < 4 / np.sqrt(2 * 2 * r.detected), r
        assert r.sigma_median == sigma
    c = DR.checks(tab)
    assert c["wrong_ids"] == 4 and not c["ids_ok"] and c["rms_ok"] and not c["rate_ok"]
    # whole / cut split: a board is whole iff every corner is visible
    whole = truth.groupby(["seed", "pose"])["visible"].min()
    assert tab["whole_visible"].sum() == truth.set_index(["seed", "pose"]).loc[whole[whole == 1].index, "visible"].sum()


def test_measurement_exact_detections_pass_every_check():
    truth = _truth(7)
    vis = truth[truth["visible"] == 1]
    det = vis[["seed", "pose", "corner", "u", "v"]].assign(sigma_px=0.01)
    tab = DR.bin_table(truth, det)
    assert (tab["rms_coord"] == 0).all() and tab["wrong_ids"].sum() == 0
    c = DR.checks(tab)
    assert c["rate_ok"] and c["ids_ok"] and c["rms_ok"] and c["charuco_rate_ok"] and c["whole_rate_pooled"] == 1.0


# --- the rendered suite ---------------------------------------------------------------------

SEEDS = [0, 1, 2, 3, 4, 5]        # the lens model of seed i: MODELS[i % 3]
BOARDS, SPP, SIZE_PX = 2, 16, (640, 800)


def _suite(root, seeds, boards, kind="chessboard"):
    """(pooled bin table, cases) of seeds, lens model of seed i MODELS[i % 3]."""
    cases = [run_case(s, root, boards=boards, spp=SPP, size_px=SIZE_PX, model=RL.MODELS[i % 3], kind=kind)
             for i, s in enumerate(seeds)]
    truth, corners, _ = pooled(cases)
    return DR.bin_table(truth, corners), cases


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    return _suite(tmp_path_factory.mktemp("robust"), SEEDS, BOARDS)


def test_suite_covers_the_field_and_both_board_kinds(suite):
    tab, cases = suite
    assert tab["whole_visible"].sum() > 0 and tab["cut_visible"].sum() > 0
    assert {c.lens.model_name for c in cases} == set(RL.MODELS)


CHARUCO_SEEDS = [6, 7]            # the lens model of seed i: MODELS[i % 3]; one board each


@pytest.fixture(scope="module")
def charuco_suite(tmp_path_factory):
    return _suite(tmp_path_factory.mktemp("robust_charuco"), CHARUCO_SEEDS, 1, kind="charuco")


def _table_text(tab):
    return "\n" + DR.markdown(tab)


def test_whole_boards_found_to_120_deg(suite):
    """>= 95% of the visible corners of boards wholly inside the image circle found to 120 deg (pooled)."""
    tab, _ = suite
    c = DR.checks(tab)
    assert c["rate_ok"], f"{c}{_table_text(tab)}"


def test_no_wrong_ids_on_whole_or_cut_boards(suite):
    """Zero wrong ids: boards cut by the rim are rejected or correctly labelled, never mislabelled."""
    tab, _ = suite
    assert tab["wrong_ids"].sum() == 0, _table_text(tab)


def test_rms_within_1p5_sigma_in_every_bin(suite):
    tab, _ = suite
    c = DR.checks(tab)
    assert c["rms_ok"], f"{c}{_table_text(tab)}"


def test_charuco_corners_never_mislabelled(charuco_suite):
    tab, cases = charuco_suite
    assert all(c.scene.board.kind == "charuco" for c in cases)
    assert tab["wrong_ids"].sum() == 0, _table_text(tab)


def test_charuco_corners_found_to_125_deg(charuco_suite):
    """ChArUco boards: >= 80% of the visible corners (boards whole or cut by the rim) found to 125 deg.
    (A strict xfail before charuco_starts' marker-free fits: 46 of 69, 0.67, whole boards 23 of 30, cut
    by the rim 23 of 39; with them 60 of 69, 0.87, whole 26 of 30, cut 34 of 39; 0 wrong ids.)"""
    tab, _ = charuco_suite
    c = DR.checks(tab)
    assert c["charuco_rate_ok"], f"{c}{_table_text(tab)}"
