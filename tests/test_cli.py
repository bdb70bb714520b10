"""The command line end to end (SPEC 8, README "The stages, each on its own"): every subcommand and
its options, on one tiny rendered data set (pancam_like at 256 px, 6 poses, 4 spp) shared by the module.

The commands run through harness.cli.main, the installed `hhcal` console script's entry point, in this
process with its file descriptors 1 and 2 captured (so whatever a library prints there is seen as a
subprocess's stdout and stderr would be), in the folder the command is given, an uncaught exception
counted as Python's exit status 1 with its traceback on stderr: each command's exit status, output
and files are what the console script gives. A process start costs about 1.5 CPU-s (imports) and
showed nothing more, so only the console script's own part runs in subprocesses: a success with its
stdout (test_lens_scales_and_writes_as_spec_3_says), one bad input (bad_runs: SUBPROCESS_CASES) and
argparse's errors (test_a_bad_option_is_exit_2_and_writes_nothing).

Success: exit 0 and the files and keys promised, checked against independent computations (the
residuals file recomputed from the written lens and poses with cv2.Rodrigues, n_params counted from
the SPEC 2 parameter lists, the lens scaling re-derived from SPEC 3). Bad input: exit 2, one line on
stderr, nothing written.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import tomllib
import traceback
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from tests.conftest import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]

HHCAL = Path(sys.executable).with_name("hhcal")
SIZE = (256, 256)
TINY_SCENE = """\
seed = 3
name = "cli_tiny"
lens = "pancam_like"

[board]
squares = [10, 7]
square_mm = 100.0

[poses]
mode = "uniform"
count = 6
zenith_deg = [0.0, 110.0]
azimuth_deg = [0.0, 360.0]
distance_mm = [500.0, 800.0]
tilt_deg = [0.0, 30.0]

[render]
spp = 4
"""


PINHOLE_LENS = """\
model = "pinhole"
name = "cli_pinhole"
image_size = [320, 240]
center = [160.3, 119.6]
max_zenith_deg = 40.0

[pinhole]
fx = 300.0
fy = 298.0
dist = [-0.2, 0.05, 0.0003, -0.0002, 0.0]
"""
PINHOLE_SCENE = TINY_SCENE.replace('name = "cli_tiny"', 'name = "cli_pinhole"').replace(
    'zenith_deg = [0.0, 110.0]', 'zenith_deg = [0.0, 15.0]').replace(
    'distance_mm = [500.0, 800.0]', 'distance_mm = [1600.0, 2400.0]').replace('count = 6', 'count = 5')


def hhcal_process(*args, cwd=None, check=True):
    """Run `hhcal ARGS` through the installed console script in a subprocess; (returncode, stdout,
    stderr, wall seconds)."""
    if not HHCAL.is_file():
        pytest.fail(f"console script not installed at {HHCAL} (pip install -e .)")
    t0 = time.perf_counter()
    p = subprocess.run([str(HHCAL), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    if check and p.returncode != 0:
        pytest.fail(f"hhcal {' '.join(map(str, args))} exited {p.returncode}:\n{p.stderr[-3000:]}")
    return p.returncode, p.stdout, p.stderr, wall


@contextlib.contextmanager
def _fds_captured():
    """File descriptors 1 and 2 (and sys.stdout, sys.stderr on them) into two files; yields a dict
    that holds their text ("out", "err") once the block ends."""
    got = {}
    sys.stdout.flush()
    sys.stderr.flush()
    saved, streams = (os.dup(1), os.dup(2)), (sys.stdout, sys.stderr)
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        os.dup2(fo.fileno(), 1)
        os.dup2(fe.fileno(), 2)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        try:
            yield got
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            sys.stdout, sys.stderr = streams
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            for key, f in (("out", fo), ("err", fe)):
                f.seek(0)
                got[key] = f.read().decode(errors="replace")


def hhcal(*args, cwd=None, check=True):
    """Run `hhcal ARGS` as the console script does (sys.exit(harness.cli.main(ARGS))), in this process,
    in folder cwd; (returncode, stdout, stderr, wall seconds), an uncaught exception being exit status 1
    with its traceback on stderr, as Python's."""
    from harness.cli import main

    here = os.getcwd()
    t0 = time.perf_counter()
    with _fds_captured() as got:
        try:
            if cwd is not None:
                os.chdir(cwd)
            rc = main([str(a) for a in args])
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if not isinstance(exc.code, (int, type(None))):
                print(exc.code, file=sys.stderr)
        except Exception:                       # noqa: BLE001 - what the process would print and exit with
            traceback.print_exc()
            rc = 1
        finally:
            os.chdir(here)
    wall = time.perf_counter() - t0
    if check and rc != 0:
        pytest.fail(f"hhcal {' '.join(map(str, args))} exited {rc}:\n{got['err'][-3000:]}")
    return rc, got["out"], got["err"], wall


