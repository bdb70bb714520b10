"""region.measure_valid (OpenCV's connected components and erosion, issue 19: 1.1-1.4x cheaper in CPU
at 1024-2048 px) against a second code path: the same rule written with scipy.ndimage, on random
images seeded per case."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from harness.detect import region as R


def reference_valid(img):
    """measure_valid's rule (see its docstring) with scipy.ndimage's labelling and erosion."""
    f = np.asarray(img, dtype=np.float64)
    h, w = f.shape
    k = max(4, int(round(R.CORNER_PATCH * min(h, w))))
    corners = [(slice(0, k), slice(0, k)), (slice(0, k), slice(w - k, w)),
               (slice(h - k, h), slice(0, k)), (slice(h - k, h), slice(w - k, w))]
    med = np.array([np.median(f[c]) for c in corners])
    span = float(np.percentile(f, 99)) - med.min()
    if span <= 0:
        return None
    mad = np.array([1.4826 * np.median(np.abs(f[c] - m)) for c, m in zip(corners, med)])
    out = (med <= med.min() + R.DARK_OF_RANGE * span) & (mad <= R.FLAT_OF_RANGE * span)
    if not out.any():
        return None
    t = med[out].max() + R.OUTSIDE_NOISE * mad[out].max() + R.OUTSIDE_OF_RANGE * span
    dark = f <= t
    labels, _ = ndimage.label(dark, np.ones((3, 3), bool))
    seeded = {int(v) for c, o in zip(corners, out) if o for v in np.unique(labels[c][dark[c]])}
    outside = np.isin(labels, sorted(seeded)) & dark
    if outside.mean() < R.MIN_OUTSIDE:
        return None
    inside, n = ndimage.label(~outside)
    if n == 0:
        return None
    largest = np.argmax(np.bincount(inside.ravel())[1:]) + 1
    return ndimage.binary_erosion(inside == largest, np.ones((3, 3), bool), border_value=1)


def random_image(rng):
    """A dark outside around an image circle (centre, radius at random; sometimes cut by the sensor,
    sometimes none), a checker pattern and dark blobs inside, some touching the rim, noise."""
    h, w = rng.integers(60, 200, 2)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    r = rng.uniform(0.3, 0.9) * max(h, w) * rng.choice([1.0, 2.0], p=[0.8, 0.2])   # 2x: no outside
    s = rng.uniform(4, 15)
    img = 0.2 + 0.6 * (((u // s) + (v // s)) % 2)
    for _ in range(rng.integers(0, 6)):                 # dark blobs, anywhere (touching the rim or not)
        bx, by, br = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(2, 12)
        img[(u - bx) ** 2 + (v - by) ** 2 < br * br] = rng.uniform(0.0, 0.05)
    img[(u - cx) ** 2 + (v - cy) ** 2 > r * r] = rng.uniform(0.0, 0.03)
    img += rng.normal(0, rng.choice([0.0, 0.002, 0.01]), img.shape)
    return img.astype(np.float32)


@pytest.mark.parametrize("seed", range(40))
def test_measured_region_is_the_reference_rule(seed):
    img = random_image(np.random.default_rng(seed))
    got, want = R.measure_valid(img), reference_valid(img)
    assert (got is None) == (want is None)
    if want is not None:
        assert got.dtype == bool and got.shape == img.shape
        assert np.array_equal(got, want)


def test_random_images_cover_both_outcomes():
    """The cases above include images with an outside and images without (else the test says little)."""
    res = [R.measure_valid(random_image(np.random.default_rng(s))) for s in range(40)]
    assert sum(r is None for r in res) >= 3 and sum(r is not None for r in res) >= 20
