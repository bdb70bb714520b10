"""The scene file (SPEC 4): strict keys, validation, canonical TOML.

A scene file is TOML with strict keys (a typo is an error, never a silent default):

    seed = 1                       # every random choice (poses, film samples, noise) follows from it
    name = "ci_small"              # optional, free text
    lens = "pancam_like@0.25"      # optional default lens (a file or built-in name); --lens overrides

    [board]
    squares = [10, 7]              # columns, rows of squares; one even, one odd (no 180-degree symmetry)
    square_mm = 100.0
    white = 0.9                    # radiance of the white squares and the one-square white border
    black = 0.1                    # radiance of the black squares

    # A ChArUco board (issue 16): the same chessboard, frame and corner ids, with an ArUco marker
    # in every white square (OpenCV's cv2.aruco.CharucoBoard layout, scenes.board.CharucoBoard),
    # so every corner carries its own id and a board cut by the image circle's rim is still
    # labelled. Any squares >= [2, 2] (the markers fix the orientation: no parity rule). The
    # keys below belong to kind "charuco" only; without `kind` the board is the chessboard and
    # the canonical file is exactly that of a scene without these keys.
    # kind = "charuco"             # "chessboard" (default) or "charuco"
    # dictionary = "DICT_5X5_1000" # a cv2.aruco predefined dictionary, enough markers for the white squares
    # marker_ratio = 0.75          # marker side / square side, in (0, 1); the marker's cells must be whole
                                   # texels at <= 400 texels per square (0.5, 0.6, 0.7, 0.75, 0.8 are)

    [poses]
    mode = "uniform"               # "uniform" (default) or "near_far"
    count = 60                     # uniform: number of boards
    zenith_deg = [0.0, 135.0]      # board-centre zenith range, sampled uniformly in solid angle
    azimuth_deg = [0.0, 360.0]
    distance_mm = [900.0, 2500.0]  # uniform: board-centre distance from the lens
    tilt_deg = [0.0, 50.0]         # board normal away from the line of sight
    max_view_deg = 70.0            # no corner seen more obliquely than this (angle to the board normal)

    # near_far mode (issue 8): `lines` lines of sight, uniform in solid angle; on each line one
    # board per distance range, so every direction is seen near AND far. That parallax is
    # what makes a moving entrance pupil observable (SPEC 11). count = lines * len(ranges);
    # pose p lies on line p // len(ranges) at range p % len(ranges).
    # mode = "near_far"
    # lines = 20
    # distance_ranges_mm = [[400.0, 700.0], [3000.0, 6000.0]]

    [render]
    spp = 16
    sampler = "stratified"         # "stratified" (jittered, spp a square), "independent", "grid" (strata centres)
    variant = "auto"               # "auto": cuda_ad_rgb on a GPU, else llvm_ad_rgb; or any llvm_*/cuda_*
                                   # variant; scalar variants are refused
    image_scale = 1.0              # render the lens scaled (SPEC 3) for quick runs
    background = 0.5               # radiance seen where a ray misses the board
    blur_px = 0.0                  # Gaussian blur sigma (px); 0 = off
    psf = "psf/measured.npy"       # optional measured blur: a kernel file (.npy or .csv), normalised and
                                   # convolved with every channel after blur_px (scenes.psf; the canonical
                                   # scene holds its absolute path and psf_sha256, checked on load)
    noise = 0.0                    # read noise, standard deviation in full-scale units; 0 = off
    shot_noise = 0.0               # shot noise std at full-scale white (scales as sqrt(signal)); 0 = off
    bit_depth = "float"            # 8, 16 or "float" (no quantisation)

The board and its frame: scenes.board. Poses: scenes.poses.
"""
from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np

import lens_models as lm
from common.errors import HhcalError
from common import tomlw
from common.errors import read_text

from .board import Board, CharucoBoard

class SceneError(HhcalError):
    """A scene file that cannot be used, with a one-line reason."""


