"""Lens files (SPEC 3): TOML load/save with strict keys, and OCamCalib calib_results.txt."""
from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from common import tomlw
from common.atomic import atomic_write_text
from .base import file_floats, model_class, need, registered_models
from .errors import LensFileError, read_text
from .ocam import OcamModel

_COMMON = {"model", "name", "image_size", "max_zenith_deg", "fit"}
# Each model class declares its own keys (file_keys, from_file_dict, to_file_dict). A model
# class without those hooks may still be read through an entry here:
#   name -> (top-level keys, its table or None, that table's keys, build(d, table, size, common, source))
_SCHEMA: dict = {}


def _schema(name: str):
    """(top keys, table, table keys, build) of a model, None for one without lens-file hooks."""
    if name in _SCHEMA:
        return _SCHEMA[name]
    cls = model_class(name)
    try:
        return (*cls.file_keys(), cls.from_file_dict)
    except NotImplementedError:
        return None


def _known_models() -> list:
    return [n for n in dict.fromkeys(registered_models() + list(_SCHEMA)) if _schema(n) is not None]


def _tables(known) -> set:
    return {t for t in (_schema(n)[1] for n in known) if t}


def from_dict(d: dict, source: str = "lens", check: bool = True):
    """Build a model from a parsed lens file, rejecting unknown keys by name."""
    if not isinstance(d, dict):
        raise LensFileError(f"{source}: not a TOML table")
    name = need(d, "model")
    known = _known_models()
    if name not in known:
        raise LensFileError(f"unknown model {name!r} (known: {', '.join(known)})")
    top, table, tkeys, build = _schema(name)
    tables = _tables(known)
    for k in d:
        if k in _COMMON or k in top or k == table:
            continue
        if k in tables:
            raise LensFileError(f"table [{k}] does not belong to model {name!r}")
        raise LensFileError(f"unknown key {k!r}")
    tab = {}
    if table:
        tab = need(d, table)
        if not isinstance(tab, dict):
            raise LensFileError(f"{table} must be a table")
        for k in tab:
            if k not in tkeys:
                raise LensFileError(f"unknown key {table}.{k}")
    size = file_floats(need(d, "image_size"), "image_size", 2)
    if np.any(size != np.round(size)) or np.any(size <= 0):
        raise LensFileError(f"image_size must be two positive integers, got {d['image_size']}")
    size = tuple(int(x) for x in size)
    mz = float(file_floats(need(d, "max_zenith_deg"), "max_zenith_deg", 1)[0])
    common = dict(max_zenith_deg=mz, name=str(d.get("name", "")), fit=d.get("fit"), check=check)
    m = build(d, tab, size, common, source=source)
    c = getattr(m, "center", None)      # every model here maps its optical axis into the image
    if check and c is not None and not m.in_sensor(np.asarray(c, dtype=np.float64)):
        raise LensFileError(f"center ({c[0]:g}, {c[1]:g}) lies outside the {size[0]}x{size[1]} image")
    return m


def to_dict(m) -> dict:
    d = {"model": m.model_name, "name": m.name, "image_size": list(m.image_size)}
    body = m.to_file_dict()
    d["center"] = body.pop("center")
    for k in ("affine", "poly"):
        if k in body:
            d[k] = body.pop(k)
    d["max_zenith_deg"] = m.max_zenith_deg
    d.update(body)
    if m.fit:
        d["fit"] = m.fit
    return d


def dumps(m) -> str:
    return tomlw.dumps(to_dict(m))


def loads(text: str, source: str = "lens", check: bool = True):
    if "DIRECT mapping" in text or "ocam_model.ss" in text:
        return _load_ocamcalib(text, source)
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LensFileError(f"{source}: not valid TOML ({exc})") from None
    return from_dict(d, source, check)


def load(path, check: bool = True):
    """Read a lens file (SPEC 3) or an OCamCalib calib_results.txt."""
    path = Path(path)
    text = read_text(path, "lens file", LensFileError)
    try:
        return loads(text, str(path), check)
    except LensFileError as exc:
        msg = str(exc)
        raise LensFileError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def save(m, path) -> None:
    """Write a lens file atomically; a .txt path writes OCamCalib's calib_results.txt (ocam only)."""
    path = Path(path)
    if path.suffix == ".txt":
        atomic_write_text(path, ocamcalib_text(m))
    else:
        atomic_write_text(path, dumps(m))


# --- built-in truth lenses -------------------------------------------------------------------

def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("lens_models").joinpath("data").iterdir() if p.name.endswith(".toml"))


def builtin(name: str):
    """A shipped truth lens by name (pancam_like, pancam_strong, ...)."""
    f = resources.files("lens_models").joinpath("data", f"{name}.toml")
    if not f.is_file():
        raise LensFileError(f"no built-in lens {name!r} (built-in: {', '.join(builtin_names())})")
    return loads(f.read_text(encoding="utf-8"), f"builtin:{name}")


