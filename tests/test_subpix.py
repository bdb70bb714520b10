"""harness.detect.subpix: the edge-model corner fit against analytic truth (no renderer needed).

Test images are drawn exactly: each pixel is the area average (8 x 8 sub-samples) of a binary
X junction whose two lines are circles through the corner (curved like a board's lines seen by
the lens), optionally with the white squares dilated (bloom), then blurred and noised.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from harness.detect import edge_model as E
from harness.detect import subpix as S


def draw_junction(c, phi1, phi2, k1, k2, size=41, bloom=0.0, ss=8, rng=None):
    """(size, size) image of an X junction at c: black where d1 * d2 > 0 (d_k the signed distance
    to circle k through c, curvature k_k, normal angle phi_k), white elsewhere, with the black
    squares shrunk by `bloom` px along both normals; pixel value = area average over ss x ss
    sub-samples (rng given: one sample jittered at random inside each of the ss x ss strata, every
    pixel on its own: what a box-filtered render with a stratified sampler of ss^2 spp gives)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    y, x = np.mgrid[0:size, 0:size].astype(float)
    jx = np.broadcast_to(o[None, None, None, :], (size, size, ss, ss))
    jy = np.broadcast_to(o[None, None, :, None], (size, size, ss, ss))
    if rng is not None:
        jx = jx + rng.uniform(-0.5, 0.5, jx.shape) / ss
        jy = jy + rng.uniform(-0.5, 0.5, jy.shape) / ss
    sx = (x[..., None, None] + jx).reshape(size, size, -1)
    sy = (y[..., None, None] + jy).reshape(size, size, -1)
    ds = []
    for phi, k in ((phi1, k1), (phi2, k2)):
        n = np.array([np.cos(phi), np.sin(phi)])
        if abs(k) < 1e-12:
            d = (sx - c[0]) * n[0] + (sy - c[1]) * n[1]
        else:                                   # circle of radius 1/|k| through c, centre on the normal
            R = 1.0 / k
            cx, cy = c[0] - R * n[0], c[1] - R * n[1]
            d = np.sign(R) * (np.hypot(sx - cx, sy - cy) - abs(R))
        ds.append(d)
    black = ((ds[0] > bloom) & (ds[1] < -bloom)) | ((ds[0] < -bloom) & (ds[1] > bloom))
    return np.where(black, 0.1, 0.9).mean(-1)


def axes_for(phi1, phi2, length):
    """Square vectors along the two lines: the line with normal phi1 runs along t1."""
    t1 = np.array([-np.sin(phi1), np.cos(phi1)])
    t2 = np.array([-np.sin(phi2), np.cos(phi2)])
    return (length * t2)[None], (length * t1)[None]      # e_i along line 2, e_j along line 1


def test_model_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    n = 4
    p = np.zeros((n, S.P))
    p[:, 0:2] = 10 + rng.uniform(-0.5, 0.5, (n, 2))
    p[:, 2], p[:, 4] = rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)
    p[:, 3], p[:, 5] = rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n)
    p[:, 6] = rng.uniform(0.3, 1.5, n)
    p[:, 7:11] = [0.4, 0.01, -0.02, 0.7]
    p[:, 11] = [0.0, 0.4, -0.3, 1.0]
    x0 = np.full((n, 2), 10.0)
    o = np.arange(-6, 7.0)
    oy, ox = np.meshgrid(o, o, indexing="ij")
    ox, oy = np.tile(ox.ravel(), (n, 1)), np.tile(oy.ravel(), (n, 1))
    _, J = E.model(p, ox, oy, x0, True)
    for k in range(S.P):
        h = 1e-6
        pp, pm = p.copy(), p.copy()
        pp[:, k] += h
        pm[:, k] -= h
        fd = (E.model(pp, ox, oy, x0, False)[0] - E.model(pm, ox, oy, x0, False)[0]) / (2 * h)
        assert np.abs(J[:, k] - fd).max() < 1e-6 * max(1.0, np.abs(fd).max()), S.P


