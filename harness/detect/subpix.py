"""Edge-model subpixel refinement of chessboard corners (issue 3 and 4).

cornerSubPix finds the point where the image gradients of a window are orthogonal to their
offsets from it: exact for straight edges, biased where the board's lines are imaged as curves
and the corner is acute, which is what a hyper-hemispherical lens does to a board in its outer
field (measured: the same corners keep the same 0.1-0.3 px error at 256 spp). Here each corner
is instead fitted with a model of the image around it:

    I(x) = m + g . (x - x0) + a * B(x),   B = Phi(p1) Phi(q2) + Phi(q1) Phi(p2)
    p_k = (d_k - delta) / sigma,  q_k = (-d_k - delta) / sigma,
    d_k(x) = n_k . r + kappa_k / 2 * |r|^2,   r = x - c

two edges through the corner c, each a circle through c with normal n_k = (cos phi_k, sin phi_k)
there and curvature kappa_k (the board's two lines through the corner, curved by the lens; d_k
is their signed distance to first order, and exactly zero on the circle), a
symmetric edge profile of width sigma (pixel area, optics, blur), the contrast a of the squares,
a linear shading term g (vignetting, light fall-off) about the patch's centre pixel x0, and a
bloom delta: B is the indicator of one pair of opposite quadrants, each shrunk by delta px along
both edge normals, so that an overexposed image whose white squares spill over the black ones
(the black squares then no longer touch: real Fisheye190deg images) keeps its corner at the
centre of symmetry instead of on one square's tip; delta = 0 is the plain X junction, B = (1 -
E1 E2) / 2 with E_k = erf(d_k / (sqrt 2 sigma)). Phi is the normal CDF.
The binary pattern's image is fully determined by its edges, so the model needs no lens and
no local scale: only the lines. The fit uses the pixels whose board coordinates (from the
local grid: one square along each board axis) lie within WINDOW_SQUARES of the corner, so
no other line of the board enters it (a window kept EDGE_MARGIN edge widths from the next lines),
capped at MAX_RADIUS px, and centred on the fitted corner (refitted until it moves less than
RECENTRE_PX: a window centred elsewhere would weigh the two sides of the corner unequally). Each
refit starts afresh from the grid's lines: started from the previous fit's lines (and edge width and
bloom) it took 1-2 steps instead of 6 and gave the same corners on renders (5e-6 px), but on the
overexposed Fisheye190deg photos it ended elsewhere, and their calibration went from 0.2955 to
0.3206 px per point (bisected to 5c02641); the cold start costs about 1.3x in the fits, 3% of
blind detection.

All corners are solved together by a batched Levenberg-Marquardt on the 12 parameters (analytic
Jacobian, checked against finite differences in tests/test_subpix.py), each corner independently of
the others in its batch (a test); the model, its Jacobian and their arithmetic are edge_model.py's;
the Jacobian and the normal equations are formed only in iterations where a step is accepted, from
the terms the trial's model values computed, and each batch holds windows of like pixel counts. The corner's standard
deviation (sigma_px, per coordinate) has two parts: the noise, from the sandwich H^-1 (sum_m r_m^2
J_m^T J_m) H^-1, H = J^T J, since the noise of a render sits on the edge pixels only; and the
erf profile's pixel locking on a sharp image (pixel_lock.py), a fixed error that no residual shows
and the noise does not average: an edge that runs within a few degrees of a pixel axis is off by
up to 0.03 px at any spp (measured on the random suite's renders, 8 renders of each corner and one
at 256 spp: the error's fixed part was 0.013 px RMS beside 0.016 px of noise, 0.021 px where a
line runs within 1 deg of an axis, 0.003 px beyond 10 deg).
A fit that fails (singular, not converged, edge width or contrast implausible, moved away from
its start) keeps the start position and says so in `ok`.
"""
from __future__ import annotations

import numpy as np

from .edge_model import P, edge_terms, jacobian, linear_values, model_values
from .pixel_lock import lock_covariance

WINDOW_SQUARES = 0.75     # pixels within this many squares of the corner along each board axis
MAX_RADIUS = 30           # ... and within this many px
EDGE_MARGIN = 3.0         # the window keeps this many edge widths (sigma) away from the next lines
MIN_RADIUS = 2
MIN_WINDOW_SQUARES = 0.35
MAX_PASSES = 4            # fits per corner: the window is centred again on the fitted corner
RECENTRE_PX = 0.02        # ... while the fit moves farther than this from the window's centre
MAX_ITER = 60
CHUNK_SPREAD = 1.25       # the corners fitted in one batch have window pixel counts within this ratio
MAX_MOVE = 1.5            # px from the start, or MAX_MOVE_CELL of the cell height if more: farther, it ran off
MAX_MOVE_CELL = 0.25
SIGMA_RANGE = (0.05, 6.0)  # px: plausible edge-profile widths
MAX_BLOOM = 0.45          # |delta| as a fraction of the cell height: beyond, it is not a corner
MIN_CONTRAST_RMS = 3.0    # the squares' contrast must exceed this many residual rms: else no corner was fitted


