"""hhcal ablate: sweep parsing, cell ids, resume, executors (local pool, Dask) and the real pipeline.

Fast parts use an injected cell function (toy_cell: a deterministic stand-in for the study);
the end-to-end checks run harness.pipeline with corners = "truth" (exact projections plus
Gaussian noise, no rendering) on a lens scaled to 512 px with few poses.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from common.atomic import atomic_write_text
from harness.sweep.cells import expand
from harness.sweep.factors import FACTORS, SweepError
from harness.sweep.runner import run_sweep
from harness.sweep.spec import load_sweep, parse_sweep
from harness.cli import main as hhcal

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "ci_small.toml"


def sweep_text(factors: str, extra: str = "", seeds="[1, 2]") -> str:
    return (f'lens = "pancam_like"\nscene = "{SCENE}"\nseeds = {seeds}\ncorners = "truth"\n'
            f'noise_px = 0.1\nheld_out_every = 0\n{extra}\n[factors]\n{factors}\n')


def parse(text, folder=None):
    return parse_sweep(text, "test.toml", folder or ROOT)


# --- a deterministic stand-in for the study (importable by spawned and Dask workers) -------------

def toy_cell(study: dict, cell_dir: str) -> dict:
    """A summary whose figures follow from the study; leaves a marker per call (to count runs)."""
    d = Path(cell_dir)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "calls.txt", "a") as fh:
        fh.write("call\n")
    marker = d.parent / "crashed_once"
    if study["seed"] == 13 and not marker.exists():     # a worker that dies mid-cell, once per sweep folder
        marker.write_text("")
        os._exit(3)
    s, n = study["shift_scale"], study["noise_px"]
    rng = np.random.default_rng(study["seed"])
    summary = {"models": {"ocam": "ocam", "ame": "ame"}, "central_label": "ocam", "ame_label": "ame",
               "rms_central": n * (1 + s * s) + 0.001 * rng.random(), "rms_ame": n + 0.001 * rng.random(),
               "table1": {"ocam": {"rms_coord": n * (1 + s * s)}, "ame": {"rms_coord": n}},
               "ray_error": {"ocam": {"angle_p95_deg": 0.01 * (1 + s)}, "ame": {"angle_p95_deg": 0.01}},
               "timings": {"total_s": float(rng.random())}}
    summary["improvement_percent"] = 100 * (1 - summary["rms_ame"] / summary["rms_central"])
    atomic_write_text(d / "summary.json", json.dumps(summary))
    return summary


def calls(out: Path) -> int:
    return sum(len((p / "calls.txt").read_text().splitlines()) for p in (out / "cells").iterdir()
               if (p / "calls.txt").exists())


TOY = sweep_text("shift_scale = [0.0, 1.0, 2.0]\ncentral_order = [3, 4]")


# --- parsing --------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, why", [
    (TOY + "bogus = 1\n", "unknown factor 'bogus'"),
    ("colour = 1\n" + TOY, "unknown key 'colour'"),
    (sweep_text("shift_scale = []"), "not a non-empty list"),
    (sweep_text("shift_scale = [1, 1.0]"), "duplicate levels"),
    (sweep_text("shift_scale = [-1.0]"), "must be >= 0"),
    (sweep_text("central_order = [4.5]"), "not an integer"),
    (sweep_text("ame_variant = ['pupils']"), "is not one of"),
    (sweep_text("rho_s = ['sometimes']"), "is not one of"),
    (sweep_text("distance_mm = [[600.0]]"), "not a [low, high] range"),
    (sweep_text("noise_px = [0.2]"), "both as a constant and as a factor"),
    (sweep_text("shift_scale = [1.0]", seeds="[]"), "seeds"),
    (sweep_text("shift_scale = [1.0]", seeds="[1, 1]"), "duplicates"),
    (sweep_text("n_poses = [9]\npose_mode = ['near_far']"), "not a multiple"),
    (sweep_text("n_poses = [8]", extra='[calib]\name = { colour = 1 }'), "unknown calibration option 'colour'"),
    (sweep_text("shift_scale = [1.0]").replace("seeds", "seedz"), "unknown key 'seedz'"),
    ("lens = 'x'\nscene = 'y'\nseeds = [1\n", "not valid TOML"),
    (TOY + "[[parts]]\nname = 'a'\n", "either [factors] or [[parts]]"),
    (sweep_text("").replace("[factors]", "[[parts]]\nfactors = { shift_scale = [1.0] }"), "needs a name"),
    (sweep_text("").replace("[factors]", "[[parts]]\nname = 'a'\n[[parts]]\nname = 'a'"), "two parts are named"),
    (sweep_text("").replace("[factors]", "[[parts]]\nname = 'a'\nnoise_px = 0.3"), "already a constant"),
    (sweep_text("").replace("[factors]", "[[parts]]\nname = 'a'\nshift = 1"), "unknown key 'shift'"),
])
def test_bad_sweeps_rejected_with_one_line(text, why):
    with pytest.raises(SweepError) as e:
        expand(parse(text))
    msg = str(e.value)
    assert why in msg and "\n" not in msg, msg


def test_bad_sweep_on_the_command_line(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(sweep_text("shift_scale = ['big']"))
    assert hhcal(["ablate", "--sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "shift_scale" in err and "not a finite number" in err
    assert not (tmp_path / "o").exists()


def test_parts_share_cells_and_run_them_once(tmp_path):
    text = sweep_text("").replace("[factors]", "[[parts]]\nname = 'a'\n[parts.factors]\nshift_scale = [0.0, 1.0]\n"
                                  "[[parts]]\nname = 'b'\nshift_scale = 1.0\n[parts.factors]\ncentral_order = [4, 5]")
    sw = parse(text)
    cells = expand(sw)
    assert [c.part for c in cells] == ["a"] * 4 + ["b"] * 4
    assert cells[2].id == cells[4].id and cells[3].id == cells[5].id      # shift 1, order 4 (the default) in both
    info = run_sweep(sw, tmp_path, workers=1, cell_fn=toy_cell, quiet=True)
    assert info["cells"] == 6 and info["ran"] == 6 and calls(tmp_path) == 6
    df = pd.read_csv(tmp_path / "results.csv")
    assert list(df["part"]) == ["a"] * 4 + ["b"] * 4 and len(pd.read_csv(tmp_path / "timings.csv")) == 6
    report = (tmp_path / "report.md").read_text()
    assert "## Part: a" in report and "## Part: b" in report and (tmp_path / "a_rms_vs_shift_scale.png").exists()


def test_pose_factors_near_far_and_uniform():
    sw = parse(sweep_text("pose_mode = ['uniform', 'near_far']\ndistance_mm = [[500.0, 4000.0], "
                          "[[400.0, 700.0], [3000.0, 6000.0]]]\nn_poses = [12]", seeds="[1]"))
    cells = expand(sw)
    p = [c.study["scene"]["poses"] for c in cells]
    assert p[0]["mode"] == "uniform" and p[0]["distance_mm"] == [500.0, 4000.0] and p[0]["count"] == 12
    assert p[1]["distance_mm"] == [400.0, 6000.0]                         # the hull of the ranges
    lo, hi = p[2]["distance_ranges_mm"]                                   # [500, 4000] split in log thirds
    assert p[2]["lines"] == 6 and lo[0] == 500.0 and hi[1] == 4000.0
    assert np.isclose(lo[1], 1000.0) and np.isclose(hi[0], 2000.0)
    assert p[3]["distance_ranges_mm"] == [[400.0, 700.0], [3000.0, 6000.0]] and p[3]["count"] == 12
    assert [c.effective["distance_spread"] for c in cells] == [8.0, 15.0, 8.0, 15.0]


def test_rho_s_fixed_is_the_truth_value_and_number_is_used():
    sw = parse(sweep_text("rho_s = ['optimised', 'fixed', 150.0]", seeds="[1]"))
    c = expand(sw)
    assert "rho_s" not in c[0].study["calib"].get("ame", {})
    assert c[1].study["calib"]["ame"]["rho_s"] == lm.resolve("pancam_like@0.25").config()["rho_s"]
    assert c[2].study["calib"]["ame"]["rho_s"] == 150.0


def test_rho_s_fixed_needs_a_truth_that_has_it(tmp_path):
    from lens_models.examples import example_lens

    lm.save(example_lens("ocam"), tmp_path / "ocam.toml")
    text = sweep_text("rho_s = ['fixed']", '[scene_overrides]\n"poses.zenith_deg" = [0.0, 90.0]',
                      seeds="[1]").replace('"pancam_like"', '"ocam.toml"')
    with pytest.raises(SweepError) as e:
        expand(parse(text, tmp_path))
    msg = str(e.value)
    assert "has no rho_s: give a number" in msg and "\n" not in msg, msg


def test_ame_variant_maps_to_calib_options():
    c = expand(parse(sweep_text("ame_variant = ['both', 'pupil', 'hh']", seeds="[1]")))
    assert [x.study["calib"].get("ame", {}) for x in c] == [{}, {"hh": False}, {"pupil": False}]


# --- cell ids -------------------------------------------------------------------------------------

def test_cell_ids_are_content_addressed(tmp_path):
    a = expand(parse(TOY))
    assert [c.id for c in a] == [c.id for c in expand(parse(TOY))]
    assert len({c.id for c in a}) == len(a) == 12
    assert [c.id for c in expand(parse(TOY.replace("[0.0, 1.0, 2.0]", "[0, 1, 2]")))] == [c.id for c in a]
    shutil.copy(SCENE, tmp_path / "moved.toml")                 # the same scene elsewhere: same cells
    moved = expand(parse(TOY.replace(str(SCENE), "moved.toml"), tmp_path))
    assert [c.id for c in moved] == [c.id for c in a]
    (tmp_path / "moved.toml").write_text(SCENE.read_text().replace("square_mm = 100.0", "square_mm = 90.0"))
    changed = expand(parse(TOY.replace(str(SCENE), "moved.toml"), tmp_path))
    assert not {c.id for c in changed} & {c.id for c in a}
    assert a[0].seed == 1 and a[1].seed == 2 and a[0].levels == a[1].levels   # seeds innermost


# --- resume and executors (toy cells) --------------------------------------------------------------

def test_interrupted_sweep_resumes_to_the_same_table(tmp_path):
    sw = parse(TOY)
    full = run_sweep(sw, tmp_path / "full", workers=1, cell_fn=toy_cell, quiet=True, report=False)
    assert full["done"] == 12 and calls(tmp_path / "full") == 12
    part = run_sweep(sw, tmp_path / "part", workers=1, cell_fn=toy_cell, max_cells=5, quiet=True, report=False)
    assert part["done"] == 5 and len(pd.read_csv(tmp_path / "part" / "results.csv")) == 5
    rest = run_sweep(sw, tmp_path / "part", workers=2, cell_fn=toy_cell, quiet=True, report=False)
    assert rest["ran"] == 7 and calls(tmp_path / "part") == 12           # finished cells never recomputed
    again = run_sweep(sw, tmp_path / "part", workers=2, cell_fn=toy_cell, quiet=True, report=False)
    assert again["ran"] == 0
    assert (tmp_path / "full" / "results.csv").read_bytes() == (tmp_path / "part" / "results.csv").read_bytes()


def test_killed_worker_fails_its_cell_then_resume_completes(tmp_path):
    sw = parse(sweep_text("shift_scale = [0.0, 1.0]", seeds="[12, 13]"))
    first = run_sweep(sw, tmp_path / "o", workers=2, cell_fn=toy_cell, quiet=True, report=False)
    assert first["failed"] and first["done"] < 4
    for cid in first["failed"]:
        assert (tmp_path / "o" / "cells" / cid / "error.txt").exists()
    second = run_sweep(sw, tmp_path / "o", workers=2, cell_fn=toy_cell, quiet=True, report=False)
    assert second["done"] == 4 and not second["failed"]
    ref = run_sweep(sw, tmp_path / "ref", workers=1, cell_fn=_no_crash_cell, quiet=True, report=False)
    assert ref["done"] == 4
    assert (tmp_path / "o" / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()


def _no_crash_cell(study, cell_dir):
    Path(cell_dir).mkdir(parents=True, exist_ok=True)
    (Path(cell_dir).parent / "crashed_once").write_text("")
    return toy_cell(study, cell_dir)


# --- the sweep process and its surroundings: a killed parent, a closed stdout ----------------------

def _pid_cell(study, cell_dir):
    """A cell that records its worker's pid, then works far longer than the test waits."""
    d = Path(cell_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / "pid.tmp").write_text(str(os.getpid()))
    os.replace(d / "pid.tmp", d / "pid")
    time.sleep(120)
    return toy_cell(study, cell_dir)


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (an exited child nobody reaped yet)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _descendants(pid: int) -> set:
    """Every process below pid (from /proc: children of children)."""
    parent = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                parent[int(p.name)] = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