@pytest.mark.parametrize("phi1, phi2, k1, k2", [
    (0.3, 1.9, 0.0, 0.0),          # a plain junction at 92 deg
    (0.2, 0.75, 0.008, -0.012),    # acute (31 deg) and curved: radii 125 and 83 px
    (1.0, 1.45, -0.01, 0.006),     # 26 deg, curved the other way
])
def test_recovers_curved_acute_corners_where_cornersubpix_is_biased(phi1, phi2, k1, k2):
    """Noise-free exact images: the edge model lands within 0.01 px of a straight corner and within
    0.05 px of the curved acute ones (measured here 0.005, 0.007, 0.016: the model's erf-product
    profile is not exactly a box-filtered wedge), where plain cornerSubPix is off by 5x more (0.05,
    0.23, 0.29): the bias the model removes."""
    import cv2

    c = np.array([20.3, 19.6])
    img = draw_junction(c, phi1, phi2, k1, k2, ss=16)
    e_i, e_j = axes_for(phi1, phi2, 24.0)
    start = c[None] + [[0.4, -0.3]]
    uv, sigma, ok, info = S.refine_edge_model(img, start, e_i, e_j)
    assert ok[0], info
    err = np.linalg.norm(uv[0] - c)
    assert err < (0.05 if (k1 or k2) else 0.01), (uv[0] - c, info)
    csp = cv2.cornerSubPix(img.astype(np.float32), start.astype(np.float32).reshape(-1, 1, 2), (7, 7), (-1, -1),
                           (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)).reshape(2)
    if k1 or k2:
        assert np.linalg.norm(csp - c) > 5 * err


def test_bloomed_corner_stays_at_the_centre_of_symmetry():
    """White squares spilling 1.5 px over the black ones (overexposure): the corner is still found
    at the junction, and the fitted bloom is the drawn one."""
    c = np.array([20.4, 20.2])
    img = ndimage.gaussian_filter(draw_junction(c, 0.4, 1.8, 0.01, -0.01, bloom=1.5, ss=16), 0.8)
    e_i, e_j = axes_for(0.4, 1.8, 24.0)
    uv, _, ok, info = S.refine_edge_model(img, c[None] + [[1.0, 0.8]], e_i, e_j)
    assert ok[0]
    assert np.linalg.norm(uv[0] - c) < 0.03
    assert abs(abs(info["bloom"][0]) - 1.5) < 0.15


def test_reported_sigma_matches_the_scatter_under_noise():
    """Gaussian pixel noise on a blurred junction, 200 draws: the RMS error per coordinate agrees
    with the reported sigma_px within 25%, and there is no bias beyond 3 standard errors (measured:
    RMS 0.025 px, median sigma_px 0.031, mean error (0.001, 0.002) px against 3 standard errors
    (0.004, 0.006)). This was a strict xfail while draw_junction averaged its sub-samples along the
    pixel's diagonal only (ss points, not ss x ss): that image was not a box-filtered one, and the
    fit sat 0.011 px off on it; with the true pixel area it holds, with or without pixel_lock's term
    (the edge is 0.64 px wide here: no pixel locking)."""
    c = np.array([20.3, 19.6])
    clean = ndimage.gaussian_filter(draw_junction(c, 0.2, 0.9, 0.008, -0.012, ss=16), 0.6)
    _assert_sigma_is_the_scatter(clean, c, axes_for(0.2, 0.9, 20.0))


def _assert_sigma_is_the_scatter(clean, c, axes, n=200, noise=0.03):
    """n draws of white noise on `clean`, each refined from c + U(-0.5, 0.5): RMS error per
    coordinate within 25% of the median reported sigma_px, no bias beyond 3 standard errors."""
    rng = np.random.default_rng(5)
    errs, sig = [], []
    for _ in range(n):
        uv, s, ok, _ = S.refine_edge_model(clean + rng.normal(0, noise, clean.shape),
                                           c[None] + rng.uniform(-0.5, 0.5, (1, 2)), *axes)
        assert ok[0]
        errs.append(uv[0] - c)
        sig.append(s[0])
    errs = np.array(errs)
    rms = np.sqrt(np.mean(errs ** 2))
    assert 0.75 < rms / np.median(sig) < 1.25, (rms, np.median(sig))
    assert np.all(np.abs(errs.mean(0)) < 3 * errs.std(0) / np.sqrt(n))


