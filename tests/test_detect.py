"""Corner detection (issue 4): real fisheye images, rendered HH boards against truth, bad input.

The rendered check uses harness.render on a scene of this file: pancam_like at 1024 px
(image_scale 0.5), 16 spp, 8 boards whose centres lie within 115 degrees, every board wholly
inside the image circle (asserted; boards cut by its rim: the 32-board scene and the rim scene
below), corners to about 124 degrees. What holds today is asserted hard; the issue's RMS target to
120 degrees is reached with the edge-model refinement (harness.detect.subpix). Its ratio target (no
bin above 1.5x the near-axis bin) was the wrong measure: the outer bins hold less information per
corner (the lens compresses the field radially: cells 20 -> 8 px high, a corner's lines crossing
at 43 instead of 77 degrees), and the detector's own sigma_px grows by 2.1-2.3x over the same bins
(`python -m benchmarks.bench_detect --accuracy` prints both). What was meant is asserted instead:
in every zenith bin the blind RMS lies within 0.7-1.5x the reported sigma_px
(test_errors_match_the_reported_uncertainty_in_every_bin), and sigma_px itself matches the scatter
on an image that is exactly the edge model (tests/test_subpix.py).

Blind detection never reads the truth: the valid-pixel region is measured from each image, and a
data set gives the same corners as its bare images (the rim scene below).
"""
from __future__ import annotations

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
from tests.conftest import REAL_BOARDS, real_paths

REAL_SETS = {  # prefix: (inner corners counted from the images, images, required detections: every
    "Fisheye1_": ((8, 6), 15, 15),      # image shows its whole board, and issue 16 asks for all of them)
    "Fisheye2_": ((8, 6), 16, 16),
    "Fisheye190deg": ((7, 6), 8, 8),
}


def _real_paths(shared, prefix):
    return real_paths(shared, prefix)


@pytest.fixture(scope="module")
def real(real_sets):
    """The real sets detected blind (conftest.real_sets: once per run, shared with test_calib_real)."""
    for prefix, (inner, n, _) in REAL_SETS.items():
        assert REAL_BOARDS[prefix][0] == inner and len(real_sets[prefix][0]) == n
    return real_sets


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


def _hhcal_status(capsys, *argv):
    """`hhcal ARGV` through harness.cli.main in this process (the console script's entry point; a
    process start costs about 1.5 CPU-s of imports, and `python -m harness.cli` itself runs in
    tests/test_data_safety.py): (exit status, stderr). argparse's errors exit through SystemExit; any
    other exception fails the test, as a traceback on stderr did."""
    from harness.cli import main

    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def test_cli_exits_nonzero_when_no_image_has_a_board(tmp_path, capsys):
    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "blank.png"), np.full((120, 160), 90, np.uint8))
    (d / "junk.jpg").write_bytes(b"\xff\xd8\xff garbage")
    out = tmp_path / "c.csv"
    rc, err = _hhcal_status(capsys, "detect", d, "--inner", 9, 6, "--square-mm", 100, "--out", out, "--quiet")
    assert rc == 1 and "no image had a board" in err
    rep = pd.read_csv(tmp_path / "c_images.csv")
    assert len(rep) == 2 and not rep["ok"].any() and rep["reason"].notna().all()


def test_cli_folder_without_board_size_is_a_one_line_error(tmp_path, capsys):
    rc, err = _hhcal_status(capsys, "detect", tmp_path)
    assert rc == 2 and "--inner" in err and len(err.strip().splitlines()) == 1, err


# --- rendered hyper-hemispherical boards against truth ----------------------------------------------

@pytest.fixture(scope="module")
def rendered(render_cache):
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_cached

    out = render_cached(None, _scene(), render_cache, progress=False)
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


@pytest.fixture(scope="module")
def many_boards(render_cache):
    """The accuracy scene's kind with 32 boards (seed 11) at 1024 px: some boards cross the image
    circle's rim. Rendered only (about 20 s)."""
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_cached
    from scenes.scene import load_scene

    d = accuracy_scene(1024)
    d["poses"]["count"], d["seed"] = 32, 11
    return load_dataset(render_cached(None, load_scene(d), render_cache, progress=False))


