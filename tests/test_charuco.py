"""ChArUco boards (issue 16): the scene board kind, its texture and geometry, renders, detection.

The board's frame and ids are the chessboard's (scenes.board); OpenCV's ChArUco ids must map to
them unchanged. Checked three independent ways: the texture (drawn by cv2.aruco) against the
board geometry (Board.radiance_at, from square indices and marker cells), the Mitsuba render
against the numpy reference renderer, and cv2.aruco's own detector on renders against the truth
projections of our corner ids.
"""
from __future__ import annotations

import numpy as np
import pytest

from scenes.board import Board, CharucoBoard
from scenes.scene import SceneError, load_scene

from conftest import ROOT

CI_SMALL = ROOT / "scenes" / "ci_small.toml"


def _texel_centres(board):
    tex = board.texture()
    x0, x1, y0, y1 = board.extent
    H, W = tex.shape
    X, Y = np.meshgrid(x0 + (np.arange(W) + 0.5) / W * (x1 - x0), y0 + (np.arange(H) + 0.5) / H * (y1 - y0))
    return tex, X, Y


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_texture_drawn_by_opencv_equals_the_geometry(seed):
    """cv2.aruco's drawing of the board (texture) equals radiance_at (square indices, marker cells)
    at every texel centre, for random layouts, dictionaries and marker ratios; and the texture is not
    the chessboard's (the markers are there)."""
    rng = np.random.default_rng(seed)
    squares = (int(rng.integers(2, 9)), int(rng.integers(2, 9)))
    board = CharucoBoard(squares, float(rng.uniform(20, 150)), dictionary=str(rng.choice(
        ["DICT_4X4_50", "DICT_5X5_1000", "DICT_6X6_250", "DICT_APRILTAG_36h11"])),
        marker_ratio=float(rng.choice([0.5, 0.6, 0.75, 0.8])))
    tex, X, Y = _texel_centres(board)
    assert tex.shape == ((squares[1] + 2) * board.texels_per_square, (squares[0] + 2) * board.texels_per_square)
    np.testing.assert_array_equal(board.radiance_at(X, Y), tex)
    plain = Board(board.squares, board.square_mm).radiance_at(X, Y)
    c = board.cells
    cell_texels = (board.marker_ratio * board.texels_per_square / c) ** 2
    differ = int((plain != tex).sum())            # every marker's black border, and some of its bits
    assert board.n_markers * 4 * (c - 1) * cell_texels <= differ <= board.n_markers * c * c * cell_texels
    # off the board: NaN, as the chessboard
    x0, x1, y0, y1 = board.extent
    assert np.isnan(board.radiance_at(np.array([x0 - 1.0, x1 + 1.0]), np.array([0.0, 0.0]))).all()


def test_square_before_corner_0_is_black_and_markers_sit_in_white_squares():
    board = CharucoBoard((5, 4), 10.0)
    s = board.square_mm
    assert board.radiance_at(np.array([-0.5 * s]), np.array([-0.5 * s]))[0] == board.black   # square (0, 0)
    ids = board.marker_ids()
    assert ids[0, 0] == -1 and ids[0, 1] == 0 and ids.max() == board.n_markers - 1
    # the white square after corner 0 along X holds marker 0: its centre cell pattern is marker 0's bits
    cells = board.marker_cells()[0]
    c = board.cells
    u = (np.arange(c) + 0.5) / c * board.marker_mm + board.margin * s       # cell centres inside square (1, 0)
    X, Y = np.meshgrid(u, u - s)
    got = board.radiance_at(X, Y) == board.white
    np.testing.assert_array_equal(got, cells)


def _scene_dict(**board):
    d = load_scene(CI_SMALL).to_dict()
    d["board"].update(board)
    return d


def test_scene_keys_defaults_and_canonical_form():
    plain = load_scene(CI_SMALL)
    text = plain.to_toml()
    for key in ("kind", "dictionary", "marker_ratio"):
        assert key not in text
    assert load_scene(_scene_dict(kind="chessboard")).to_toml() == text       # the default spelled out
    sc = load_scene(_scene_dict(kind="charuco", squares=[6, 6]))               # any parity for ChArUco
    assert isinstance(sc.board, CharucoBoard)
    assert (sc.board.dictionary, sc.board.marker_ratio) == ("DICT_5X5_1000", 0.75)
    again = load_scene(__import__("tomllib").loads(sc.to_toml()))
    assert again.to_toml() == sc.to_toml() and again.board == sc.board
    np.testing.assert_array_equal(sc.board.corners_board(), Board((6, 6), 100.0).corners_board())


