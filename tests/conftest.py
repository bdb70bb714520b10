import os
from pathlib import Path

# Under pytest-xdist both cores are already busy with one test each, so numpy's OpenBLAS runs on one
# thread in each worker (and in the processes they start) instead of two threads per worker waiting on
# each other for a core: measured on tests/test_calib.py's noise trials, 13.6 -> 12.2 CPU-s (two runs
# each, alternated); no effect on detection or rendering. Set before numpy is imported; an explicit
# value is left as it is.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HHCAL_SHARED", ROOT.parent / "shared"))

# Under pytest-xdist (`-n 2 --dist loadgroup --no-loadscope-reorder`, README): the tests of a file that
# share a module-scoped fixture of that file (a render, a detection, a study), directly or through another
# such fixture, run in one worker, so that fixture is computed once; one group per set of tests linked by
# such fixtures, not per file, so that a file's independent fixtures (test_detect's rendered scenes, its
# 32-board set, its rim set) go to whichever worker is free. The tests that read the real image sets'
# detections (real_sets below: tests/test_detect.py and tests/test_calib_real.py) run in one worker
# together, so those are made once per run; every other test is handed out on its own. The work is handed
# out longest first (files in the order of their CPU seconds, measured with HHCAL_TEST_CPU_LOG: README's
# test profile), so that no worker is left alone with a long group or a Monte Carlo at the end. Only
# grouping and order change, never a test.
FIRST = ("test_gates.py", "test_detect.py", "test_calib_real.py", "test_ablate.py", "test_calib_pupil.py",
         "test_calib.py", "test_crossval.py", "test_uncertainty.py", "test_cli.py", "test_aperture_study.py",
         "test_render.py", "test_detect_random.py", "test_data_safety.py", "test_traced.py", "test_charuco.py",
         "test_colour.py")
REAL_GROUP = "real_sets"

# Under pytest-xdist both cores are already busy with one test each: a data set's images are detected
# in this process (batch.default_jobs), not in two more worker processes of their own, each of which
# costs about 2 CPU-s to start (measured: 4 real images, 3.8 CPU-s serially against 7.5 in 2 workers).
# Serial and parallel detection give identical tables (tests/test_detect_parallel.py, which sets its
# jobs itself). An explicit HHCAL_DETECT_JOBS is left as it is.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("HHCAL_DETECT_JOBS", "1")


