"""Synthetic calibration sets for tests and benchmarks: board poses and their exact corners.

Board centres are spread evenly in solid angle over a zenith range and all azimuths, at a
distance drawn log-uniformly (or, in "near_far" mode, each line of sight seen at a near and
a far distance: the poses that make a pupil shift observable, SPEC 11). Each board faces
the camera, tilted and rolled at random, and is kept only if every corner projects inside
the image. Corners are lens_models projections of the board points; noise is optional.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

import lens_models as lm

from common.rotations import matrix_to_rodrigues
from common.tables import POSE_COLUMNS, board_to_camera


def board_points(inner=(9, 6), square_mm=100.0) -> np.ndarray:
    """(nx*ny, 3) inner corners at (i*square, j*square, 0), i along board columns (fastest)."""
    nx, ny = inner
    j, i = np.mgrid[0:ny, 0:nx]
    return np.stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(nx * ny)], axis=1)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _pose_for(direction, distance, tilt, roll, center_b):
    """R, t of a board whose centre lies at distance along direction, normal tilted from -direction."""
    d = _unit(direction)
    helper = np.where(abs(d[2]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    e1 = _unit(np.cross(d, helper))
    e2 = np.cross(d, e1)
    a = roll[1]
    axis = np.cos(a) * e1 + np.sin(a) * e2
    n = -d * np.cos(tilt) + np.cross(axis, -d) * np.sin(tilt)
    hx = _unit(np.cross(n, e1 if abs(np.dot(n, e1)) < 0.9 else e2))
    bx = np.cos(roll[0]) * hx + np.sin(roll[0]) * np.cross(n, hx)
    by = np.cross(n, bx)
    R = np.stack([bx, by, n], axis=1)
    t = distance * d - R @ center_b
    return R, t


def generate_poses(lens, count, rng, *, inner=(9, 6), square_mm=100.0, zenith_deg=(0.0, 135.0),
                   distance_mm=(900.0, 2500.0), tilt_deg=(0.0, 50.0), mode="uniform",
                   near_mm=(400.0, 700.0), far_mm=(3000.0, 6000.0), margin_px=3.0, max_tries=200) -> pd.DataFrame:
    """Poses (POSE_COLUMNS) whose every corner the lens sees at least margin_px inside its image."""
    Xb = board_points(inner, square_mm)
    center_b = Xb.mean(axis=0)
    z_lo, z_hi = np.radians(zenith_deg[0]), np.radians(min(zenith_deg[1], lens.max_zenith_deg))
    rows = []
    while len(rows) < count:
        for _ in range(max_tries):
            cz = rng.uniform(np.cos(z_hi), np.cos(z_lo))
            zen, az = np.arccos(cz), rng.uniform(0, 2 * np.pi)
            direction = np.array([np.sin(zen) * np.cos(az), np.sin(zen) * np.sin(az), np.cos(zen)])
            if mode == "near_far":
                dists = [np.exp(rng.uniform(*np.log(near_mm))), np.exp(rng.uniform(*np.log(far_mm)))]
            elif mode == "uniform":
                dists = [np.exp(rng.uniform(*np.log(distance_mm)))]
            else:
                raise ValueError(f"unknown pose mode {mode!r}")
            found = []
            for dist in dists:
                for _ in range(max_tries):
                    tilt = np.radians(rng.uniform(*tilt_deg))
                    R, t = _pose_for(direction, dist, tilt, rng.uniform(0, 2 * np.pi, 2), center_b)
                    q, ok = lens.project(Xb @ R.T + t)
                    w, h = lens.image_size
                    if ok.all() and np.all((q >= margin_px - 0.5) & (q <= np.array([w, h]) - 0.5 - margin_px)):
                        found.append((R, t))
                        break
            if len(found) == len(dists):
                rows.extend(found)
                break
        else:
            raise RuntimeError("could not place a board fully inside the image; widen the ranges")
    rows = rows[:count]
    R = np.stack([r for r, _ in rows])
    t = np.stack([t for _, t in rows])
    rv = matrix_to_rodrigues(R)
    return pd.DataFrame(np.column_stack([np.arange(count), rv, t]), columns=POSE_COLUMNS).astype({"pose": int})


def corners_for(lens, poses: pd.DataFrame, rng=None, noise_px=0.0, *, inner=(9, 6), square_mm=100.0) -> pd.DataFrame:
    """Corners table (pose, corner, X, Y, Z, u, v, zenith_deg) of every pose, with optional Gaussian noise."""
    Xb = board_points(inner, square_mm)
    n = len(Xb)
    tab = pd.DataFrame({
        "pose": np.repeat(poses["pose"].to_numpy(), n),
        "corner": np.tile(np.arange(n), len(poses)),
        "X": np.tile(Xb[:, 0], len(poses)), "Y": np.tile(Xb[:, 1], len(poses)), "Z": np.tile(Xb[:, 2], len(poses)),
    })
    P = board_to_camera(poses, tab)
    q, ok = lens.project(P)
    if not ok.all():
        raise ValueError("a pose has corners the lens does not see")
    if noise_px:
        q = q + rng.normal(0.0, noise_px, q.shape)
    tab["u"], tab["v"] = q[:, 0], q[:, 1]
    tab["zenith_deg"] = lm.point_zenith_deg(P)
    return tab


def synthetic_set(lens, count, seed, noise_px=0.0, *, inner=(9, 6), square_mm=100.0, **pose_options):
    """(poses, corners) from one seed: exact poses, then corners with noise drawn after them."""
    rng = np.random.default_rng(seed)
    poses = generate_poses(lens, count, rng, inner=inner, square_mm=square_mm, **pose_options)
    return poses, corners_for(lens, poses, rng, noise_px, inner=inner, square_mm=square_mm)