# key -> (default, kind); kind is a checker name, see _check
_SCHEMA = {
    "": {"seed": (1, "seed"), "name": ("", "str"), "lens": (None, "str")},
    "board": {"kind": (None, "str"), "squares": ([10, 7], "int2"), "square_mm": (100.0, "pos"),
              "white": (0.9, "unit"), "black": (0.1, "unit"), "dictionary": (None, "str"),
              "marker_ratio": (None, "pos")},
    "poses": {"mode": ("uniform", "str"), "count": (None, "int"), "zenith_deg": ([0.0, 135.0], "range"),
              "azimuth_deg": ([0.0, 360.0], "range"), "distance_mm": (None, "range"), "tilt_deg": ([0.0, 50.0], "range"),
              "max_view_deg": (70.0, "pos"),
              "lines": (None, "int"), "distance_ranges_mm": (None, "ranges")},
    "render": {"spp": (16, "int"), "sampler": ("stratified", "str"), "variant": ("auto", "str"),
               "image_scale": (1.0, "pos"), "background": (0.5, "unit"), "blur_px": (0.0, "nonneg"),
               "psf": (None, "str"), "psf_sha256": (None, "str"), "noise": (0.0, "nonneg"), "shot_noise": (0.0, "nonneg"), "bit_depth": ("float", "depth")},
}
_UNIFORM_DEFAULTS = {"count": 60, "distance_mm": [900.0, 2500.0]}
_CHARUCO_DEFAULTS = {"dictionary": "DICT_5X5_1000", "marker_ratio": 0.75}
BOARD_KINDS = ("chessboard", "charuco")
SAMPLERS = ("stratified", "independent", "grid")


def _check(key: str, v, kind: str):
    """Validate and normalise one value; returns it in canonical form."""
    def fail(why):
        raise SceneError(f"{key} {why}, got {v!r}")

    if kind == "str":
        if not isinstance(v, str):
            fail("must be a string")
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            fail("must be an integer")
        return int(v)
    if kind == "seed":                       # numpy's SeedSequence takes integers >= 0 only
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2 ** 63:
            fail("must be an integer in [0, 2**63)")
        return int(v)
    if kind == "depth":
        if v in (8, 16, "float"):
            return v
        fail('must be 8, 16 or "float"')
    if kind in ("pos", "nonneg", "unit"):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            fail("must be a finite number")
        v = float(v)
        if kind == "pos" and not v > 0:
            fail("must be positive")
        if kind == "nonneg" and v < 0:
            fail("must be >= 0")
        if kind == "unit" and not 0 <= v <= 1:
            fail("must be in [0, 1]")
        return v
    if kind == "int2":
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
            fail("must be two integers")
        return [int(x) for x in v]
    if kind == "range":
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in v)):
            fail("must be [low, high] numbers")
        lo, hi = float(v[0]), float(v[1])
        if lo > hi:
            fail("must have low <= high")
        return [lo, hi]
    if kind == "ranges":
        if not (isinstance(v, list) and v):
            fail("must be a non-empty list of [low, high] ranges")
        return [_check(f"{key}[{i}]", r, "range") for i, r in enumerate(v)]
    raise AssertionError(kind)


def _normalise(d: dict) -> dict:
    """Strict keys, types and defaults: the canonical scene dictionary."""
    if not isinstance(d, dict):
        raise SceneError("a scene must be a TOML table")
    out = {}
    for k, v in d.items():
        if k in _SCHEMA and k:
            continue
        if k not in _SCHEMA[""]:
            raise SceneError(f"unknown key {k!r} (known: {', '.join(list(_SCHEMA[''])+ [t for t in _SCHEMA if t])})")
    for k, (default, kind) in _SCHEMA[""].items():
        v = d.get(k, default)
        if v is not None:
            out[k] = _check(k, v, kind)
    for table, keys in _SCHEMA.items():
        if not table:
            continue
        sub = d.get(table, {})
        if not isinstance(sub, dict):
            raise SceneError(f"[{table}] must be a table")
        for k in sub:
            if k not in keys:
                raise SceneError(f"unknown key {table}.{k} (known: {', '.join(keys)})")
        out[table] = {}
        for k, (default, kind) in keys.items():
            v = sub.get(k, default)
            if v is not None:
                out[table][k] = _check(f"{table}.{k}", v, kind)
    _check_consistency(out)
    for table, keys in _SCHEMA.items():       # canonical key order: to_toml() is stable
        if table:
            out[table] = {k: out[table][k] for k in keys if k in out[table]}
    return out


