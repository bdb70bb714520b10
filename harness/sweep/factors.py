"""Sweep factors: the one list of them (FACTORS), each level validated and put in canonical form."""
from __future__ import annotations

import math

from common.errors import HhcalError

AME = "ame"                 # the model family whose calibration options ame_variant and CONFIG_FACTORS set
AME_VARIANTS = {"both": {}, "pupil": {"hh": False}, "hh": {"pupil": False}}
POSE_MODES = ("uniform", "near_far")
CORNER_SOURCES = ("truth", "seeded", "blind")


class SweepError(HhcalError):
    """A sweep file that cannot be used: one line, names the key."""


# --- factor levels: validation and canonical form -------------------------------------------------

def check_number(key, v, lo=None, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepError(f"{key}: {v!r} is not a finite number")
    if integer and not isinstance(v, int):
        raise SweepError(f"{key}: {v!r} is not an integer")
    if lo is not None and v < lo:
        raise SweepError(f"{key}: {v!r} must be >= {lo}")
    return int(v) if integer else float(v)


def _choice(key, v, choices, aliases=None):
    v = (aliases or {}).get(v, v)
    if v not in choices:
        raise SweepError(f"{key}: {v!r} is not one of {', '.join(map(str, choices))}")
    return v


def _range(key, v):
    if not (isinstance(v, list) and len(v) == 2):
        raise SweepError(f"{key}: {v!r} is not a [low, high] range")
    lo, hi = (check_number(key, x, lo=0) for x in v)
    if not 0 < lo <= hi:
        raise SweepError(f"{key}: {v!r} needs 0 < low <= high")
    return [lo, hi]


def _ranges(key, v):
    """One range [lo, hi] or a list of ranges -> list of ranges."""
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        return [_range(key, r) for r in v]
    return [_range(key, v)]


def _config_level(key, v):
    """A level of a factor that sets a model configuration value (lens_models: model.config())."""
    if isinstance(v, str):
        return _choice(key, v, ("optimised", "fixed"), {"optimized": "optimised"})
    return check_number(key, v, lo=1e-9)


def _tilt(key, v):
    if not (isinstance(v, list) and len(v) == 2):
        raise SweepError(f"{key}: {v!r} is not a [low, high] range")
    lo, hi = (check_number(key, x, lo=0) for x in v)
    if not lo <= hi < 90:
        raise SweepError(f"{key}: {v!r} needs 0 <= low <= high < 90 degrees")
    return [lo, hi]


def _lens(key, v):
    if not isinstance(v, str) or not v:
        raise SweepError(f"{key}: {v!r} is not a lens name or file")
    return v


# factor -> checker(key, value) returning the canonical level
FACTORS = {
    "shift_scale": lambda k, v: check_number(k, v, lo=0),
    "central_order": lambda k, v: check_number(k, v, lo=2, integer=True),
    "ame_variant": lambda k, v: _choice(k, v, tuple(AME_VARIANTS), {"pupil_only": "pupil", "hh_only": "hh"}),
    "rho_s": _config_level,
    "noise_px": lambda k, v: check_number(k, v, lo=0),
    "corners": lambda k, v: _choice(k, v, CORNER_SOURCES),
    "spp": lambda k, v: check_number(k, v, lo=1, integer=True),
    "n_poses": lambda k, v: check_number(k, v, lo=1, integer=True),
    "distance_mm": _ranges,
    "pose_mode": lambda k, v: _choice(k, v, POSE_MODES),
    "lens": _lens,
    "held_out_every": lambda k, v: check_number(k, v, lo=0, integer=True),
    "tilt_deg": _tilt,
}
# the factors named as the model configuration value they set (lens_models: config(); the calibrator's
# option of that name): "optimised" leaves it to the calibrator, "fixed" holds it at the truth's value
CONFIG_FACTORS = tuple(k for k, check in FACTORS.items() if check is _config_level)
