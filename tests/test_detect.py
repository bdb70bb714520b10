"""Corner detection (issue 4): real fisheye images, rendered HH boards against truth, bad input.

The rendered check uses harness.render on a scene of this file: pancam_like at 1024 px
(image_scale 0.5), 16 spp, 8 boards whose centres lie within 115 degrees, every board wholly
inside the image circle (asserted; boards cut by its rim: the 32-board scene below), corners to
about 124 degrees. What holds today is asserted hard; the issue's RMS target to 120 degrees is
reached with the edge-model refinement (harness.detect.subpix); its ratio target (no bin above 1.5x the
near-axis bin) is not, and is an xfail(strict) test, so it turns red the day it passes: 1.58x at
1024 px and 1.68x at 2048 px on this 8-board scene, 2.50x and 2.56x on 32 boards (`python -m
benchmarks.bench_detect --accuracy --boards 32 --seed 11`), where the near-axis bin is better
sampled. The errors follow the information in the pixels: the detector's own sigma_px grows
by 2.1-2.3x over the same bins (the lens compresses the field radially: cells 20 -> 8 px high,
a corner's lines crossing at 43 instead of 77 degrees; bench_detect --accuracy prints both).
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pandas as pd
import pytest

from harness import detect as D
from benchmarks.bench_detect import accuracy_scene
from harness.detect.report import matched, zenith_report

REAL_SETS = {  # prefix: (inner corners counted from the images, images, required detections)
    "Fisheye1_": ((8, 6), 15, 12),
    "Fisheye2_": ((8, 6), 16, 12),
    "Fisheye190deg": ((7, 6), 8, 6),
}

def _real_paths(shared, prefix):
    d = shared / "data" / "ocamcalib"
    paths = sorted(d.glob(f"{prefix}*.jpg"), key=lambda p: int(re.findall(r"(\d+)\.jpg$", p.name)[0]))
    assert paths, f"no {prefix} images in {d}"
    return paths


@pytest.fixture(scope="module")
def real(shared):
    out = {}
    for prefix, (inner, n, _) in REAL_SETS.items():
        paths = _real_paths(shared, prefix)
        assert len(paths) == n
        out[prefix] = (paths,) + D.detect_images(paths, inner=inner, square_mm=30.0)
    return out


@pytest.mark.parametrize("prefix", list(REAL_SETS))
def test_real_images_board_found(real, prefix):
    (nx, ny), n, need = REAL_SETS[prefix]
    _, corners, report = real[prefix]
    assert report["ok"].sum() >= need, report[~report["ok"]][["path", "reason"]].to_string()
    # corners the edge model cannot fit, or fits with an outlying sigma (squares cut by the paper's
    # edge in Fisheye190deg), are dropped: a found board keeps >= 90% of them (measured 39-42 of 42)
    assert (report.loc[report["ok"], "n_corners"] >= 0.9 * nx * ny).all(), report.to_string()
    assert set(corners["corner"]) == set(range(nx * ny))


@pytest.mark.parametrize("prefix", list(REAL_SETS))
def test_real_images_ids_follow_the_board_frame(real, prefix):
    """Checked here independently of the detector's code: every cell has the board's handedness
    (cross(dP/di, dP/dj) > 0: no mirrored ids), and the squares between detected corners follow the
    board's colours, square (a, b) black iff a + b even: the square diagonally after corner 0 (1, 1)
    and its diagonal neighbours are dark, darker than the squares beside them (>= 90 % of squares)."""
    (nx, ny), _, _ = REAL_SETS[prefix]
    paths, corners, report = real[prefix]
    for pose, g in corners.groupby("pose"):
        grid = np.full((ny * nx, 2), np.nan)
        grid[g["corner"].to_numpy()] = g[["u", "v"]].to_numpy()
        grid = grid.reshape(ny, nx, 2)
        di, dj = grid[:-1, 1:] - grid[:-1, :-1], grid[1:, :-1] - grid[:-1, :-1]
        cross = di[..., 0] * dj[..., 1] - di[..., 1] * dj[..., 0]
        assert np.all(cross[np.isfinite(cross)] > 0), f"{paths[pose].name}: mirrored ids"
        img = D.read_image(paths[pose])
        centres = 0.25 * (grid[:-1, :-1] + grid[:-1, 1:] + grid[1:, :-1] + grid[1:, 1:])
        val = np.array([[cv2.getRectSubPix(img, (3, 3), tuple(map(float, c))).mean() if np.isfinite(c).all()
                         else np.nan for c in row] for row in centres])
        b, a = np.mgrid[1:ny, 1:nx]
        dark = (a + b) % 2 == 0
        right = np.zeros_like(dark)                  # compare each square with its right-hand neighbour
        right[:, :-1] = np.where(dark[:, :-1], val[:, :-1] < val[:, 1:], val[:, :-1] > val[:, 1:])
        down = np.where(dark[:-1], val[:-1] < val[1:], val[:-1] > val[1:])
        have_r = np.isfinite(val[:, :-1]) & np.isfinite(val[:, 1:])
        have_d = np.isfinite(val[:-1]) & np.isfinite(val[1:])
        agree = (right[:, :-1][have_r].sum() + down[have_d].sum()) / (have_r.sum() + have_d.sum())
        assert agree >= 0.9, f"{paths[pose].name}: square colours fit the ids for only {agree:.0%}"


def test_asymmetric_real_board_ids_do_not_depend_on_image_rotation(real):
    """A half-turn of the image must not swap ids: detect the 190-degree set rotated by 180 degrees
    and map back; every corner id lands where it was."""
    paths, corners, report = real["Fisheye190deg"]
    pose = int(report[report["ok"]]["pose"].iloc[0])
    img = D.read_image(paths[pose])
    res = D.detect_blind(np.ascontiguousarray(img[::-1, ::-1]), D.board_from_inner((7, 6), 30.0))
    assert res.ok, res.reason
    h, w = img.shape
    back = np.stack([w - 1 - res.uv[:, 0], h - 1 - res.uv[:, 1]], -1)
    orig = corners[corners["pose"] == pose].sort_values("corner")[["u", "v"]].to_numpy()
    assert np.max(np.linalg.norm(back - orig, axis=-1)) < 0.5


def test_mirrored_image_keeps_handedness(real):
    """A mirrored image is a different board frame: the detector must still hand out ids whose frame
    has the board's handedness (it mirrors i), never a left-handed labelling."""
    paths, _, _ = real["Fisheye190deg"]
    img = np.ascontiguousarray(D.read_image(paths[0])[:, ::-1])
    res = D.detect_blind(img, D.board_from_inner((7, 6), 30.0))
    assert res.ok, res.reason
    assert np.all(D.grid_handedness(res.uv.reshape(6, 7, 2)) == D.HANDEDNESS)