def grid_axes(grid: np.ndarray):
    """Per corner of a (ny, nx, 2) grid (NaN where absent): the image vectors of one square along
    the board's i and j axes and the curvature of the two grid lines through the corner.

    Each vector has the direction of the central difference (one-sided at the ends or next to a
    missing neighbour) and the length of the shorter one-sided step: where the scale changes fast
    (the outer field), the window it defines must not reach the nearer neighbouring line. The
    curvature is that of the circle through the corner and its two neighbours along the line (0
    where one is missing), signed as in the model (d = n.r + kappa/2 (t.r)^2 = 0 on the line,
    n = perp(e)). Returns (e_i, e_j, kappa_i, kappa_j): kappa_i belongs to the line along i."""
    vecs, kaps = [], []
    for axis in (1, 0):                          # i runs along axis 1 of the grid, j along axis 0
        g = np.moveaxis(grid, axis, 0)
        fwd = np.full_like(g, np.nan)
        bwd = np.full_like(g, np.nan)
        fwd[:-1] = g[1:] - g[:-1]
        bwd[1:] = g[1:] - g[:-1]
        both = np.isfinite(fwd).all(-1) & np.isfinite(bwd).all(-1)
        cen = np.where(both[..., None], 0.5 * (fwd + bwd), np.where(np.isfinite(fwd), fwd, bwd))
        lf, lb = np.linalg.norm(fwd, axis=-1), np.linalg.norm(bwd, axis=-1)
        length = np.fmin(lf, lb)                 # fmin: the one that exists
        e = cen / np.linalg.norm(cen, axis=-1, keepdims=True) * length[..., None]
        n = np.stack([-cen[..., 1], cen[..., 0]], -1) / np.linalg.norm(cen, axis=-1, keepdims=True)
        cross = bwd[..., 0] * fwd[..., 1] - bwd[..., 1] * fwd[..., 0]
        k = 2 * np.abs(cross) / (lf * lb * np.linalg.norm(fwd + bwd, axis=-1))
        k = -np.sign((n * (fwd - bwd)).sum(-1)) * k
        vecs.append(np.moveaxis(e, 0, axis))
        kaps.append(np.moveaxis(np.where(both, k, 0.0), 0, axis))
    return vecs[0], vecs[1], np.nan_to_num(kaps[0]), np.nan_to_num(kaps[1])


def _chunks(order, key, size, spread):
    """Split indices (sorted by key) into chunks of at most `size` whose keys stay within `spread`
    times the chunk's first."""
    lo = 0
    while lo < len(order):
        hi = lo + 1
        while hi < len(order) and hi - lo < size and key[order[hi]] <= spread * key[order[lo]]:
            hi += 1
        yield order[lo:hi]
        lo = hi


def _gram(A, B):
    """(n, p, q) = A B^T per corner for A (n, p, M), B (n, q, M) (rows of pixels): batched BLAS, not einsum."""
    return A @ B.transpose(0, 2, 1)


def _cell_height(e_i, e_j):
    """(n,) smaller height of the cell spanned by the square vectors: the distance from a line
    through the corner to its parallel neighbour."""
    det = np.abs(e_i[:, 0] * e_j[:, 1] - e_i[:, 1] * e_j[:, 0])
    return det / np.maximum(np.maximum(np.linalg.norm(e_i, axis=1), np.linalg.norm(e_j, axis=1)), 1e-9)