@pytest.mark.parametrize("board, match", [
    (dict(kind="aruco"), "board.kind"),
    (dict(dictionary="DICT_4X4_50"), "belongs to kind"),
    (dict(marker_ratio=0.5), "belongs to kind"),
    (dict(kind="charuco", dictionary="DICT_9X9"), "unknown ArUco dictionary"),
    (dict(kind="charuco", dictionary="DICT_4X4_50", squares=[12, 10]), "need 60 markers"),
    (dict(kind="charuco", marker_ratio=1.2), "marker_ratio"),
    (dict(kind="charuco", marker_ratio=0.7123), "texels per square"),
    (dict(kind="charuco", marker_ratio="big"), "finite number"),
])
def test_bad_board_keys_are_one_line_errors(board, match):
    with pytest.raises(SceneError, match=match) as exc:
        load_scene(_scene_dict(**board))
    assert "\n" not in str(exc.value)


# --- renders ---------------------------------------------------------------------------------------

@pytest.mark.mitsuba
def test_mitsuba_render_agrees_with_the_numpy_reference():
    """The texture as Mitsuba shows it (nearest filter, several texels a square) and the geometry
    through the numpy renderer: the same film samples (grid sampler) give the same image."""
    pytest.importorskip("mitsuba")
    import lens_models as lm
    from common.rotations import rodrigues_to_matrix
    from harness import render as hr
    from harness.numpy_render import render_reference

    lens = lm.resolve("pancam_like@0.125")
    d = _scene_dict(kind="charuco", squares=[5, 4], square_mm=100.0, dictionary="DICT_4X4_50")
    d["render"].update(sampler="grid", spp=16, variant="llvm_ad_rgb")
    d["poses"].update(count=1, distance_mm=[400.0, 600.0], zenith_deg=[0.0, 90.0])
    sc = load_scene(d)
    poses = hr.generate_poses(sc, lens)
    rnd = hr.BoardRenderer(lens, sc)
    for k in range(1):
        row = poses.iloc[k]
        R = rodrigues_to_matrix(row[["rx", "ry", "rz"]].to_numpy(float))
        t = row[["tx", "ty", "tz"]].to_numpy(float)
        img = rnd.render(R, t, hr.pose_seed(sc.seed, k))
        ref = render_reference(lens, sc.board, R, t, 16, sc.render["background"])
        plain = render_reference(lens, Board(sc.board.squares, sc.board.square_mm), R, t, 16, sc.render["background"])
        assert np.mean(np.abs(ref - plain)) > 5e-3, "the markers must be in the picture"
        assert np.mean(np.abs(img - ref)) < 1e-4


# --- detection --------------------------------------------------------------------------------------

def _truth_of(ds, pose):
    t = ds.truth[ds.truth["pose"] == pose].sort_values("corner")
    return t[["u", "v"]].to_numpy(), t["visible"].to_numpy() == 1, t["zenith_deg"].to_numpy()


@pytest.fixture(scope="module")
def near_axis(tmp_path_factory):
    """One ChArUco board near the axis, 512 px: OpenCV's own detector works there unchanged."""
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_dataset

    d = load_scene(ROOT / "scenes" / "charuco_rim.toml").to_dict()
    d["poses"].update(count=2, zenith_deg=[0.0, 50.0], distance_mm=[600.0, 800.0], tilt_deg=[0.0, 30.0])
    d["render"]["image_scale"] = 0.25
    return load_dataset(render_dataset(None, load_scene(d), tmp_path_factory.mktemp("charuco_axis"), progress=False))