def test_reported_sigma_matches_the_scatter_when_the_image_is_the_model():
    """White Gaussian noise on an image drawn by the model itself (curved acute junction, edge
    width 0.8 px), 200 draws: the RMS error per coordinate agrees with the median reported sigma_px
    within 25% (measured 0.0303 vs 0.0288 px), and no bias beyond 3 standard errors. So the sandwich
    covariance is right where the model holds."""
    c = np.array([20.3, 19.6])
    e_i, e_j = axes_for(0.2, 0.9, 20.0)
    yy, xx = np.mgrid[0:41, 0:41].astype(float)
    phi_i, phi_j = np.arctan2(e_i[0, 0], -e_i[0, 1]), np.arctan2(e_j[0, 0], -e_j[0, 1])
    p = np.array([[c[0], c[1], phi_i, 0.008, phi_j, -0.012, 0.8, 0.1, 0.0, 0.0, 0.8, 0.0]])
    clean = E.model(p, xx.ravel()[None], yy.ravel()[None], np.zeros((1, 2)), False)[0].reshape(41, 41)
    _assert_sigma_is_the_scatter(clean, c, (e_i, e_j))


def _rendered_junctions(rng, n, aligned):
    """n random junctions drawn like a 16-spp render (box pixel, stratified 4 x 4 sampler, no blur):
    angles 35-145 deg apart, curvatures within +-0.01 / px, squares of 10-26 px, the corner anywhere
    inside its pixel; aligned: one line within 2 deg of a pixel axis (else at any angle)."""
    out = []
    for _ in range(n):
        phi1 = rng.integers(0, 4) * np.pi / 2 + np.radians(rng.uniform(-2, 2)) if aligned else rng.uniform(0, np.pi)
        phi2 = phi1 + np.radians(rng.uniform(35, 145))
        k1, k2 = rng.uniform(-0.01, 0.01, 2)
        L = rng.uniform(10, 26)
        size = int(2 * np.ceil(1.2 * L) + 9)
        c = size // 2 + rng.uniform(-0.5, 0.5, 2)
        img = draw_junction(c, phi1, phi2, k1, k2, size=size, ss=4, rng=rng)
        start = c + 0.3 * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        out.append((img, c, axes_for(phi1, phi2, L), start))
    return out


@pytest.mark.parametrize("aligned", [False, True])
def test_sigma_predicts_the_error_of_a_sharp_render(aligned):
    """On sharp renders (box pixels, 16-spp stratified noise, no blur) a corner's error has two
    parts of like size: the sampling noise, which the sandwich covariance predicts, and the erf
    profile's pixel locking (pixel_lock.py), which stays at any spp and is largest where a line runs
    along a pixel axis. sigma_px carries both: over random corners the RMS error per coordinate
    lies within 0.75-1.33x the RMS of sigma_px (60 corners, 120 coordinates: about 3 standard
    errors of the ratio), with one line within 2 deg of a pixel axis too (measured on these seeds
    and two more each: ratio 0.98-1.14 at random angles and 0.86-0.99 with a line along an axis;
    from the sandwich alone 1.10-1.31 and 1.40-1.61, which this test rejects)."""
    rng = np.random.default_rng(21 if aligned else 20)
    err, sig = [], []
    for img, c, (e_i, e_j), start in _rendered_junctions(rng, 60, aligned):
        uv, s, ok, _ = S.refine_edge_model(img, start[None], e_i, e_j)
        assert ok[0]
        err.append(uv[0] - c)
        sig.append(s[0])
    err, sig = np.array(err), np.array(sig)
    ratio = np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(sig ** 2))
    assert 0.75 < ratio < 1.33, (ratio, np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean(sig ** 2)))


def test_pixel_locking_of_a_1d_step_against_a_direct_fit():
    """pixel_lock's phase bias (closed-form trapezoid pixels, its own Gauss-Newton over all phases)
    against scipy's least_squares of the same erf on pixels averaged over 64 x 64 sub-samples of a
    tilted, blurred step (two tilts, three widths: sharp box and blurred); the offset variance of an
    edge along a pixel axis is the phase bias's mean square (Parseval), that of one tilted by 10 deg
    across 20 rows much less."""
    from scipy.optimize import least_squares
    from scipy.special import ndtr

    from harness.detect import pixel_lock as PL

    j = np.arange(-PL.HALF_SPAN, PL.HALF_SPAN + 1.0)
    o = (np.arange(64) + 0.5) / 64 - 0.5
    ox, oy = [a.ravel() for a in np.meshgrid(o, o)]
    for tilt in (0.0, np.radians(30)):
        cs, sn = np.cos(tilt), np.sin(tilt)
        for width in (0.25, 0.31, 0.45):
            b = PL._phase_bias(width, tilt)
            s = np.sqrt(max(width ** 2 - 1 / 12, 0))
            for k in (0, 9, 23, 40):
                y0 = k / PL.PHASES - 0.5
                d = (j[:, None] + oy[None] - y0) * cs - ox[None] * sn          # sub-samples' normal distances
                v = (ndtr(d / s) if s > 0 else (d > 0)).mean(1)
                fit = least_squares(lambda p: p[0] + p[1] * ndtr((j - p[2]) * cs / width) - v, [0, 1, y0],
                                    xtol=1e-14, ftol=1e-14).x
                assert abs(b[k] - (fit[2] - y0) * cs) < 2e-4, (tilt, width, k, b[k], (fit[2] - y0) * cs)
            if tilt == 0.0:
                var0 = PL.edge_offset_var(np.array([width]), np.array([0.0]), np.array([20]))[0]
                assert abs(var0 - np.mean(b ** 2)) < 0.02 * np.mean(b ** 2)
                assert PL.edge_offset_var(np.array([width]), np.array([np.radians(10)]), np.array([20]))[0] < 0.1 * var0