def _check_consistency(d: dict) -> None:
    b, p, r = d["board"], d["poses"], d["render"]
    sx, sy = b["squares"]
    if sx < 2 or sy < 2:
        raise SceneError(f"board.squares must be at least [2, 2] (one inner corner), got {b['squares']}")
    _check_board_kind(b)
    if b.get("kind") != "charuco" and (sx + sy) % 2 == 0:
        raise SceneError(f"board.squares = {b['squares']}: one count must be even and one odd, "
                         "or the pattern is 180-degree symmetric and its orientation ambiguous")
    if b["white"] <= b["black"]:
        raise SceneError(f"board.white ({b['white']}) must be brighter than board.black ({b['black']})")
    z0, z1 = p["zenith_deg"]
    if z0 < 0 or z1 > 180:
        raise SceneError(f"poses.zenith_deg = {p['zenith_deg']} must lie in [0, 180]")
    a0, a1 = p["azimuth_deg"]
    if a1 - a0 > 360:
        raise SceneError(f"poses.azimuth_deg = {p['azimuth_deg']} spans more than 360 degrees")
    t0, t1 = p["tilt_deg"]
    if t0 < 0 or t1 >= 90:
        raise SceneError(f"poses.tilt_deg = {p['tilt_deg']} must lie in [0, 90) (the board must face the lens)")
    if not t1 < p["max_view_deg"] < 90:
        raise SceneError(f"poses.max_view_deg = {p['max_view_deg']} must lie between the largest tilt ({t1:g}) and 90")
    mode = p["mode"]
    if mode == "uniform":
        for k in ("lines", "distance_ranges_mm"):
            if k in p:
                raise SceneError(f"poses.{k} belongs to mode \"near_far\", not \"uniform\"")
        for k, v in _UNIFORM_DEFAULTS.items():
            p.setdefault(k, copy.deepcopy(v))
        ranges = [p["distance_mm"]]
    elif mode == "near_far":
        if "distance_mm" in p:
            raise SceneError("poses.distance_mm belongs to mode \"uniform\"; near_far uses poses.distance_ranges_mm")
        for k in ("lines", "distance_ranges_mm"):
            if k not in p:
                raise SceneError(f"mode \"near_far\" needs poses.{k}")
        ranges = p["distance_ranges_mm"]
        n = p["lines"] * len(ranges)
        if p.get("count", n) != n:
            raise SceneError(f"poses.count = {p['count']} but near_far gives lines * ranges = {n} boards")
        p["count"] = n
    else:
        raise SceneError(f"poses.mode must be \"uniform\" or \"near_far\", got {mode!r}")
    if p["count"] < 1 or p.get("lines", 1) < 1:
        raise SceneError("poses.count and poses.lines must be at least 1")
    for lo, hi in ranges:
        if lo <= 0:
            raise SceneError(f"distances must be positive, got [{lo}, {hi}]")
    if r["spp"] < 1:
        raise SceneError(f"render.spp must be at least 1, got {r['spp']}")
    if r["sampler"] not in SAMPLERS:
        raise SceneError(f"render.sampler must be one of {', '.join(SAMPLERS)}, got {r['sampler']!r}")
    if r["sampler"] != "independent" and math.isqrt(r["spp"]) ** 2 != r["spp"]:
        raise SceneError(f"render.spp = {r['spp']} must be a square (4, 16, 64, ...) for sampler {r['sampler']!r}")
    if r["variant"].startswith("scalar"):
        raise SceneError(f"render.variant {r['variant']!r} is refused: scalar variants call the Python sensor per "
                         "sample (about 100x slower); use llvm_ad_rgb or a cuda_ad_* variant")
    if r["variant"] != "auto" and not r["variant"].startswith(("llvm_", "cuda_")):
        raise SceneError(f"render.variant must be \"auto\" or an llvm_* / cuda_* Mitsuba variant, got {r['variant']!r}")
    if "psf_sha256" in r and "psf" not in r:
        raise SceneError("render.psf_sha256 is given without render.psf")
    if "psf" in r:                  # the kernel read and checked now: a bad file is one line at load
        from . import psf

        try:
            _, path, digest = psf.read(r["psf"], r.get("psf_sha256"))
        except psf.PsfError as exc:
            raise SceneError(str(exc)) from None
        r["psf"], r["psf_sha256"] = str(path), digest


def _check_board_kind(b: dict) -> None:
    """kind and its keys: the chessboard's canonical form has none of them; a ChArUco board gets
    its defaults and must be drawable (scenes.board.CharucoBoard)."""
    kind = b.get("kind", "chessboard")
    if kind not in BOARD_KINDS:
        raise SceneError(f"board.kind must be one of {', '.join(BOARD_KINDS)}, got {kind!r}")
    if kind == "chessboard":
        b.pop("kind", None)
        for k in _CHARUCO_DEFAULTS:
            if k in b:
                raise SceneError(f"board.{k} belongs to kind \"charuco\", not to the chessboard")
        return
    for k, v in _CHARUCO_DEFAULTS.items():
        b.setdefault(k, v)
    try:
        _make_board(b)
    except ValueError as exc:
        raise SceneError(f"board: {exc}") from None


