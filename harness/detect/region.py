"""Which pixels are image: the valid-pixel mask (H, W) bool and the corners that lie outside it
or too near its rim to be searched for."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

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