FINDER_LEAK = """
import json, sys
from harness import detect as D
from harness.dataset import load_dataset
from harness.detect import finder_server
from harness.detect.finders import FINDERS, sb, search, search_fresh

ds = load_dataset(sys.argv[1])
board = D.scene_board(ds.scene)
img8 = [D.to_uint8(D.read_image(p)) for p in ds.image_paths[:20]]
# the finders in the order that showed the leak (issue 19 put the cheap ones before SB at 2x), SB first with
# CALIB_CB_ACCURACY as when it was measured (finders.sb_first resets the generator before that call, which
# would hide the leak in the control)
LEGACY = tuple(("sb", None, sb) if n == "sb" else {f[0]: f for f in FINDERS}[n]
               for n in ("sb", "sb-clahe", "sb-x2", "classic", "classic-x2", "xgrid", "grow"))
for im in img8[:19]:
    search(im, board, LEGACY)               # in this process: OpenCV's state accumulates
polluted = search(img8[19], board, LEGACY)  # control: no isolation, after 19 other images
fresh = search_fresh(img8[19], board, LEGACY)    # this process, OpenCV's generator reset (blind detection's way)
isolated = finder_server.find(img8[19], board)   # a fresh child of the server, same moment
current = search_fresh(img8[19], board)          # blind detection's finders as they are, after the same 19 images
print(json.dumps({"polluted": [polluted[0] is not None, polluted[1]],
                  "current": [current[0] is not None, current[1]],
                  "fresh": [fresh[0] is not None, fresh[1]],
                  "isolated": [isolated[0] is not None, isolated[1]]}))
"""