def _patches(img, c0, e_i, e_j, radius, ws, valid=None):
    """Pixel offsets, values and masks of each corner's window (padded to a common size): the
    window's pixels in the order of their (2R + 1)^2 box, then padding (mask 0, the box's first
    pixel: any finite values, since every term of the fit is weighted by the mask)."""
    n = len(c0)
    R = int(radius.max())
    off = np.arange(-R, R + 1)
    oyb, oxb = (g.ravel().astype(np.float64) for g in np.meshgrid(off, off, indexing="ij"))   # (B,) box offsets
    x0 = np.round(c0)
    px = (x0[:, 0:1] + oxb).astype(int)
    py = (x0[:, 1:2] + oyb).astype(int)
    h, w = img.shape
    inside = (px >= 0) & (py >= 0) & (px < w) & (py < h)
    if valid is not None:
        inside &= valid[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)]
    # board coordinates of each pixel from the local affine map [e_i e_j]
    A = np.stack([e_i, e_j], -1)                                   # (n, 2, 2): columns e_i, e_j
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    good = np.isfinite(det) & (np.abs(det) > 1e-9)
    Ainv = np.linalg.inv(np.where(good[:, None, None], A, np.eye(2)))
    rx = oxb - (c0[:, 0:1] - x0[:, 0:1])
    ry = oyb - (c0[:, 1:2] - x0[:, 1:2])
    s = Ainv[:, 0, 0:1] * rx + Ainv[:, 0, 1:2] * ry
    t = Ainv[:, 1, 0:1] * rx + Ainv[:, 1, 1:2] * ry
    mask = (inside & (np.abs(s) <= ws[:, None]) & (np.abs(t) <= ws[:, None])
            & (np.maximum(np.abs(rx), np.abs(ry)) <= radius[:, None]) & good[:, None])
    # keep only the window's pixels (each row padded to the longest window of the chunk)
    count = mask.sum(1)
    m = max(int(count.max()) if n else 0, 1)
    rows, cols = np.nonzero(mask)                                  # row by row, each row's in box order
    keep = np.zeros((n, m), int)
    keep[rows, np.arange(len(rows)) - np.repeat(np.cumsum(count) - count, count)] = cols
    wk = (np.arange(m) < count[:, None]).astype(np.float64)
    ox, oy = oxb[keep], oyb[keep]
    vals = img[np.clip(np.take_along_axis(py, keep, 1), 0, h - 1),
               np.clip(np.take_along_axis(px, keep, 1), 0, w - 1)].astype(np.float64)
    return ox, oy, x0, vals, wk


def refine_edge_model(img: np.ndarray, uv: np.ndarray, e_i: np.ndarray, e_j: np.ndarray,
                      kappa_i=None, kappa_j=None, valid=None, chunk: int = 256):
    """Fit the two-curved-edge model to each corner. uv (n, 2) start positions, e_i / e_j (n, 2)
    image vectors of one square along the board axes at each corner, kappa_* initial curvatures
    of the lines along them, valid an optional (H, W) bool mask of the pixels that are image (inside
    the lens's image circle): the others are left out of every fit. Returns (uv, sigma_px, ok, info) with info a dict of per-corner
    arrays (edge width, contrast, pixel count, iterations, residual rms)."""
    img = np.asarray(img)                  # _patches converts the window's pixels to float64
    uv = np.asarray(uv, np.float64)
    valid = None if valid is None else np.asarray(valid, bool)
    n = len(uv)
    kappa_i = np.zeros(n) if kappa_i is None else np.asarray(kappa_i, float)
    kappa_j = np.zeros(n) if kappa_j is None else np.asarray(kappa_j, float)
    out = uv.copy()
    sigma = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    info = {k: np.full(n, np.nan) for k in ("edge_sigma", "contrast", "bloom", "pixels", "iterations", "rms", "radius",
                                             "window_squares")}
    have = np.isfinite(uv).all(1) & np.isfinite(e_i).all(1) & np.isfinite(e_j).all(1)
    idx = np.nonzero(have)[0]
    # The window spans WINDOW_SQUARES of a square along each board axis, but keeps EDGE_MARGIN edge
    # widths from the neighbouring parallel lines: a first fit measures the edge width, and the
    # corners whose cells are too thin for it (blurred real images) are fitted again in a smaller
    # window. Its radius is capped at MAX_RADIUS px.
    ws = np.full(n, WINDOW_SQUARES)
    height = _cell_height(e_i, e_j)
    todo = idx
    centre = uv.copy()
    for _pass in range(MAX_PASSES):
        ext = ws * (np.abs(e_i) + np.abs(e_j)).max(1)
        radius = np.clip(np.ceil(ext), MIN_RADIUS, MAX_RADIUS)
        # batched by the window's pixel count (its parallelogram within the radius box): every window
        # of a batch is padded to the batch's largest, and each padded pixel costs as much as a real one
        area = np.minimum((2 * ws) ** 2 * np.abs(e_i[:, 0] * e_j[:, 1] - e_i[:, 1] * e_j[:, 0]), (2 * radius + 1) ** 2)
        order = todo[np.argsort(area[todo], kind="stable")]
        for sel in _chunks(order, area, chunk, CHUNK_SPREAD):
            res = _fit(img, centre[sel], e_i[sel], e_j[sel], kappa_i[sel], kappa_j[sel], radius[sel], ws[sel], valid)
            out[sel], sigma[sel], ok[sel] = res[0], res[1], res[2]
            for k, v in res[3].items():
                info[k][sel] = v
            info["radius"][sel] = radius[sel]
            info["window_squares"][sel] = ws[sel]
        # again where the window must shrink (edge width) or be centred on the fitted corner
        edge = np.where(np.isfinite(info["edge_sigma"]), info["edge_sigma"], 0.0)
        need = np.maximum(1.0 - EDGE_MARGIN * edge / np.maximum(height, 1e-9), MIN_WINDOW_SQUARES)
        shrink = need[todo] < ws[todo] - 0.05
        off = ok[todo] & (np.linalg.norm(out[todo] - centre[todo], axis=1) > RECENTRE_PX)
        again = todo[shrink | off]
        if not len(again):
            break
        ws[todo[shrink]] = need[todo[shrink]]
        centre[again] = np.where(ok[again, None], out[again], centre[again])
        todo = again
    moved = np.linalg.norm(out - uv, axis=1)
    ok &= moved <= np.maximum(MAX_MOVE, MAX_MOVE_CELL * height)
    out[~ok], sigma[~ok] = uv[~ok], np.nan
    return out, sigma, ok, info


