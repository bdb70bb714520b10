"""Sequential lens prescriptions (issue 15, SPEC 3.1): parse, validate, write, paraxial facts.

The file format is the one of ../shared/data/lenses/nikkor_6mm_f2.8.toml:

    name = "..."; source = "..."; units = "mm"; f_number = 2.8; full_field_deg = 220.0
    surfaces = [
      # radius_mm, thickness_mm, nd, vd, semi_diameter_mm, kind      (kind: glass | stop | filter)
      [ 143.47, 7.0, 1.5168, 64.2, 106.5, "glass"],
      ...
    ]

Rows run from the object to the image; thickness is the axial distance to the next surface
(the last: to the paraxial image plane); nd / vd are the medium after the surface; radius 0 is
flat. z runs along the axis from the vertex of row 1 toward the image (mm).

Extensions (all optional, so the shared file reads as it is):

- a 7th element of a row, an inline table of surface extras:
      {conic = -0.5, asphere = [A4, A6, ...], decenter_mm = [dx, dy], tilt_arcmin = [ax, ay]}
  sag z(r) = c r^2 / (1 + sqrt(1 - (1 + conic) c^2 r^2)) + A4 r^4 + A6 r^6 + ...  (c = 1/radius)
- [[groups]]: a rigid decentre / tilt of a run of rows (an element or a cemented group):
      surfaces = [first, last]    (1-based row numbers, inclusive)
      decenter_mm = [dx, dy]; tilt_arcmin = [ax, ay]
- [sensor]: decenter_mm = [dx, dy]; tilt_arcmin = [ax, ay] of the image plane.
- [draw]: metadata of a tolerance draw (seed, base, ...), kept as it is.

Wavelength (lateral colour, issue 17): at_wavelength(nm) is the same design traced at nm, every
glass's index from its nd and vd by lens_models/glass.py's rule (None, or the d line: nd as
given). It is a way of tracing, not part of the file (dumps writes it as a comment only).

Where each row sits (its frame in lens coordinates): placement.py.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import glass
from .errors import LensFileError, read_text
from .trace import check_chief_ray

KINDS = ("glass", "stop", "filter")
_TOP_KEYS = {"name", "source", "units", "f_number", "full_field_deg", "surfaces", "groups", "sensor", "draw"}
_EXTRA_KEYS = {"conic", "asphere", "decenter_mm", "tilt_arcmin"}
_GROUP_KEYS = {"surfaces", "decenter_mm", "tilt_arcmin"}
_SENSOR_KEYS = {"decenter_mm", "tilt_arcmin"}


def _num(v, what: str, positive=False, nonneg=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise LensFileError(f"{what} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise LensFileError(f"{what} is not finite ({v!r})")
    if positive and not x > 0:
        raise LensFileError(f"{what} must be positive, got {v!r}")
    if nonneg and not x >= 0:
        raise LensFileError(f"{what} must not be negative, got {v!r}")
    return x


def _pair(v, what: str) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise LensFileError(f"{what} must be two numbers [x, y], got {v!r}")
    return (_num(v[0], what), _num(v[1], what))


@dataclass(frozen=True)
class Surface:
    radius: float                  # mm, 0 = flat
    thickness: float               # mm, to the next vertex (last: to the paraxial image plane)
    nd: float                      # medium after the surface
    vd: float
    semi_diameter: float           # mm
    kind: str = "glass"            # glass | stop | filter
    conic: float = 0.0
    asphere: tuple = ()            # A4, A6, ... (mm^-3, mm^-5, ...)
    decenter: tuple = (0.0, 0.0)   # mm
    tilt: tuple = (0.0, 0.0)       # arcmin about x, about y

    @property
    def curvature(self) -> float:
        return 0.0 if self.radius == 0 else 1.0 / self.radius

    @property
    def placed(self) -> bool:
        return any(self.decenter) or any(self.tilt)


@dataclass(frozen=True)
class Group:
    first: int                     # 1-based row numbers, inclusive
    last: int
    decenter: tuple = (0.0, 0.0)
    tilt: tuple = (0.0, 0.0)


@dataclass(frozen=True)
class Prescription:
    surfaces: tuple
    name: str = ""
    source: str = ""
    units: str = "mm"
    f_number: float | None = None
    full_field_deg: float | None = None
    groups: tuple = ()
    sensor_decenter: tuple = (0.0, 0.0)
    sensor_tilt: tuple = (0.0, 0.0)
    draw: dict = field(default_factory=dict)
    path: str | None = field(default=None, compare=False)      # the file it was read from (not the design)
    sha256: str | None = field(default=None, compare=False)    # of that file's text
    wavelength_nm: float | None = None                         # None: the d line (nd as given)

    def __post_init__(self):
        validate(self)

    # --- geometry -------------------------------------------------------------------------
    @property
    def stop_index(self) -> int:
        """0-based index of the aperture stop row."""
        return next(i for i, s in enumerate(self.surfaces) if s.kind == "stop")

    @property
    def vertices(self) -> np.ndarray:
        """Axial z of every vertex (row 1 at 0) and, last, of the paraxial image plane (mm)."""
        t = np.array([s.thickness for s in self.surfaces])
        return np.concatenate([[0.0], np.cumsum(t)])

    @property
    def symmetric(self) -> bool:
        """No decentre or tilt anywhere: rotationally symmetric about the axis."""
        return (not any(s.placed for s in self.surfaces) and not any(any(g.decenter) or any(g.tilt) for g in self.groups)
                and not any(self.sensor_decenter) and not any(self.sensor_tilt))

    def nominal(self) -> "Prescription":
        """The same design without any decentre or tilt (no file: it is another design)."""
        if self.symmetric:
            return self
        surfs = tuple(replace(s, decenter=(0.0, 0.0), tilt=(0.0, 0.0)) for s in self.surfaces)
        return replace(self, surfaces=surfs, groups=(), sensor_decenter=(0.0, 0.0), sensor_tilt=(0.0, 0.0), draw={},
                       path=None, sha256=None)

    def at_wavelength(self, nm) -> "Prescription":
        """The same design traced at nm (None or glass.D_NM: the d line, this design as given)."""
        nm = None if nm is None else glass.check_wavelength(nm)
        nm = None if nm == glass.D_NM else nm
        return self if nm == self.wavelength_nm else replace(self, wavelength_nm=nm)

    def indices(self) -> tuple[np.ndarray, np.ndarray]:
        """Refractive index before and after every row (at wavelength_nm)."""
        w = self.wavelength_nm
        after = np.array([glass.index(s.nd, s.vd, w, f"surface row {i}") for i, s in enumerate(self.surfaces, 1)])
        before = np.concatenate([[1.0], after[:-1]])
        return before, after

    # --- paraxial optics (nominal vertices) ------------------------------------------------
    def _paraxial(self, y, u, start=0, stop=None):
        """y-nu trace from just before row `start` to just after row `stop - 1`; returns y, u at
        every surface (after refraction) and the final (y, u) in the last medium."""
        before, after = self.indices()
        stop = len(self.surfaces) if stop is None else stop
        ys, us = [], []
        nu = before[start] * u
        for i in range(start, stop):
            s = self.surfaces[i]
            nu = nu - y * (after[i] - before[i]) * s.curvature
            ys.append(y)
            us.append(nu / after[i])
            if i < stop - 1:
                y = y + s.thickness * nu / after[i]
        return np.array(ys), np.array(us)

    def efl(self) -> float:
        """Effective focal length (paraxial), mm."""
        _, u = self._paraxial(1.0, 0.0)
        return -1.0 / u[-1]

    def bfl(self) -> float:
        """Back focal length: last surface to the paraxial focus (infinity), mm."""
        y, u = self._paraxial(1.0, 0.0)
        return -y[-1] / u[-1]

    def paraxial_image_z(self, object_distance=None) -> float:
        """z of the paraxial image of an axial object (None: at infinity; else object at
        z = -object_distance from the vertex of row 1)."""
        if object_distance is None:
            y, u = self._paraxial(1.0, 0.0)
        else:
            y, u = self._paraxial(float(object_distance), 1.0)   # ray from the object point at z = -L
        return float(self.vertices[-2] - y[-1] / u[-1])

    def entrance_pupil_z(self) -> float:
        """z of the paraxial entrance pupil (image of the stop centre in object space), mm."""
        k = self.stop_index
        # y at the stop of two rays leaving row 1: (y1 = 1, u = 0) and (y1 = 0, u = 1)
        ya, _ = self._paraxial(1.0, 0.0, 0, k + 1)
        yb, _ = self._paraxial(0.0, 1.0, 0, k + 1)
        a, b = ya[-1], yb[-1]
        if a == 0:
            raise LensFileError("the stop is imaged to infinity in object space (no finite entrance pupil)")
        # y1 a + u0 b = 0 at the stop: the object-space ray crosses the axis at z = -y1/u0 = b/a
        return float(b / a)

    def focus_shift(self, object_distance_from_pupil: float) -> float:
        """Image-plane shift (mm, + away from the lens) that focuses an object this far in front
        of the paraxial entrance pupil."""
        L = object_distance_from_pupil - self.entrance_pupil_z()
        if not L > 0:
            raise LensFileError(f"focus distance {object_distance_from_pupil:g} mm lies behind the front vertex")
        return self.paraxial_image_z(L) - self.paraxial_image_z(None)

    # --- files ------------------------------------------------------------------------------
    def dumps(self) -> str:
        return dumps(self)

    def save(self, path) -> "Prescription":
        """Write the file; returns the prescription as read back from it (with its path)."""
        from common.atomic import atomic_write_text

        atomic_write_text(Path(path), dumps(self))
        return load(path)


# --- validation --------------------------------------------------------------------------------

def validate(p: Prescription) -> None:
    surfs = p.surfaces
    if len(surfs) < 2:
        raise LensFileError(f"a prescription needs at least 2 surfaces, got {len(surfs)}")
    stops = [i + 1 for i, s in enumerate(surfs) if s.kind == "stop"]
    if not stops:
        raise LensFileError("no aperture stop: one surface must have kind \"stop\"")
    if len(stops) > 1:
        raise LensFileError(f"two aperture stops (surface rows {', '.join(map(str, stops))}): exactly one is allowed")
    for i, s in enumerate(surfs, 1):
        if s.kind not in KINDS:
            raise LensFileError(f"surface row {i}: kind must be one of {', '.join(KINDS)}, got {s.kind!r}")
        if s.nd < 1.0:
            raise LensFileError(f"surface row {i}: nd must be >= 1, got {s.nd:g}")
        if s.thickness < 0:
            where = "the paraxial image plane" if i == len(surfs) else f"row {i + 1}"
            raise LensFileError(f"surface row {i}: thickness {s.thickness:g} mm makes it cross {where} on the axis")
        if not s.semi_diameter > 0:
            raise LensFileError(f"surface row {i}: semi_diameter must be positive, got {s.semi_diameter:g}")
        if s.kind == "stop" and (s.radius != 0 or s.conic or s.asphere):
            raise LensFileError(f"surface row {i}: the aperture stop must be flat")
        if s.radius != 0 and abs(s.radius) < 1e-6:
            raise LensFileError(f"surface row {i}: radius {s.radius:g} mm is degenerate")
    n = len(surfs)
    for g in p.groups:
        if not (1 <= g.first <= g.last <= n):
            raise LensFileError(f"group surfaces [{g.first}, {g.last}] outside rows 1..{n}")
    for a in range(len(p.groups)):
        for b in range(a + 1, len(p.groups)):
            ga, gb = p.groups[a], p.groups[b]
            if ga.first <= gb.last and gb.first <= ga.last:
                raise LensFileError(f"groups [{ga.first}, {ga.last}] and [{gb.first}, {gb.last}] overlap")
    if p.f_number is not None and not p.f_number > 0:
        raise LensFileError(f"f_number must be positive, got {p.f_number}")
    if p.units != "mm":
        raise LensFileError(f"units must be \"mm\", got {p.units!r}")
    if p.wavelength_nm is not None:
        p.indices()                       # every glass must have a vd to disperse


# --- parsing -----------------------------------------------------------------------------------

def _row(i: int, row) -> Surface:
    if not isinstance(row, list) or len(row) not in (6, 7):
        raise LensFileError(f"surface row {i}: expected [radius, thickness, nd, vd, semi_diameter, kind] "
                            f"(and an optional table of extras), got {row!r}")
    names = ("radius", "thickness", "nd", "vd", "semi_diameter")
    vals = [_num(v, f"surface row {i}: {k}") for k, v in zip(names, row[:5])]
    kind = row[5]
    if not isinstance(kind, str):
        raise LensFileError(f"surface row {i}: kind must be a string, got {kind!r}")
    extra = {}
    if len(row) == 7:
        ex = row[6]
        if not isinstance(ex, dict):
            raise LensFileError(f"surface row {i}: the 7th element must be a table of extras, got {ex!r}")
        for k in ex:
            if k not in _EXTRA_KEYS:
                raise LensFileError(f"surface row {i}: unknown key {k!r} (known: {', '.join(sorted(_EXTRA_KEYS))})")
        if "conic" in ex:
            extra["conic"] = _num(ex["conic"], f"surface row {i}: conic")
        if "asphere" in ex:
            a = ex["asphere"]
            if not isinstance(a, list):
                raise LensFileError(f"surface row {i}: asphere must be a list [A4, A6, ...], got {a!r}")
            extra["asphere"] = tuple(_num(x, f"surface row {i}: asphere") for x in a)
        if "decenter_mm" in ex:
            extra["decenter"] = _pair(ex["decenter_mm"], f"surface row {i}: decenter_mm")
        if "tilt_arcmin" in ex:
            extra["tilt"] = _pair(ex["tilt_arcmin"], f"surface row {i}: tilt_arcmin")
    return Surface(*vals, kind=kind, **extra)


def from_dict(d: dict, path: str | None = None) -> Prescription:
    if not isinstance(d, dict):
        raise LensFileError("a prescription must be a TOML table")
    for k in d:
        if k not in _TOP_KEYS:
            raise LensFileError(f"unknown key {k!r} in the prescription (known: {', '.join(sorted(_TOP_KEYS))})")
    if "surfaces" not in d:
        raise LensFileError("missing key surfaces")
    rows = d["surfaces"]
    if not isinstance(rows, list):
        raise LensFileError("surfaces must be a list of rows")
    surfs = tuple(_row(i, r) for i, r in enumerate(rows, 1))
    groups = []
    gl = d.get("groups", [])
    if not isinstance(gl, list):
        raise LensFileError("groups must be an array of tables ([[groups]])")
    for j, g in enumerate(gl, 1):
        if not isinstance(g, dict):
            raise LensFileError(f"groups entry {j} must be a table")
        for k in g:
            if k not in _GROUP_KEYS:
                raise LensFileError(f"groups entry {j}: unknown key {k!r} (known: {', '.join(sorted(_GROUP_KEYS))})")
        if "surfaces" not in g:
            raise LensFileError(f"groups entry {j}: missing key surfaces = [first, last]")
        se = g["surfaces"]
        if (not isinstance(se, list) or len(se) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) for x in se)):
            raise LensFileError(f"groups entry {j}: surfaces must be two row numbers [first, last], got {se!r}")
        groups.append(Group(se[0], se[1], _pair(g.get("decenter_mm", [0.0, 0.0]), f"groups entry {j}: decenter_mm"),
                            _pair(g.get("tilt_arcmin", [0.0, 0.0]), f"groups entry {j}: tilt_arcmin")))
    sensor = d.get("sensor", {})
    if not isinstance(sensor, dict):
        raise LensFileError("sensor must be a table")
    for k in sensor:
        if k not in _SENSOR_KEYS:
            raise LensFileError(f"unknown key sensor.{k} (known: {', '.join(sorted(_SENSOR_KEYS))})")
    draw = d.get("draw", {})
    if not isinstance(draw, dict):
        raise LensFileError("draw must be a table")
    for k in ("name", "source", "units"):
        if k in d and not isinstance(d[k], str):
            raise LensFileError(f"{k} must be a string, got {d[k]!r}")
    fn = d.get("f_number")
    ff = d.get("full_field_deg")
    return Prescription(
        surfaces=surfs, name=d.get("name", ""), source=d.get("source", ""), units=d.get("units", "mm"),
        f_number=None if fn is None else _num(fn, "f_number", positive=True),
        full_field_deg=None if ff is None else _num(ff, "full_field_deg", positive=True),
        groups=tuple(groups), sensor_decenter=_pair(sensor.get("decenter_mm", [0.0, 0.0]), "sensor.decenter_mm"),
        sensor_tilt=_pair(sensor.get("tilt_arcmin", [0.0, 0.0]), "sensor.tilt_arcmin"), draw=dict(draw), path=path)


def loads(text: str, source: str = "prescription", path: str | None = None) -> Prescription:
    import hashlib

    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LensFileError(f"{source}: not valid TOML ({exc})") from None
    p = replace(from_dict(d, path), sha256=hashlib.sha256(text.encode("utf-8")).hexdigest())
    check_chief_ray(p)
    return p


def load(path) -> Prescription:
    """Read a prescription file; errors are one line starting with the path."""
    path = Path(path)
    text = read_text(path, "prescription file", LensFileError)
    try:
        return loads(text, str(path), str(path.resolve()))
    except LensFileError as exc:
        msg = str(exc)
        raise LensFileError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


# --- writing -----------------------------------------------------------------------------------

def _f(x: float) -> str:
    s = repr(float(x))
    return s if any(ch in s for ch in ".en") else s + ".0"


def _s(x: str) -> str:
    return '"' + str(x).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return _f(v)
    if isinstance(v, str):
        return _s(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise LensFileError(f"cannot write {type(v).__name__} into a prescription file")


def dumps(p: Prescription) -> str:
    """The prescription as a file of the shared format (floats written exactly: repr)."""
    out = []
    if p.name:
        out.append(f"name = {_s(p.name)}")
    if p.source:
        out.append(f"source = {_s(p.source)}")
    out.append(f"units = {_s(p.units)}")
    if p.wavelength_nm is not None:
        out.append(f"# traced at wavelength_nm = {_f(p.wavelength_nm)} (not read back: Prescription.at_wavelength)")
    if p.f_number is not None:
        out.append(f"f_number = {_f(p.f_number)}")
    if p.full_field_deg is not None:
        out.append(f"full_field_deg = {_f(p.full_field_deg)}")
    out.append("")
    out.append("# radius_mm, thickness_mm, nd, vd, semi_diameter_mm, kind[, {extras}]")
    out.append("surfaces = [")
    for i, s in enumerate(p.surfaces, 1):
        cells = [_f(s.radius), _f(s.thickness), _f(s.nd), _f(s.vd), _f(s.semi_diameter), _s(s.kind)]
        extra = {}
        if s.conic:
            extra["conic"] = s.conic
        if s.asphere:
            extra["asphere"] = list(s.asphere)
        if any(s.decenter):
            extra["decenter_mm"] = list(s.decenter)
        if any(s.tilt):
            extra["tilt_arcmin"] = list(s.tilt)
        if extra:
            cells.append(_toml_value(extra))
        out.append(f"  [{', '.join(cells)}],   # {i}")
    out.append("]")
    if any(p.sensor_decenter) or any(p.sensor_tilt):
        out += ["", "[sensor]", f"decenter_mm = {_toml_value(list(p.sensor_decenter))}",
                f"tilt_arcmin = {_toml_value(list(p.sensor_tilt))}"]
    if p.draw:
        out += ["", "[draw]"] + [f"{k} = {_toml_value(v)}" for k, v in p.draw.items()]
    for g in p.groups:
        out += ["", "[[groups]]", f"surfaces = [{g.first}, {g.last}]", f"decenter_mm = {_toml_value(list(g.decenter))}",
                f"tilt_arcmin = {_toml_value(list(g.tilt))}"]
    return "\n".join(out) + "\n"