def test_finders_do_not_depend_on_the_images_searched_before(many_boards):
    """OpenCV's findChessboardCornersSB keeps state between calls in one process (measured with
    opencv 5.1: image 19 of this scene, a fully visible board at 85-134 degrees, is missed when
    images 0-18 were searched before it in the same process and found when searched alone). In a
    fresh interpreter that has searched images 0-18 itself, the same image is searched three times: in
    that process (the control, no isolation: missed, the state leaks), in that process from OpenCV's
    generator reset (finders.search_fresh, blind detection's way: found) and through
    harness.detect.finder_server, a fresh fork of a server that has searched nothing (found)."""
    import json

    p = subprocess.run([sys.executable, "-c", FINDER_LEAK, str(many_boards.path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["isolated"][0], f"isolated search missed the board: {got['isolated'][1]}"
    assert got["fresh"][0], f"the search from the reset generator missed the board: {got['fresh'][1]}"
    assert got["current"][0], f"blind detection's own finders missed the board: {got['current'][1]}"
    assert not got["polluted"][0], ("the control found the board after 19 other images in one process: the state "
                                    "leak no longer reproduces, so this test no longer shows isolation matters")


def _blind_one(ds, pose):
    """Blind detection of one image of a data set, as detect_dataset does it: the valid region
    measured from the image, no truth."""
    img = D.read_image(ds.image_paths[pose])
    return D.detect_blind(img, D.scene_board(ds.scene), D.measure_valid(img))


@pytest.mark.parametrize("pose", [2, 6])
def test_a_board_cut_by_the_image_circle_keeps_its_ids(many_boards, pose):
    """Poses 2 and 6 reach 135.5 and 136.8 degrees: one corner of each lies past the image circle.
    Their visible part spans the whole board, so the ids are fixed (issue 16: a cut board is labelled
    when the visible part fixes the ids): every visible corner found is found with the truth's id
    (within 0.15 px of it), at least 95% of them are found, the one outside is left out and the note
    says so. (Pose 6 was rejected before the X-junction finder; a board whose visible part does not
    fix the ids is rejected in tests/test_xgrid.py and the random suite, tests/test_detect_random.py.)"""
    ds = many_boards
    res = _blind_one(ds, pose)
    t = ds.truth[ds.truth["pose"] == pose].sort_values("corner")
    vis = t["visible"].to_numpy() == 1
    got = np.isfinite(res.uv[:, 0])
    assert res.ok and vis.sum() == 53, (res.reason, vis.sum())
    assert got.sum() >= 0.95 * vis.sum() and not (got & ~vis).any(), res.note
    err = np.hypot(*(res.uv[got] - t[["u", "v"]].to_numpy()[got]).T)
    assert err.max() < 0.15, err.max()
    assert "outside the image" in res.note


# --- blind means blind: a data set is detected exactly as its bare images are --------------------

def rim_scene() -> dict:
    """A small scene with boards at the image circle's rim: pancam_like at 512 px (image_scale 0.25),
    4 boards of 7 x 4 inner corners, 120 mm squares, centres at 95-128 degrees, 0.5-0.9 m (seed 2).
    Measured with this seed: pose 1 crosses the rim (27 of its 28 corners inside) and is found with
    the corners inside; pose 0 lies wholly inside; two boards at 81-133 degrees are not found."""
    return {"seed": 2, "name": "detect_rim", "lens": "pancam_like",
            "board": {"squares": [8, 5], "square_mm": 120.0},
            "poses": {"mode": "uniform", "count": 4, "zenith_deg": [95.0, 128.0], "azimuth_deg": [0.0, 360.0],
                      "distance_mm": [500.0, 900.0], "tilt_deg": [0.0, 30.0]},
            "render": {"spp": 16, "sampler": "stratified", "variant": "llvm_ad_rgb", "image_scale": 0.25}}


@pytest.fixture(scope="module")
def rim_set(render_cache):
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_cached
    from scenes.scene import load_scene

    return load_dataset(render_cached(None, load_scene(rim_scene()), render_cache, progress=False))


def _hhcal(*argv):
    from harness.cli import main

    return main(["detect", *map(str, argv), "--quiet"])


def test_blind_detection_reads_only_the_images_and_the_board(rim_set, tmp_path):
    """`hhcal detect` on the data set and on its bare EXRs in a folder with the board given on the
    command line (no lens.toml, truth.csv, poses.csv or manifest.json there to read) writes
    byte-identical corners tables (ids, positions, sigma_px) and the same per-image reports: the
    data set's result owes nothing to its truth. The scene has a board cut by the image circle's rim
    that is found, its corners past the rim left out, every corner nearest its own true position
    (the truth's ids)."""
    ds = rim_set
    bare = tmp_path / "bare"
    bare.mkdir()
    for p in ds.image_paths:
        shutil.copy(p, bare)
    assert _hhcal(ds.path, "--out", tmp_path / "ds.csv") == 0
    nx, ny = ds.scene.board.inner
    assert _hhcal(bare, "--inner", nx, ny, "--square-mm", ds.scene.board.square_mm, "--out", tmp_path / "bare.csv") == 0
    assert (tmp_path / "ds.csv").read_bytes() == (tmp_path / "bare.csv").read_bytes()
    reports = [pd.read_csv(tmp_path / f"{name}_images.csv").drop(columns="path") for name in ("ds", "bare")]
    pd.testing.assert_frame_equal(reports[0], reports[1])
    corners = pd.read_csv(tmp_path / "ds.csv")
    m = matched(corners, ds.truth)
    cut = [p for p, t in ds.truth.groupby("pose") if 0 < t["visible"].sum() < len(t)]
    found_cut = [p for p in cut if m[m["pose"] == p]["du"].notna().any()]
    assert found_cut, f"no board cut by the rim was found (cut boards: {cut})"
    for pose, g in corners.groupby("pose"):                    # the truth's ids: each corner nearest its own
        t = ds.truth[(ds.truth["pose"] == pose) & ds.truth["visible"].astype(bool)]
        d = np.linalg.norm(g[["u", "v"]].to_numpy()[:, None] - t[["u", "v"]].to_numpy()[None], axis=-1)
        assert np.array_equal(t["corner"].to_numpy()[d.argmin(1)], g["corner"].to_numpy()), pose
    assert set(zip(corners["pose"], corners["corner"])) <= set(zip(m["pose"], m["corner"]))  # none past the rim


def test_measured_valid_region_is_the_lens_image_circle(rim_set):
    """The valid region measured from each image (region.measure_valid, no truth) against the truth
    lens, whose image circle is rho <= rho_max about its centre: every measured pixel's centre lies
    inside that circle (a pixel cut by the rim is left out); the measured region holds every pixel of
    the lens's own mask (image_circle_mask: centre and 8 neighbours inside), and the pixels it adds
    lie within 3 px of the rim; the circle fitted to the region's rim lies within 0.1 px of the lens
    centre, its radius 0.5-2 px inside rho_max (the rim pixels are the last wholly covered ones, and a
    pixel's centre lies half a pixel to one pixel inside the rim where the pixel is wholly inside)."""
    from harness.detect.region import fit_circle, image_circle_mask, measure_valid

    lens = rim_set.lens
    cx, cy = lens.center
    rho_max = lens.rho_max
    lens_mask = image_circle_mask(lens)
    w, h = lens.image_size
    v, u = np.mgrid[0:h, 0:w]
    r = np.hypot(u - cx, v - cy)
    for path in rim_set.image_paths:
        valid = measure_valid(D.read_image(path))
        assert valid is not None
        assert r[valid].max() <= rho_max, (path.name, r[valid].max(), rho_max)
        assert not (lens_mask & ~valid).any(), path.name
        assert r[valid & ~lens_mask].min() >= rho_max - 3.0
        fx, fy, fr, rms = fit_circle(valid)
        assert np.hypot(fx - cx, fy - cy) < 0.1 and rho_max - 2.0 <= fr <= rho_max - 0.5, (path.name, fx, fy, fr)


def test_valid_region_options_and_their_mistakes(tmp_path, rim_set, capsys):
    """--circle gives the disc's pixels (as image_circle_mask makes a lens's: the same pixels for a
    lens whose image circle is that disc); --mask reads nonzero as valid; the mistakes (both given,
    a radius that is not positive, a mask of another size, seeded mode with either) are one-line
    errors with exit status 2 and nothing written."""
    from harness.detect.region import image_circle_mask, region_rule

    lens = rim_set.lens
    img = D.read_image(rim_set.image_paths[0])
    disc = region_rule(circle=(*lens.center, lens.rho_max))(img)
    assert np.array_equal(disc, image_circle_mask(lens))
    png = tmp_path / "mask.png"
    cv2.imwrite(str(png), np.where(disc, 255, 0).astype(np.uint8))
    assert np.array_equal(region_rule(mask=png)(img), disc)

    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "blank.png"), np.full((120, 160), 90, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((10, 10), 255, np.uint8))
    board = ["--inner", "9", "6", "--square-mm", "100"]
    for extra in (["--mask", png, "--circle", "1", "1", "5"], ["--circle", "80", "60", "0"], ["--mask", small],
                  ["--mask", tmp_path / "missing.png"]):
        out = tmp_path / "c.csv"
        capsys.readouterr()
        assert _hhcal(d, *board, *extra, "--out", out) == 2, extra
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and not out.exists(), (extra, err)
    assert _hhcal(rim_set.path, "--mode", "seeded", "--circle", "1", "1", "5", "--out", tmp_path / "s.csv") == 2
    err = capsys.readouterr().err
    assert "seeded" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "s.csv").exists(), err


@pytest.mark.parametrize("cut", ["row", "column", "corner", "none"])
def test_a_grid_whose_found_corners_do_not_span_the_board_is_rejected(cut):
    """blind.check_span: a finder's whole grid of which a row or a column lies past the rim, or is
    no corner (the edge model fits none of it), leaves a block that may be the board turned by 90
    degrees (the random suite's seed 8, pose 4: 25 wrong ids before this check). Missing a whole
    row or column: rejected as partial; a single corner or none missing: kept."""
    from harness.detect.blind import check_span
    from harness.detect.images import ImageError
    from scenes.board import Board

    board = Board((6, 7), 50.0)                 # 5 x 6 inner corners: grids are (6, 5)
    absent = np.zeros((6, 5), bool)
    if cut == "row":
        absent[-1] = True
    elif cut == "column":
        absent[:, 0] = True
    elif cut == "corner":
        absent[0, 0] = True
    if cut in ("row", "column"):
        with pytest.raises(ImageError, match="partial board"):
            check_span(absent, board)
    else:
        check_span(absent, board)
