"""Shared pieces of every lens model: the ray bundle, the registry, the root finder."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import LensFileError
from .ops import NUMPY

_REGISTRY: dict[str, type] = {}


def register(name: str):
    """Class decorator: make a model loadable from lens files and tested by the generic tests."""

    def deco(cls):
        cls.model_name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def registered_models() -> list[str]:
    return list(_REGISTRY)


def model_class(name: str) -> type:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise LensFileError(f"unknown model {name!r} (known: {', '.join(_REGISTRY)})") from None


@dataclass(frozen=True)
class Rays:
    """Rays in the camera frame: origin (..., 3) mm, unit direction (..., 3), valid (...,)."""

    origin: np.ndarray
    direction: np.ndarray
    valid: np.ndarray

    def point_at(self, distance) -> np.ndarray:
        """Points along each ray at the given distance (mm) from its origin."""
        return self.origin + np.asarray(distance)[..., None] * self.direction


class LensModel:
    """Common interface. Subclasses set model_name, implement the equations.

    project(p, jac=False) -> (q, valid) or, with jac=True, (q, valid, dq_dp, dq_dparams)
    unproject(q) -> Rays
    params / param_names / with_params(vector): the flat parameter vector calibrators fit.
    """

    model_name = "?"
    central = True
    calibratable = True

    def __init__(self, image_size, max_zenith_deg, name="", fit=None):
        w, h = (int(x) for x in image_size)
        if w <= 0 or h <= 0:
            raise LensFileError(f"image_size must be two positive integers, got {list(image_size)}")
        self.image_size = (w, h)
        self.max_zenith_deg = float(max_zenith_deg)
        if not (0.0 < self.max_zenith_deg <= 180.0):
            raise LensFileError(f"max_zenith_deg must be in (0, 180], got {max_zenith_deg}")
        self.name = str(name)
        self.fit = fit

    # --- to be provided -------------------------------------------------------------------
    param_names: tuple = ()

    @property
    def params(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def with_params(self, params, check=False):  # pragma: no cover - abstract
        raise NotImplementedError

    def unproject_components(self, u, v, ops=NUMPY):  # pragma: no cover - abstract
        raise NotImplementedError

    # --- shared ---------------------------------------------------------------------------
    def unproject(self, q) -> Rays:
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1:] != (2,):
            raise ValueError(f"unproject expects (..., 2) pixels, got shape {q.shape}")
        ox, oy, oz, dx, dy, dz, valid = self.unproject_components(q[..., 0], q[..., 1])
        origin = np.stack(np.broadcast_arrays(ox, oy, oz), axis=-1)
        direction = np.stack([dx, dy, dz], axis=-1)
        return Rays(origin, direction, np.asarray(valid, dtype=bool))

    def zenith_deg_of_pixel(self, q) -> np.ndarray:
        rays = self.unproject(q)
        return np.degrees(np.arctan2(np.hypot(rays.direction[..., 0], rays.direction[..., 1]), rays.direction[..., 2]))

    def in_sensor(self, q) -> np.ndarray:
        """Pixel centres inside the sensor: u in [-0.5, W-0.5], v in [-0.5, H-0.5]."""
        q = np.asarray(q)
        w, h = self.image_size
        return (q[..., 0] >= -0.5) & (q[..., 0] <= w - 0.5) & (q[..., 1] >= -0.5) & (q[..., 1] <= h - 0.5)

    def param_dict(self) -> dict:
        return dict(zip(self.param_names, self.params.tolist()))

    def _scaled_frame(self, s: float):
        """Image size, centre and name of this lens scaled by s (SPEC 3: pixel centres at integers)."""
        size = (round(self.image_size[0] * s), round(self.image_size[1] * s))
        return size, (self.center + 0.5) * s - 0.5, self.name + f"@{s:g}" if self.name else ""

    def __repr__(self):
        vals = ", ".join(f"{k}={v:.6g}" for k, v in self.param_dict().items())
        return f"<{self.model_name} {self.name!r} {self.image_size[0]}x{self.image_size[1]}: {vals}>"


def point_zenith_deg(P) -> np.ndarray:
    """Zenith (deg) of camera-frame points or directions (..., 3): their angle to the optical axis."""
    P = np.asarray(P, dtype=np.float64)
    return np.degrees(np.arctan2(np.hypot(P[..., 0], P[..., 1]), P[..., 2]))


def newton_increasing(fun: Callable, x0, lo, hi, tol: float, max_iter: int = 80):
    """Vectorised safeguarded Newton for h(x) = 0 with h increasing on [lo, hi].

    fun(x, idx) -> (h, dh) evaluated for the points ``idx`` (indices into the flat inputs).
    The caller guarantees h(lo) <= 0 <= h(hi). A Newton step that leaves the current bracket
    is replaced by bisection, so it converges for every point; only unconverged points are
    evaluated again. Returns (x, converged).
    """
    x = np.array(x0, dtype=np.float64, copy=True)
    lo = np.array(lo, dtype=np.float64, copy=True)
    hi = np.array(hi, dtype=np.float64, copy=True)
    x = np.clip(x, lo, hi)
    done = np.zeros(x.shape, dtype=bool)
    active = np.arange(x.size)
    for _ in range(max_iter):
        if active.size == 0:
            break
        xa, la, ha = x[active], lo[active], hi[active]
        h, dh = fun(xa, active)
        neg = h <= 0
        la = np.where(neg, xa, la)
        ha = np.where(neg, ha, xa)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = xa - h / dh
        outside = ~((xn >= la) & (xn <= ha))   # also catches NaN
        xn = np.where(outside, 0.5 * (la + ha), xn)
        step = np.abs(xn - xa)
        x[active], lo[active], hi[active] = xn, la, ha
        conv = (step <= tol) | (h == 0) | (ha - la <= tol)
        done[active[conv]] = True
        active = active[~conv]
    return x, done