def _make_board(b: dict) -> Board:
    args = (tuple(b["squares"]), b["square_mm"], b["white"], b["black"])
    if b.get("kind") == "charuco":
        return CharucoBoard(*args, dictionary=b["dictionary"], marker_ratio=b["marker_ratio"])
    return Board(*args)


class Scene:
    """A validated scene: attribute access to its tables, canonical TOML, lens-dependent checks."""

    def __init__(self, d: dict, source: str = "scene"):
        self.source = source
        self.data = _normalise(d)
        self.board = _make_board(self.data["board"])

    seed = property(lambda self: self.data["seed"])
    name = property(lambda self: self.data.get("name", ""))
    lens = property(lambda self: self.data.get("lens"))
    poses = property(lambda self: self.data["poses"])
    render = property(lambda self: self.data["render"])

    @property
    def count(self) -> int:
        return self.poses["count"]

    @property
    def distance_ranges(self) -> list:
        p = self.poses
        return p["distance_ranges_mm"] if p["mode"] == "near_far" else [p["distance_mm"]]

    def to_dict(self) -> dict:
        return copy.deepcopy(self.data)

    def to_toml(self) -> str:
        return tomlw.dumps(self.data)

    def lens_for_render(self, lens) -> lm.LensModel:
        """The lens as rendered: resolved from a spec if needed, scaled by render.image_scale."""
        if lens is None:
            if not self.lens:
                raise SceneError(f"{self.source}: no lens given and the scene names none (lens = ...)")
            lens = self.lens
        m = lm.resolve(lens) if isinstance(lens, (str, Path)) else lens
        s = self.render["image_scale"]
        if s == 1.0:
            return m
        try:
            return lm.scale(m, s)
        except HhcalError as exc:
            raise SceneError(f"{self.source}: render.image_scale = {s:g}: {exc}") from None

    MIN_IMAGE_PX = 32      # below this a board's squares are a few pixels: nothing a detector can use

    def validate_render(self, lens) -> None:
        """Checks of the lens as rendered: an image big enough to hold a board, a centre on the sensor."""
        w, h = (int(x) for x in lens.image_size)
        if min(w, h) < self.MIN_IMAGE_PX:
            raise SceneError(f"{self.source}: render.image_scale = {self.render['image_scale']:g} gives a {w}x{h} px "
                             f"image; at least {self.MIN_IMAGE_PX} px a side is needed")
        c = getattr(lens, "center", None)
        if c is not None:
            cx, cy = (float(x) for x in np.ravel(c)[:2])
            if not (0 <= cx <= w and 0 <= cy <= h):
                raise SceneError(f"{self.source}: the lens centre ({cx:g}, {cy:g}) lies outside its {w}x{h} px image")

    def validate(self, lens) -> None:
        """Checks that need the lens: the zenith range and whether the board fits the field."""
        z1 = self.poses["zenith_deg"][1]
        if z1 > lens.max_zenith_deg + 1e-9:
            raise SceneError(f"{self.source}: poses.zenith_deg reaches {z1:g} deg, beyond the lens "
                             f"(max_zenith_deg = {lens.max_zenith_deg:g})")
        d_min = min(lo for lo, _ in self.distance_ranges)
        R = np.eye(3)
        t = np.array([0.0, 0.0, d_min]) - self.board.centre
        q, ok = lens.project(self.board.corners_board() @ R.T + t)
        inside = ok & lens.in_sensor(np.where(ok[:, None], q, 0.0))
        if not inside.all():
            w = self.board.square_mm * (self.board.squares[0] + 2)
            raise SceneError(f"{self.source}: the board ({w:g} mm wide) cannot fit the field: seen head-on on the "
                             f"axis at the nearest distance {d_min:g} mm, {int((~inside).sum())} of its "
                             f"{inside.size} corners fall outside the image")

    def __repr__(self):
        return f"<Scene {self.name!r} seed={self.seed} {self.poses['mode']} x{self.count}>"


def load_scene(path_or_dict) -> Scene:
    """A Scene from a file path, a parsed dictionary, or a Scene (returned as is)."""
    if isinstance(path_or_dict, Scene):
        return path_or_dict
    if isinstance(path_or_dict, dict):
        return Scene(path_or_dict, "scene")
    path = Path(path_or_dict)
    if not path.exists() and not path.suffix and (_SCENES / f"{path}.toml").exists():
        path = _SCENES / f"{path}.toml"       # a shipped scene by name
    text = read_text(path, "scene file", SceneError)
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None
    try:
        return Scene(d, str(path))
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None


_SCENES = Path(__file__).resolve().parent