def test_wrong_board_size_is_not_found_or_rejected(shared):
    """A grid that does not match the given board never yields a full-size detection with junk ids:
    9 x 6 inner corners asked of the 7 x 6 board of the 190-degree set."""
    paths = _real_paths(shared, "Fisheye190deg")[:3]
    corners, report = D.detect_images(paths, inner=(9, 6), square_mm=30.0)
    assert not report["ok"].any() and len(corners) == 0
    assert report["reason"].str.len().gt(0).all()


# --- bad input ----------------------------------------------------------------------------------

def test_bad_files_get_reasons_and_the_run_goes_on(tmp_path, shared):
    good = _real_paths(shared, "Fisheye2_")[0]
    shutil.copy(good, tmp_path / "a_good.jpg")
    (tmp_path / "b_text.png").write_text("not an image")
    cv2.imwrite(str(tmp_path / "c_blank.png"), np.full((240, 320), 128, np.uint8))
    data = good.read_bytes()
    (tmp_path / "d_truncated.jpg").write_bytes(data[: len(data) // 20])
    _write_truncated_exr(tmp_path / "e_truncated.exr")
    paths = sorted(tmp_path.iterdir())
    corners, report = D.detect_images(paths, inner=(8, 6), square_mm=117.0)
    r = report.set_index(report["path"].map(lambda p: p.rsplit("/", 1)[-1]))
    assert r.loc["a_good.jpg", "ok"] and r.loc["a_good.jpg", "n_corners"] == 48
    for name in ("b_text.png", "c_blank.png", "d_truncated.jpg", "e_truncated.exr"):
        assert not r.loc[name, "ok"] and r.loc[name, "reason"], name
    assert "no board" in r.loc["c_blank.png", "reason"]
    assert set(corners["pose"]) == {int(r.loc["a_good.jpg", "pose"])}


def _write_truncated_exr(path):
    import OpenEXR

    full = path.with_name("full.exr.tmp")
    img = np.random.default_rng(0).uniform(0, 1, (64, 64)).astype(np.float32)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Y": img}) as f:
        f.write(str(full))
    data = full.read_bytes()
    full.unlink()
    path.write_bytes(data[: len(data) // 2])


def test_cli_exits_nonzero_when_no_image_has_a_board(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "blank.png"), np.full((120, 160), 90, np.uint8))
    (d / "junk.jpg").write_bytes(b"\xff\xd8\xff garbage")
    out = tmp_path / "c.csv"
    p = subprocess.run([sys.executable, "-m", "harness.cli", "detect", str(d), "--inner", "9", "6",
                        "--square-mm", "100", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert p.returncode == 1 and "no image had a board" in p.stderr
    rep = pd.read_csv(tmp_path / "c_images.csv")
    assert len(rep) == 2 and not rep["ok"].any() and rep["reason"].notna().all()


def test_cli_folder_without_board_size_is_a_one_line_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "harness.cli", "detect", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 2 and "--inner" in p.stderr and "Traceback" not in p.stderr


# --- rendered hyper-hemispherical boards against truth ----------------------------------------------

@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_dataset

    out = render_dataset(None, _scene(), tmp_path_factory.mktemp("detect_ds"), progress=False)
    ds = load_dataset(out)
    blind, blind_rep = D.detect_dataset(out, mode="blind")
    seeded, _ = D.detect_dataset(out, mode="seeded", seed_offset_px=0.5, seed=3)
    return ds, blind, blind_rep, seeded


def _scene():
    from scenes.scene import load_scene

    return load_scene(accuracy_scene(1024))


def test_scene_boards_are_wholly_visible(rendered):
    ds, _, _, _ = rendered
    assert ds.truth["visible"].astype(bool).all()
    assert ds.truth["zenith_deg"].max() > 115


def test_blind_ids_match_truth(rendered):
    """Every blind detection carries the truth's ids: each corner within 0.5 px of its own truth."""
    ds, blind, rep, _ = rendered
    m = matched(blind, ds.truth).dropna(subset=["du"])
    assert len(m) > 0.6 * len(ds.truth)
    err = np.hypot(m["du"], m["dv"])
    assert err.max() < 0.5, m.loc[err.idxmax()].to_dict()


def test_blind_finds_the_visible_corners_to_120_degrees(rendered):
    ds, blind, _, _ = rendered
    zr = zenith_report(blind, ds.truth)
    upto = zr[zr["zenith_hi"] <= 120]
    assert upto["detected"].sum() >= 0.95 * upto["visible"].sum(), upto.to_string()


def test_blind_accuracy_to_100_degrees(rendered):
    """Up to 100 degrees: RMS per coordinate <= 0.08 px in every bin, and up to 90 degrees no bin
    above 1.5x the near-axis bin (the first bin with at least 20 corners)."""
    ds, blind, _, _ = rendered
    zr = zenith_report(blind, ds.truth)
    assert (zr[zr["zenith_hi"] <= 100]["rms_coord"] <= 0.08).all(), zr.to_string()
    ref = zr[zr["visible"] >= 20]["rms_coord"].iloc[0]
    assert (zr[zr["zenith_hi"] <= 90]["rms_coord"] <= 1.5 * ref).all(), zr.to_string()


def test_seeded_accuracy_to_120_degrees(rendered):
    """Seeded from 0.5 px offsets (the refinement alone): all visible corners kept, RMS per
    coordinate <= 0.05 px in every bin to 120 degrees (measured with the edge model 0.012-0.020
    to 100 degrees, 0.025 at 100-110 and 0.029 at 110-120 degrees; cornerSubPix alone: 0.04-0.07,
    0.08 and 0.10)."""
    ds, _, _, seeded = rendered
    zr = zenith_report(seeded, ds.truth)
    upto = zr[zr["zenith_hi"] <= 120]
    assert (upto["rate"] == 1.0).all(), upto.to_string()
    assert (upto["rms_coord"] <= 0.05).all(), upto.to_string()


def test_uncertainty_orders_the_errors(rendered):
    """sigma_px is larger where the errors are larger (high zenith): the median error of the
    corners with the largest quarter of sigma exceeds that of the smallest quarter."""
    ds, blind, _, _ = rendered
    m = matched(blind, ds.truth).dropna(subset=["du"])
    err = np.hypot(m["du"], m["dv"])
    lo, hi = m["sigma_px"].quantile([0.25, 0.75])
    assert err[m["sigma_px"] >= hi].median() > err[m["sigma_px"] <= lo].median()


def test_errors_match_the_reported_uncertainty_in_every_bin(rendered):
    """The detector is at the noise of its pixels in every zenith bin, the outer field included:
    blind RMS per coordinate within 0.7-1.5x the median reported sigma_px in every bin of at least
    20 corners to 120 degrees (measured 0.87-1.27). So the growth of the error with zenith is the
    images' (less information per corner where the lens compresses the board), not a bias of the
    detector that grows there (cornerSubPix alone keeps 0.1-0.3 px errors on acute outer corners even
    at 256 spp: a bias, see harness/detect/subpix.py)."""
    ds, blind, _, _ = rendered
    zr = zenith_report(blind, ds.truth)
    sel = zr[(zr["zenith_hi"] <= 120) & (zr["visible"] >= 20)]
    ratio = sel["rms_coord"] / sel["sigma_median"]
    assert ratio.between(0.7, 1.5).all(), sel.assign(ratio=ratio).to_string()


def test_issue_target_blind_rms_to_120_degrees(rendered):
    """The issue's absolute target: blind RMS per coordinate <= 0.08 px in every bin to 120 degrees
    (measured with the edge model: 0.012-0.020 px to 100 degrees, 0.027 at 100-110, 0.030 at
    110-120; cornerSubPix alone gave 0.082 and 0.098 there)."""
    ds, blind, _, _ = rendered
    zr = zenith_report(blind, ds.truth)
    upto = zr[zr["zenith_hi"] <= 120]
    assert (upto["rms_coord"] <= 0.08).all(), upto.to_string()


@pytest.mark.xfail(strict=True, reason="issue 4 ratio target not reached at 16 spp: every bin is at the noise "
                   "of its pixels (RMS tracks the reported sigma_px), and the radially compressed outer field holds "
                   "less information per corner: 110-120 deg is 1.58x the near-axis bin at 1024 px (0.030 vs "
                   "0.019 px) and 1.68x at 2048 px here, 2.50x and 2.56x on 32 boards")
def test_issue_target_blind_rms_ratio_to_120_degrees(rendered):
    ds, blind, _, _ = rendered
    zr = zenith_report(blind, ds.truth)
    upto = zr[zr["zenith_hi"] <= 120]
    ref = zr[zr["visible"] >= 20]["rms_coord"].iloc[0]
    assert (upto["rms_coord"] <= 1.5 * ref).all()


@pytest.fixture(scope="module")
def many_boards(tmp_path_factory):
    """The accuracy scene's kind with 32 boards (seed 11) at 1024 px: some boards cross the image
    circle's rim. Rendered only (about 20 s)."""
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_dataset
    from scenes.scene import load_scene

    d = accuracy_scene(1024)
    d["poses"]["count"], d["seed"] = 32, 11
    return load_dataset(render_dataset(None, load_scene(d), tmp_path_factory.mktemp("many_ds"), progress=False))


def test_finders_do_not_depend_on_the_images_searched_before(many_boards):
    """OpenCV's findChessboardCornersSB keeps state between calls in one process (measured with
    opencv 5.1: image 19 of this scene, a fully visible board at 85-134 degrees, is missed when
    images 0-18 were searched before it in the same process and found when searched alone). With the
    finders run in a fresh process per image (harness.detect.finder_server) the result is the same either
    way, and the board is found."""
    from harness.detect import finder_server

    ds = many_boards
    board = D.scene_board(ds.scene)
    paths = list(ds.image_paths)
    for p in paths[:19]:
        D.find_grid(D.to_uint8(D.read_image(p)), board)
    after = D.find_grid(D.to_uint8(D.read_image(paths[19])), board)
    alone = finder_server.find(D.to_uint8(D.read_image(paths[19])), board)   # a process of its own
    assert alone[0] is not None, alone[1]
    assert after[1] == alone[1], f"after 19 other images: {after[1]}; alone: {alone[1]}"
    np.testing.assert_array_equal(after[0], alone[0])


def _blind_one(ds, pose):
    board = D.scene_board(ds.scene)
    return D.detect_blind(D.read_image(ds.image_paths[pose]), board, D.image_circle_mask(ds.lens))


def test_a_board_cut_by_the_image_circle_keeps_its_ids(many_boards):
    """Pose 2 reaches 135.5 degrees: one corner lies past the image circle. Its visible part spans
    the whole board, so the ids are fixed: every visible corner is found with the truth's id (within
    0.15 px of it), the one outside is left out and the note says so."""
    ds = many_boards
    res = _blind_one(ds, 2)
    t = ds.truth[ds.truth["pose"] == 2].sort_values("corner")
    vis = t["visible"].to_numpy() == 1
    got = np.isfinite(res.uv[:, 0])
    assert res.ok and vis.sum() == 53, (res.reason, vis.sum())
    assert got.sum() >= 0.95 * vis.sum() and not (got & ~vis).any(), res.note
    err = np.hypot(*(res.uv[got] - t[["u", "v"]].to_numpy()[got]).T)
    assert err.max() < 0.15, err.max()
    assert "outside the image" in res.note


def test_a_partial_board_is_rejected_with_its_reason(many_boards):
    """Pose 6 crosses the rim at 136.8 degrees; its grid cannot be labelled to the board's span:
    rejected, with a reason that says what was found, never silently given wrong ids."""
    res = _blind_one(many_boards, 6)
    assert not res.ok
    assert "partial board" in res.reason or "ambiguous" in res.reason, res.reason
