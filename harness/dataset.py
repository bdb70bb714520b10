"""Reading data sets (SPEC 5) and their images.

    from harness.dataset import load_dataset, read_image
    ds = load_dataset("out/ci")          # refuses a folder without manifest.json (incomplete)
    img = read_image(ds.image_paths[0])  # float32 (H, W) grey in [0, 1]
    ds.truth[ds.truth.visible == 1]      # exact corner projections (NaN u, v where unseen)

load_dataset checks what it reads: every file the manifest lists must have the hash the render
wrote (a damaged, truncated or replaced image is refused with its name, never read as an image
without a board), and every file it opens must be listed.

read_image takes EXR (OpenEXR package: opencv's wheel cannot read EXR) or PNG/JPG (8 or 16
bit, colour converted to grey), and raises a one-line HhcalError for anything unreadable; an
RGB EXR (a colour render) reads as the mean of R, G, B, or as one channel (channel="R", ...).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.errors import HhcalError

from scenes.scene import Scene, load_scene


class DatasetError(HhcalError):
    """A data set folder or image that cannot be used."""


def _read_exr(path: Path, channel=None) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if channel is not None:         # the OpenEXR package reads R, G, B as one (H, W, 3) "RGB"
                if channel in ch:
                    img = np.asarray(ch[channel].pixels, dtype=np.float32)
                elif "RGB" in ch and channel in "RGB":
                    img = np.asarray(ch["RGB"].pixels, dtype=np.float32)[..., "RGB".index(channel)]
                else:
                    raise DatasetError(f"{path}: no channel {channel} (it has {', '.join(sorted(ch))})")
            elif "Y" in ch:
                img = np.asarray(ch["Y"].pixels, dtype=np.float32)
            else:
                rgb = [k for k in ("R", "G", "B") if k in ch]
                if not rgb:
                    names = [k for k in ch if k != "A"]
                    if not names:
                        raise DatasetError(f"{path}: EXR without an image channel")
                    rgb = names[:1]
                img = np.mean([np.asarray(ch[k].pixels, dtype=np.float32) for k in rgb], axis=0)
    except DatasetError:
        raise
    except Exception as exc:  # OpenEXR raises RuntimeError / OSError variants for bad files
        raise DatasetError(f"{path}: unreadable EXR ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if img.ndim == 3:
        img = img.mean(axis=-1)
    return img.astype(np.float32)


def _read_raster(path: Path) -> np.ndarray:
    import cv2

    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DatasetError(f"{path}: unreadable or truncated image")
    if img.ndim == 3:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32)


def read_image(path, channel=None) -> np.ndarray:
    """float32 (H, W) grey image in [0, 1] (EXR: linear as stored) from EXR, PNG or JPG; channel (EXR
    only): that channel alone (e.g. "R"), None the grey image (Y, else the mean of R, G, B)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such image")
    if path.suffix.lower() == ".exr":
        img = _read_exr(path, channel)
    elif channel is not None:
        raise DatasetError(f"{path}: a channel ({channel}) can only be chosen from an EXR image")
    else:
        img = _read_raster(path)
    if img.size == 0:
        raise DatasetError(f"{path}: empty image")
    return img


@dataclass
class Dataset:
    """A rendered data set: truth lens, scene, poses, truth corners, image paths, manifest."""

    path: Path
    lens: lm.LensModel
    scene: Scene
    poses: pd.DataFrame
    truth: pd.DataFrame
    image_paths: list = field(default_factory=list)
    manifest: dict = field(default_factory=dict)

    @property
    def visible(self) -> pd.DataFrame:
        """Truth rows of the corners inside the image circle and the sensor."""
        return self.truth[self.truth["visible"] == 1]


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_files(path, manifest: dict, needed=()) -> None:
    """DatasetError naming the first file that is missing, unlisted or not the one the render wrote."""
    path = Path(path)
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or not files:
        raise DatasetError(f"{path / 'manifest.json'}: lists no file hashes (not a complete data set: render it again)")
    for name in needed:
        if name not in files:
            raise DatasetError(f"{path / name}: not listed in the manifest (a file the render did not write)")
    for name, digest in files.items():
        f = path / name
        if not f.is_file():
            raise DatasetError(f"{f}: missing from the data set (render it again)")
        if sha256(f) != digest:
            raise DatasetError(f"{f}: damaged or replaced (its hash differs from the manifest's; render the data "
                               "set again)")


def read_manifest(path) -> dict:
    """The manifest of a complete data set folder, or DatasetError with one line."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such data set folder")
    man_path = path / "manifest.json"
    if not man_path.is_file():
        raise DatasetError(f"{path}: no manifest.json: not a data set, or an incomplete one (render it again)")
    try:
        manifest = json.loads(man_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{man_path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "hhcal-dataset":
        raise DatasetError(f"{man_path}: not an hhcal data set manifest")
    return manifest


def verify_dataset(path, needed=()) -> dict:
    """Check a data set before any of it is used: its manifest, and every file it lists against
    the hash the render wrote (needed: files that must be listed). Returns the manifest."""
    manifest = read_manifest(path)
    verify_files(path, manifest, needed)
    return manifest


def looks_like_dataset(path) -> bool:
    """A folder with a render's manifest: what a stage must verify before it reads any of it. (A
    folder of bare images with a scene.toml is a user's folder of images: blind detection reads it
    as such.)"""
    path = Path(path)
    return path.is_dir() and (path / "manifest.json").exists()


def load_dataset(path) -> Dataset:
    """Open a complete data set folder (SPEC 5); images are the EXRs, in pose order."""
    from common.tables import read_corners, read_poses

    path = Path(path)
    tables = ["lens.toml", "scene.toml", "poses.csv", "truth.csv"]
    manifest = verify_dataset(path, tables)
    lens = lm.load(path / "lens.toml")
    scene = load_scene(path / "scene.toml")
    poses = read_poses(path / "poses.csv")
    truth = read_corners(path / "truth.csv", require_finite=False)
    images = [path / "images" / f"pose_{int(k):03d}.exr" for k in poses["pose"]]
    verify_files(path, manifest, [p.relative_to(path).as_posix() for p in images])
    return Dataset(path, lens, scene, poses, truth, images, manifest)