def hhcal_many(jobs):
    """Run [(args, cwd)] one after the other: [(returncode, stdout, stderr, wall seconds)]."""
    return [hhcal(*args, cwd=cwd, check=False) for args, cwd in jobs]


def listing(d: Path) -> dict:
    return {p.relative_to(d): p.stat().st_mtime_ns for p in d.rglob("*")}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "tiny.toml").write_text(TINY_SCENE)
    return d


@pytest.fixture(scope="module")
def dataset(work):
    hhcal("render", "--lens", "pancam_like@0.125", "--scene", work / "tiny.toml", "--out", work / "ds", "--quiet")
    return work / "ds"


@pytest.fixture(scope="module")
def blind(work, dataset):
    out = work / "blind.csv"
    hhcal("detect", dataset, "--mode", "blind", "--out", out, "--quiet")
    return out


CALIBRATIONS = {       # name: (extra arguments, intrinsics the fit frees, counted from SPEC 2)
    # ocam order N: cx, cy, c, d, a0, a2..aN (a1 = 0; e = 0 is the gauge): N + 4
    "ocam": ([], 4 + 4),
    "ocam_order5": (["--model", "ocam", "--order", "5"], 5 + 4),
    # + the printed board's Y scale and shear, shared by all views
    "ocam_board_affine": (["--model", "ocam", "--board-affine"], 4 + 4 + 2),
    # ame order N: ocam's N + 4, + b2, c2, h3, h4, + the searched rho_s (z_a = 0 is the gauge)
    "ame": ([], 4 + 4 + 4 + 1),
    # rho_s given (--rho-s): not searched, so one intrinsic fewer; --no-nested: no F-test
    "ame_fixed_rho_s": (["--model", "ame", "--rho-s", "52", "--no-nested"], 4 + 4 + 4),
    # the other options of the command (robust loss, centre at the image centre, iteration cap)
    "ocam_options": (["--model", "ocam", "--loss", "huber", "--f-scale", "0.5", "--no-center-search",
                      "--max-iter", "100"], 4 + 4),
    # kb: fx, fy, cx, cy, k1..k4
    "kb": ([], 8),
    # pinhole: fx, fy, cx, cy, k1, k2, p1, p2, k3
    "pinhole": ([], 9),
}


@pytest.fixture(scope="module")
def pinhole_corners(work):
    """Pinhole (Brown-Conrady, Z > 0 only, SPEC 2.4) gets a data set of its own: a pinhole lens, boards
    within 15 deg of the axis (a fisheye field is not what it models)."""
    (work / "pinhole.toml").write_text(PINHOLE_LENS)
    (work / "pinhole_scene.toml").write_text(PINHOLE_SCENE)
    hhcal("render", "--lens", work / "pinhole.toml", "--scene", work / "pinhole_scene.toml", "--out", work / "ds_pinhole",
          "--quiet")
    out = work / "pinhole_corners.csv"
    hhcal("detect", work / "ds_pinhole", "--out", out, "--quiet")
    return out