@pytest.mark.mitsuba
def test_opencv_charuco_ids_are_our_corner_ids(near_axis):
    """cv2.aruco.CharucoDetector alone (its defaults) on our renders: each corner id it returns lies
    within 0.5 px of the truth projection of our corner with that id (a frame shifted by one square,
    mirrored or turned would put them squares away). At 512 px its defaults decode about half the
    markers (11 and more of the 24 corners found here), enough to check every id it gives."""
    import cv2
    from harness import detect as D

    board = near_axis.scene.board
    for k, path in enumerate(near_axis.image_paths):
        cc, ci, _, _ = cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(D.to_uint8(D.read_image(path)))
        assert ci is not None and len(ci) >= board.n_corners // 3, (k, None if ci is None else len(ci))
        tuv, _, _ = _truth_of(near_axis, k)
        err = np.hypot(*(cc.reshape(-1, 2) - tuv[ci.ravel()]).T)
        assert err.max() < 0.5, err.max()


@pytest.fixture(scope="module")
def rim(tmp_path_factory):
    """scenes/charuco_rim.toml with 4 of its boards (1024 px, 95-135 degrees), detected blind."""
    pytest.importorskip("mitsuba")
    from harness import detect as D
    from harness.dataset import load_dataset
    from harness.render import render_dataset

    d = load_scene(ROOT / "scenes" / "charuco_rim.toml").to_dict()
    d["poses"]["count"] = 4
    out = render_dataset(None, load_scene(d), tmp_path_factory.mktemp("charuco_rim"), progress=False)
    corners, report = D.detect_dataset(out, mode="blind")
    return load_dataset(out), corners, report


@pytest.mark.mitsuba
def test_rim_boards_zero_wrong_ids_and_cut_boards_labelled(rim):
    """Every detected corner is a visible corner within 0.5 px of its own id's truth (zero wrong ids),
    boards cut by the rim give their corners, and the detector's error is of the size of the
    uncertainty it reports (within 2x: measured 0.074 px RMS per coordinate against a median
    sigma_px of 0.042, the edge model's small windows between the markers)."""
    ds, corners, report = rim
    m = corners.merge(ds.truth[["pose", "corner", "u", "v", "visible"]], on=["pose", "corner"], suffixes=("", "_t"))
    assert len(m) == len(corners) and len(m) > 0
    err = np.hypot(m["u"] - m["u_t"], m["v"] - m["v_t"])
    assert (m["visible"] == 1).all() and err.max() < 0.5, err.max()
    per_pose = ds.truth.groupby("pose")["visible"].sum()
    cut = per_pose[per_pose < ds.scene.board.n_corners].index
    assert len(cut) and corners["pose"].isin(cut).any(), "no board cut by the rim gave corners"
    rms = np.sqrt(np.mean(((m["u"] - m["u_t"]) ** 2 + (m["v"] - m["v_t"]) ** 2) / 2))
    sig = corners["sigma_px"].median()
    assert 0.5 * sig < rms < 2.0 * sig, (rms, sig)
    # every image that misses visible corners says why (corners dropped and why, or markers not confirmed)
    got = set(zip(corners["pose"], corners["corner"]))
    vis = ds.truth[ds.truth["visible"] == 1]
    missed = {p for p, c in zip(vis["pose"], vis["corner"]) if (p, c) not in got}
    assert missed
    for p in missed:
        why = report.loc[report["pose"] == p, "reason"].iloc[0]
        assert isinstance(why, str) and ("corners dropped" in why or "no marker gives their ids" in why or "none" in why), why


@pytest.mark.mitsuba
def test_issue_target_80_percent_of_visible_corners_to_125_degrees(rim):
    """Issue 16: blind ChArUco detection finds at least 80% of the visible corners to 125 degrees on
    boards at the rim, many cut by it (the scene's first 4 boards)."""
    ds, corners, _ = rim
    vis = ds.truth[(ds.truth["visible"] == 1) & (ds.truth["zenith_deg"] <= 125.0)]
    found = vis.merge(corners[["pose", "corner"]], on=["pose", "corner"])
    assert len(found) >= 0.8 * len(vis), (len(found), len(vis))


