"""Random scenes for the robustness suite nothing is tuned on (issue 16, part 3).

    from scenes.random_scene import random_scene
    scene = random_scene(seed, lens, boards=8)     # a scenes.scene.Scene; scene.to_toml() reproduces it

A random scene is an ordinary scene dictionary (SPEC 4), so it renders with harness.render and,
written as scene.toml, gives the same poses again (the pose generator draws from the scene's
seed). What is drawn, from the seed alone (numpy's SeedSequence), given the lens:

- the board: columns in SQUARES_X and rows in SQUARES_Y of squares, one count even and one odd
  (no 180-degree symmetry); kind "charuco" (scenes.board.CharucoBoard) adds a marker of
  DICTIONARY in every white square, its side a ratio drawn from MARKER_RATIOS of the square's;
- the distances: a range [d_lo, d_hi] inside DISTANCE_MM, d_lo log-uniform, d_hi / d_lo in
  DISTANCE_SPAN (capped at the range's end);
- the square size: such that a square seen head-on on the axis at the farthest distance spans
  FAR_SQUARE_PX pixels of this lens (CHARUCO_FAR_SQUARE_PX for ChArUco boards, whose markers need
  about 2 px for each of their 7 cells across 0.6-0.8 of a square) (its pixels per radian at the axis, measured with project), and
  the board seen head-on on the axis at the nearest distance still fits the image (SPEC 4's check);
- the poses: board centres uniform in solid angle over the lens's whole field (0 to its
  max_zenith_deg: boards near the rim cross it, and the pose generator keeps those showing at least
  a quarter of their corners), all azimuths, tilts in TILT_DEG. Where the sensor's edges cut the
  image circle, the centres reach the largest zenith seen on the sensor at every azimuth
  (sensor_zenith_deg): boards there cross the sensor's edge, and a line of sight beyond it would
  show no board at some azimuths. A draw whose poses cannot be placed (scenes.poses) is drawn again.
"""
from __future__ import annotations

import math

import numpy as np

from .poses import generate_poses
from .scene import Scene, SceneError

SQUARES_X = (5, 12)
SQUARES_Y = (4, 9)
DISTANCE_MM = (300.0, 5000.0)
NEAR_MM = (300.0, 2500.0)        # where the nearest distance is drawn
DISTANCE_SPAN = (1.5, 3.0)
FAR_SQUARE_PX = (8.0, 20.0)
CHARUCO_FAR_SQUARE_PX = (24.0, 48.0)
TILT_DEG = (0.0, 60.0)
MAX_VIEW_DEG = 70.0              # SPEC 4's default: no corner seen more obliquely
MAX_TRIES = 50
KINDS = ("chessboard", "charuco")
DICTIONARY = "DICT_5X5_1000"
MARKER_RATIOS = (0.6, 0.7, 0.75, 0.8)


def axis_px_per_rad(lens) -> float:
    """Pixels per radian at the optical axis, measured through project (any model)."""
    eps = 1e-3
    q, ok = lens.project(np.array([[0.0, 0.0, 1e6], [1e6 * math.sin(eps), 0.0, 1e6 * math.cos(eps)],
                                   [0.0, 1e6 * math.sin(eps), 1e6 * math.cos(eps)]]))
    if not ok.all():
        raise SceneError("the lens does not see its own axis")
    return float(np.sqrt(np.linalg.norm(q[1] - q[0]) * np.linalg.norm(q[2] - q[0])) / eps)


def sensor_zenith_deg(lens, n_azimuth: int = 360) -> float:
    """The largest zenith (deg, up to max_zenith_deg) whose whole azimuth circle projects onto the sensor."""
    phi = np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False)

    def on_sensor(zen_deg):
        z = math.radians(zen_deg)
        d = np.stack([np.sin(z) * np.cos(phi), np.sin(z) * np.sin(phi), np.full(phi.shape, math.cos(z))], -1)
        q, ok = lens.project(d * 1e6)
        return bool((ok & lens.in_sensor(np.where(ok[:, None], q, 0.0))).all())

    hi = lens.max_zenith_deg - 0.01
    if on_sensor(hi):
        return float(lens.max_zenith_deg)
    lo = 0.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if on_sensor(mid) else (lo, mid)
    return lo


def _squares(rng) -> list:
    sx = int(rng.integers(SQUARES_X[0], SQUARES_X[1] + 1))
    sy = int(rng.integers(SQUARES_Y[0], SQUARES_Y[1] + 1))
    if (sx + sy) % 2 == 0:
        sy = sy + 1 if sy < SQUARES_Y[1] else sy - 1
    return [sx, sy]


def random_scene_dict(seed: int, lens, boards: int = 8, spp: int = 16, kind: str = "chessboard") -> dict:
    """The scene dictionary (SPEC 4) of a random scene for this lens; see the module docstring."""
    if kind not in KINDS:
        raise SceneError(f"random scenes have boards of kind {' or '.join(KINDS)}, not {kind!r}")
    rng = np.random.default_rng([int(seed), 0x5CE7])
    f_px = axis_px_per_rad(lens)
    z_max = sensor_zenith_deg(lens)
    for _ in range(MAX_TRIES):
        squares = _squares(rng)
        d_lo = math.exp(rng.uniform(math.log(NEAR_MM[0]), math.log(NEAR_MM[1])))
        d_hi = min(DISTANCE_MM[1], d_lo * rng.uniform(*DISTANCE_SPAN))
        square_mm = rng.uniform(*(CHARUCO_FAR_SQUARE_PX if kind == "charuco" else FAR_SQUARE_PX)) / f_px * d_hi
        board = {"squares": squares, "square_mm": round(square_mm, 3)}
        if kind == "charuco":
            board.update(kind=kind, dictionary=DICTIONARY, marker_ratio=float(rng.choice(MARKER_RATIOS)))
        d = {"seed": int(seed), "name": f"random_{kind}_{seed}" if kind != "chessboard" else f"random_{seed}",
             "board": board,
             "poses": {"mode": "uniform", "count": int(boards), "zenith_deg": [0.0, z_max],
                       "azimuth_deg": [0.0, 360.0], "distance_mm": [round(d_lo, 1), round(d_hi, 1)],
                       "tilt_deg": list(TILT_DEG), "max_view_deg": MAX_VIEW_DEG},
             "render": {"spp": int(spp), "sampler": "stratified", "variant": "auto"}}
        scene = Scene(d, f"random scene {seed}")
        try:
            generate_poses(scene, lens)     # the board fits the image head-on at the nearest distance, poses place
        except SceneError:
            continue
        return scene.to_dict()
    raise SceneError(f"random scene {seed}: no board fits {lens.name or 'the lens'} in {MAX_TRIES} draws")


def random_scene(seed: int, lens, boards: int = 8, spp: int = 16, kind: str = "chessboard") -> Scene:
    """random_scene_dict as a Scene."""
    return Scene(random_scene_dict(seed, lens, boards, spp, kind), f"random scene {seed}")