@pytest.fixture(scope="module")
def calibrations(work, blind, pinhole_corners):
    """Every calibrate run: name -> (result toml, wall seconds of the command, corners table)."""
    jobs, out = [], {}
    for name, (extra, _) in CALIBRATIONS.items():
        corners = pinhole_corners if name == "pinhole" else blind
        toml = work / f"r_{name}.toml"
        size = (320, 240) if name == "pinhole" else SIZE
        jobs.append(["calibrate", corners, *(extra or ["--model", name]), "--image-size", *size, "--out", toml, "--quiet"])
        out[name] = (toml, corners)
    for (name, (toml, corners)), (rc, stdout, stderr, wall) in zip(out.items(), hhcal_many([(j, None) for j in jobs])):
        assert rc == 0, f"hhcal calibrate ({name}) exited {rc}: {stderr[-2000:]}"
        assert str(toml) in stdout
        out[name] = (toml, wall, corners)
    return out


# --- lens -------------------------------------------------------------------------------------------

def test_lens_scales_and_writes_as_spec_3_says(work):
    out = work / "lens_scaled.toml"
    _, stdout, _, _ = hhcal_process("lens", "pancam_like", "--scale", "0.125", "--out", out)   # the console script
    assert "ame" in stdout and "256x256" in stdout and f"wrote {out}" in stdout
    base = tomllib.loads((ROOT / "lens_models" / "data" / "pancam_like.toml").read_text())   # the shipped file
    d = tomllib.loads(out.read_text())
    s = 0.125
    # SPEC 3: a_i -> a_i s^(1-i), rho_s -> s rho_s, h3 / s^2, h4 / s^3, b2, c2 / s^2, size x s, c -> (c + 0.5) s - 0.5
    assert d["image_size"] == [round(x * s) for x in base["image_size"]]
    np.testing.assert_allclose(d["center"], (np.array(base["center"]) + 0.5) * s - 0.5, rtol=1e-12)
    np.testing.assert_allclose(d["poly"], [a * s ** (1 - i) for i, a in enumerate(base["poly"])], rtol=1e-12)
    np.testing.assert_allclose(d["ame"]["rho_s"], s * base["ame"]["rho_s"], rtol=1e-12)
    h3, h4 = base["ame"]["hh"]
    np.testing.assert_allclose(d["ame"]["hh"], [h3 / s ** 2, h4 / s ** 3], rtol=1e-12)
    np.testing.assert_allclose([d["ame"]["b2"], d["ame"]["c2"]], [base["ame"]["b2"] / s ** 2, base["ame"]["c2"] / s ** 2],
                               rtol=1e-12)
    # the built-in spec name@scale is the same lens
    again = work / "lens_at.toml"
    hhcal("lens", "pancam_like@0.125", "--out", again)
    assert {k: v for k, v in tomllib.loads(again.read_text()).items() if k != "name"} == \
        {k: v for k, v in d.items() if k != "name"}


