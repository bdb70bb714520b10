"""Detection of many images: a folder of images (blind) or a rendered data set (SPEC 5, blind or
seeded), as (corners table, per-image report).

Blind detection knows only the images and what a user can give: the board (a data set's
scene.toml, or --inner/--square-mm) and, optionally, the valid-pixel region (--mask, --circle);
otherwise that region is measured from each image (region.measure_valid). It reads none of a data
set's lens.toml, truth.csv, poses.csv or manifest.json, so a data set is detected exactly as its
bare images are. Seeded detection reads the truth (its start positions) and leaves the pixels
outside the truth lens's image circle out of the subpixel fit.

Images are independent: a data set's images are detected by up to MAX_JOBS worker processes
(workers.py: one BLAS thread each), results in image order and identical to a serial run (each
image's board search starts from OpenCV's initial random state either way, see
finders.search_fresh; the rest is the same arithmetic on the same pixels). HHCAL_DETECT_JOBS=N sets the
number (1: serial); a process that is itself a pool worker (a sweep cell) detects serially."""
from __future__ import annotations

import multiprocessing
import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .blind import detect_blind
from .images import DetectError, ImageError, board_from_inner, read_image
from .region import image_circle_mask, measure_valid
from .result import empty_result
from .seeded import SEEDED_MAX_MOVE, detect_seeded, seed_positions
from .tables import result_tables


def _progress(i, n, path, res, quiet):
    if not quiet:
        state = f"{res.n_corners} corners" if res.ok else res.reason
        print(f"detect [{i + 1}/{n}] {Path(path).name}: {state}", file=sys.stderr, flush=True)


MAX_JOBS = 2                # worker processes for a data set's images (the development machine has 2 cores)
MIN_PARALLEL = 4            # fewer images than this are detected serially (a worker costs ~2 s to start)


def default_jobs() -> int:
    """Worker processes for detection: HHCAL_DETECT_JOBS, else 1 in a pool worker (a sweep cell runs
    beside others), else min(MAX_JOBS, the cores this process may use)."""
    env = os.environ.get("HHCAL_DETECT_JOBS")
    if env:
        try:
            jobs = int(env)
        except ValueError:
            jobs = 0
        if jobs < 1:
            raise DetectError(f"HHCAL_DETECT_JOBS={env!r}: must be a whole number >= 1")
        return jobs
    if multiprocessing.parent_process() is not None:
        return 1
    return max(1, min(MAX_JOBS, len(os.sched_getaffinity(0))))


@dataclass
class BlindTask:
    """Blind detection of one image (picklable, for worker processes): board and region rule."""
    board: object
    region: object = measure_valid

    def __call__(self, i, img):
        return detect_blind(img, self.board, self.region(img))


@dataclass
class SeededTask:
    """Seeded detection of image i from its seeds (picklable, for worker processes)."""
    board: object
    seeds: list
    max_move: float
    valid: object = None

    def __call__(self, i, img):
        return detect_seeded(img, self.board, *self.seeds[i], max_move=self.max_move, valid=self.valid)


def detect_one(per_image, board, i, path):
    """ImageResult of image i: per_image on the image read, or the reason it cannot be read."""
    try:
        return per_image(i, read_image(path))
    except ImageError as exc:
        return empty_result(board, str(exc))


def _picklable(obj) -> bool:
    try:
        pickle.dumps(obj)
        return True
    except (pickle.PicklingError, AttributeError, TypeError):
        return False


def run_images(paths, board, per_image, quiet, jobs=1):
    """per_image(i, img) -> ImageResult for every image (an image that cannot be read gets its
    reason); (corners, report) with pose = index of the image in paths. jobs > 1: that many worker
    processes (see the module docstring) where per_image can be sent to them (a BlindTask or
    SeededTask; anything else runs serially) and there are at least MIN_PARALLEL images."""
    paths = list(paths)
    jobs = min(jobs, len(paths))
    if jobs > 1 and len(paths) >= MIN_PARALLEL and _picklable(per_image):
        from .workers import run_parallel
        results = run_parallel(per_image, paths, jobs)
    else:
        results = (detect_one(per_image, board, i, p) for i, p in enumerate(paths))
    out = []
    for i, (path, res) in enumerate(zip(paths, results)):
        out.append(res)
        _progress(i, len(paths), path, res, quiet)
    return result_tables(board, out, paths)


