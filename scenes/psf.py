"""A measured pixel response: the blur kernel of a scene's `[render] psf` (issue 17 part 4).

    [render]
    psf = "psf/measured.npy"     # .npy (a 2-D numeric array) or .csv (comma-separated rows, # comments);
                                 # absolute, or relative to the working directory like the scene's lens
    psf_sha256 = "..."           # written in the canonical scene; a kernel file changed since is refused

The kernel is the sensor's point-spread function sampled on the pixel grid: both sides odd, so its
middle element is the pixel itself (no half-pixel shift), every value finite and >= 0, the sum
positive. It is normalised to sum 1 (the blur keeps the image's mean) and convolved with every
channel of the render (harness.render.apply_effects: a true convolution, the kernel flipped; the
image edge extended by its nearest pixel, as the Gaussian blur_px). The canonical scene holds the
file's absolute path and its SHA-256, so a data set's cache key changes with the kernel's bytes.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np

from common.errors import HhcalError

SUFFIXES = (".npy", ".csv")


class PsfError(HhcalError):
    """A PSF kernel file that cannot be used, with a one-line reason."""


def resolve(path_text) -> Path:
    """The kernel file's absolute path (relative paths from the working directory)."""
    if not isinstance(path_text, str) or not path_text.strip():
        raise PsfError(f"render.psf must be a file path (.npy or .csv), got {path_text!r}")
    p = Path(path_text).expanduser()
    if p.suffix.lower() not in SUFFIXES:
        raise PsfError(f"render.psf {path_text}: a kernel file must end in .npy or .csv")
    return p.resolve()


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise PsfError(f"render.psf {path}: no such kernel file") from None
    except OSError as exc:
        raise PsfError(f"render.psf {path}: cannot read ({exc.strerror or exc})") from None


def _parse(path: Path, blob: bytes) -> np.ndarray:
    try:
        if path.suffix.lower() == ".npy":
            a = np.load(io.BytesIO(blob), allow_pickle=False)
        else:
            a = np.loadtxt(io.StringIO(blob.decode("utf-8")), delimiter=",", ndmin=2, dtype=np.float64)
    except (ValueError, UnicodeDecodeError, EOFError, OSError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PsfError(f"render.psf {path}: not a numeric {path.suffix} kernel ({why})") from None
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "iuf":
        raise PsfError(f"render.psf {path}: the kernel must hold real numbers, got {getattr(a, 'dtype', type(a))}")
    return a


def check_kernel(a, source: str = "kernel") -> np.ndarray:
    """A valid kernel normalised to sum 1 (float64), or PsfError naming what is wrong."""
    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0:
        raise PsfError(f"render.psf {source}: the kernel must be a 2-D array, got shape {a.shape}")
    h, w = a.shape
    if h % 2 == 0 or w % 2 == 0:
        raise PsfError(f"render.psf {source}: the kernel's sides must be odd (its middle element is the pixel), "
                       f"got {h} x {w}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise PsfError(f"render.psf {source}: the kernel holds a non-finite value")
    if np.any(a < 0):
        raise PsfError(f"render.psf {source}: the kernel holds a negative value ({a.min():g}); a PSF is an intensity")
    total = a.sum()
    if not total > 0:
        raise PsfError(f"render.psf {source}: the kernel sums to 0")
    return a / total


def read(path_text, sha256: str | None = None) -> tuple[np.ndarray, Path, str]:
    """(normalised kernel, absolute path, SHA-256 of the file); a given sha256 must match."""
    path = resolve(path_text)
    blob = _read_bytes(path)
    digest = hashlib.sha256(blob).hexdigest()
    if sha256 is not None and sha256 != digest:
        raise PsfError(f"render.psf {path}: the kernel file has changed since this scene was written "
                       f"(sha256 {digest[:12]}..., the scene says {str(sha256)[:12]}...)")
    return check_kernel(_parse(path, blob), str(path)), path, digest


def convolve(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """img (H, W) or (H, W, C) convolved with the kernel, each channel alike; edges: nearest pixel."""
    from scipy.ndimage import convolve as nd_convolve

    img = np.asarray(img, dtype=np.float64)
    if img.ndim == 2:
        return nd_convolve(img, kernel, mode="nearest")
    return np.stack([nd_convolve(img[..., c], kernel, mode="nearest") for c in range(img.shape[-1])], axis=-1)
