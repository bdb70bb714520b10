"""Shared pieces of every lens model: the ray bundle, the registry, the model API, the root finder.

The model API (what calib, reports and harness ask of a model; none of them indexes a
parameter vector by hand or probes attributes):

    central                 class attribute: the family is central (its instances may say so too)
    param_groups()          named slices of params: "center", "affine", "radial", "focal", "pupil", ...
    fixed_mask()            slots fixed by the gauge or by convention, never freed by a calibrator
    config(), with_config() configuration values that are not optimised (AME: rho_s)
    with_params(p, check, max_zenith_deg=None, **config)   a copy with other parameters
    field_split_deg()       zenith where a report splits narrow / hyper-hemispherical field
    has_pupil, with_pupil_zeroed()   the nested no-pupil model
    monotonic_zenith_deg()  largest zenith of the monotonic range (a calibrator's working limit)
    file_keys(), to_file_dict(), from_file_dict()   the model's lens-file schema (SPEC 3)
"""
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


def unregister(name: str) -> None:
    """Remove a model from the registry (a test that registered its own model cleans up)."""
    _REGISTRY.pop(name, None)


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


class central_unless_shifted:
    """`central` of a family that may have a moving pupil: False on the class, and on an instance
    whatever the instance's pupil says (fn(self)), so a copy with the pupil zeroed is central."""

    def __init__(self, fn):
        self.fn = fn

    def __get__(self, obj, cls=None):
        return False if obj is None else bool(self.fn(obj))


def need(d: dict, key: str, where: str = ""):
    """d[key], or a LensFileError naming the missing key (where: "table." prefix)."""
    if key not in d:
        raise LensFileError(f"missing key {where}{key}")
    return d[key]


def file_floats(v, key: str, n: int | None = None) -> np.ndarray:
    """A lens-file value as finite float64 numbers (n of them when given), else a one-line error."""
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise LensFileError(f"{key} must be numbers, got {v!r}") from None
    a = np.atleast_1d(a)
    if n is not None and a.size != n:
        raise LensFileError(f"{key} must have {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise LensFileError(f"{key} holds a non-finite value")
    return a


def table_floats(tab: dict, table: str, key: str, n: int | None = None) -> np.ndarray:
    """Numbers of key in the model's own table [table] (required)."""
    return file_floats(need(tab, key, f"{table}."), f"{table}.{key}", n)


def table_float(tab: dict, table: str, key: str) -> float:
    return float(table_floats(tab, table, key, 1)[0])


class LensModel:
    """Common interface. Subclasses set model_name, implement the equations and the model API.

    project(p, jac=False) -> (q, valid) or, with jac=True, (q, valid, dq_dp, dq_dparams)
    unproject(q) -> Rays
    params / param_names / with_params(vector): the flat parameter vector calibrators fit.
    The rest of the API (module docstring) has defaults here for a model without groups,
    configuration or pupil.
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

    # --- the model API: defaults ---------------------------------------------------------
    def param_groups(self) -> dict:
        """Named slices of params (see the module docstring); they cover params without overlap."""
        raise NotImplementedError(f"{self.model_name} declares no parameter groups")

    def fixed_mask(self) -> np.ndarray:
        """True for the slots a calibrator must hold (gauge or convention); none by default."""
        return np.zeros(len(self.param_names), dtype=bool)

    def config(self) -> dict:
        """Configuration values that are not optimised (none by default)."""
        return {}

    def with_config(self, **cfg):
        """A copy with other configuration values (keys of config())."""
        unknown = sorted(set(cfg) - set(self.config()))
        if unknown:
            raise LensFileError(f"{self.model_name} has no configuration value {', '.join(unknown)} "
                                f"(known: {', '.join(self.config()) or 'none'})")
        return self.with_params(self.params, **cfg)

    def field_split_deg(self):
        """Zenith (deg) where a report splits the field in two regions; None for one region."""
        return None

    @property
    def has_pupil(self) -> bool:
        return "pupil" in self.param_groups()

    def with_pupil_zeroed(self):
        """A copy with the "pupil" group zeroed: the nested model without pupil shift."""
        groups = self.param_groups()
        if "pupil" not in groups:
            raise LensFileError(f"model {self.model_name!r} has no pupil parameters to zero")
        p = self.params.copy()
        p[groups["pupil"]] = 0.0
        return self.with_params(p)

    def monotonic_zenith_deg(self) -> float:
        """Largest zenith (deg) of the model's monotonic range (max_zenith_deg by default)."""
        return self.max_zenith_deg

    @classmethod
    def init_from_points(cls, image_size, center, P, uv, max_zenith_deg):
        """A first model (check=False) fitted to camera-frame points P (n, 3) and their pixels uv
        (n, 2), the distortion centre given: how a calibrator without a pipeline of its own for
        this family starts (calib.fit.points). None when the data admit no such model."""
        raise NotImplementedError(f"{cls.model_name} declares no init_from_points")

    problem = None      # why the zenith map is not usable up to max_zenith_deg (check=False), else None

    # --- lens-file schema (SPEC 3): the model's own keys ---------------------------------------
    @classmethod
    def file_keys(cls):
        """(top-level keys, name of the model's own table or None, that table's keys)."""
        raise NotImplementedError(f"{cls.model_name} declares no lens-file keys")

    def to_file_dict(self) -> dict:
        """The model's own lens-file keys (center first), beside the common ones."""
        if hasattr(type(self), "to_dict"):        # a model written before this hook had its name
            return self.to_dict()
        raise NotImplementedError(f"{self.model_name} has no lens-file writer")

    @classmethod
    def from_file_dict(cls, d: dict, table: dict, image_size, common: dict, source: str = "lens"):
        """Build from a parsed lens file d (keys checked), its own table (or {}), the parsed image
        size and the common keyword arguments (max_zenith_deg, name, fit, check); source is
        where the text came from (a path: files named relative to it)."""
        raise NotImplementedError(f"{cls.model_name} has no lens-file reader")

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


def flat_points(p):
    """Camera-frame points (..., 3) as float64: (the leading shape, X, Y, Z flattened, finite) for
    a model's project."""
    p = np.asarray(p, dtype=np.float64)
    X, Y, Z = (p[..., i].ravel() for i in range(3))
    return p.shape[:-1], X, Y, Z, np.isfinite(X) & np.isfinite(Y) & np.isfinite(Z)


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
