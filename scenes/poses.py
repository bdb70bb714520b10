"""The pose generator (SPEC 4): board poses from a scene and a lens, deterministic from the seed.

Poses are board -> camera (X_cam = R X_board + t), Rodrigues vector, mm. The board centre
sits on a line of sight from the lens; lines of sight come from a shifted R2 low-discrepancy
sequence mapped to equal solid angle (so the field is covered evenly, not just on average);
distance, tilt, tilt azimuth and in-plane roll are drawn from the seeded generator. A board
that shows fewer than MIN_VISIBLE_FRACTION of its corners, or shows a corner more obliquely
than max_view_deg (grazing views make slivers no detector can measure), is redrawn on the
same line of sight (distance, tilt, roll), so the directions stay uniform in solid angle.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.rotations import matrix_to_rodrigues
from common.tables import POSE_COLUMNS

from .scene import Scene, SceneError, load_scene

MIN_VISIBLE_FRACTION = 0.25
MAX_REDRAWS = 200


# --- poses ---------------------------------------------------------------------------------

def _r2_points(n: int, shift: np.ndarray) -> np.ndarray:
    """(n, 2) points of Roberts' R2 low-discrepancy sequence in [0, 1)^2, shifted."""
    g = 1.32471795724474602596   # plastic number
    alpha = np.array([1 / g, 1 / g ** 2])
    return np.mod(shift + np.arange(1, n + 1)[:, None] * alpha, 1.0)


def lines_of_sight(scene: Scene, n: int, rng) -> np.ndarray:
    """(n, 3) unit directions, even in solid angle over the scene's zenith and azimuth ranges."""
    z0, z1 = np.radians(scene.poses["zenith_deg"])
    a0, a1 = np.radians(scene.poses["azimuth_deg"])
    s = _r2_points(n, rng.uniform(0, 1, 2))
    s = s[rng.permutation(n)]          # the sequence order would correlate with the pose index
    cz = np.cos(z0) + s[:, 0] * (np.cos(z1) - np.cos(z0))
    az = a0 + s[:, 1] * (a1 - a0)
    sz = np.sqrt(np.clip(1 - cz * cz, 0, None))
    return np.stack([sz * np.cos(az), sz * np.sin(az), cz], axis=-1)


def _perp_basis(v: np.ndarray):
    """Two unit vectors orthogonal to the unit vectors v (n, 3) and to each other."""
    helper = np.where(np.abs(v[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(helper, v)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(v, e1)


def _board_poses(scene: Scene, los: np.ndarray, dist: np.ndarray, rng):
    """Rotations and translations placing the board centre at dist * los, tilted and rolled."""
    n = len(los)
    t0, t1 = np.radians(scene.poses["tilt_deg"])
    tilt = rng.uniform(t0, t1, n)
    psi = rng.uniform(0, 2 * np.pi, n)
    roll = rng.uniform(0, 2 * np.pi, n)
    e1, e2 = _perp_basis(los)
    normal = np.cos(tilt)[:, None] * los + np.sin(tilt)[:, None] * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    f1, f2 = _perp_basis(normal)
    bx = np.cos(roll)[:, None] * f1 + np.sin(roll)[:, None] * f2
    by = np.cross(normal, bx)
    R = np.stack([bx, by, normal], axis=-1)       # columns: board axes in the camera frame
    t = dist[:, None] * los - R @ scene.board.centre
    return R, t


def corner_visibility(lens, scene: Scene, R: np.ndarray, t: np.ndarray):
    """Every corner of every pose: camera points P (n, N, 3), pixels q (n, N, 2), valid (in front
    and inside the image circle), in_sensor (valid and inside the sensor)."""
    X = scene.board.corners_board()
    P = np.einsum("nij,kj->nki", R, X) + t[:, None, :]
    q, valid = lens.project(P)
    in_sensor = valid & lens.in_sensor(np.where(valid[..., None], q, 0.0))
    return P, q, valid, in_sensor


def view_angle_deg(P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(n, N) angle between the line of sight to each corner P (n, N, 3) and its board's normal."""
    normal = R[:, None, :, 2]
    c = np.sum(P * normal, axis=-1) / np.linalg.norm(P, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def generate_poses(scene, lens) -> pd.DataFrame:
    """Board poses (common.tables.POSE_COLUMNS), deterministic from scene.seed; see the module docstring."""
    scene = load_scene(scene)
    lens = lm.resolve(lens) if isinstance(lens, (str, Path)) else lens
    scene.validate(lens)
    rng = np.random.default_rng([scene.seed, 0x905E])
    ranges = scene.distance_ranges
    per_line = len(ranges) if scene.poses["mode"] == "near_far" else 1
    n_lines = scene.count // per_line
    los = np.repeat(lines_of_sight(scene, n_lines, rng), per_line, axis=0)
    lo = np.array([ranges[k % len(ranges)][0] for k in range(scene.count)])
    hi = np.array([ranges[k % len(ranges)][1] for k in range(scene.count)])
    R = np.empty((scene.count, 3, 3))
    t = np.empty((scene.count, 3))
    todo = np.arange(scene.count)
    need = MIN_VISIBLE_FRACTION * scene.board.n_corners
    for _ in range(MAX_REDRAWS):
        Rn, tn = _board_poses(scene, los[todo], rng.uniform(lo[todo], hi[todo]), rng)
        P, _, _, seen = corner_visibility(lens, scene, Rn, tn)
        ok = (seen.sum(axis=1) >= need) & (view_angle_deg(P, Rn).max(axis=1) <= scene.poses["max_view_deg"])
        R[todo[ok]], t[todo[ok]] = Rn[ok], tn[ok]
        todo = todo[~ok]
        if todo.size == 0:
            break
    else:
        k = int(todo[0])
        zen = math.degrees(math.acos(np.clip(los[k, 2], -1, 1)))
        raise SceneError(f"{scene.source}: the board cannot fit the field: after {MAX_REDRAWS} draws, pose {k} "
                         f"(zenith {zen:.1f} deg) never shows {MIN_VISIBLE_FRACTION:.0%} of its corners in the image "
                         f"with every corner seen within max_view_deg = {scene.poses['max_view_deg']:g}")
    rv = matrix_to_rodrigues(R)
    df = pd.DataFrame(np.column_stack([rv, t]), columns=POSE_COLUMNS[1:])
    df.insert(0, "pose", np.arange(scene.count))
    return df
