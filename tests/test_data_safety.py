"""Data safety (issue 20): one writer per data set, readers that check, no output over an input,
one error line for every user mistake and OS error, output modes from the umask.

Each test replays a reproduction from the issue. Data sets are tiny (pancam_like at 256 px, a
few poses, 4 spp) so the file runs in well under a minute.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from common import tomlw
from common.atomic import atomic_write_text
from common.errors import HhcalError
from conftest import ROOT

pytestmark = pytest.mark.mitsuba
pytest.importorskip("mitsuba")

from harness import render as hr  # noqa: E402
from harness.cli import main as hhcal  # noqa: E402
from harness.dataset import DatasetError, load_dataset  # noqa: E402

LENS = "pancam_like@0.125"      # 256 x 256 px


def scene_text(seed=3, count=2, name="tiny", **render):
    r = {"spp": 4, **render}
    lines = "\n".join(f"{k} = {json.dumps(v)}" for k, v in r.items())
    return textwrap.dedent(f"""\
        seed = {seed}
        name = "{name}"
        lens = "{LENS}"
        [board]
        squares = [5, 4]
        square_mm = 150.0
        [poses]
        count = {count}
        distance_mm = [900.0, 1500.0]
        zenith_deg = [0.0, 60.0]
        [render]
        """) + lines + "\n"


def write_scene(path: Path, **kw) -> Path:
    path.write_text(scene_text(**kw))
    return path


def one_error_line(capsys, rc, *must):
    """The command failed with exit status 2 and exactly one stderr line holding every `must`."""
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, f"exit status {rc}, stderr {err}"
    assert len(err) == 1, err
    for m in must:
        assert m in err[0], err[0]
    return err[0]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("safety")
    out = root / "ds"
    hr.render_dataset(None, write_scene(root / "tiny.toml"), out, progress=False)
    return out


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --- 1. one writer at a time -------------------------------------------------------------------

RENDER_AFTER_GO = """
import sys, time
from pathlib import Path
import harness.render, harness.cli
go = Path(sys.argv[1])
while not go.exists():
    time.sleep(0.01)