# a sweep run in its own process, toy cells: `hhcal ablate` with the cell function swapped
SWEEP_SCRIPT = """
import sys
sys.path[:0] = [{root!r}, {tests!r}]
import harness.sweep.runner as runner, test_ablate
runner.run_sweep.__kwdefaults__["cell_fn"] = getattr(test_ablate, {cell!r})
from harness.cli import main
sys.exit(main(["ablate", "--sweep", {sweep!r}, "--out", {out!r}, "--workers", {workers!r}]))
"""


def _sweep_process(tmp_path, cell: str, workers: int, **popen):
    (tmp_path / "sweep.toml").write_text(TOY)
    script = SWEEP_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests"), cell=cell, workers=str(workers),
                                 sweep=str(tmp_path / "sweep.toml"), out=str(tmp_path / "out"))
    return subprocess.Popen([sys.executable, "-c", script], cwd=tmp_path, **popen)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_killed_sweep_leaves_no_process_behind(tmp_path):
    """SIGKILL to a two-worker sweep: its pool workers (and whatever else it started) end with it
    instead of finishing the queued cells and idling forever."""
    proc = _sweep_process(tmp_path, "_pid_cell", 2, stderr=subprocess.DEVNULL)
    below = set()
    try:
        deadline = time.monotonic() + 120
        while len(list((tmp_path / "out").glob("cells/*/pid"))) < 2:     # both workers inside a cell
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep did not start two cells"
            time.sleep(0.1)
        below = _descendants(proc.pid)
        workers = {int(p.read_text()) for p in (tmp_path / "out").glob("cells/*/pid")}
        assert len(workers) == 2 and workers <= below
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in below) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = sorted(p for p in below if _alive(p))
        assert not left, f"processes left behind by the killed sweep: {left}"
    finally:
        for p in [proc.pid, *below]:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