def test_board_spec_on_the_command_line():
    from harness.detect.images import DetectError, board_from_spec

    b = board_from_spec("charuco:7x5:120:72:DICT_4X4_50")
    assert isinstance(b, CharucoBoard) and b.squares == (7, 5) and b.marker_ratio == pytest.approx(0.6)
    for bad in ("charuco:7x5:120:DICT_4X4_50", "chessboard:7x5:120:72:DICT_4X4_50", "charuco:7by5:120:72:DICT_4X4_50",
                "charuco:7x5:120:130:DICT_4X4_50", "charuco:7x5:120:72:DICT_NONE", "charuco:2x5:120:72:DICT_4X4_50"):
        with pytest.raises(DetectError) as exc:
            board_from_spec(bad)
        assert "\n" not in str(exc.value)


@pytest.mark.mitsuba
def test_cli_folder_of_images_with_board_spec(rim, tmp_path, capsys):
    """`hhcal detect FOLDER --board charuco:...` on bare images (two of the data set's) gives the data
    set's corners; a bad spec is a one-line error with exit status 2."""
    import shutil

    from harness.cli import main

    ds, corners, _ = rim
    folder = tmp_path / "photos"
    folder.mkdir()
    for p in ds.image_paths[:2]:
        shutil.copy(p, folder / p.name)
    b = ds.scene.board
    spec = f"charuco:{b.squares[0]}x{b.squares[1]}:{b.square_mm:g}:{b.marker_mm:g}:{b.dictionary}"
    out = tmp_path / "c.csv"
    assert main(["detect", str(folder), "--board", spec, "--out", str(out), "--quiet"]) == 0
    import pandas as pd

    got = pd.read_csv(out)
    want = corners[corners["pose"].isin([0, 1])]
    assert len(want) > 0
    np.testing.assert_allclose(got[["u", "v"]].to_numpy(), want[["u", "v"]].to_numpy())
    capsys.readouterr()
    assert main(["detect", str(folder), "--board", "charuco:7x5", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--board" in err[0]


# --- grid growth (harness.detect.charuco_grow) on a synthetic image ---------------------------------

def _affine_charuco_image(board, A, t, shape=(360, 480), ss=4, seed=0):
    """The board's radiance through the affine map px = A @ (x, y) + t, area-sampled (ss x ss per pixel),
    with a little noise."""
    h, w = shape
    o = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    ou, ov = (a.ravel() for a in np.meshgrid(o, o))
    U = (u[..., None] + ou).reshape(-1) - t[0]
    V = (v[..., None] + ov).reshape(-1) - t[1]
    xy = np.linalg.solve(A, np.stack([U, V]))
    val = np.nan_to_num(board.radiance_at(xy[0], xy[1]), nan=0.5).reshape(h, w, ss * ss).mean(-1)
    return val + np.random.default_rng(seed).normal(0, 0.01, val.shape)


def _grow_case(shift_ids):
    from harness.detect.charuco_grow import grow
    from harness.detect.subpix import refine_edge_model

    board = CharucoBoard((7, 5), 120.0, dictionary="DICT_4X4_50", marker_ratio=0.6)
    A, t = np.array([[0.5, 0.08], [-0.05, 0.45]]), np.array([110.0, 80.0])
    img = _affine_charuco_image(board, A, t)
    truth = board.corners_board()[:, :2] @ A.T + t
    nx = board.inner[0]
    seeds = [0, 1, nx, nx + 1]                   # a 2 x 2 block of accepted corners
    uv = np.full((board.n_corners, 2), np.nan)
    e = np.repeat((A * board.square_mm * board.margin).T[None], len(seeds), 0)
    fit, sig, ok, info = refine_edge_model(img, truth[seeds], e[:, 0], e[:, 1])
    assert ok.all()
    ids = np.array(seeds) + shift_ids            # shift_ids = 1: the block labelled one column off
    uv[ids] = fit
    sigma = np.full(board.n_corners, np.nan)
    sigma[ids] = sig
    look = np.full((board.n_corners, 2), np.nan)
    look[ids] = np.stack([info["contrast"], info["edge_sigma"]], -1)
    return truth, grow(img, board, uv, sigma, look)


def test_grid_growth_finds_the_board_from_a_block_of_corners():
    """From a 2 x 2 block of corners with their ids, growth reaches every corner of an affine ChArUco
    image, each within 0.1 px of its own id's truth."""
    truth, (uv, _, _, added) = _grow_case(0)
    assert added.sum() == len(truth) - 4
    assert np.hypot(*(uv - truth).T).max() < 0.1


def test_grid_growth_refuses_a_block_labelled_one_column_off():
    """The same block labelled one column off (a wrong id, the case growth must never extend): the
    X junctions next to it have the other colour order, so nothing is added."""
    _, (_, _, _, added) = _grow_case(1)
    assert not added.any()


# --- the last fit along the board's lines, marker pixels left out (harness.detect.charuco_refine) ---

def _warped_charuco_with_map(rng):
    """A random ChArUco board drawn like a 16-spp render (box pixels, a jittered 4 x 4 sampler: the
    noise sits on the edges) through a random affine map (rotation, shear, aspect; squares of 16-34
    px, so the clean cell is 2-7 px) and a radial warp (up to 15% at the image's size: the lines
    curve). Returns (board, image, true corners (n, 2), board coordinates in mm of every sub-sample
    (2, H, W, 16), the map of board points (k, 2) mm to px)."""
    board = CharucoBoard((int(rng.integers(6, 10)), int(rng.integers(5, 8))), 100.0, dictionary="DICT_4X4_50",
                         marker_ratio=float(rng.choice([0.6, 0.7, 0.75])))
    th, sh, asp = rng.uniform(0, np.pi), rng.uniform(-0.2, 0.2), rng.uniform(0.8, 1.2)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = R @ np.array([[1, sh], [0, asp]]) * rng.uniform(16, 34) / board.square_mm
    x0, x1, y0, y1 = board.extent
    box = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) @ A.T
    t = -box.min(0) + 8
    w, h = (box.max(0) - box.min(0) + 16).astype(int)
    c0 = np.array([w, h]) / 2 + rng.uniform(-20, 20, 2)
    beta = rng.uniform(-1, 1) * 0.15 / max(w, h) ** 2
    ss = 4
    o = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    ou, ov = (a.ravel() for a in np.meshgrid(o, o))
    U = u[..., None] + ou + rng.uniform(-0.5, 0.5, (h, w, ss * ss)) / ss
    V = v[..., None] + ov + rng.uniform(-0.5, 0.5, (h, w, ss * ss)) / ss
    r2 = (U - c0[0]) ** 2 + (V - c0[1]) ** 2
    xy = np.linalg.solve(A, np.stack([(c0[0] + (U - c0[0]) * (1 + beta * r2)).ravel() - t[0],
                                      (c0[1] + (V - c0[1]) * (1 + beta * r2)).ravel() - t[1]]))
    img = np.nan_to_num(board.radiance_at(xy[0], xy[1]), nan=0.5).reshape(h, w, ss * ss).mean(-1)
    def project(pts):                                                 # the truth: the radial warp inverted
        q = np.asarray(pts, float) @ A.T + t - c0
        rho = np.linalg.norm(q, axis=1)
        r = rho.copy()
        for _ in range(30):
            r -= (r * (1 + beta * r ** 2) - rho) / (1 + 3 * beta * r ** 2)
        return c0 + q * (r / np.maximum(rho, 1e-12))[:, None]
    return board, img, project(board.corners_board()[:, :2]), xy.reshape(2, h, w, ss * ss), project


def _warped_charuco(rng):
    """_warped_charuco_with_map without the map: (board, image, true corners, sub-samples' board coordinates)."""
    return _warped_charuco_with_map(rng)[:4]


@pytest.fixture(scope="module")
def warped_fits():
    """On 5 random boards (seeds nothing was developed on), every corner fitted as charuco.py fits it
    first (the edge model in the clean cell, started 0.3 px off the truth in a random direction) and
    then along its lines (charuco_refine.refit_cross), with the board axes and curvatures from the
    true grid: per board (board, image, truth, sub-sample board coordinates, axes, clean fit, cross fit)."""
    from harness.detect.charuco_refine import refit_cross
    from harness.detect.refine import corner_axes
    from harness.detect.subpix import refine_edge_model

    out = []
    for seed in (41, 42, 43, 44, 45):
        rng = np.random.default_rng(seed)
        board, img, truth, xy, project = _warped_charuco_with_map(rng)
        axes = corner_axes(truth.reshape(board.inner[1], board.inner[0], 2))
        e_i, e_j, k_i, k_j = axes
        a = rng.uniform(0, 2 * np.pi, len(truth))
        start = truth + 0.3 * np.stack([np.cos(a), np.sin(a)], -1)
        m = board.margin
        f1, s1, ok1, info = refine_edge_model(img, start, m * e_i, m * e_j, k_i, k_j)
        f2, s2, ok2 = refit_cross(img, np.where(ok1[:, None], f1, np.nan), e_i, e_j, k_i, k_j, m, info["edge_sigma"],
                                  None, 1.0)
        out.append((board, img, truth, xy, axes, (f1, s1, ok1, info), (f2, s2, ok2), project))
    return out


def test_fit_along_the_lines_is_three_times_as_accurate_as_the_clean_cell(warped_fits):
    """Against the truth: the fit along the lines (4 arms of half a square, the markers' pixels left
    out) has 4-5x the edge pixels of the clean cell, so its noise alone should be about half; it is
    also no longer a 12-parameter fit to a few high-leverage pixels. Its RMS error per coordinate is
    at most 0.6x the clean-cell fit's on the same corners (measured on 5 other seeds: 0.25-0.35x,
    0.017-0.029 px against 0.047-0.091 px), no corner is off by more than 0.15 px, and at least 97%
    of the clean-cell fits are refitted (the rest keep their first fit in charuco.py)."""
    e1, e2, n1, n2 = [], [], 0, 0
    for board, img, truth, xy, axes, (f1, s1, ok1, info), (f2, s2, ok2), _ in warped_fits:
        both = ok1 & ok2
        e1.append(f1[both] - truth[both])
        e2.append(f2[both] - truth[both])
        n1 += ok1.sum()
        n2 += both.sum()
    e1, e2 = np.concatenate(e1), np.concatenate(e2)
    rms1, rms2 = np.sqrt(np.mean(e1 ** 2)), np.sqrt(np.mean(e2 ** 2))
    assert n1 >= 120 and n2 >= 0.97 * n1, (n1, n2)
    assert rms2 <= 0.6 * rms1, (rms1, rms2)
    assert np.abs(e2).max() < 0.15, np.abs(e2).max()


def test_sigma_of_the_fit_along_the_lines_is_its_error(warped_fits):
    """A Monte-Carlo check of sigma_px: over the refitted corners (about 300, 600 coordinates) the RMS
    error per coordinate is within 0.8-1.25x the RMS of sigma_px, and so is RMS(err / sigma_px)
    (about 4 standard errors of the ratio; measured on 5 other seeds: 1.05-1.09). The clean-cell fit's
    sigma_px on the same corners fails one or the other (its noise sits on few pixels of high leverage,
    where each squared residual understates it; measured 0.36-1.71 on those seeds)."""
    def ratios(fits):
        e = np.concatenate([f[0][f[2]] - t[f[2]] for f, t in fits])
        s = np.concatenate([f[1][f[2]] for f, t in fits])
        return np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(s ** 2)), np.sqrt(np.mean((e / s[:, None]) ** 2))
    new = ratios([((f2, s2, ok2), truth) for _, _, truth, _, _, _, (f2, s2, ok2), _ in warped_fits])
    both = [(ok1 & ok2) for *_, (f1, s1, ok1, _), (f2, s2, ok2), _ in warped_fits]
    old = ratios([((f1, s1, b), truth) for (_, _, truth, _, _, (f1, s1, _, _), _, _), b in zip(warped_fits, both)])
    assert all(0.8 <= r <= 1.25 for r in new), new
    assert not all(0.8 <= r <= 1.25 for r in old), old