def _module_fixtures(item) -> set:
    """The fixtures of item's own file with a scope wider than a test that item needs (directly or
    through other fixtures)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return set()
    return {name for name, defs in info.name2fixturedefs.items()
            if any(fd.scope != "function" and fd.baseid.endswith(".py") for fd in defs)}


def xdist_groups(items) -> dict:
    """nodeid -> xdist group of the items that share a computed fixture (see above); items in none are
    left out. Within a file, tests are linked when they need a common module fixture (union-find)."""
    groups, parent = {}, {}

    def find(x):
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    needs = {}
    for it in items:
        if REAL_GROUP in getattr(it, "fixturenames", ()):
            groups[it.nodeid] = REAL_GROUP
            continue
        fx = {(Path(str(it.fspath)).name, name) for name in _module_fixtures(it)}
        if fx:
            needs[it.nodeid] = fx
            first, *rest = sorted(fx)
            for other in rest:
                parent[find(other)] = find(first)
    for nodeid, fx in needs.items():
        file, name = find(next(iter(fx)))
        groups[nodeid] = f"{file}::{name}"
    return groups


def pytest_collection_modifyitems(config, items):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    groups = xdist_groups(items)
    for it in items:
        if it.nodeid in groups:
            it.add_marker(pytest.mark.xdist_group(groups[it.nodeid]))
    rank = {name: k for k, name in enumerate(FIRST)}
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(FIRST)))   # stable: order in a file kept


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With $HHCAL_TEST_CPU_LOG set: one JSON line per test (setup, call and teardown together) with its
    wall and CPU seconds, this process's and its finished children's (the suite's profile by file, in
    CPU seconds that a busy machine does not inflate), and the board-finder server's (cpu_finder:
    detection in this process searches each image in a fork of a server that lives until the process
    ends, so its CPU would otherwise show in no test). Off otherwise."""
    log = os.environ.get("HHCAL_TEST_CPU_LOG")
    if not log:
        return (yield)
    import json
    import resource
    import time

    def cpu():
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime

    w0, (c0, k0), f0 = time.perf_counter(), cpu(), _finder_server_cpu()
    try:
        return (yield)
    finally:
        c1, k1 = cpu()
        f1 = _finder_server_cpu()
        # the same server: its CPU since; one started: all of its; one stopped (reaped, so its whole life is
        # in cpu_children): less what earlier tests were given. Each case is f1 - f0.
        finder = f1[1] - f0[1]
        rec = {"test": item.nodeid, "file": Path(str(item.fspath)).name, "wall": time.perf_counter() - w0,
               "cpu": c1 - c0, "cpu_children": k1 - k0, "cpu_finder": finder,
               "worker": os.environ.get("PYTEST_XDIST_WORKER", "-")}
        with open(log, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _finder_server_cpu():
    """(pid, CPU seconds) of this process's board-finder server (harness.detect.finder_server) and its
    reaped children, the per-image forks (/proc/PID/stat: utime, stime, cutime, cstime); (None, 0.0)
    when none runs."""
    import sys

    srv = getattr(sys.modules.get("harness.detect.finder_server"), "_SERVER", None)
    if srv is None or srv.poll() is not None:
        return None, 0.0
    try:
        fields = Path(f"/proc/{srv.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None, 0.0
    return srv.pid, sum(int(fields[i]) for i in (11, 12, 13, 14)) / os.sysconf("SC_CLK_TCK")


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session")
def shared():
    if not SHARED.is_dir():
        pytest.fail(f"../shared not found at {SHARED} (set HHCAL_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def render_cache(tmp_path_factory):
    """This run's content-addressed render cache (harness.render.render_cached): one data set per
    lens + scene, rendered once and read by every test that asks for it. Under pytest-xdist the
    workers share it (their base temp folders' common parent is the run's own); a worker asking for a
    set another is rendering waits for it. A fresh folder per run: a cache never outlives the code
    that rendered it. Tests must not change a cached set: one that damages files copies it first."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "render-cache"
    root.mkdir(exist_ok=True)
    return root


# The real image sets of ../shared/data/ocamcalib (its README: squares of 32.5 mm, 117 mm; the 190-degree
# set's 30 mm as the tests have always used): inner corners counted from the images, square size.
REAL_BOARDS = {"Fisheye1_": ((8, 6), 32.5), "Fisheye2_": ((8, 6), 117.0), "Fisheye190deg": ((7, 6), 30.0)}


def real_paths(shared, prefix):
    """A real set's images in their numbered order (Fisheye1_2 before Fisheye1_10)."""
    import re

    d = shared / "data" / "ocamcalib"
    paths = sorted(d.glob(f"{prefix}*.jpg"), key=lambda p: int(re.findall(r"(\d+)\.jpg$", p.name)[0]))
    assert paths, f"no {prefix} images in {d}"
    return paths


@pytest.fixture(scope="session")
def real_sets(shared):
    """prefix -> (paths, corners, per-image report): every real set detected blind once per run, as
    `hhcal detect` does (harness.detect.detect_images with the board's inner corners and squares), read
    by tests/test_detect.py (the detector's checks) and tests/test_calib_real.py (the calibrations):
    the same call both made on their own before. The tests using it share one xdist group. Tests must
    not change the tables (they are shared): copy first."""
    from harness.detect import detect_images

    out = {}
    for prefix, (inner, square_mm) in REAL_BOARDS.items():
        paths = real_paths(shared, prefix)
        out[prefix] = (paths,) + tuple(detect_images(paths, inner=inner, square_mm=square_mm))
    return out