def _edge_rows(e_i, e_j, radius, ws):
    """Per corner, the pixel rows (columns, for a line closer to vertical) that the lines along e_i
    and along e_j cross inside the window centred on it: the line's chord through the window (ws
    squares each way, inside the radius box), projected on the pixel axis it runs along."""
    out = []
    for e in (e_i, e_j):
        length = np.linalg.norm(e, axis=1)
        axis = np.abs(e).max(1) / np.maximum(length, 1e-12)          # cosine to the nearer pixel axis
        out.append(np.minimum(2 * ws * length * axis, 2 * radius) + 1)
    return out


def _solve(Hd, g):
    """(n, P) solutions of the damped normal equations Hd (n, P, P) x = g (n, P): batched LU; where a
    matrix is singular, that corner's system alone by least squares."""
    try:
        return np.linalg.solve(Hd, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.empty_like(g)
        for k, (h, v) in enumerate(zip(Hd, g)):
            try:
                out[k] = np.linalg.solve(h, v)
            except np.linalg.LinAlgError:
                out[k] = np.linalg.lstsq(h, v, rcond=None)[0]
        return out


def _fit(img, c0, e_i, e_j, k_i, k_j, radius, ws, valid):
    """Batched Levenberg-Marquardt of the corners of one chunk. The weighted Jacobian (n, P, M) and
    its normal equations are computed once per accepted step: a rejected trial costs only the
    model's values, and a corner's H and gradient stay as they were until its step is accepted.
    Returns (uv, sigma_px, ok, info, parameters: NaN rows where not ok)."""
    n = len(c0)
    ox, oy, x0, vals, w = _patches(img, c0, e_i, e_j, radius, ws, valid)
    npix = (w > 0).sum(1).astype(np.float64)
    wsum = w.sum(1)
    # the line along e_i is the edge whose normal is perpendicular to e_i
    phi_i = np.arctan2(e_i[:, 0], -e_i[:, 1])                     # n = perp(e_i) = (-e_iy, e_ix)
    phi_j = np.arctan2(e_j[:, 0], -e_j[:, 1])
    p = np.zeros((n, P))
    p[:, 0:2] = c0
    p[:, 2], p[:, 3], p[:, 4], p[:, 5] = phi_i, k_i, phi_j, k_j
    p[:, 6] = 0.7
    # linear parameters (m, g, a) by least squares for the starting geometry (rows 1, ox, oy, B: the
    # weighted Jacobian's rows of m, g, a), then the model and its Jacobian there (the same edges)
    terms = edge_terms(p, ox, oy, x0)
    L = np.stack([w, ox * w, oy * w, terms[3] * w], 1)
    p[:, 7:11] = np.linalg.solve(_gram(L, L) + 1e-9 * np.eye(4), L @ vals[..., None])[..., 0]
    lam = np.full(n, 1e-3)
    terms = terms[:4] + (p[:, 10:11],) + terms[5:]
    f, J = linear_values(p, terms), jacobian(terms, w)
    r = (vals - f) * w
    cost = (r ** 2).sum(1)
    H, gr = _gram(J, J), (J @ r[..., None])[..., 0]
    done = npix < P + 4
    it = np.zeros(n)
    eye = np.eye(P)
    final = np.zeros(n, bool)                    # J[k] holds the Jacobian at corner k's final parameters
    final[done] = True
    for _ in range(MAX_ITER):
        ai = np.nonzero(~done)[0]
        if not len(ai):
            break
        every = len(ai) == n
        sub = (lambda a: a) if every else (lambda a: a[ai])  # noqa: E731
        Ha, ga = sub(H), sub(gr)
        dg = np.diagonal(Ha, axis1=1, axis2=2)
        Hd = Ha + (lam[ai][:, None] * np.maximum(dg, 1e-12))[:, :, None] * eye
        step = _solve(Hd, ga)
        pn = p[ai] + step
        pn[:, 6] = np.abs(pn[:, 6])
        oxa, oya, x0a, wa, va = sub(ox), sub(oy), sub(x0), sub(w), sub(vals)
        fn, terms = model_values(pn, oxa, oya, x0a)
        rn = (va - fn) * wa
        cn = (rn ** 2).sum(1)
        better = cn < cost[ai]
        acc = ai[better]
        small = np.abs(step[:, :2]).max(1) < 1e-5
        rel = (cost[ai] - cn) <= 1e-10 * np.maximum(cost[ai], 1e-30)
        if len(acc):
            # the Jacobian of every trial (a rejected one is rare: cheaper than gathering the accepted terms)
            Jn = jacobian(terms, wa)
            Hn, gn = _gram(Jn, Jn), (Jn @ rn[..., None])[..., 0]
            p[acc], r[acc], H[acc], gr[acc] = pn[better], rn[better], Hn[better], gn[better]
            last = better & (small | rel)        # converged at this step: its Jacobian is the final one
            J[ai[last]] = Jn[last]
            final[ai[last]] = True
            final[ai[better & ~last]] = False
        cost[acc] = cn[better]
        lam[acc] /= 3.0
        lam[ai[~better]] *= 4.0
        it[ai] += 1
        done[ai[(better & (small | rel)) | (lam[ai] > 1e8)]] = True
    redo = np.nonzero(~final)[0]                 # stopped by the step limit or damping: the Jacobian again
    if len(redo):
        J[redo] = jacobian(edge_terms(p[redo], ox[redo], oy[redo], x0[redo]), w[redo])
    # covariance of the corner: the sandwich H^-1 (sum r^2 J^T J) H^-1 with each pixel's own squared
    # residual, since the noise sits on the edge pixels (inside a square a render is exact) and a
    # single residual variance over the window would understate it where the information comes from;
    # plus the pixel locking of the two edges (pixel_lock.py), which the residuals cannot show
    dof = np.maximum(npix - P, 1)
    s2 = cost / np.maximum(wsum * dof / np.maximum(npix, 1), 1e-9)   # weighted residual variance
    Jr = J * r[:, None, :]
    Bm = _gram(Jr, Jr) * (npix / dof)[:, None, None]
    det = np.linalg.det(H)
    good = np.isfinite(det) & (np.abs(det) > 0)
    cov = np.full((n, P, P), np.nan)
    if good.any():
        Hi = np.linalg.pinv(H[good])
        cov[good] = Hi @ Bm[good] @ Hi
    lock = lock_covariance(p[:, 2], p[:, 4], np.abs(p[:, 6]), *_edge_rows(e_i, e_j, radius, ws))   # phi1: the line along e_i
    with np.errstate(invalid="ignore"):          # a negative variance (rank-deficient fit) gives NaN: not ok
        sd = np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1] + lock[:, 0, 0] + lock[:, 1, 1]))
    moved = np.linalg.norm(p[:, :2] - c0, axis=1)
    contrast = np.abs(p[:, 10])
    height = _cell_height(e_i, e_j)
    ok = (done & good & np.isfinite(sd) & (npix >= P + 4) & (moved <= np.maximum(MAX_MOVE, MAX_MOVE_CELL * height))
          & (p[:, 6] >= SIGMA_RANGE[0]) & (p[:, 6] <= SIGMA_RANGE[1])
          & (contrast > MIN_CONTRAST_RMS * np.sqrt(s2)) & (np.abs(p[:, 11]) <= MAX_BLOOM * height))
    uv = np.where(ok[:, None], p[:, :2], c0)
    info = dict(edge_sigma=p[:, 6], contrast=contrast, bloom=p[:, 11], pixels=npix, iterations=it,
                rms=np.sqrt(cost / np.maximum(wsum, 1e-9)))
    return uv, np.where(ok, sd, np.nan), ok, info, np.where(ok[:, None], p, np.nan)
