"""Which pixels are image: the valid-pixel mask (H, W) bool and the corners that lie outside it
or too near its rim to be searched for.

Blind detection gets its mask from the image itself (measure_valid: the dark outside of the image
circle, one rule for renders and photos) or from the user (--mask FILE, --circle CX CY R:
region_rule); seeded detection may use the truth lens's (image_circle_mask)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from .images import DetectError

RIM_PX = 3.0                # a corner within this many px of the image's edge (or the valid region's
                            # rim) is outside the image: left out, not searched for (see outside_image)


def image_circle_mask(lens) -> np.ndarray:
    """(H, W) bool: pixels whose whole area lies where the lens has rays (unproject valid at the
    pixel centre and its 8 neighbours, so that pixels cut by the rim are left out too)."""
    w, h = (int(x) for x in lens.image_size)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ok = np.asarray(lens.unproject(np.stack([u.ravel(), v.ravel()], -1)).valid).reshape(h, w)
    return ndimage.binary_erosion(ok, np.ones((3, 3), bool), border_value=1)


def outside_image(grid: np.ndarray, shape, valid=None) -> np.ndarray:
    """(ny, nx) bool: the corners that lie outside the image, or within RIM_PX of its edge or of the
    valid region's rim (valid mask). They are absent: not searched for and not reported (placed
    corners past the rim, and those a finder returned there: findChessboardCornersSB extrapolates a
    board's corners past the rim)."""
    h, w = shape[:2]
    x, y = grid[..., 0], grid[..., 1]
    out = ~((x >= RIM_PX) & (y >= RIM_PX) & (x <= w - 1 - RIM_PX) & (y <= h - 1 - RIM_PX))
    if valid is not None:
        out |= near_rim(grid.reshape(-1, 2), valid).reshape(out.shape)
    return out


def near_rim(pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n,) bool: the valid region's rim (valid False) lies within RIM_PX of the point, judged by
    the mask at the point's 8 neighbours at that distance."""
    h, w = valid.shape
    near = np.zeros(len(pts), bool)
    for a in np.arange(8) * np.pi / 4:
        xi = np.clip(np.round(pts[:, 0] + RIM_PX * np.cos(a)), 0, w - 1).astype(int)
        yi = np.clip(np.round(pts[:, 1] + RIM_PX * np.sin(a)), 0, h - 1).astype(int)
        near |= ~valid[yi, xi]
    return near


# --- the valid region measured from the image (blind detection) ----------------------------------

CORNER_PATCH = 0.02         # side of the four corner patches, as a fraction of the image's smaller side
DARK_OF_RANGE = 0.1         # a corner patch is outside the image circle if its median lies within this
                            # fraction of the image's range (p99 - darkest patch) above the darkest patch
FLAT_OF_RANGE = 0.02        # ... and its noise (1.4826 MAD) is below this fraction of the range: flat
OUTSIDE_NOISE = 5.0         # the outside level: the outside patches' highest median + this many noise sigmas
OUTSIDE_OF_RANGE = 0.02     # ... + this fraction of the range (renders: the outside is exactly constant)
MIN_OUTSIDE = 0.005         # an outside region smaller than this fraction of the image is no image circle


def measure_valid(img: np.ndarray):
    """The valid-pixel region measured from the image itself: (H, W) bool, or None where the image
    shows no outside (the whole image is valid). One rule for renders and photos:

    1. the four corner patches (CORNER_PATCH of the smaller side) that are dark (median within
       DARK_OF_RANGE of the image's range above the darkest patch) and flat (noise below
       FLAT_OF_RANGE of the range) are outside the image circle (none: no outside, None). This
       assumes what renders and circular fisheye photos show, a dark outside; for anything else
       the user gives the region (--mask, --circle);
    2. the outside level t is their highest median plus OUTSIDE_NOISE x their noise (1.4826 MAD,
       the largest of the patches) plus OUTSIDE_OF_RANGE of the range;
    3. the outside is every pixel at or below t that is connected (8-neighbours) to a pixel at or
       below t in an outside patch: dark scene parts inside the circle that do not touch it stay
       image (the board's white border keeps its squares apart from it);
    4. the valid region is the largest 4-connected piece of the rest, less every pixel that has an
       outside pixel among its 8 neighbours (a pixel cut by the rim is not image, as
       image_circle_mask leaves it out).
    An outside smaller than MIN_OUTSIDE of the image is none (None)."""
    f = np.asarray(img, dtype=np.float64)
    h, w = f.shape
    k = max(4, int(round(CORNER_PATCH * min(h, w))))
    patches = [f[:k, :k], f[:k, -k:], f[-k:, :k], f[-k:, -k:]]
    med = np.array([np.median(p) for p in patches])
    span = float(np.percentile(f, 99)) - med.min()
    if span <= 0:
        return None
    mad = np.array([1.4826 * np.median(np.abs(p - m)) for p, m in zip(patches, med)])
    out_patches = (med <= med.min() + DARK_OF_RANGE * span) & (mad <= FLAT_OF_RANGE * span)
    if not out_patches.any():
        return None
    t = med[out_patches].max() + OUTSIDE_NOISE * mad[out_patches].max() + OUTSIDE_OF_RANGE * span
    dark = f <= t
    seeds = np.zeros_like(dark)
    for (rows, cols), o in zip(((slice(0, k), slice(0, k)), (slice(0, k), slice(w - k, w)),
                                (slice(h - k, h), slice(0, k)), (slice(h - k, h), slice(w - k, w))), out_patches):
        if o:
            seeds[rows, cols] = dark[rows, cols]
    n, labels = cv2.connectedComponents(dark.view(np.uint8), connectivity=8)   # label 0: not dark
    touches = np.zeros(n, bool)
    touches[labels[seeds]] = True
    touches[0] = False
    outside = touches[labels]
    if outside.mean() < MIN_OUTSIDE:
        return None
    n, inside, stats, _ = cv2.connectedComponentsWithStats((~outside).view(np.uint8), connectivity=4)
    if n < 2:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    # erosion by the 3 x 3 square; outside the image counts as valid (OpenCV's default border)
    return cv2.erode((inside == largest).view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)