def _on_markers(board, xy):
    """(H, W) bool: a pixel with a sub-sample (board coordinates xy, mm) on a marker; and the
    sub-samples' square coordinates fx, fy (corner (i, j) at (i + 1, j + 1))."""
    fx, fy = xy[0] / board.square_mm + 1.0, xy[1] / board.square_mm + 1.0
    p, q = np.floor(fx).astype(int), np.floor(fy).astype(int)
    inside = (p >= 0) & (p < board.squares[0]) & (q >= 0) & (q < board.squares[1])
    white = inside & (board.marker_ids()[np.clip(q, 0, board.squares[1] - 1), np.clip(p, 0, board.squares[0] - 1)] >= 0)
    a, b = fx - p, fy - q
    lo, hi = board.margin, 1 - board.margin
    return (white & (a >= lo) & (a < hi) & (b >= lo) & (b < hi)).any(-1), fx, fy


def test_decoded_markers_cover_their_pixels(warped_fits):
    """charuco_refine.near_markers from the markers' true corners (OpenCV's object points through the
    drawing's map): every pixel with a sub-sample on a marker lies within a pixel's half-diagonal (and
    0.3 px for the straight sides of a warped marker) of its quadrilateral, and every pixel it flags
    with no reach has its centre on a marker or is next to one that has (cv2.fillPoly takes the
    pixels its outline touches: 13% more on these boards)."""
    from scipy import ndimage

    from harness.detect.charuco_refine import PIXEL_HALF, near_markers

    for board, img, _, xy, *_, project in warped_fits:
        obj = np.asarray(board.cv_board().getObjPoints(), float)[:, :, :2] - board.square_mm   # OpenCV frame -> ours
        quads = project(obj.reshape(-1, 2)).reshape(-1, 4, 2)
        on, _, _ = _on_markers(board, xy)
        assert on.sum() > 100
        assert not (on & ~near_markers(img.shape, quads, PIXEL_HALF + 0.3)).any()
        centre = _on_markers(board, xy.mean(-1, keepdims=True))[0]
        flagged = near_markers(img.shape, quads, 0.0)
        assert (flagged & centre).sum() >= 0.8 * flagged.sum()
        assert not (flagged & ~ndimage.binary_dilation(centre, np.ones((3, 3), bool))).any()


