"""Scenes and poses (issue 3 item 2, issue 8 item 1): strict scene files, even coverage of the
field in solid angle, boards in front of the lens, and exact visibility in the truth table."""
import copy
import tomllib

import numpy as np
import pytest
from scipy import stats

import lens_models as lm
from common.tables import POSE_COLUMNS
from common.rotations import rodrigues_to_matrix
from harness.render import truth_table
from scenes.scene import SceneError, load_scene
from scenes.poses import generate_poses, view_angle_deg
from lens_models.examples import example_lens

from conftest import ROOT

SHIPPED = ["ci_small", "pancam_60", "synth_default"]
BASE = {"seed": 5, "poses": {"count": 12, "distance_mm": [600.0, 1500.0]}}


def scene_with(**tables):
    d = copy.deepcopy(BASE)
    for table, keys in tables.items():
        d.setdefault(table, {}).update(keys)
    return load_scene(d)


def pose_geometry(scene, poses):
    """Board centres (n, 3) and normals (n, 3) in the camera frame, rotations (n, 3, 3)."""
    R = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
    t = poses[["tx", "ty", "tz"]].to_numpy()
    centre = R @ scene.board.centre + t
    return centre, R[:, :, 2], R, t


# --- scene files -------------------------------------------------------------------------

@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenes_load_round_trip_and_pose(name):
    sc = load_scene(ROOT / "scenes" / f"{name}.toml")
    again = load_scene(tomllib.loads(sc.to_toml()))
    assert again.to_toml() == sc.to_toml()
    lens = sc.lens_for_render(None)
    poses = generate_poses(sc, lens)
    assert list(poses.columns) == POSE_COLUMNS and len(poses) == sc.count


def test_shipped_scene_facts():
    p60 = load_scene(ROOT / "scenes" / "pancam_60.toml")
    assert p60.count == 60 and p60.lens_for_render(None).image_size == (2048, 2048)
    sd = load_scene(ROOT / "scenes" / "synth_default.toml")
    assert sd.poses["mode"] == "near_far"
    lo = min(r[0] for r in sd.distance_ranges)
    hi = max(r[1] for r in sd.distance_ranges)
    assert hi / lo >= 4, "synth_default needs a wide distance spread (SPEC 11)"


def test_board_frame_and_ids():
    b = load_scene(BASE).board
    assert b.squares == (10, 7) and b.inner == (9, 6) and b.square_mm == 100.0
    X = b.corners_board()
    assert X.shape == (54, 3)
    k = 3 * 9 + 5                                  # j = 3, i = 5
    assert np.allclose(X[k], [500.0, 300.0, 0.0])
    # the square diagonally before corner 0 is black, the border white
    assert b.radiance_at(np.array([-50.0]), np.array([-50.0]))[0] == b.black
    assert b.radiance_at(np.array([50.0]), np.array([-50.0]))[0] == b.white
    assert b.radiance_at(np.array([-150.0]), np.array([-150.0]))[0] == b.white
    assert np.isnan(b.radiance_at(np.array([-250.0]), np.array([0.0]))[0])
    # 180-degree turn about the board centre swaps the colours: the pattern is not symmetric
    x = np.linspace(-95, 895, 40)
    y = np.linspace(-95, 595, 30)
    xx, yy = np.meshgrid(x, y)
    c = b.centre
    assert np.all(b.radiance_at(xx, yy) != b.radiance_at(2 * c[0] - xx, 2 * c[1] - yy))


@pytest.mark.parametrize("patch, reason", [
    ({"colour": 1}, "unknown key 'colour'"),
    ({"poses": {"count": 4, "distnce_mm": [1, 2]}}, "unknown key poses.distnce_mm"),
    ({"render": {"spp": 10}}, "must be a square"),
    ({"render": {"variant": "scalar_rgb"}}, "scalar variants"),
    ({"render": {"bit_depth": 12}}, "bit_depth"),
    ({"board": {"squares": [9, 7]}}, "180-degree symmetric"),
    ({"poses": {"tilt_deg": [0.0, 95.0]}}, "must face the lens"),
    ({"poses": {"mode": "near_far"}}, "distance_mm belongs to mode"),
    ({"poses": {"mode": "spiral"}}, "poses.mode"),
    ({"poses": {"distance_mm": [0.0, 100.0]}}, "positive"),
    ({"seed": "one"}, "seed must be an integer"),
])
def test_bad_scene_rejected_with_reason(patch, reason):
    d = copy.deepcopy(BASE)
    for k, v in patch.items():
        if isinstance(v, dict):
            d.setdefault(k, {}).update(v)
        else:
            d[k] = v
    with pytest.raises(SceneError, match=reason) as exc:
        load_scene(d)
    assert "\n" not in str(exc.value)