def test_lens_converts_ocamcalib_both_ways(work, shared):
    src = shared / "data" / "ocamcalib" / "calib_results.txt"
    toml, txt, back = work / "ocam.toml", work / "ocam_out.txt", work / "ocam_back.toml"
    hhcal("lens", src, "--out", toml)
    hhcal("lens", toml, "--out", txt)
    hhcal("lens", txt, "--out", back)
    a, b = tomllib.loads(toml.read_text()), tomllib.loads(back.read_text())
    assert a["model"] == b["model"] == "ocam" and a["image_size"] == b["image_size"] == [748, 480]
    for key in ("center", "affine", "poly"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-9, atol=1e-12)
    # SPEC 3: OCamCalib's 0-based (row, column) centre becomes (cx, cy) = (column, row)
    rows = [ln.split() for ln in src.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    nums = [list(map(float, r)) for r in rows if all(_is_number(x) for x in r)]
    row_col = next(r for r in nums if len(r) == 2 and 100 < r[0] < 480 and 100 < r[1] < 748)
    np.testing.assert_allclose(a["center"], [row_col[1], row_col[0]], rtol=1e-12)


def _is_number(x: str) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return False


# --- render and detect --------------------------------------------------------------------------

def test_render_writes_the_spec_5_data_set_and_a_rerun_is_a_no_op(work, dataset):
    for f in ("lens.toml", "scene.toml", "poses.csv", "truth.csv", "manifest.json"):
        assert (dataset / f).is_file(), f
    for k in range(6):
        assert (dataset / "images" / f"pose_{k:03d}.exr").is_file() and (dataset / "images" / f"pose_{k:03d}.png").is_file()
    lens = tomllib.loads((dataset / "lens.toml").read_text())
    assert lens["image_size"] == list(SIZE) and lens["model"] == "ame"
    man = json.loads((dataset / "manifest.json").read_text())
    assert man["poses"] == 6 and man["spp"] == 4 and set(man["files"]) >= {"truth.csv", "images/pose_005.exr"}
    truth = pd.read_csv(dataset / "truth.csv")
    assert list(truth.columns[:9]) == ["pose", "corner", "X", "Y", "Z", "u", "v", "zenith_deg", "rho_px"]
    assert len(truth) == 6 * 54 and len(pd.read_csv(dataset / "poses.csv")) == 6
    before = listing(dataset)
    hhcal("render", "--lens", "pancam_like@0.125", "--scene", work / "tiny.toml", "--out", dataset, "--quiet")
    assert listing(dataset) == before
    # --force renders again: the same bytes (the manifest's hashes), written anew
    hhcal("render", "--lens", "pancam_like@0.125", "--scene", work / "tiny.toml", "--out", dataset, "--quiet", "--force")
    again = json.loads((dataset / "manifest.json").read_text())
    assert again["files"] == man["files"]
    assert (dataset / "images" / "pose_000.exr").stat().st_mtime_ns != before[Path("images/pose_000.exr")]


def test_detect_blind_writes_corners_and_a_reason_per_image(blind):
    c = pd.read_csv(blind)
    assert list(c.columns[:7]) == ["pose", "corner", "X", "Y", "Z", "u", "v"]
    assert {"detector", "sigma_px"} <= set(c.columns)
    report = pd.read_csv(blind.with_name("blind_images.csv"))
    assert len(report) == 6 and report["ok"].sum() >= 3
    bad = report[~report["ok"].astype(bool)]
    assert bad["reason"].fillna("").str.len().gt(0).all(), "every image without a board has a reason"


def test_detect_a_folder_of_images_with_inner_and_square_mm(work, dataset, blind):
    """The data set's images alone, in a bare folder, board given on the command line (issue 14 part 1:
    blind detection knows only the images, so it finds the same corners)."""
    import shutil

    bare = work / "bare"
    bare.mkdir()
    for p in sorted((dataset / "images").glob("*.exr")):
        shutil.copy(p, bare / p.name)
    out = work / "bare.csv"
    hhcal("detect", bare, "--inner", 9, 6, "--square-mm", 100, "--out", out, "--quiet")
    a, b = pd.read_csv(blind), pd.read_csv(out)
    assert len(pd.read_csv(work / "bare_images.csv")) == 6
    key = ["pose", "corner"]
    assert a[key].equals(b[key]), "the same corners from the data set and from its bare images"
    np.testing.assert_array_equal(a[["u", "v"]].to_numpy(), b[["u", "v"]].to_numpy())


def test_detect_seeded_with_report_dir(work, dataset):
    out, rep = work / "seeded.csv", work / "seeded_report"
    hhcal("detect", dataset, "--mode", "seeded", "--out", out, "--report-dir", rep, "--seed-offset-px", "0.4",
          "--seed", "2", "--quiet")
    c = pd.read_csv(out)
    t = pd.read_csv(dataset / "truth.csv")
    m = c.merge(t[["pose", "corner", "u", "v"]], on=["pose", "corner"], suffixes=("", "_t"))
    assert len(m) == len(c) and c["pose"].nunique() >= 5
    # seeded: the truth plus a 0.4 px offset, refined: within 3 x 0.4 + 0.5 px of the truth (the run-off rule)
    assert np.hypot(m["u"] - m["u_t"], m["v"] - m["v_t"]).max() <= 1.7
    assert (rep / "detect_zenith.csv").is_file() and (rep / "detect_zenith.png").is_file()
    z = pd.read_csv(rep / "detect_zenith.csv")
    assert len(z) >= 1


# --- calibrate --------------------------------------------------------------------------------

def _board_to_camera(poses, table):
    m = table.merge(poses, on="pose")
    P = np.empty((len(m), 3))
    for k, r in enumerate(m.itertuples()):
        R, _ = cv2.Rodrigues(np.array([r.rx, r.ry, r.rz], float))
        P[k] = R @ np.array([r.X, r.Y, r.Z], float) + np.array([r.tx, r.ty, r.tz], float)
    return m, P


@pytest.mark.parametrize("name", list(CALIBRATIONS))
def test_calibrate_writes_lens_fit_poses_and_residuals_that_agree(calibrations, name):
    import lens_models as lm

    toml, wall, corners = calibrations[name]
    stem = toml.with_suffix("")
    poses_csv, resid_csv = Path(f"{stem}.poses.csv"), Path(f"{stem}.residuals.csv")
    assert poses_csv.is_file() and resid_csv.is_file()
    d = tomllib.loads(toml.read_text())
    model = CALIBRATIONS[name][0][1] if CALIBRATIONS[name][0] else name
    f = d["fit"]
    assert d["model"] == model and f["model"] == model and f["converged"] is True
    poses, resid = pd.read_csv(poses_csv), pd.read_csv(resid_csv)
    table = pd.read_csv(corners)
    assert list(poses.columns) == ["pose", "rx", "ry", "rz", "tx", "ty", "tz"]
    assert {"du", "dv", "zenith_deg"} <= set(resid.columns)
    # every corner of the input, once
    assert len(resid) == len(table) == f["n_points"]
    assert set(zip(resid["pose"], resid["corner"])) == set(zip(table["pose"], table["corner"]))
    # the residuals are the written lens at the written poses minus the observed corners
    lens = lm.load(toml)
    board = resid
    if "board" in f:          # the printed board as fitted: X + shear Y, scale_y Y (calib.problem)
        board = resid.assign(X=resid["X"] + f["board"]["shear"] * resid["Y"], Y=f["board"]["scale_y"] * resid["Y"])
    m, P = _board_to_camera(poses, board)
    q, ok = lens.project(P)
    assert ok.all()
    np.testing.assert_allclose(q[:, 0] - m["u"], m["du"], atol=1e-6)
    np.testing.assert_allclose(q[:, 1] - m["v"], m["dv"], atol=1e-6)
    # both RMS conventions (SPEC 7) from that file
    msq = np.mean(resid["du"] ** 2 + resid["dv"] ** 2)
    assert math.isclose(f["rms_point"], math.sqrt(msq), rel_tol=1e-9)
    assert math.isclose(f["rms_coord"], math.sqrt(msq / 2), rel_tol=1e-9)
    # n_params: the free intrinsics of the model (SPEC 2) plus 6 per view
    n_intr = CALIBRATIONS[name][1]
    assert f["n_params"] == n_intr + 6 * len(poses), (f["n_params"], n_intr, len(poses))
    assert set(d["fit"]["std"]) and len(d["fit"]["std"]) == n_intr
    assert all(v > 0 and math.isfinite(v) for v in d["fit"]["std"].values())
    assert isinstance(f["iterations"], int) and f["iterations"] >= 1
    assert 0 < f["seconds"] < wall            # measured inside the command the test timed
    if name == "ame":
        assert {"rho_s", "rho_s_curve", "pupil", "nested", "verdict"} <= set(f)
        assert f["nested"]["available"] is True and 0 <= f["nested"]["p_value"] <= 1
        assert 0 < d["ame"]["rho_s"] == f["rho_s"]
    if name == "ocam_board_affine":
        b = f["board"]
        assert {"scale_y", "shear", "std_scale_y", "std_shear"} <= set(b)
        assert abs(b["scale_y"] - 1) < 10 * b["std_scale_y"] + 1e-3 and abs(b["shear"]) < 10 * b["std_shear"] + 1e-3, \
            "a rendered board is a perfect grid"
    if name == "ocam_order5":
        assert len(d["poly"]) == 6
    if name == "ame_fixed_rho_s":
        assert d["ame"]["rho_s"] == 52.0 and "nested" not in f and "rho_s" not in f["std"]
    if name == "ocam_options":
        assert f["loss"] == "huber"


def test_calibrate_order_changes_the_polynomial(calibrations):
    a = tomllib.loads(calibrations["ocam"][0].read_text())
    b = tomllib.loads(calibrations["ocam_order5"][0].read_text())
    assert len(a["poly"]) == 5 and len(b["poly"]) == 6
    # a model that nests the other cannot fit worse
    assert b["fit"]["rms_coord"] <= a["fit"]["rms_coord"] * (1 + 1e-6)


# --- compare -------------------------------------------------------------------------------------

def test_compare_writes_its_tables_and_a_lens_against_itself_has_no_error(work, calibrations, dataset):
    toml = calibrations["ame"][0]
    out = work / "cmp"
    corners = calibrations["ame"][2]
    _, stdout, _, _ = hhcal("compare", toml, "--truth", dataset / "lens.toml", "--out", out, "--grid", "32",
                            "--held-out", corners)
    s = json.loads((out / "ame_compare.json").read_text())
    assert s["model"] == "ame"
    ray = s["ray_error"]
    for key in ("angle_p50_deg", "angle_p95_deg", "reproj_1m_p95_px", "reproj_10m_p95_px", "field_deg"):
        assert key in ray and math.isfinite(ray[key]), key
    assert (out / "ame_ray_error_bins.csv").is_file() and (out / "ame_residuals_vs_zenith.csv").is_file()
    assert list(out.glob("*.png")), "the figures"
    # the residual statistics are those of the residuals file (SPEC 7 per coordinate)
    resid = pd.read_csv(toml.with_suffix("").with_name(toml.stem + ".residuals.csv"))
    rms = math.sqrt(np.mean(resid["du"] ** 2 + resid["dv"] ** 2) / 2)
    assert math.isclose(s["residuals"]["rms_coord"], rms, rel_tol=1e-9)
    # --held-out with the fit's own corners: the poses re-fitted with the intrinsics fixed land where the
    # joint fit left them, so the held-out RMS is the fit's (to the solver's tolerance)
    assert s["held_out"]["n_poses"] == resid["pose"].nunique()
    assert math.isclose(s["held_out"]["rms_coord"], rms, rel_tol=1e-3)
    # identity: the result compared with itself as truth has no ray error
    self_out = work / "cmp_self"
    hhcal("compare", toml, "--truth", toml, "--out", self_out, "--grid", "32", "--label", "self", "--align", "none")
    z = json.loads((self_out / "self_compare.json").read_text())["ray_error"]
    assert z["angle_max_deg"] < 1e-6 and z["reproj_1m_max_px"] < 1e-6


# --- bench and ablate ----------------------------------------------------------------------------

def test_bench_with_a_tiny_config(work):
    cfg = work / "bench_tiny.toml"
    cfg.write_text('lens = "pancam_like@0.125"\nscene = "tiny.toml"\ncorners = "truth"\nnoise_px = 0.05\n'
                   'held_out_every = 3\nmodels = ["ocam", "ame"]\n')
    out = work / "bench"
    _, stdout, _, _ = hhcal("bench", "--config", cfg, "--out", out, "--quiet")
    assert f"report: {out / 'report.md'}" in stdout
    s = json.loads((out / "summary.json").read_text())
    # held-out boards reaching past the fitted lens's declared circle are counted, not a crash
    split = s["held_out_split"]
    assert split["every"] == 3 and split["views"] >= 1 and 0 <= split["outside_field"] < split["corners"]
    assert (out / "report.md").is_file() and (out / "ocam.toml").is_file() and (out / "ame.toml").is_file()
    assert {"ocam", "ame"} <= set(s["ray_error"]) and "rms_ame" in s and "rms_central" in s
    # the fitted corners are the truth (an AME lens) plus 0.05 px noise: AME, the exact model, leaves that
    # noise, sqrt(1 - p / n) of it (its degrees of freedom), within the chi-square spread of ~400 terms
    fit = tomllib.loads((out / "ame.toml").read_text())["fit"]
    expect = 0.05 * math.sqrt(1 - fit["n_params"] / (2 * fit["n_points"]))
    spread = math.sqrt(2 / (2 * fit["n_points"] - fit["n_params"]))       # relative SD of a chi-square RMS^2
    assert abs(fit["rms_coord"] ** 2 / expect ** 2 - 1) < 4 * spread, (fit["rms_coord"], expect)


def test_ablate_a_two_cell_sweep_resumes_without_recomputing(work):
    sweep = work / "sweep_tiny.toml"
    sweep.write_text('name = "cli tiny"\nlens = "pancam_like@0.125"\nscene = "tiny.toml"\nseeds = [1]\n'
                     'corners = "truth"\nnoise_px = 0.1\nheld_out_every = 0\nmodels = ["ocam"]\n'
                     '[factors]\ncentral_order = [3, 4]\n')
    out = work / "ablate"
    hhcal("ablate", "--sweep", sweep, "--out", out, "--workers", "1", "--max-cells", "1", "--quiet")
    first = [p for p in (out / "cells").iterdir() if (p / "summary.json").is_file()]
    assert len(first) == 1
    stamp = (first[0] / "summary.json").stat().st_mtime_ns
    hhcal("ablate", "--sweep", sweep, "--out", out, "--workers", "1", "--quiet")      # resumes: the other cell
    res = pd.read_csv(out / "results.csv")
    assert len(res) == 2 and sorted(res["central_order"]) == [3, 4]
    cells = [p for p in (out / "cells").iterdir() if p.is_dir()]
    assert len(cells) == 2 and all((c / "summary.json").is_file() for c in cells)
    assert (first[0] / "summary.json").stat().st_mtime_ns == stamp, "a finished cell was computed again"
    # each cell's fit is the study's: order 3 and 4 central fits of the same corners, nested
    fits = {o: tomllib.loads(next(c for c in cells if (c / "ocam.toml").is_file()
                                  and len(tomllib.loads((c / "ocam.toml").read_text())["poly"]) == o + 1)
                             .joinpath("ocam.toml").read_text())["fit"] for o in (3, 4)}
    assert fits[4]["rms_coord"] <= fits[3]["rms_coord"] * (1 + 1e-6)
    _, stdout, _, _ = hhcal("ablate", "--sweep", sweep, "--out", out, "--dry-run")
    assert stdout.count("done") == 2 and "2 cells" in stdout


# --- bad input: exit 2, one line on stderr, nothing written --------------------------------------

BAD = {
    "calibrate: no such corners file": ["calibrate", "missing.csv", "--model", "ocam", "--image-size", 256, 256,
                                        "--out", "x.toml"],
    "calibrate: --order for kb": ["calibrate", "{blind}", "--model", "kb", "--order", "5", "--image-size", 256, 256,
                                  "--out", "x.toml"],
    "calibrate: corners outside the image": ["calibrate", "{blind}", "--model", "ocam", "--image-size", 64, 64,
                                             "--out", "x.toml"],
    "render: unknown scene key": ["render", "--lens", "pancam_like@0.125", "--scene", "bad_scene.toml", "--out", "ds_bad"],
    "render: unknown lens": ["render", "--lens", "no_such_lens", "--scene", "{scene}", "--out", "ds_bad"],
    "detect: a folder that is not a data set": ["detect", "empty_dir", "--out", "c.csv"],
    "compare: another sensor": ["compare", "{ame}", "--truth", "pancam_like@0.25", "--out", "cmp_bad"],
    "lens: unknown lens": ["lens", "no_such_lens", "--out", "l.toml"],
    "bench: unknown config key": ["bench", "--config", "bad_cfg.toml", "--out", "bench_bad"],
    "ablate: unknown sweep key": ["ablate", "--sweep", "bad_sweep.toml", "--out", "ablate_bad"],
}
SUBPROCESS_CASES = {"calibrate: no such corners file"}     # through the console script too (module docstring)


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory, work, blind, calibrations):
    """Every bad-input case, each in a folder of its own (those of SUBPROCESS_CASES through the console
    script in a subprocess, the others through main in this process): case -> (args, rc, stderr, the
    folder's listing before and after)."""
    subst = {"blind": blind, "scene": work / "tiny.toml", "ame": calibrations["ame"][0]}
    jobs, dirs = [], []
    for k, case in enumerate(BAD):
        d = tmp_path_factory.mktemp(f"bad{k}")
        (d / "bad_scene.toml").write_text(TINY_SCENE + "\n[board2]\nsquares = [3, 3]\n")
        (d / "bad_cfg.toml").write_text(f'lens = "pancam_like@0.125"\nscene = "{work / "tiny.toml"}"\nmodel = ["ocam"]\n')
        (d / "bad_sweep.toml").write_text(f'lens = "pancam_like@0.125"\nscene = "{work / "tiny.toml"}"\n'
                                          'seeds = [1]\n[factors]\nno_such_factor = [1, 2]\n')
        (d / "empty_dir").mkdir()
        jobs.append(([str(a).format(**subst) for a in BAD[case]], d))
        dirs.append((d, listing(d)))
    results = [(hhcal_process if case in SUBPROCESS_CASES else hhcal)(*args, cwd=d, check=False)
               for case, (args, d) in zip(BAD, jobs)]
    return {case: (args, rc, stderr, before, listing(d))
            for case, (args, _), (rc, _, stderr, _), (d, before) in zip(BAD, jobs, results, dirs)}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(bad_runs, case):
    args, rc, stderr, before, after = bad_runs[case]
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert rc == 2, f"exit {rc}: {stderr[-2000:]}"
    assert len(lines) == 1 and lines[0].startswith(f"hhcal {args[0]}: error:"), stderr
    assert "Traceback" not in stderr
    assert after == before, f"written: {sorted(set(after) - set(before))}"


def test_a_bad_option_is_exit_2_and_writes_nothing(tmp_path):
    """argparse's own errors: exit 2 and one line (argparse's default prints its usage block above it)."""
    rc, _, stderr, _ = hhcal_process("calibrate", "x.csv", "--model", "nope", "--image-size", 1, 1, cwd=tmp_path,
                                     check=False)
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("hhcal calibrate: error:") and "invalid choice" in lines[0]
    rc, _, stderr, _ = hhcal_process(cwd=tmp_path, check=False)          # no subcommand at all
    assert rc == 2 and len(stderr.strip().splitlines()) == 1 and "required" in stderr
    assert "Traceback" not in stderr
    assert not list(tmp_path.iterdir())