@pytest.mark.parametrize("closed", ["stdout", "stdout and stderr"])
def test_closed_stdout_never_aborts_the_sweep(tmp_path, closed):
    """`hhcal ablate ... | head -1`: the reader of stdout (and of stderr) gone before the first
    line; every cell still runs, the tables are written and the exit status is 0."""
    err = tmp_path / "stderr.txt"
    with open(err, "w") as fh:
        proc = _sweep_process(tmp_path, "toy_cell", 1, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE if "stderr" in closed else fh)
        proc.stdout.close()
        if proc.stderr is not None:
            proc.stderr.close()
        rc = proc.wait(timeout=120)
    log = err.read_text()
    assert rc == 0, log
    assert "Traceback" not in log and "Error" not in log, log
    if "stderr" not in closed:
        assert "12/12 cells finished" in log
    assert calls(tmp_path / "out") == 12 and len(pd.read_csv(tmp_path / "out" / "results.csv")) == 12
    assert (tmp_path / "out" / "report.md").is_file()


def test_results_table_is_tidy_and_timings_are_apart(tmp_path):
    run_sweep(parse(TOY), tmp_path, workers=1, cell_fn=toy_cell, quiet=True)
    df = pd.read_csv(tmp_path / "results.csv")
    assert len(df) == 12 and df["cell_id"].is_unique
    for col in (*FACTORS, "seed", "rms_central", "rms_ame", "angle_p95_deg_ocam", "angle_p95_deg_ame"):
        assert col in df, col
    assert not [c for c in df if "total_s" in c or "timing" in c]
    assert len(pd.read_csv(tmp_path / "timings.csv")) == 12
    assert "shift_scale" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "rms_vs_shift_scale.png").stat().st_size > 1000