def test_marker_pixels_stay_out_of_the_fit(warped_fits):
    """charuco_refine.marker_side_mask against the board's geometry: within half a square of every
    corner (along its true axes), no pixel the mask keeps has any of its 16 sub-samples inside a
    marker (their board coordinates from the drawing), and the mask keeps the strips beside the two
    lines: every pixel whose centre lies farther from the markers' borders (along the true axes) than
    the edge's reach the mask keeps (EDGE_MARGIN edge widths + SLACK_PX) and 0.5 px more (the mask
    places the corner's neighbourhood with the local affine map, the drawing with the warp)."""
    from harness.detect.charuco_refine import HALF_SQUARE, SLACK_PX, marker_side_mask
    from harness.detect.subpix import EDGE_MARGIN

    for board, img, truth, xy, (e_i, e_j, k_i, k_j), (f1, s1, ok1, info), _, _ in warped_fits:
        cut = marker_side_mask(img.shape, truth, e_i, e_j, board.margin, info["edge_sigma"], k_i, k_j)
        in_marker, fx, fy = _on_markers(board, xy)
        # pixels near a corner: within HALF_SQUARE of it in board coordinates (mean of the sub-samples)
        cx, cy = fx.mean(-1) - 1.0, fy.mean(-1) - 1.0             # in squares, corner (i, j) at (i, j)
        nx = board.inner[0]
        det = np.abs(e_i[:, 0] * e_j[:, 1] - e_i[:, 1] * e_j[:, 0])
        px_s, px_t = det / np.linalg.norm(e_j, axis=1), det / np.linalg.norm(e_i, axis=1)   # px per square, each normal
        reach = EDGE_MARGIN * info["edge_sigma"] + SLACK_PX + 0.5
        kept = 0
        for k in range(board.n_corners):
            j, i = divmod(k, nx)
            ds, dt = np.abs(cx - i), np.abs(cy - j)
            near = np.maximum(ds, dt) <= HALF_SQUARE - 0.05
            assert not (near & ~cut & in_marker).any(), (k, int((near & ~cut & in_marker).sum()))
            clear = near & (((board.margin - ds) * px_s[k] > reach[k]) | ((board.margin - dt) * px_t[k] > reach[k]))
            assert not (clear & cut).any(), (k, int((clear & cut).sum()), int(clear.sum()))
            kept += clear.sum()
        assert kept > 0
