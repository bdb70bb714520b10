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
    d["poses"].update(count=2, distance_mm=[400.0, 600.0], zenith_deg=[0.0, 90.0])
    sc = load_scene(d)
    poses = hr.generate_poses(sc, lens)
    rnd = hr.BoardRenderer(lens, sc)
    for k in range(2):
        row = poses.iloc[k]
        R = rodrigues_to_matrix(row[["rx", "ry", "rz"]].to_numpy(float))
        t = row[["tx", "ty", "tz"]].to_numpy(float)
        img = rnd.render(R, t, hr.pose_seed(sc.seed, k))
        ref = render_reference(lens, sc.board, R, t, 16, sc.render["background"])
        plain = render_reference(lens, Board(sc.board.squares, sc.board.square_mm), R, t, 16, sc.render["background"])
        assert np.mean(np.abs(ref - plain)) > 5e-3, "the markers must be in the picture"
        assert np.mean(np.abs(img - ref)) < 1e-4