# --- the real pipeline ---------------------------------------------------------------------------

def central_truth_lens(path: Path) -> str:
    """pancam_strong (the scene scales it to 512 px) without the hyper-hemispherical polynomial: its only non-centrality is
    the pupil shift, so at shift scale 0 it is exactly a central ocam lens of order 4."""
    d = lm.to_dict(lm.resolve("pancam_strong"))
    d["ame"]["hh"] = [0.0, 0.0]
    d["name"] = "pancam_strong single polynomial"
    lm.save(lm.from_dict(d), path)
    return str(path)


FAST = ("[calib]\name = { rho_s = %s, nested = false }\n[scene_overrides]\n\"poses.count\" = 12\n"
        "\"poses.distance_mm\" = [400.0, 3000.0]\n")


@pytest.fixture(scope="module")
def shift_sweep(tmp_path_factory):
    """One real sweep through the command line, shift scale 0..2 with 0.1 px noise, run once for the
    checks below."""
    tmp = tmp_path_factory.mktemp("shift")
    lens = central_truth_lens(tmp / "lens.toml")
    rho_s = lm.load(lens).rho_s * 0.25                     # as the scene (image_scale 0.25) renders it
    text = sweep_text("shift_scale = [0.0, 0.5, 1.0, 2.0]", FAST % rho_s, seeds="[5]").replace(
        '"pancam_like"', '"lens.toml"')
    (tmp / "sweep.toml").write_text(text)
    rc = hhcal(["ablate", "--sweep", str(tmp / "sweep.toml"), "--out", str(tmp / "out"), "--workers", "2", "--quiet"])
    return load_sweep(tmp / "sweep.toml"), tmp, rc


