"""`hhcal render`: a chessboard data set through a truth lens, with exact truth (SPEC 5, issue 3).

    from harness.render import render_dataset
    out = render_dataset("pancam_like@0.25", "scenes/ci_small.toml", "out/ci")

writes into the folder

    lens.toml, scene.toml       the truth lens as rendered (image_scale applied) and the scene
    poses.csv                   board -> camera poses (common.tables layout)
    images/pose_000.exr         linear float render (OpenEXR, one channel Y; a colour lens: R, G, B, one pass
                                per channel, harness/sensor.py); pose_000.png 8-bit preview
    truth.csv                   every corner of every pose: pose, corner, X, Y, Z, u, v, zenith_deg,
                                rho_px, visible, in_sensor (u, v float64 from lens_models.project;
                                NaN where the lens cannot see the corner); a colour lens adds u_R, v_R,
                                u_G, v_G, u_B, v_B, each channel's own projection (u, v: the d line)
    manifest.json               versions, timings, content hashes, cache key: written LAST

One render writes a folder at a time: it holds .hhcal-render.lock (flock; a second render is
refused with the holder's pid, a killed holder's lock is free at once). Every file is written
into .staging-<pid>/ first and hashed there; only a finished render moves them into place and
then writes the manifest, so a failed or killed render leaves the previous data set (or
nothing), and the manifest's hashes are those of the bytes this render wrote (a folder with
files of two renders is never complete). Readers (harness.dataset) check those hashes.

The board is a one-sided area emitter carrying the board's texture (scenes.board: one texel per
square for the chessboard, texels_per_square for a ChArUco board's marker cells; nearest
filtering: the squares and cells are exact), seen with max_depth 1, so shading is noise free
and only anti-aliasing noise remains; rays that miss it see a grey background. The camera
moves, the board stays: poses do not recompile the kernel. Same lens + scene (+ seed) again
is a cache hit (the manifest's cache key), unless force=True.

Image effects from [render], applied after the render in this order, each deterministic from
the seed: Gaussian blur (blur_px), a measured blur (psf: a kernel file, normalised, convolved
with each channel; scenes.psf), shot noise (shot_noise, std sqrt(I) * shot_noise), read
noise (noise), clipping to [0, 1] when any noise is on, quantisation to bit_depth.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.atomic import atomic_path, atomic_write_text
from common.errors import HhcalError
from common.outputs import LOCK, OutputError, check_output_dir

from . import sensor as hs
from .render_lock import RenderBusy, render_lock  # noqa: F401  (RenderBusy: part of this module's API)
from .dataset import DatasetError, sha256, verify_files
from scenes.scene import Scene, load_scene
from scenes.poses import corner_visibility, generate_poses

RENDER_VERSION = 2      # bump when a change alters rendered pixels or truth: invalidates caches (2: the aperture
                        # sampler draws in an ellipse, 17c1df6, which the key of an aperture render did not see)
MANIFEST = "manifest.json"


# --- the Mitsuba scene -----------------------------------------------------------------------

def board_shape_dict(mi, board) -> dict:
    """The board as a rectangle emitter in the world (= board) frame, emitting toward -Z."""
    x0, x1, y0, y1 = board.extent
    T = mi.ScalarTransform4f().translate([(x0 + x1) / 2, (y0 + y1) / 2, 0.0]) @ \
        mi.ScalarTransform4f().scale([(x1 - x0) / 2, (y1 - y0) / 2, 1.0])
    tex = board.texture().astype(np.float32)[:, :, None]      # row 0 = lowest Y = rectangle uv.y 0
    return {"type": "rectangle", "to_world": T, "flip_normals": True,
            "emitter": {"type": "area", "radiance": {"type": "bitmap", "bitmap": mi.Bitmap(tex), "raw": True,
                                                     "filter_type": "nearest", "wrap_mode": "clamp"}}}


def scene_dict(mi, board, sensor: dict, background: float) -> dict:
    return {"type": "scene", "integrator": {"type": "path", "max_depth": 1}, "sensor": sensor,
            "board": board_shape_dict(mi, board),
            "background": {"type": "constant", "radiance": {"type": "rgb", "value": float(background)}}}


class BoardRenderer:
    """One Mitsuba scene (board + lens sensor); render(R, t, seed) -> (H, W) float32 image."""

    def __init__(self, lens, scene: Scene, variant: str | None = None):
        self.mi = hs.set_variant(variant or resolved_variant(scene))
        r = scene.render
        self.spp = r["spp"]
        self.lens = lens
        self.scenes = [self.mi.load_dict(scene_dict(self.mi, scene.board, hs.sensor_dict(c, r["spp"], r["sampler"]),
                                                    r["background"])) for _, c in hs.channels(lens)]
        self.scene = self.scenes[0]
        self.sensor = hs.lens_sensor(self.scene)

    def render(self, R, t, seed: int) -> np.ndarray:
        import drjit as dr

        out = []
        for sc in self.scenes:          # one pass per channel (a colour lens: R, G, B), the same seed
            hs.lens_sensor(sc).set_pose(R, t)
            img = self.mi.render(sc, seed=int(seed), spp=self.spp)
            out.append(np.array(img, dtype=np.float32)[:, :, 0])
        dr.sync_thread()
        return out[0] if len(out) == 1 else np.stack(out, axis=-1)


# --- seeds and image effects -----------------------------------------------------------------

def pose_seed(seed: int, pose: int, stream: int = 0) -> int:
    """A 32-bit seed for one pose and purpose, from the scene seed."""
    return int(np.random.SeedSequence([int(seed), int(pose), int(stream)]).generate_state(1)[0])


def apply_effects(img: np.ndarray, render: dict, seed: int, pose: int) -> np.ndarray:
    """Blur, measured PSF, shot noise, read noise, quantisation (see the module docstring); all off by
    default. img is (H, W) or (H, W, C): blurs act on each channel alike, never across channels."""
    out = img.astype(np.float64)
    if render["blur_px"] > 0:
        from scipy.ndimage import gaussian_filter

        sigma = (render["blur_px"],) * 2 + (0.0,) * (out.ndim - 2)
        out = gaussian_filter(out, sigma, mode="nearest")
    if render.get("psf"):
        from scenes import psf

        kernel, _, _ = psf.read(render["psf"], render.get("psf_sha256"))
        out = psf.convolve(out, kernel)
    noisy = render["shot_noise"] > 0 or render["noise"] > 0
    if noisy:
        rng = np.random.default_rng(pose_seed(seed, pose, 1))
        if render["shot_noise"] > 0:
            out = out + render["shot_noise"] * np.sqrt(np.clip(out, 0, None)) * rng.standard_normal(out.shape)
        if render["noise"] > 0:
            out = out + render["noise"] * rng.standard_normal(out.shape)
        out = np.clip(out, 0.0, 1.0)
    depth = render["bit_depth"]
    if depth != "float":
        levels = 2 ** int(depth) - 1
        out = np.round(np.clip(out, 0.0, 1.0) * levels) / levels
    return out.astype(np.float32)


# --- output files ----------------------------------------------------------------------------

def write_exr(path, img: np.ndarray) -> None:
    """float32 EXR, one channel (Y) or, for (H, W, 3), R, G, B; written synchronously and atomically."""
    import OpenEXR

    img = np.asarray(img, dtype=np.float32)
    chans = {"Y": np.ascontiguousarray(img)} if img.ndim == 2 else \
        {c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def write_png(path, img: np.ndarray) -> None:
    """8-bit preview: linear values times 255, clipped."""
    import cv2

    q = np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
    q = q if q.ndim == 2 else np.ascontiguousarray(q[..., ::-1])     # RGB -> OpenCV's BGR
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), q):
            raise HhcalError(f"{path}: cannot write PNG")


def truth_table(lens, scene: Scene, poses: pd.DataFrame) -> pd.DataFrame:
    """Every corner of every pose with its exact projection, zenith, radius and visibility."""
    from common.rotations import rodrigues_to_matrix

    R = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
    t = poses[["tx", "ty", "tz"]].to_numpy()
    P, q, valid, in_sensor = corner_visibility(lens, scene, R, t)
    n, N = valid.shape
    X = np.tile(scene.board.corners_board(), (n, 1))
    P, q, valid = P.reshape(-1, 3), q.reshape(-1, 2), valid.ravel()
    geo_zen = lm.point_zenith_deg(P)
    qs = np.where(valid[:, None], q, 0.0)
    ray_zen = lens.zenith_deg_of_pixel(qs)
    if hasattr(lens, "to_ideal"):
        rho = np.hypot(*lens.to_ideal(qs[:, 0], qs[:, 1]))
    else:
        rho = np.hypot(qs[:, 0] - lens.center[0], qs[:, 1] - lens.center[1])
    return pd.DataFrame({
        "pose": np.repeat(poses["pose"].to_numpy(), N), "corner": np.tile(np.arange(N), n),
        "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2], "u": q[:, 0], "v": q[:, 1],
        "zenith_deg": np.where(valid, ray_zen, geo_zen), "rho_px": np.where(valid, rho, np.nan),
        "visible": in_sensor.ravel().astype(int), "in_sensor": in_sensor.ravel().astype(int),
        **{f"{c}_{name}": qc[:, k] for name, (qc, _) in hs.channel_truth(lens, P).items() for k, c in enumerate("uv")}})





def versions() -> dict:
    import cv2
    import drjit
    import mitsuba
    import OpenEXR
    import scipy

    from importlib.metadata import PackageNotFoundError, version

    try:
        hh = version("hhcal")
    except PackageNotFoundError:
        hh = "unknown"
    return {"hhcal": hh, "render_version": RENDER_VERSION, "python": platform.python_version(),
            "mitsuba": mitsuba.__version__, "drjit": drjit.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "pandas": pd.__version__, "opencv": cv2.__version__,
            "openexr": getattr(OpenEXR, "__version__", "?")}


def resolved_variant(scene: Scene) -> str:
    v = scene.render["variant"]
    return hs.default_variant() if v == "auto" else v


def cache_key(lens, scene: Scene) -> str:
    """What decides the rendered bytes: lens file, scene file, variant actually used, renderer version."""
    import mitsuba

    blob = json.dumps({"lens": lm.dumps(lens), "scene": scene.to_toml(), "render_version": RENDER_VERSION,
                       "variant": resolved_variant(scene), "mitsuba": mitsuba.__version__}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def cached(out_dir: Path, key: str) -> bool:
    """True when out_dir holds a complete data set with this cache key and unchanged files."""
    try:
        man = json.loads((out_dir / MANIFEST).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return False
    if not isinstance(man, dict) or man.get("cache_key") != key:
        return False
    try:
        verify_files(out_dir, man, _output_names(int(man.get("poses", 0))))
    except (DatasetError, TypeError, ValueError):
        return False
    return True


def _progress(msg: str, enabled: bool) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


# --- one writer at a time, nothing partial (issue 20): harness.render_lock --------------------

def _output_names(n: int) -> list:
    return ["lens.toml", "scene.toml", "poses.csv", "truth.csv"] + \
        [f"images/pose_{k:03d}.{ext}" for k in range(n) for ext in ("exr", "png")]


def _own_path(out_dir: Path, p: Path) -> bool:
    """True when p is a file a render of out_dir writes or replaces."""
    try:
        rel = Path(os.path.realpath(p)).relative_to(os.path.realpath(out_dir))
    except ValueError:
        return False
    return rel.as_posix() in ("lens.toml", "scene.toml", "poses.csv", "truth.csv", MANIFEST, LOCK) or \
        rel.parts[0] == "images" or rel.parts[0].startswith(".staging")


def _check_inputs_outside(out_dir: Path, lens_spec, scene_spec) -> None:
    """Refuse a lens or scene file that this render would overwrite (e.g. --lens D/lens.toml --out D)."""
    for what, spec in (("lens", lens_spec), ("scene", scene_spec)):
        if not isinstance(spec, (str, os.PathLike)):
            continue
        p = Path(spec)
        if not p.is_file() and "@" in p.name:               # name@scale of a lens file
            p = p.with_name(p.name.rsplit("@", 1)[0])
        if p.is_file() and _own_path(out_dir, p):
            raise OutputError(f"{spec}: this {what} file is one the render of {out_dir} writes; copy it out of "
                              "the folder first (the data set's lens is already scaled by render.image_scale)")


def _sweep_stale(out_dir: Path) -> None:
    """Staging folders of renders that were killed (the lock is ours, so none is live)."""
    import shutil

    for d in out_dir.glob(".staging-*"):
        shutil.rmtree(d, ignore_errors=True)


def _commit(stage: Path, out_dir: Path, names: list, manifest: dict) -> None:
    """Move the staged files into place, then the manifest (last: the set is complete only then)."""
    import shutil

    (out_dir / MANIFEST).unlink(missing_ok=True)          # from here the folder reads as incomplete
    keep = set(names)
    img = out_dir / "images"
    if img.is_dir():
        for f in img.glob("pose_*.*"):
            if f"images/{f.name}" not in keep:
                f.unlink()
    img.mkdir(parents=True, exist_ok=True)
    for name in names:
        os.replace(stage / name, out_dir / name)
    shutil.rmtree(stage, ignore_errors=True)
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n")


def _log_render(out_dir: Path, key: str, hit: bool, seconds: float) -> None:
    """One JSON line per call into $HHCAL_RENDER_LOG when it is set (profiling: renders per data set)."""
    log = os.environ.get("HHCAL_RENDER_LOG")
    if log:
        line = json.dumps({"key": key[:12], "out": str(out_dir), "hit": hit, "s": round(seconds, 3),
                           "pid": os.getpid()}) + "\n"
        with open(log, "a") as f:
            f.write(line)


def render_dataset(lens, scene, out_dir, *, progress: bool = True, force: bool = False,
                   wait: bool = False) -> Path:
    """Render a data set (SPEC 5) into out_dir and return it; a cache hit returns at once.

    lens: a LensModel or a spec for lens_models.resolve (None: the scene's `lens`); scene: a
    Scene or a scene file path.

    One render at a time per folder (a lock file; a second is refused with its holder, or with
    wait=True waits for it and then finds its data set: a cache hit). Every
    file is written into a staging folder first and hashed there; only a render that finished
    moves its files into place and writes the manifest, so a failed or killed render leaves the
    previous data set (or nothing) behind, and a folder is never complete with mixed files.
    """
    t_start = time.perf_counter()
    scene_spec = scene
    scene = load_scene(scene)
    lens_spec = lens if lens is not None else scene.lens
    lens = scene.lens_for_render(lens)
    scene.validate_render(lens)
    out_dir = Path(out_dir)
    check_output_dir(out_dir, dataset_ok=True)
    key = cache_key(lens, scene)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = None
    try:
        with render_lock(out_dir, wait=wait, progress=progress):
            if not force and cached(out_dir, key):
                _progress(f"render: {out_dir} is up to date (cache key {key[:12]})", progress)
                _log_render(out_dir, key, True, time.perf_counter() - t_start)
                return out_dir
            _check_inputs_outside(out_dir, lens_spec, scene_spec)
            _sweep_stale(out_dir)
            t0 = time.perf_counter()
            renderer = BoardRenderer(lens, scene)            # a bad variant fails here, before any file
            t_setup = time.perf_counter() - t0
            poses = generate_poses(scene, lens)
            truth = truth_table(lens, scene, poses)
            stage = out_dir / f".staging-{os.getpid()}"
            (stage / "images").mkdir(parents=True)
            from common.rotations import rodrigues_to_matrix
            from common.tables import write_table

            atomic_write_text(stage / "lens.toml", lm.dumps(lens))
            atomic_write_text(stage / "scene.toml", scene.to_toml())
            write_table(poses, stage / "poses.csv")
            write_table(truth, stage / "truth.csv")
            R = rodrigues_to_matrix(poses[["rx", "ry", "rz"]].to_numpy())
            t = poses[["tx", "ty", "tz"]].to_numpy()
            per_pose = []
            n = len(poses)
            for k in range(n):
                t1 = time.perf_counter()
                img = renderer.render(R[k], t[k], pose_seed(scene.seed, k))
                img = apply_effects(img, scene.render, scene.seed, k)
                write_exr(stage / "images" / f"pose_{k:03d}.exr", img)
                write_png(stage / "images" / f"pose_{k:03d}.png", img)
                per_pose.append(time.perf_counter() - t1)
                vis = int(truth.loc[truth["pose"] == k, "visible"].sum())
                _progress(f"render: pose {k + 1}/{n}  {per_pose[-1]:.2f} s  {vis}/{scene.board.n_corners} corners "
                          "visible", progress)
            names = _output_names(n)
            manifest = {
                "format": "hhcal-dataset", "cache_key": key, "lens": lens.name, "model": lens.model_name,
                "scene": scene.name, "seed": scene.seed, "poses": n, "image_size": list(lens.image_size),
                "spp": scene.render["spp"], "variant": renderer.mi.variant(), "versions": versions(),
                "timings": {"total_s": time.perf_counter() - t_start, "setup_s": t_setup, "per_pose_s": per_pose},
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "host": {"cpus": os.cpu_count(), "machine": platform.machine()},
                "files": {f: sha256(stage / f) for f in names},      # the bytes this render wrote
            }
            _commit(stage, out_dir, names, manifest)
            stage = None
    except BaseException:
        import shutil

        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
        if created:
            with contextlib.suppress(OSError):
                out_dir.rmdir()                  # only if empty: a folder this failed render made
        raise
    _progress(f"render: wrote {n} images to {out_dir} in {manifest['timings']['total_s']:.1f} s", progress)
    _log_render(out_dir, key, False, time.perf_counter() - t_start)
    return out_dir


def cache_dir(lens, scene, cache_root) -> Path:
    """Where render_cached keeps the data set of lens + scene: cache_root/<its cache key>."""
    sc = load_scene(scene)
    return Path(cache_root) / cache_key(sc.lens_for_render(lens if lens is not None else sc.lens), sc)[:24]


def render_cached(lens, scene, cache_root, *, progress: bool = True) -> Path:
    """The data set of lens + scene in a content-addressed cache (cache_dir), rendered once.
    Processes that ask for the same data set at once (test workers, sweep cells) wait for the one
    that renders it and then read it (render_dataset with wait=True); a complete set is a cache
    hit. Readers must not change the folder: it is shared."""
    sc = load_scene(scene)
    return render_dataset(lens, sc, cache_dir(lens, sc, cache_root), progress=progress, wait=True)


# --- command line ----------------------------------------------------------------------------

def add_arguments(p) -> None:
    p.add_argument("--lens", help="truth lens: a lens file or a built-in name (name@scale); default: the scene's lens")
    p.add_argument("--scene", required=True, help="scene file (SPEC 4) or a shipped scene name (ci_small, pancam_60, ...)")
    p.add_argument("--out", required=True, help="output folder (SPEC 5)")
    p.add_argument("--force", action="store_true", help="render even when the folder already holds this data set")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    out = render_dataset(args.lens, args.scene, args.out, progress=not args.quiet, force=args.force)
    print(out)
    return 0
