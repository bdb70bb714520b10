"""The board search needs no process per image (issue 19): finders.search_fresh, run in this process
whatever OpenCV's random state was left in, gives the grid of a process forked for the image from a
server that has searched nothing (finder_server, the reference). The state is OpenCV's random
generator, which findChessboardCornersSB advances (the control below); that it decides whether some
boards are found is tests/test_detect.py's test_finders_do_not_depend_on_the_images_searched_before."""
from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from benchmarks.bench_detect import accuracy_scene
from harness import detect as D
from harness.detect import finder_server
from harness.detect.finders import FINDERS, search_fresh

# image 19 of the 32-board scene of tests/test_detect.py: missed by findChessboardCornersSB on the 2x
# image after 19 other images were searched in one process (that test), found by it in a fresh one
POSE, NAMES = 19, ("sb-x2",)


@pytest.fixture(scope="module")
def image(render_cache):
    """Image POSE of the accuracy scene's kind with 32 boards (seed 11) at 1024 px: the set of
    tests/test_detect.py's many_boards (rendered once per run: the same cache entry)."""
    pytest.importorskip("mitsuba")
    from harness.dataset import load_dataset
    from harness.render import render_cached
    from scenes.scene import load_scene

    d = accuracy_scene(1024)
    d["poses"]["count"], d["seed"] = 32, 11
    ds = load_dataset(render_cached(None, load_scene(d), render_cache, progress=False))
    img = D.read_image(ds.image_paths[POSE])
    return D.to_uint8(img), D.scene_board(ds.scene), D.measure_valid(img)


def same(a, b) -> bool:
    (ga, na), (gb, nb) = a, b
    if ga is None or gb is None:
        return ga is None and gb is None and na == nb
    return na == nb and np.array_equal(ga, gb)


def test_fresh_search_is_the_fresh_process_whatever_came_before(image):
    """The finder of the 2x image, from this process's generator left in other states, gives the
    forked reference's grid bit for bit."""
    img8, board, valid = image
    finders = tuple(f for f in FINDERS if f[0] in NAMES)
    reference = finder_server.find(img8, board, valid, NAMES)
    assert reference[0] is not None, reference[1]           # the 2x finder finds this board when fresh
    for s in np.random.default_rng(5).integers(1, 2**31 - 1, 2):
        cv2.setRNGSeed(int(s))                            # this process's generator left elsewhere
        assert same(search_fresh(img8, board, finders, valid), reference)


PROBE = "import cv2, numpy as np; a = np.zeros((1, 8)); cv2.randu(a, 0, 1); print(repr(a.ravel().tolist()))"


def probe():
    a = np.zeros((1, 8))
    cv2.randu(a, 0, 1)
    return a.ravel().tolist()


def test_reset_gives_the_generator_of_a_fresh_process():
    """After findChessboardCornersSB has run here, search_fresh's reset (setRNGSeed(0)) leaves OpenCV's
    generator where a new interpreter's starts (its first draws, from a subprocess); without the reset
    it is elsewhere (the control: SB draws from it)."""
    fresh = eval(subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True).stdout)
    u, v = np.meshgrid(np.arange(320), np.arange(240))
    img8 = np.where(((u - 40) // 30 + (v - 30) // 30) % 2 == 0, 40, 215).astype(np.uint8)
    img8[:30], img8[-30:], img8[:, :40], img8[:, -40:] = 215, 215, 215, 215   # a white border
    ok, _ = cv2.findChessboardCornersSB(img8, (7, 5), flags=cv2.CALIB_CB_EXHAUSTIVE)
    assert ok                                            # SB ran on a board (it drew from the generator)
    assert probe() != fresh
    cv2.findChessboardCornersSB(img8, (7, 5), flags=cv2.CALIB_CB_EXHAUSTIVE)
    cv2.setRNGSeed(0)
    assert probe() == fresh
