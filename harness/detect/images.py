"""Image input for the detector: reading one image, the 8-bit copy the board finders see, the
folder of images, the board a user names on the command line, and the two errors of detection.

Colour images (an RGB EXR: a render through a traced lens with colour = "rgb", issue 17): the
detector sees the mean of R, G, B by default (equal weights: each channel is one wavelength of
equal energy, not a display primary). HHCAL_DETECT_CHANNEL=R, G or B (or `hhcal detect --channel`)
detects that channel alone; "mean" is the default. An image without the channel asked for is
left out with its reason."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.errors import HhcalError
from scenes.board import Board

IMAGE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")
CHANNELS = ("mean", "R", "G", "B")
CHANNEL_ENV = "HHCAL_DETECT_CHANNEL"


class DetectError(HhcalError):
    """Detection cannot run at all (bad folder, bad board description)."""


class ImageError(Exception):
    """One image cannot be used; the run goes on and the report gives the reason."""


def board_from_inner(inner, square_mm) -> Board:
    """The board of a folder of images, from its inner corners (nx, ny) and square size (mm)."""
    nx, ny = (int(v) for v in inner)
    if nx < 3 or ny < 3:
        raise DetectError(f"a board needs at least 3 x 3 inner corners, got {nx} x {ny}")
    square_mm = float(square_mm)
    if not (square_mm > 0 and math.isfinite(square_mm)):
        raise DetectError(f"square size must be positive, got {square_mm}")
    return Board((nx + 1, ny + 1), square_mm)


BOARD_SPEC = "charuco:SXxSY:SQUARE_MM:MARKER_MM:DICT"


def board_from_spec(spec: str) -> Board:
    """A board named on the command line: `charuco:SXxSY:SQUARE_MM:MARKER_MM:DICT`, e.g.
    charuco:8x6:40:30:DICT_4X4_50 (squares, not inner corners; marker side in mm; a cv2.aruco
    dictionary), OpenCV's ChArUco layout (scenes.board.CharucoBoard: boards drawn by OpenCV >= 4.6)."""
    from scenes.board import CharucoBoard

    parts = str(spec).split(":")
    if len(parts) != 5 or parts[0] != "charuco":
        raise DetectError(f"--board {spec!r}: expected {BOARD_SPEC}")
    try:
        sx, sy = (int(v) for v in parts[1].lower().split("x"))
        square_mm, marker_mm = float(parts[2]), float(parts[3])
    except ValueError:
        raise DetectError(f"--board {spec!r}: expected {BOARD_SPEC} (SX, SY integers, sizes in mm)") from None
    if sx < 3 or sy < 3:
        raise DetectError(f"--board {spec!r}: a board needs at least 3 x 3 squares")
    if not (math.isfinite(square_mm) and math.isfinite(marker_mm) and 0 < marker_mm < square_mm):
        raise DetectError(f"--board {spec!r}: need 0 < MARKER_MM < SQUARE_MM")
    try:
        return CharucoBoard((sx, sy), square_mm, dictionary=parts[4], marker_ratio=marker_mm / square_mm)
    except ValueError as exc:
        raise DetectError(f"--board {spec!r}: {exc}") from None


def image_paths(folder) -> list:
    """The images of a folder (IMAGE_SUFFIXES), sorted by name; DetectError if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DetectError(f"{folder}: no such folder")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise DetectError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return paths


def detect_channel(channel=None) -> str | None:
    """The colour channel detection reads (None: the grey image, the mean of R, G, B), from channel or
    $HHCAL_DETECT_CHANNEL; DetectError for a name that is not one of CHANNELS."""
    import os

    name = channel if channel is not None else os.environ.get(CHANNEL_ENV, "mean")
    if name not in CHANNELS:
        raise DetectError(f"detection channel {name!r} ({CHANNEL_ENV} or --channel): must be one of {', '.join(CHANNELS)}")
    return None if name == "mean" else name


def read_image(path, channel=None) -> np.ndarray:
    """float32 grey image in [0, 1] through harness.dataset.read_image (an RGB image: the mean of its
    channels, or the one detect_channel names); ImageError with a reason."""
    from harness.dataset import read_image as dataset_read

    ch = detect_channel(channel)
    try:
        img = np.asarray(dataset_read(path, ch), dtype=np.float32)
    except Exception as exc:  # any reader failure is that image's reason, never the run's end
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ImageError(msg.replace(f"{path}: ", "")) from None
    if img.ndim != 2 or min(img.shape) < 16:
        raise ImageError(f"not a usable grey image (shape {img.shape})")
    if not np.isfinite(img).all():
        raise ImageError("image holds NaN or inf pixels")
    return img


def grey_levels(img: np.ndarray) -> np.ndarray:
    """The image's robust dark and bright levels: its 0.5 and 99.5 percentiles (to_uint8's stretch,
    orient's contrast scale)."""
    return np.percentile(img, [0.5, 99.5])


def to_uint8(img: np.ndarray, levels=None) -> np.ndarray:
    """8-bit copy for the OpenCV board finders, stretched between robust dark and bright levels
    (grey_levels, or the levels given: the same, computed once)."""
    lo, hi = grey_levels(img) if levels is None else levels
    if hi - lo < 1e-6:
        hi = lo + 1e-6
    x = img - lo                      # in place: (img - lo) * (255 / (hi - lo)) + 0.5, clipped to [0, 255]
    x *= 255.0 / (hi - lo)
    x += 0.5
    np.clip(x, 0, 255, out=x)
    return x.astype(np.uint8)
