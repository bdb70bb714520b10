"""The corners table and the poses table (SPEC 5, 6): one reader and writer for every stage.

Corners: one row per observation, `pose, corner, X, Y, Z, u, v` (board-frame mm, px);
truth adds `zenith_deg, rho_px` (and `visible`, `in_sensor`); detections add `detector`;
residual tables add `du, dv`. Poses: `pose, rx, ry, rz, tx, ty, tz` (board -> camera,
Rodrigues vector, mm).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .atomic import atomic_path
from .errors import HhcalError
from .rotations import rodrigues_to_matrix

CORNER_COLUMNS = ["pose", "corner", "X", "Y", "Z", "u", "v"]
POSE_COLUMNS = ["pose", "rx", "ry", "rz", "tx", "ty", "tz"]


class TableError(HhcalError):
    """A corners or poses table that cannot be used."""


def _read(path, columns, what) -> pd.DataFrame:
    path = Path(path)
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise TableError(f"{path}: no such {what} table") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TableError(f"{path}: not a readable CSV ({str(exc).splitlines()[0]})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise TableError(f"{path}: {what} table lacks column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    for c in columns:
        if not pd.api.types.is_numeric_dtype(df[c]):
            raise TableError(f"{path}: column {c} holds non-numeric values")
    return df


def _int_column(df: pd.DataFrame, c: str, path) -> None:
    """Cast an id column to int, refusing values that are not whole numbers (1.5 is not pose 1)."""
    x = df[c].to_numpy(dtype=float)
    bad = ~(np.isfinite(x) & (x == np.round(x)))
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise TableError(f"{path}: column {c} must hold whole numbers, got {df[c].iloc[i]!r} at row {i + 2}")
    df[c] = df[c].astype(int)


def read_corners(path, require_finite: bool = True) -> pd.DataFrame:
    """Read any corners table; NaNs in the core columns are an error unless allowed."""
    df = _read(path, CORNER_COLUMNS, "corners")
    if require_finite:
        bad = ~np.isfinite(df[CORNER_COLUMNS].to_numpy(dtype=float)).all(axis=1)
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise TableError(f"{path}: {int(bad.sum())} rows with NaN or inf in {', '.join(CORNER_COLUMNS)} (first at row {i + 2})")
    _int_column(df, "pose", path)
    _int_column(df, "corner", path)
    dup = df.duplicated(["pose", "corner"])
    if dup.any():
        r = df[dup].iloc[0]
        raise TableError(f"{path}: corner {int(r.corner)} of pose {int(r.pose)} appears twice")
    return df


def write_table(df: pd.DataFrame, path) -> None:
    """Write a CSV atomically, floats with full precision (round-trips float64 exactly)."""
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.17g")


def read_poses(path) -> pd.DataFrame:
    df = _read(path, POSE_COLUMNS, "poses")
    _int_column(df, "pose", path)
    return df


def board_to_camera(poses: pd.DataFrame, corners: pd.DataFrame) -> np.ndarray:
    """Camera-frame points (n, 3) of each corner row, from its pose: X_cam = R X_board + t."""
    P = poses.set_index("pose")
    missing = sorted(set(corners["pose"]) - set(P.index))
    if missing:
        raise TableError(f"poses table lacks pose {missing[0]}")
    rv = P.loc[corners["pose"], ["rx", "ry", "rz"]].to_numpy()
    tv = P.loc[corners["pose"], ["tx", "ty", "tz"]].to_numpy()
    R = rodrigues_to_matrix(rv)
    X = corners[["X", "Y", "Z"]].to_numpy(dtype=float)
    return np.einsum("nij,nj->ni", R, X) + tv