def test_no_corner_is_not_fitted():
    """A window of one flat square or of a single straight edge is not a corner: not ok."""
    flat = np.full((41, 41), 0.9)
    edge = np.where(np.arange(41)[None, :] < 20.5, 0.1, 0.9) * np.ones((41, 1))
    e_i, e_j = axes_for(0.0, 1.57, 24.0)
    rng = np.random.default_rng(0)
    for img in (flat + rng.normal(0, 0.01, flat.shape), edge + rng.normal(0, 0.01, edge.shape)):
        _, sigma, ok, _ = S.refine_edge_model(img, np.array([[20.0, 20.0]]), e_i, e_j)
        assert not ok[0] and np.isnan(sigma[0])


def test_grid_axes_of_a_curved_grid():
    """grid_axes on points of circles: curvature of each line is 1/R with the model's sign, and
    the square vectors take the shorter neighbour step where the spacing changes."""
    R = 200.0
    i = np.arange(5)
    ang = 0.05 * i                                  # corners along an arc of radius R
    row = np.stack([R * np.sin(ang), R - R * np.cos(ang)], -1)
    grid = np.stack([row, row + [0.0, 10.0], row + [0.0, 20.0]])      # (3, 5, 2)
    e_i, e_j, k_i, k_j = S.grid_axes(grid)
    n = np.stack([-e_i[1, 2, 1], e_i[1, 2, 0]]) / np.linalg.norm(e_i[1, 2])
    # the circle's centre (0, R) lies on the +y side: the line bends toward +n if n_y > 0
    assert abs(abs(k_i[1, 2]) - 1 / R) < 1e-6
    assert np.sign(k_i[1, 2]) == -np.sign(n[1])
    assert np.allclose(k_j, 0)
    grid2 = grid.copy()
    grid2[:, 3:] += [[5.0, 0.0]]                    # a longer step after corner 2
    e2 = S.grid_axes(grid2)[0]
    assert abs(np.linalg.norm(e2[1, 2]) - np.linalg.norm(grid2[1, 2] - grid2[1, 1])) < 1e-9


def _random_junctions(rng, n):
    """n noisy blurred curved junctions (random angles >= 30 deg apart, curvatures, sub-pixel
    corners), with their truth, square vectors and a start 0.3-0.6 px off."""
    cases = []
    for _ in range(n):
        phi1 = rng.uniform(0, np.pi)
        phi2 = phi1 + rng.uniform(np.radians(30), np.radians(150))
        k1, k2 = rng.uniform(-0.012, 0.012, 2)
        c = 20 + rng.uniform(-0.5, 0.5, 2)
        img = ndimage.gaussian_filter(draw_junction(c, phi1, phi2, k1, k2), rng.uniform(0.4, 1.0))
        img = img + rng.normal(0, 0.01, img.shape)
        off = rng.uniform(0.3, 0.6) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        cases.append((img, c, axes_for(phi1, phi2, rng.uniform(16, 26)), c + off))
    return cases


def test_a_corner_fit_does_not_depend_on_the_corners_batched_with_it():
    """The batched fit (all corners of an image in one Levenberg-Marquardt run) gives each corner
    what it gets fitted alone: random junctions side by side in one image, fitted together and one
    by one, agree to 1e-9 px, ok flags and sigma_px alike."""
    rng = np.random.default_rng(11)
    cases = _random_junctions(rng, 6)
    img = np.concatenate([c[0] for c in cases], axis=1)          # six 41 px tiles side by side
    shift = np.array([[41.0 * k, 0.0] for k in range(6)])
    start = np.array([c[3] for c in cases]) + shift
    e_i = np.concatenate([c[2][0] for c in cases])
    e_j = np.concatenate([c[2][1] for c in cases])
    together = S.refine_edge_model(img, start, e_i, e_j)
    for k in range(6):
        alone = S.refine_edge_model(img, start[k:k + 1], e_i[k:k + 1], e_j[k:k + 1])
        assert alone[2][0] == together[2][k]
        assert np.abs(alone[0][0] - together[0][k]).max() < 1e-9
        assert abs(alone[1][0] - together[1][k]) < 1e-9 * together[1][k]