sys.exit(harness.cli.main(["render", "--scene", sys.argv[2], "--out", sys.argv[3], "--quiet"]))
"""


def test_two_concurrent_renders_never_leave_a_complete_mixed_set(tmp_path):
    scenes = [write_scene(tmp_path / f"s{k}.toml", seed=10 + k, count=6, name=f"s{k}") for k in range(2)]
    refs = {}
    for k, s in enumerate(scenes):               # each scene alone, for the bytes it must give
        man = json.loads((hr.render_dataset(None, s, tmp_path / f"ref{k}", progress=False) / "manifest.json").read_text())
        refs[man["cache_key"]] = man["files"]
    out, go = tmp_path / "shared", tmp_path / "go"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    procs = [subprocess.Popen([sys.executable, "-c", RENDER_AFTER_GO, str(go), str(s), str(out)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for s in scenes]
    time.sleep(4.0)                                # both have imported mitsuba and wait
    go.touch()
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(rc for rc, _, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    for rc, _, err in results:
        if rc == 2:                                # refused, one line, naming the holder
            assert len(err.strip().splitlines()) == 1 and "another render is writing" in err, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["files"] == refs[man["cache_key"]], "the folder mixes the files of two renders"
    load_dataset(out)
    assert not list(out.glob(".staging-*")) and not (out / hr.LOCK).exists()


def test_a_held_lock_refuses_and_a_dead_holders_lock_is_taken_over(tmp_path, capsys):
    import fcntl

    scene = write_scene(tmp_path / "s.toml")
    out = tmp_path / "d"
    out.mkdir()
    lock = out / hr.LOCK
    lock.write_text("pid 999999 on elsewhere\n")          # a stale file: its process is gone
    fd = os.open(lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)                         # ... until someone holds it
    try:
        rc = hhcal(["render", "--scene", str(scene), "--out", str(out), "--quiet"])
        one_error_line(capsys, rc, "another render is writing", "pid 999999")
        assert not (out / "manifest.json").exists() and not (out / "lens.toml").exists()
    finally:
        os.close(fd)
    assert hhcal(["render", "--scene", str(scene), "--out", str(out), "--quiet"]) == 0
    load_dataset(out)
    assert not lock.exists()


RENDER_CACHED = """
import sys
from harness.render import render_cached
print(render_cached(None, sys.argv[1], sys.argv[2], progress=True))
"""


def test_the_cache_waits_for_a_render_of_the_same_set_and_then_reuses_it(tmp_path):
    """render_cached (the path of test workers and sweeps) does not refuse a busy folder as a user's
    `hhcal render` does (test above): two processes asking for one data set while its folder's lock is
    held both wait; once it is free, exactly one renders and the other finds its complete set (a cache
    hit, its files untouched), both exit 0 with the same folder, and nothing is left half-written."""
    import fcntl

    scene = write_scene(tmp_path / "s.toml", seed=21)
    root = tmp_path / "cache"
    folder = hr.cache_dir(None, scene, root)
    folder.mkdir(parents=True)
    lock = folder / hr.LOCK
    lock.write_text("pid 424242 (this test)\n")
    fd = os.open(lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    log = tmp_path / "renders.jsonl"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               HHCAL_RENDER_LOG=str(log))
    procs = [subprocess.Popen([sys.executable, "-c", RENDER_CACHED, str(scene), str(root)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        for p in procs:                             # each says it waits for the holder, and keeps waiting
            line = p.stderr.readline()
            assert "waiting for pid 424242" in line and p.poll() is None, line
        assert not (folder / "manifest.json").exists()
    finally:
        os.close(fd)                                # the holder ends without a data set
    results = [(p.wait(timeout=300), p.stdout.read(), p.stderr.read()) for p in procs]
    assert [rc for rc, _, _ in results] == [0, 0], results
    assert {out.strip() for _, out, _ in results} == {str(folder)}
    calls = [json.loads(x) for x in log.read_text().splitlines()]
    assert sorted(c["hit"] for c in calls) == [False, True], calls
    load_dataset(folder)
    assert not list(folder.glob(".staging-*")) and not lock.exists()
    again = snapshot(folder)
    assert hr.render_cached(None, scene, root, progress=False) == folder and snapshot(folder) == again


def test_a_failed_render_leaves_nothing_and_keeps_the_previous_set(tmp_path, capsys, ds):
    bad = write_scene(tmp_path / "bad.toml", variant="llvm_no_such_variant")
    fresh = tmp_path / "fresh"
    rc = hhcal(["render", "--scene", str(bad), "--out", str(fresh), "--quiet"])
    one_error_line(capsys, rc, "llvm_no_such_variant")
    assert not fresh.exists() or not any(fresh.rglob("*")), sorted(fresh.rglob("*"))
    old = tmp_path / "old"
    hr.render_dataset(None, write_scene(tmp_path / "good.toml"), old, progress=False)
    before = snapshot(old)
    rc = hhcal(["render", "--scene", str(bad), "--out", str(old), "--quiet"])
    one_error_line(capsys, rc, "llvm_no_such_variant")
    assert snapshot(old) == before
    load_dataset(old)


def test_a_killed_render_leaves_the_previous_set_and_is_redone(tmp_path):
    old = tmp_path / "d"
    hr.render_dataset(None, write_scene(tmp_path / "a.toml"), old, progress=False)
    before = snapshot(old)
    other = write_scene(tmp_path / "b.toml", seed=5, count=6, spp=16)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.Popen([sys.executable, "-m", "harness.cli", "render", "--scene", str(other), "--out", str(old),
                          "--quiet"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(old.glob(".staging-*/images/pose_001.png")) and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    p.kill()
    p.wait()
    left = snapshot(old)
    assert {k: v for k, v in left.items() if not k.startswith(".")} == before, "the killed render changed the data set"
    assert any(k.startswith(".staging-") for k in left), "killed before it staged anything: the test saw nothing"
    load_dataset(old)
    hr.render_dataset(None, other, old, progress=False)          # the lock is free, the staging swept
    assert json.loads((old / "manifest.json").read_text())["seed"] == 5
    assert not list(old.glob(".staging-*")) and not (old / hr.LOCK).exists()
    load_dataset(old)


# --- 2. readers check what they read -------------------------------------------------------------

@pytest.mark.parametrize("damage", ["truncated", "random"])
def test_a_damaged_image_is_refused_with_its_name(tmp_path, capsys, ds, damage):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(ds, copy)
    exr = copy / "images" / "pose_001.exr"
    data = exr.read_bytes()
    exr.write_bytes(data[: len(data) // 2] if damage == "truncated" else
                    np.random.default_rng(1).integers(0, 256, len(data), dtype=np.uint8).tobytes())
    with pytest.raises(DatasetError, match="pose_001.exr"):
        load_dataset(copy)
    rc = hhcal(["detect", str(copy), "--out", str(tmp_path / "c.csv"), "--quiet"])
    one_error_line(capsys, rc, "pose_001.exr", "damaged")
    assert not (tmp_path / "c.csv").exists()


@pytest.mark.parametrize("target", ["truth.csv", "images/pose_000.exr", "manifest.json"])
def test_detect_never_writes_into_the_data_set(tmp_path, capsys, ds, target):
    import shutil

    own = tmp_path / "ds"
    shutil.copytree(ds, own)
    before = snapshot(own)
    rc = hhcal(["detect", str(own), "--out", str(own / target), "--quiet"])
    one_error_line(capsys, rc, "data set")
    assert snapshot(own) == before


@pytest.fixture(scope="module")
def corners_csv(tmp_path_factory):
    """Noisy corners of pancam_like at 512 px (calib.synthetic: exact projections + noise)."""
    from calib.synthetic import synthetic_set
    from common.tables import write_table

    _, corners = synthetic_set(lm.resolve("pancam_like@0.25"), 10, 4, noise_px=0.3)
    path = tmp_path_factory.mktemp("corners") / "self.csv"
    write_table(corners, path)
    return path


def test_calibrate_refuses_its_input_as_output(corners_csv, tmp_path, capsys):
    own = tmp_path / "self.csv"
    own.write_bytes(corners_csv.read_bytes())
    rc = hhcal(["calibrate", str(own), "--model", "ocam", "--image-size", "512", "512", "--out", str(own), "--quiet"])
    one_error_line(capsys, rc, "also an input")
    assert own.read_bytes() == corners_csv.read_bytes()


def test_render_refuses_to_overwrite_its_own_lens_and_scene(tmp_path, capsys):
    d = tmp_path / "D"
    d.mkdir()
    lm.save(lm.resolve("pancam_like@0.25"), d / "lens.toml")
    write_scene(d / "scene.toml", image_scale=0.5)
    before = snapshot(d)
    rc = hhcal(["render", "--lens", str(d / "lens.toml"), "--scene", str(d / "scene.toml"), "--out", str(d), "--quiet"])
    one_error_line(capsys, rc, "lens.toml", "copy it out")
    assert snapshot(d) == before


# --- 3. a wrong image size cannot fool the centre ----------------------------------------------------

def test_a_wrong_image_size_does_not_move_the_centre(tmp_path, capsys):
    """Five large boards of an exact ocam lens with 0.2 px noise: whatever size is declared, the
    centre lies within 4 sigma of the truth and the residual is the noise's (chi-square bound).
    Before the corners' own radial centre joined the search, (W, 2H) gave a converged fit 541 px
    off with 17.8 px RMS, and (2W, 2H) 440 px off."""
    import calib
    from calib.synthetic import synthetic_set
    from common.tables import write_table
    from lens_models.examples import example_lens

    truth = example_lens("ocam")
    W, H = truth.image_size
    sigma = 0.2
    _, corners = synthetic_set(truth, 5, 1, noise_px=sigma, distance_mm=(400.0, 700.0))
    n = 2 * len(corners)
    path = tmp_path / "c.csv"
    write_table(corners, path)
    fits = {(W, 2 * H): calib.calibrate(corners, "ocam", (W, 2 * H), progress=False).lens}
    # the command line also says that the centre sits far from the declared image's centre
    assert hhcal(["calibrate", str(path), "--model", "ocam", "--image-size", str(2 * W), str(2 * H),
                  "--out", str(tmp_path / "r.toml"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "is --image-size right?" in err and len(err.strip().splitlines()) == 1, err
    fits[(2 * W, 2 * H)] = calib.read_result(tmp_path / "r.toml")[0]
    for size, lens in fits.items():
        d = lens.center - truth.center
        s = np.array([lens.fit["std"]["cx"], lens.fit["std"]["cy"]])
        assert np.hypot(*(d / s)) < 4, (size, lens.center, s)
        assert lens.fit["rms_coord"] < sigma * (1 + 4 / np.sqrt(2 * n)), (size, lens.fit["rms_coord"])


# --- 4. one error path -----------------------------------------------------------------------------

def test_os_errors_are_one_line_and_leave_nothing(tmp_path, capsys, ds, corners_csv):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    scene = write_scene(tmp_path / "s.toml")
    cases = [
        (["detect", str(ds), "--out", str(folder), "--quiet"], "is a folder"),
        (["lens", LENS, "--out", str(folder)], "is a folder"),
        (["render", "--scene", str(scene), "--out", str(a_file), "--quiet"], "is a file"),
        (["render", "--scene", str(scene), "--out", str(a_file / "sub"), "--quiet"], "is a file"),
        (["calibrate", str(corners_csv), "--model", "ocam", "--image-size", "512", "512", "--out", str(folder),
          "--quiet"], "is a folder"),
        (["bench", "--config", str(scene), "--out", str(a_file), "--quiet"], "is a file"),
        (["ablate", "--sweep", str(ROOT / "scenes" / "ablation_ci.toml"), "--out", str(a_file), "--quiet"], "is a file"),
        (["bench", "--config", str(scene), "--out", str(ds), "--quiet"], "is a data set"),
    ]
    for argv, why in cases:
        one_error_line(capsys, hhcal(argv), why)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "a_folder", "s.toml"]
    assert not any(folder.iterdir())


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a folder that nobody may write (/sys)")
def test_unwritable_folders_are_one_line(tmp_path, capsys, ds, corners_csv):
    ro = Path("/sys/hhcal_no_such_folder")
    scene = write_scene(tmp_path / "s.toml")
    for argv in (["render", "--scene", str(scene), "--out", str(ro), "--quiet"],
                 ["detect", str(ds), "--out", str(ro / "c.csv"), "--quiet"],
                 ["lens", LENS, "--out", "/sys/hhcal.toml"]):
        one_error_line(capsys, hhcal(argv), "/sys/hhcal")


def test_a_failed_calibrate_write_leaves_no_poses_or_residuals(tmp_path, capsys, corners_csv, monkeypatch):
    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "r.toml"))

    monkeypatch.setattr(lm, "save", refuse)
    rc = hhcal(["calibrate", str(corners_csv), "--model", "ocam", "--image-size", "512", "512",
                "--out", str(tmp_path / "r.toml"), "--quiet"])
    one_error_line(capsys, rc, "Permission denied")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, why", [
    (["lens", LENS, "--scale", "inf"], "--scale"),
    (["lens", LENS, "--scale", "0"], "--scale"),
    (["detect", "{ds}", "--mode", "seeded", "--seed-offset-px", "-2", "--out", "{tmp}/c.csv"], "--seed-offset-px"),
    (["detect", "{ds}", "--mode", "seeded", "--seed-offset-px", "1e6", "--out", "{tmp}/c.csv"], "--seed-offset-px"),
    (["calibrate", "{corners}", "--model", "ame", "--image-size", "512", "512", "--pupil-bound-mm", "-1",
      "--out", "{tmp}/r.toml"], "--pupil-bound-mm"),
    (["ablate", "--sweep", str(ROOT / "scenes" / "ablation_ci.toml"), "--out", "{tmp}/sw", "--max-cells", "-1",
      "--dry-run"], "--max-cells"),
])
def test_bad_argument_values_are_refused(argv, why, ds, corners_csv, tmp_path, capsys):
    argv = [a.format(ds=ds, tmp=tmp_path, corners=corners_csv) for a in argv]
    one_error_line(capsys, hhcal(argv + ["--quiet"] if argv[0] != "lens" else argv), why)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("change, why", [
    ({"seed": -1}, "seed"),
    ({"image_scale": 0.01}, "image_scale"),       # a 3x3 px data set
    ({"image_scale": 0.001}, "image_scale"),      # no pixel at all
])
def test_bad_scene_values_are_refused(change, why, tmp_path, capsys):
    text = scene_text(**{k: v for k, v in change.items() if k != "seed"})
    if "seed" in change:
        text = text.replace("seed = 3", f"seed = {change['seed']}")
    (tmp_path / "s.toml").write_text(text)
    rc = hhcal(["render", "--scene", str(tmp_path / "s.toml"), "--out", str(tmp_path / "d"), "--quiet"])
    one_error_line(capsys, rc, why)
    assert not (tmp_path / "d").exists()


def test_a_lens_centre_off_the_image_is_refused(tmp_path, capsys):
    d = lm.to_dict(lm.resolve(LENS))
    d["center"] = [5000.0, 5000.0]
    (tmp_path / "far.toml").write_text(tomlw.dumps(d))      # by hand: the lens writer refuses it too
    rc = hhcal(["render", "--lens", str(tmp_path / "far.toml"), "--scene", str(write_scene(tmp_path / "s.toml")),
                "--out", str(tmp_path / "d"), "--quiet"])
    one_error_line(capsys, rc, "center (5000, 5000)", "outside")
    rc = hhcal(["lens", str(tmp_path / "far.toml")])
    one_error_line(capsys, rc, "center (5000, 5000)", "outside")


@pytest.mark.parametrize("line, key", [
    ('noise_px = "lots"', "noise_px"), ('held_out_every = "x"', "held_out_every"), ('seed = "abc"', "seed"),
    ("[calib]\nocam = 5", "calib.ocam"),
])
def test_bad_study_configs_are_one_line(line, key, tmp_path, capsys):
    cfg = tmp_path / "study.toml"
    cfg.write_text(f'lens = "{LENS}"\nscene = "{ROOT / "scenes" / "ci_small.toml"}"\ncorners = "truth"\n{line}\n')
    rc = hhcal(["bench", "--config", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    one_error_line(capsys, rc, key)


def test_a_fractional_pose_id_is_refused(tmp_path, corners_csv):
    from common.tables import TableError, read_corners

    t = pd.read_csv(corners_csv)
    t["pose"] = t["pose"].astype(float)
    t.loc[3, "pose"] = 1.5
    t.to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(TableError, match="pose.*1.5"):
        read_corners(tmp_path / "c.csv")


def test_compare_label_cannot_leave_the_output_folder(tmp_path, capsys, corners_csv):
    res = tmp_path / "run" / "r.toml"
    assert hhcal(["calibrate", str(corners_csv), "--model", "ocam", "--image-size", "512", "512", "--out", str(res),
                  "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "run" / "cmp"
    rc = hhcal(["compare", str(res), "--truth", "pancam_like@0.25", "--out", str(out), "--label", "../../evil"])
    one_error_line(capsys, rc, "--label")
    assert not list(tmp_path.rglob("*evil*")) and not list(tmp_path.parent.glob("*evil*"))


NOISY_LENS = """
import sys, warnings
import numpy as np
import lens_models as lm
from common.errors import HhcalError
def noisy(spec):
    np.log(np.zeros(1))                       # numpy's RuntimeWarning: divide by zero
    warnings.warn("a second one", RuntimeWarning)
    raise HhcalError(f"{spec}: no such lens")
lm.resolve = noisy
from harness.cli import main
sys.exit(main(["lens", "nowhere.toml"]))
"""


def test_warnings_do_not_add_lines_to_an_error():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-c", NOISY_LENS], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == ["hhcal lens: error: nowhere.toml: no such lens"], p.stderr


# --- 5. modes ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_output_files_get_the_umask_mode(tmp_path, mask):
    old = os.umask(mask)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        ref = tmp_path / "plain.txt"
        ref.write_text("x")                       # what open() gives under this umask
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == ref.stat().st_mode & 0o777 == 0o666 & ~mask


def test_a_rendered_data_set_is_readable_by_others(ds):
    bad = [p for p in ds.rglob("*") if p.is_file() and not p.stat().st_mode & 0o004]
    old = os.umask(0o022)
    os.umask(old)
    if old & 0o004:
        pytest.skip(f"umask {old:o} withholds read from others")
    assert not bad, bad