def test_pipeline_shift_zero_matches_central_and_central_error_grows(shift_sweep):
    sw, tmp, rc = shift_sweep
    assert rc == 0
    df = pd.read_csv(tmp / "out" / "results.csv").sort_values("shift_scale")
    assert len(df) == 4
    noise = 0.1
    s0 = df.iloc[0]
    # a central truth at shift 0: both fits reach the noise (per coordinate, less the fitted fraction)
    assert 0.8 * noise < s0["rms_ame"] < 1.05 * noise and 0.8 * noise < s0["rms_central"] < 1.05 * noise
    assert abs(s0["rms_central"] - s0["rms_ame"]) < 0.05 * noise
    rc = df["rms_central"].to_numpy()
    assert np.all(np.diff(rc) > 0), rc                                   # grows with the shift
    assert rc[-1] > 1.5 * noise                                          # and leaves the noise behind
    assert np.all(df["rms_ame"] < 1.05 * noise), df["rms_ame"]            # AME stays at the noise
    assert np.all(np.diff(df["angle_p95_deg_ocam"].to_numpy()) > 0)      # so do the central ray errors
    c = pd.read_csv(tmp / "out" / "crossing.csv")
    assert len(c) == 1 and c["status"][0] == "crossed" and 0 < c["crossing_shift"][0] < 1
    assert "exceeds the noise 0.1 px (corner noise) at shift scale" in (tmp / "out" / "report.md").read_text()