def resolve(spec: str):
    """A lens from a path or a built-in name, optionally scaled: 'pancam_like', 'pancam_like@0.25', 'lens.toml'."""
    base, _, s = str(spec).partition("@")
    if Path(base).exists() or base.endswith((".toml", ".txt")):
        m = load(base)
    else:
        m = builtin(base)
    if s:
        try:
            m = scale(m, float(s))
        except ValueError:
            raise LensFileError(f"bad scale in lens spec {spec!r}") from None
    return m


def scale(m, s: float):
    """The same lens on a sensor s times the size: every ray direction kept (SPEC 3)."""
    if not (s > 0):
        raise LensFileError(f"scale must be positive, got {s}")
    return m.scaled(s)


# --- OCamCalib calib_results.txt ------------------------------------------------------------

def _numeric_lines(text: str):
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            out.append([float(x) for x in line.split()])
        except ValueError:
            raise LensFileError(f"unexpected line in OCamCalib file: {line[:60]!r}") from None
    return out


def _load_ocamcalib(text: str, source: str):
    rows = _numeric_lines(text)
    if len(rows) < 5:
        raise LensFileError(f"{source}: OCamCalib file needs 5 data lines (ss, invpol, center, affine, size), got {len(rows)}")
    ss, inv, cen, aff, size = rows[:5]
    n = int(ss[0])
    if len(ss) != n + 1:
        raise LensFileError(f"{source}: ss line declares {n} coefficients but holds {len(ss) - 1}")
    if len(cen) != 2 or len(aff) != 3 or len(size) != 2:
        raise LensFileError(f"{source}: center needs 2 values, affine 3, size 2")
    row, col = cen
    height, width = int(size[0]), int(size[1])
    center = (col, row)
    # the declared image circle is not in the file: take the farthest sensor corner,
    # or the end of the monotonic range if the polynomial turns before it
    probe = OcamModel((width, height), center, aff, ss[1:], 179.9, check=False)
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]])
    x, y = probe.to_ideal(corners[:, 0], corners[:, 1])
    rho = min(float(np.max(np.hypot(x, y))), probe.rho_max * (1 - 1e-9))
    mz = math.floor(float(probe.zenith(rho)) * 100) / 100
    m = OcamModel((width, height), center, aff, ss[1:], mz, name=Path(source).stem)
    m.ocamcalib_invpol = np.array(inv[1:1 + int(inv[0])])
    return m


def fit_invpol(m, max_err_px: float = 0.01, max_degree: int = 24) -> np.ndarray:
    """OCamCalib's world2cam polynomial rho(theta), theta = elevation (atan(z/norm) in its frame)."""
    rho = np.linspace(0.0, m.rho_max, 2000)
    zen = np.radians(m.zenith(rho))
    theta = zen - np.pi / 2
    for deg in range(2, max_degree + 1):
        V = np.vander(theta, deg + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(V, rho, rcond=None)
        if np.max(np.abs(V @ coef - rho)) < max_err_px:
            return coef
    return coef


def ocamcalib_text(m) -> str:
    if not isinstance(m, OcamModel):
        raise LensFileError(f"only the central ocam model can be written as an OCamCalib file, not {m.model_name!r}")
    inv = fit_invpol(m)
    c, d, e = m.affine
    fmt = lambda a: " ".join(f"{x:.6e}" for x in a)  # noqa: E731
    return (
        "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). These are used by cam2world\n\n"
        f"{m.poly.size} {fmt(m.poly)} \n\n"
        "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). These are used by world2cam\n\n"
        f"{inv.size} {' '.join(f'{x:.6f}' for x in inv)} \n\n"
        "#center: \"row\" and \"column\", starting from 0 (C convention)\n\n"
        f"{m.center[1]:.6f} {m.center[0]:.6f}\n\n"
        "#affine parameters \"c\", \"d\", \"e\"\n\n"
        f"{c:.6f} {d:.6f} {e:.6f}\n\n"
        "#image size: \"height\" and \"width\"\n\n"
        f"{m.image_size[1]} {m.image_size[0]}\n\n"
    )


def world2cam(invpol, center_rc, affine, p_ocam):
    """OCamCalib's own world2cam, in its frame and conventions (used by the tests to check ours)."""
    x, y, z = p_ocam[..., 0], p_ocam[..., 1], p_ocam[..., 2]
    norm = np.hypot(x, y)
    theta = np.arctan2(z, norm)
    rho = np.polynomial.polynomial.polyval(theta, invpol)
    nz = np.where(norm > 0, norm, 1.0)
    xs, ys = x / nz * rho, y / nz * rho
    c, d, e = affine
    row = xs * c + ys * d + center_rc[0]
    col = xs * e + ys + center_rc[1]
    return row, col


__all__ = ["load", "loads", "save", "dumps", "builtin", "builtin_names", "resolve", "scale", "from_dict",
           "to_dict", "model_class", "ocamcalib_text", "fit_invpol", "world2cam"]
