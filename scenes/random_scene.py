"""Random scenes for the robustness suite nothing is tuned on (issue 16, part 3).

    from scenes.random_scene import random_scene
    scene = random_scene(seed, lens, boards=8)     # a scenes.scene.Scene; scene.to_toml() reproduces it

A random scene is an ordinary scene dictionary (SPEC 4), so it renders with harness.render and,
written as scene.toml, gives the same poses again (the pose generator draws from the scene's
seed). What is drawn, from the seed alone (numpy's SeedSequence), given the lens:

- the board: columns in SQUARES_X and rows in SQUARES_Y of squares, one count even and one odd
  (no 180-degree symmetry);
- the distances: a range [d_lo, d_hi] inside DISTANCE_MM, d_lo log-uniform, d_hi / d_lo in
  DISTANCE_SPAN (capped at the range's end);
- the square size: such that a square seen head-on on the axis at the farthest distance spans
  FAR_SQUARE_PX pixels of this lens (its pixels per radian at the axis, measured with project), and
  the board seen head-on on the axis at the nearest distance still fits the image (SPEC 4's check);
- the poses: board centres uniform in solid angle over the lens's whole field (0 to its
  max_zenith_deg: boards near the rim cross it, and the pose generator keeps those showing at least
  a quarter of their corners), all azimuths, tilts in TILT_DEG.
"""
from __future__ import annotations

import math

import numpy as np

from .scene import Scene, SceneError

SQUARES_X = (5, 12)
SQUARES_Y = (4, 9)
DISTANCE_MM = (300.0, 5000.0)
NEAR_MM = (300.0, 2500.0)        # where the nearest distance is drawn
DISTANCE_SPAN = (1.5, 3.0)
FAR_SQUARE_PX = (8.0, 20.0)
TILT_DEG = (0.0, 60.0)
MAX_VIEW_DEG = 70.0              # SPEC 4's default: no corner seen more obliquely
MAX_TRIES = 50


def axis_px_per_rad(lens) -> float:
    """Pixels per radian at the optical axis, measured through project (any model)."""
    eps = 1e-3
    q, ok = lens.project(np.array([[0.0, 0.0, 1e6], [1e6 * math.sin(eps), 0.0, 1e6 * math.cos(eps)],
                                   [0.0, 1e6 * math.sin(eps), 1e6 * math.cos(eps)]]))
    if not ok.all():
        raise SceneError("the lens does not see its own axis")
    return float(np.sqrt(np.linalg.norm(q[1] - q[0]) * np.linalg.norm(q[2] - q[0])) / eps)


def _squares(rng) -> list:
    sx = int(rng.integers(SQUARES_X[0], SQUARES_X[1] + 1))
    sy = int(rng.integers(SQUARES_Y[0], SQUARES_Y[1] + 1))
    if (sx + sy) % 2 == 0:
        sy = sy + 1 if sy < SQUARES_Y[1] else sy - 1
    return [sx, sy]


def random_scene_dict(seed: int, lens, boards: int = 8, spp: int = 16) -> dict:
    """The scene dictionary (SPEC 4) of a random scene for this lens; see the module docstring."""
    rng = np.random.default_rng([int(seed), 0x5CE7])
    f_px = axis_px_per_rad(lens)
    for _ in range(MAX_TRIES):
        squares = _squares(rng)
        d_lo = math.exp(rng.uniform(math.log(NEAR_MM[0]), math.log(NEAR_MM[1])))
        d_hi = min(DISTANCE_MM[1], d_lo * rng.uniform(*DISTANCE_SPAN))
        square_mm = rng.uniform(*FAR_SQUARE_PX) / f_px * d_hi
        d = {"seed": int(seed), "name": f"random_{seed}",
             "board": {"squares": squares, "square_mm": round(square_mm, 3)},
             "poses": {"mode": "uniform", "count": int(boards), "zenith_deg": [0.0, float(lens.max_zenith_deg)],
                       "azimuth_deg": [0.0, 360.0], "distance_mm": [round(d_lo, 1), round(d_hi, 1)],
                       "tilt_deg": list(TILT_DEG), "max_view_deg": MAX_VIEW_DEG},
             "render": {"spp": int(spp), "sampler": "stratified", "variant": "auto"}}
        scene = Scene(d, f"random scene {seed}")
        try:
            scene.validate(lens)            # the board fits the image head-on at the nearest distance
        except SceneError:
            continue
        return scene.to_dict()
    raise SceneError(f"random scene {seed}: no board fits {lens.name or 'the lens'} in {MAX_TRIES} draws")


def random_scene(seed: int, lens, boards: int = 8, spp: int = 16) -> Scene:
    """random_scene_dict as a Scene."""
    return Scene(random_scene_dict(seed, lens, boards, spp), f"random scene {seed}")