def disc_mask(shape, cx: float, cy: float, r: float) -> np.ndarray:
    """(H, W) bool: pixels whose centre and 8 neighbours lie within r of (cx, cy) (a user's circle,
    made as image_circle_mask makes the lens's)."""
    h, w = shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ok = (u - cx) ** 2 + (v - cy) ** 2 <= r * r
    return ndimage.binary_erosion(ok, np.ones((3, 3), bool), border_value=1)


def fit_circle(valid: np.ndarray, trim_px: float = 2.0, iters: int = 10):
    """(cx, cy, r, rms) of the circle through the rim of a valid region (its pixels with an invalid
    4-neighbour, the image's border excluded), least squares trimmed to the points within trim_px of
    the last fit (so that a dark square cut by the rim does not pull it); None if under 20 points."""
    ring = valid & ~ndimage.binary_erosion(valid, border_value=1)
    ys, xs = np.nonzero(ring)
    if len(xs) < 20:
        return None
    x, y = xs.astype(float), ys.astype(float)
    keep = np.ones(len(x), bool)
    for _ in range(iters):
        A = np.stack([x[keep], y[keep], np.ones(keep.sum())], -1)
        sol, *_ = np.linalg.lstsq(A, x[keep] ** 2 + y[keep] ** 2, rcond=None)
        cx, cy = sol[0] / 2, sol[1] / 2
        r = np.sqrt(sol[2] + cx * cx + cy * cy)
        res = np.hypot(x - cx, y - cy) - r
        new = np.abs(res) <= trim_px
        if new.sum() < 20 or np.array_equal(new, keep):
            break
        keep = new
    return float(cx), float(cy), float(r), float(np.sqrt(np.mean(res[keep] ** 2)))


# --- the valid region a user gives -----------------------------------------------------------------

def load_mask(path) -> np.ndarray:
    """A user's mask image (PNG, or any image OpenCV reads): nonzero = valid, in any channel."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DetectError(f"{path}: no such mask file")
    m = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DetectError(f"{path}: cannot be read as a mask image (PNG, nonzero = valid)")
    m = m.reshape(m.shape[0], m.shape[1], -1)
    valid = (m != 0).any(axis=-1)
    if not valid.any():
        raise DetectError(f"{path}: the mask has no valid (nonzero) pixel")
    return valid


def region_rule(mask=None, circle=None):
    """img -> valid mask (or None: all valid) for blind detection: measured from each image
    (measure_valid) unless the user gives a mask image (`mask`: a path) or a circle (cx, cy, r) px."""
    if mask is not None and circle is not None:
        raise DetectError("give the valid region as --mask or as --circle, not both")
    if mask is not None:
        valid = load_mask(mask)

        def given(img):
            if valid.shape != img.shape[:2]:
                raise DetectError(f"{mask}: the mask is {valid.shape[1]}x{valid.shape[0]} px, an image "
                                  f"{img.shape[1]}x{img.shape[0]}")
            return valid
        return given
    if circle is not None:
        cx, cy, r = (float(v) for v in circle)
        if not (np.isfinite([cx, cy, r]).all() and r > 0):
            raise DetectError(f"--circle needs a finite centre and a positive radius, got {cx:g} {cy:g} {r:g}")
        return lambda img: disc_mask(img.shape, cx, cy, r)
    return measure_valid