def detect_images(paths, inner, square_mm, mode="blind", quiet=True, region=measure_valid, jobs=None):
    """Blind detection on any images: (corners_df, report_df); pose = index of the image in paths.
    region: img -> valid mask or None (region.region_rule: measured, or the user's mask or circle);
    jobs: worker processes (None: default_jobs())."""
    if mode != "blind":
        raise DetectError(f"images without truth can only be detected blind, not {mode!r}")
    board = board_from_inner(inner, square_mm)
    paths = [Path(p) for p in paths]
    return run_images(paths, board, BlindTask(board, region), quiet, default_jobs() if jobs is None else jobs)


def detect_dataset(directory, mode="blind", seed_offset_px=0.5, seed=0, quiet=True, region=measure_valid, jobs=None):
    """Detect every image of a rendered data set (SPEC 5): (corners_df, report_df), pose ids of the set.

    blind: the board from scene.toml and the images (pose ids from their names), nothing else
    (see the module docstring); region as in detect_images.
    seeded: start from the truth plus an offset of seed_offset_px in a random direction (seeded,
    deterministic), refine; corners that are not visible in the truth are not refined, corners that
    end farther than 3 x seed_offset_px + 0.5 px from their start are dropped (run off); the pixels
    outside the truth lens's image circle (image_circle_mask) are left out of the subpixel fit.
    jobs: worker processes (None: default_jobs(); the results do not depend on it)."""
    if mode not in ("blind", "seeded"):
        raise DetectError(f"mode must be blind or seeded, not {mode!r}")
    if mode == "blind":
        board, paths, poses = blind_inputs(directory)
        per_image = BlindTask(board, region)
    else:
        ds = load_dataset(directory)
        board = scene_board(ds.scene)
        valid = image_circle_mask(ds.lens)
        paths = list(ds.image_paths)
        poses = [int(k) for k in ds.poses["pose"]]
        seeds = seed_positions(ds.truth, board, poses, seed_offset_px, seed)
        max_move = SEEDED_MAX_MOVE * seed_offset_px + 0.5
        per_image = SeededTask(board, seeds, max_move, valid)
    corners, report = run_images(paths, board, per_image, quiet, default_jobs() if jobs is None else jobs)
    index = np.asarray(poses)
    corners["pose"] = index[corners["pose"].to_numpy(dtype=int)]
    report["pose"] = index[report["pose"].to_numpy(dtype=int)]
    return corners, report


def blind_inputs(directory):
    """What blind detection reads of a data set: (board from scene.toml, image paths, pose ids from
    the image names images/pose_NNN.exr, in pose order)."""
    from scenes.scene import load_scene

    directory = Path(directory)
    if not (directory / "scene.toml").is_file():
        raise DetectError(f"{directory}: no scene.toml: not a data set (a folder of images needs --inner and --square-mm)")
    found = []
    for p in (directory / "images").glob("pose_*.exr"):
        try:
            found.append((int(p.stem[len("pose_"):]), p))
        except ValueError:
            continue
    if not found:
        raise DetectError(f"{directory}: no images/pose_NNN.exr: an empty or unfinished data set")
    found.sort()
    return scene_board(load_scene(directory / "scene.toml")), [p for _, p in found], [k for k, _ in found]


def load_dataset(directory):
    """harness.dataset.load_dataset, DetectError for a folder that does not exist."""
    from harness.dataset import load_dataset as load

    directory = Path(directory)
    if not directory.is_dir():
        raise DetectError(f"{directory}: no such folder")
    return load(directory)


def scene_board(scene):
    """The board of a scene, checked as a board given on the command line is (a ChArUco board as it is)."""
    if scene.board.kind != "chessboard":
        return scene.board
    return board_from_inner(scene.board.inner, scene.board.square_mm)