def test_bad_scene_file_names_the_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("seed = 1\n[board]\nsquare_mm = 100.0\nsquare = [10, 7]\n")
    with pytest.raises(SceneError, match=r"s\.toml: unknown key board\.square "):
        load_scene(f)
    f.write_text("seed = = 1\n")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(f)
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")


def test_zenith_range_beyond_the_lens_rejected():
    sc = scene_with(poses={"zenith_deg": [0.0, 150.0]})
    with pytest.raises(SceneError, match="beyond the lens .max_zenith_deg = 135"):
        generate_poses(sc, lm.resolve("pancam_like@0.25"))


def test_board_that_cannot_fit_the_field_rejected():
    narrow = example_lens("pinhole")               # 40 degrees
    sc = scene_with(poses={"zenith_deg": [0.0, 30.0], "distance_mm": [300.0, 400.0], "tilt_deg": [0.0, 20.0]})
    with pytest.raises(SceneError, match="cannot fit the field"):
        sc.validate(narrow)
    with pytest.raises(SceneError, match="cannot fit the field"):
        generate_poses(sc, narrow)
    far = scene_with(poses={"zenith_deg": [0.0, 20.0], "distance_mm": [6000.0, 8000.0], "tilt_deg": [0.0, 20.0]})
    far.validate(narrow)                           # the same board far away fits


# --- pose generator ------------------------------------------------------------------------

def test_poses_deterministic_from_seed():
    lens = lm.resolve("pancam_like@0.25")
    a = generate_poses(scene_with(), lens)
    b = generate_poses(scene_with(), lens)
    assert a.equals(b)
    c = generate_poses(load_scene(dict(BASE, seed=6)), lens)
    assert not np.allclose(a[["tx", "ty", "tz"]], c[["tx", "ty", "tz"]])


def test_poses_uniform_in_solid_angle_and_in_front():
    lens = lm.resolve("pancam_like@0.25")
    sc = scene_with(poses={"count": 1500, "tilt_deg": [5.0, 45.0]})
    poses = generate_poses(sc, lens)
    centre, normal, R, t = pose_geometry(sc, poses)
    dist = np.linalg.norm(centre, axis=1)
    los = centre / dist[:, None]
    zen = np.degrees(np.arccos(los[:, 2]))
    az = np.degrees(np.arctan2(los[:, 1], los[:, 0])) % 360
    # uniform in solid angle over [0, 135] deg: cos(zenith) uniform in [cos 135, 1]
    cz = (np.cos(np.radians(zen)) - np.cos(np.radians(135))) / (1 - np.cos(np.radians(135)))
    assert stats.kstest(cz, "uniform").pvalue > 0.01
    assert stats.kstest(az / 360, "uniform").pvalue > 0.01
    # the test has power: uniform-in-zenith directions fail it
    wrong = np.random.default_rng(1).uniform(0, 135, 1500)
    wz = (np.cos(np.radians(wrong)) - np.cos(np.radians(135))) / (1 - np.cos(np.radians(135)))
    assert stats.kstest(wz, "uniform").pvalue < 1e-6
    # even coverage, not just on average: every cell of 6 zenith bands x 8 azimuth sectors
    # of equal solid angle holds its share within 25%
    cells = np.floor(cz * 6).clip(0, 5) * 8 + np.floor(az / 45).clip(0, 7)
    counts = np.bincount(cells.astype(int), minlength=48)
    assert counts.min() > 0.75 * 1500 / 48 and counts.max() < 1.25 * 1500 / 48
    # distances and tilts in range; every board faces the lens, every corner within max_view
    assert dist.min() >= 600 - 1e-9 and dist.max() <= 1500 + 1e-9
    tilt = np.degrees(np.arccos(np.sum(normal * los, axis=1)))
    assert tilt.min() >= 5 - 1e-6 and tilt.max() <= 45 + 1e-6
    P = np.einsum("nij,kj->nki", R, sc.board.corners_board()) + t[:, None]
    assert np.all(np.einsum("nki,ni->nk", P, normal) > 0)          # camera on the board's front side
    assert view_angle_deg(P, R).max() <= sc.poses["max_view_deg"] + 1e-9


