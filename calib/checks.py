"""Input checks of a calibration: one clear reason for every unusable corners set."""
from __future__ import annotations

import numpy as np
import pandas as pd

import lens_models as lm
from common.errors import HhcalError
from common.tables import CORNER_COLUMNS


def calibration_models() -> list[str]:
    """The models calib.calibrate fits: every registered lens model that is calibratable."""
    return [n for n in lm.registered_models() if lm.model_class(n).calibratable]


MODELS = tuple(calibration_models())        # those registered at import (the command line's choices)
MIN_VIEWS = 3
MIN_CORNERS_PER_VIEW = 8


class CalibError(HhcalError):
    """A calibration that cannot be done (bad input) or did not succeed (no convergence)."""


def check_image_size(image_size):
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise CalibError(f"image size must be two positive integers W H, got {image_size!r}") from None
    if w <= 0 or h <= 0 or len(tuple(image_size)) != 2:
        raise CalibError(f"image size must be two positive integers W H, got {list(image_size)}")
    return w, h


def check_model(model):
    known = calibration_models()
    if model not in known:
        raise CalibError(f"unknown model {model!r} (known: {', '.join(known)})")


def check_corners(corners, image_size, min_views=MIN_VIEWS, intrinsics=True) -> pd.DataFrame:
    """The usable corner rows (views with too few corners dropped), or a CalibError saying why not.

    intrinsics: the corners are to determine intrinsics (False: poses alone, the intrinsics fixed),
    so boards that never move are degenerate; a pose fit works with any number of views."""
    if not isinstance(corners, pd.DataFrame):
        raise CalibError(f"corners must be a table (pandas DataFrame), got {type(corners).__name__}")
    missing = [c for c in CORNER_COLUMNS if c not in corners.columns]
    if missing:
        raise CalibError(f"corners table lacks column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    try:
        core = corners[CORNER_COLUMNS].to_numpy(dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibError(f"corners table has non-numeric values in {', '.join(CORNER_COLUMNS)}") from None
    bad = ~np.isfinite(core).all(axis=1)
    if bad.any():
        raise CalibError(f"corners table has {int(bad.sum())} rows with NaN or inf (first at row {int(np.argmax(bad))})")
    df = corners.copy()
    df["pose"], df["corner"] = df["pose"].astype(int), df["corner"].astype(int)
    if df.duplicated(["pose", "corner"]).any():
        r = df[df.duplicated(["pose", "corner"])].iloc[0]
        raise CalibError(f"corner {int(r.corner)} of pose {int(r.pose)} appears twice")
    if np.any(df["Z"].to_numpy() != 0):
        raise CalibError("board points must be planar (Z = 0 in the board frame, SPEC 1)")
    w, h = image_size
    u, v = df["u"].to_numpy(), df["v"].to_numpy()
    m = max(2.0, 0.01 * max(w, h))        # a detection may sit a little past the edge, a wrong size far
    out = (u < -0.5 - m) | (u > w - 0.5 + m) | (v < -0.5 - m) | (v > h - 0.5 + m)
    if out.any():
        raise CalibError(f"{int(out.sum())} corners lie outside the {w}x{h} image (wrong --image-size?)")
    counts = df.groupby("pose")["corner"].transform("size")
    df = df[counts >= MIN_CORNERS_PER_VIEW]
    n_views = df["pose"].nunique()
    if n_views < min_views:
        raise CalibError(f"too few views: {n_views} with at least {MIN_CORNERS_PER_VIEW} corners (need {min_views})")
    if intrinsics:
        _check_not_one_place(df)
    return df


def _check_not_one_place(df: pd.DataFrame, tol_px: float = 0.5):
    """All boards in one place give no information on the intrinsics."""
    piv = df.pivot_table(index="corner", columns="pose", values=["u", "v"])
    u, v = piv["u"].to_numpy(), piv["v"].to_numpy()
    d2 = (u - u[:, :1]) ** 2 + (v - v[:, :1]) ** 2
    shared = np.isfinite(d2)
    d = np.sqrt(np.where(shared, d2, 0.0).sum(axis=0) / np.maximum(shared.sum(axis=0), 1))
    if np.all(d < tol_px):
        raise CalibError("degenerate set: every view shows the board in the same place (move the board between views)")


def check_determined(cov_intr, names, rel_tol=1e12):
    """After the fit: a parameter the data do not determine (singular normal equations) is an error."""
    d = np.diag(cov_intr)
    bad = [n for n, x in zip(names, d) if not np.isfinite(x)]
    if bad:
        raise CalibError(f"degenerate set: the views do not determine {', '.join(bad)} (more varied board poses needed)")