def test_damped_systems_are_solved_by_lu_and_singular_ones_alone_by_least_squares():
    """The LM step (subpix._solve): a batch of random 12 x 12 symmetric systems, well-conditioned
    ones mixed with singular ones (rank 6-11), gives each well-conditioned system np.linalg.solve's
    answer alone and each singular one np.linalg.lstsq's: one singular matrix no longer sends the
    whole batch to least squares."""
    rng = np.random.default_rng(5)
    mats, rhs, singular = [], [], []
    for k in range(40):
        rank = S.P if rng.random() < 0.7 else int(rng.integers(6, S.P))
        A = rng.normal(size=(S.P, rank)) * np.exp(rng.uniform(-3, 3, rank))
        H = A @ A.T
        if rank < S.P:
            H[:, -1] = H[-1, :] = 0.0            # an exactly zero row and column: LU finds a zero pivot
        mats.append(H)
        rhs.append(rng.normal(size=S.P))
        singular.append(rank < S.P)
    Hd, g = np.array(mats), np.array(rhs)
    assert any(singular) and not all(singular)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(Hd, g[..., None])
    x = S._solve(Hd, g)
    for k in range(len(mats)):
        ref = np.linalg.lstsq(Hd[k], g[k], rcond=None)[0] if singular[k] else np.linalg.solve(Hd[k], g[k])
        assert np.array_equal(x[k], ref)
        if not singular[k]:                      # and it solves the system
            assert np.allclose(Hd[k] @ x[k], g[k], rtol=1e-6, atol=1e-8 * np.abs(Hd[k]).max())


def test_window_pixels_are_those_within_the_squares_and_the_radius():
    """subpix._patches against a direct per-corner selection: for random corners, square vectors,
    radii and window sizes (some windows cut by the image's edge or by an invalid region), each
    corner's kept pixels are exactly the box pixels inside the image and the valid mask whose board
    coordinates lie within ws squares along both axes and within the radius, in box order, with
    their image values; the padding after them has weight 0."""
    rng = np.random.default_rng(9)
    img = rng.uniform(0, 1, (60, 70)).astype(np.float32)
    valid = np.ones(img.shape, bool)
    valid[:, 55:] = False
    n = 12
    c0 = rng.uniform([-3, -3], [73, 63], (n, 2))
    ang = rng.uniform(0, np.pi, n)
    e_i = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(5, 15, (n, 1))
    ang2 = ang + rng.uniform(0.6, 2.5, n)
    e_j = np.stack([np.cos(ang2), np.sin(ang2)], -1) * rng.uniform(5, 15, (n, 1))
    radius = rng.integers(3, 12, n).astype(float)
    ws = rng.uniform(0.35, 0.75, n)
    ox, oy, x0, vals, w = S._patches(img, c0, e_i, e_j, radius, ws, valid)
    R = int(radius.max())
    for k in range(n):
        A = np.stack([e_i[k], e_j[k]], -1)
        want = []
        for dy in range(-R, R + 1):
            for dx in range(-R, R + 1):
                x, y = int(np.round(c0[k, 0])) + dx, int(np.round(c0[k, 1])) + dy
                r = np.array([dx, dy]) - (c0[k] - np.round(c0[k]))
                st = np.linalg.solve(A, r)
                if (0 <= x < 70 and 0 <= y < 60 and valid[y, x] and np.abs(st).max() <= ws[k] + 1e-12
                        and np.abs(r).max() <= radius[k]):
                    want.append((dx, dy, img[y, x]))
        m = int(w[k].sum())
        assert m == len(want) and np.all(w[k, :m] == 1) and np.all(w[k, m:] == 0)
        got = list(zip(ox[k, :m], oy[k, :m], vals[k, :m]))
        assert [(a, b) for a, b, _ in got] == [(a, b) for a, b, _ in want]
        assert np.array_equal([v for *_, v in got], [v for *_, v in want])