def test_near_far_lines_share_direction_at_each_range():
    lens = lm.resolve("pancam_strong@0.5")
    ranges = [[400.0, 700.0], [1500.0, 2500.0], [4000.0, 6000.0]]
    sc = load_scene({"seed": 3, "poses": {"mode": "near_far", "lines": 20, "distance_ranges_mm": ranges,
                                          "tilt_deg": [0.0, 30.0]}})
    assert sc.count == 60
    poses = generate_poses(sc, lens)
    centre, *_ = pose_geometry(sc, poses)
    dist = np.linalg.norm(centre, axis=1).reshape(20, 3)
    los = (centre / np.linalg.norm(centre, axis=1)[:, None]).reshape(20, 3, 3)
    assert np.allclose(los - los[:, :1], 0, atol=1e-12)              # one line of sight per triple
    for k, (lo, hi) in enumerate(ranges):
        assert np.all((dist[:, k] >= lo) & (dist[:, k] <= hi))
    with pytest.raises(SceneError, match="count = 50 but near_far gives"):
        load_scene({"poses": {"mode": "near_far", "lines": 20, "count": 50, "distance_ranges_mm": ranges}})


# --- truth and visibility --------------------------------------------------------------------

@pytest.mark.parametrize("lens", [lm.resolve("pancam_strong@0.25"), example_lens("kb")], ids=["ame", "kb"])
def test_truth_visibility_is_exact(lens):
    """visible = the lens sees the corner (in front, inside the image circle) and it lands on the sensor."""
    sc = scene_with(poses={"count": 40, "zenith_deg": [0.0, min(lens.max_zenith_deg, 135.0)]})
    poses = generate_poses(sc, lens)
    truth = truth_table(lens, sc, poses)
    assert len(truth) == 40 * 54
    P = np.einsum("nij,kj->nki", *[rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy()),
                                   sc.board.corners_board()]).reshape(-1, 3) + np.repeat(poses[["tx", "ty", "tz"]].to_numpy(), 54, 0)
    vis = truth["visible"].to_numpy() == 1
    q = truth[["u", "v"]].to_numpy()
    # visible corners: the lens ray through (u, v) passes through the corner, inside the sensor
    rays = lens.unproject(q[vis])
    miss = np.linalg.norm(np.cross(P[vis] - rays.origin, rays.direction), axis=1)
    assert rays.valid.all() and miss.max() < 1e-6
    w, h = lens.image_size
    assert np.all((q[vis] >= -0.5).all(1) & (q[vis, 0] <= w - 0.5) & (q[vis, 1] <= h - 0.5))
    # the rest: beyond the declared field, or off the sensor
    geo = np.degrees(np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2]))
    off = ~vis
    beyond = geo > lens.max_zenith_deg + 1.0
    assert np.all(off[beyond])
    inside_field = off & ~np.isnan(q[:, 0])
    if inside_field.any():   # projectable but not visible: must be off the sensor
        u, v = q[inside_field].T
        assert np.all((u < -0.5) | (u > w - 0.5) | (v < -0.5) | (v > h - 0.5))
    # zenith column: the zenith of the chief ray through the corner, re-derived here from the lens
    # file's numbers (SPEC 2.2: the pupil point of the pixel's rho; origin 0 for a central lens),
    # as the direction from that origin to the 3-D corner
    d = lm.to_dict(lens)
    origin = np.zeros((int(vis.sum()), 3))
    if "ame" in d:
        c, dd, e = d["affine"]
        A = np.array([[1.0, e], [dd, c]])
        xy = np.linalg.solve(A, (q[vis] - np.asarray(d["center"])).T).T
        rho = np.hypot(xy[:, 0], xy[:, 1])
        t2 = np.maximum(rho - d["ame"]["rho_s"], 0.0) ** 2
        r_o = d["ame"]["c2"] * t2 / np.where(rho > 0, rho, 1.0)
        origin = np.column_stack([r_o * xy[:, 0], r_o * xy[:, 1], d["ame"]["z_a"] + d["ame"]["b2"] * t2])
    ray = P[vis] - origin
    zen = np.degrees(np.arctan2(np.hypot(ray[:, 0], ray[:, 1]), ray[:, 2]))
    # the corner lies on the lens ray within 1e-6 mm (above), >= 100 mm away: 1e-8 rad, 1e-6 deg
    np.testing.assert_allclose(truth.loc[vis, "zenith_deg"], zen, rtol=0, atol=1e-6)
    if isinstance(lens, lm.KbModel):
        assert (~vis).sum() > 0 and inside_field.sum() > 0, "the cropped kb sensor must cut some corners"