@pytest.fixture(scope="class")
def dask_cluster():
    """One Dask LocalCluster (2 worker processes) for the Dask checks of TestDask: each sweep is its own
    client of the scheduler, as sweeps sent to a running cluster are, so a cluster per test would only
    add its start (about 5 CPU-s: two processes importing distributed and the cell's modules). Class
    scope: closed as soon as the last of them ends (an idle cluster's workers keep polling)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        yield cl


class TestDask:
    def test_dask_local_cluster_matches_local_pool(self, shift_sweep, dask_cluster, tmp_path):
        sw, tmp, _ = shift_sweep
        d = run_sweep(sw, tmp_path / "dask", scheduler=dask_cluster.scheduler_address, quiet=True)
        assert d["done"] == 4 and not d["failed"]
        assert (tmp_path / "dask" / "results.csv").read_bytes() == (tmp / "out" / "results.csv").read_bytes()

    def test_dask_path_runs_toy_cells_like_the_pool(self, dask_cluster, tmp_path):
        sw = parse(TOY)
        run_sweep(sw, tmp_path / "pool", workers=2, cell_fn=toy_cell, quiet=True, report=False)
        part = run_sweep(sw, tmp_path / "dask", scheduler=dask_cluster.scheduler_address, cell_fn=toy_cell,
                         max_cells=4, quiet=True, report=False)
        rest = run_sweep(sw, tmp_path / "dask", scheduler=dask_cluster.scheduler_address, cell_fn=toy_cell,
                         quiet=True, report=False)
        assert part["ran"] == 4 and rest["ran"] == 8 and not rest["failed"]
        assert (tmp_path / "pool" / "results.csv").read_bytes() == (tmp_path / "dask" / "results.csv").read_bytes()


# --- studies with few views (issue 14 part 3) ----------------------------------------------------

def test_sweep_of_an_eight_pose_scene_finishes_every_cell(tmp_path):
    """8 poses, every 5th held out: the held-out refit has one view (pose 4), and a pose fit of one
    view is not the intrinsics' degenerate set "every view shows the board in the same place"."""
    text = (f'lens = "pancam_like"\nscene = "{SCENE}"\nseeds = [1]\nmodels = ["ame"]\ncorners = "truth"\n'
            'noise_px = 0.1\nheld_out_every = 5\nrho_s = "fixed"\n[calib]\name = { nested = false }\n'
            '[factors]\nshift_scale = [0.0, 1.0, 2.0]\n')
    (tmp_path / "sweep.toml").write_text(text)
    sw = load_sweep(tmp_path / "sweep.toml")
    assert [c.study["scene"]["poses"]["count"] for c in expand(sw)] == [8] * 3
    rc = hhcal(["ablate", "--sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "out"), "--workers", "1",
                "--quiet"])
    df = pd.read_csv(tmp_path / "out" / "results.csv")
    errors = [p.read_text().splitlines()[0] for p in (tmp_path / "out" / "cells").glob("*/error.txt")]
    assert rc == 0 and len(df) == 3 and not errors, errors
    for c in expand(sw):
        s = json.loads((tmp_path / "out" / "cells" / c.id / "summary.json").read_text())
        assert s["held_out_split"] == {"every": 5, "views": 1, "corners": 54, "outside_field": 0}
        # AME is the truth's family: one view, its 6 pose parameters fitted to 108 coordinates with
        # 0.1 px noise, gives an RMS per coordinate of 0.1 sqrt(1 - 6/108) = 0.097 px, whose relative
        # standard deviation is 1 / sqrt(2 * 102) = 7%: within 4 of them
        held = s["held_out"]["ame"]["rms_coord"]
        assert abs(held / 0.097 - 1) < 4 * 0.07, held


def test_held_out_view_too_small_for_a_pose_fit_leaves_an_empty_held_out_set():
    """A held-out board found with 5 corners (a pose fit takes 8) is left out: the held-out set ends
    empty instead of failing the study."""
    from harness.pipeline import split_held_out

    rows = [(pose, k) for pose in range(8) for k in range(5 if pose == 4 else 54)]
    corners = pd.DataFrame({"pose": [p for p, _ in rows], "corner": [k for _, k in rows],
                            "X": 0.0, "Y": 0.0, "Z": 0.0, "u": 1.0, "v": 1.0})
    train, held = split_held_out(corners, 5)
    assert len(held) == 0 and sorted(train["pose"].unique()) == [0, 1, 2, 3, 5, 6, 7]
    train, held = split_held_out(corners, 3)                 # poses 2 and 5 held, both whole
    assert sorted(held["pose"].unique()) == [2, 5] and len(held) == 108 and len(train) == 5 * 54 + 5


@pytest.mark.parametrize("name", ["ablation_default.toml", "ablation_ci.toml"])
def test_shipped_sweeps_expand(name, capsys):
    """The cells are the crossing of the levels the file lists, read here from the raw TOML (not
    the parser's count): parts in file order, factors crossed in file order, seeds innermost, and
    each part's and the file's constants in every cell of that part."""
    import itertools
    import tomllib

    raw = tomllib.loads((ROOT / "scenes" / name).read_text())
    parts = raw.get("parts") or [{"name": "main", "factors": raw["factors"]}]

    def level(factor, v):      # a distance level of one [lo, hi] range is a list of one range
        return [v] if factor == "distance_mm" and not isinstance(v[0], list) else v

    expected = [(p["name"], list(zip(p["factors"], combo)), seed)
                for p in parts for combo in itertools.product(*p["factors"].values()) for seed in raw["seeds"]]
    cells = expand(load_sweep(ROOT / "scenes" / name))
    assert [(c.part, list(c.levels.items()), c.seed) for c in cells] == \
        [(part, [(f, level(f, v)) for f, v in levels], seed) for part, levels, seed in expected]
    for c in cells:
        part = next(p for p in parts if p["name"] == c.part)
        for f, v in [(f, v) for f, v in {**raw, **part}.items() if f in FACTORS]:
            assert c.effective[f] == level(f, v), (c.label(), f)
    assert all(c.study["corners"] == "truth" for c in cells)     # no rendering: fits the make target's budget
