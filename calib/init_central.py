"""Linear initialisation of a central radially symmetric camera (Scaramuzza et al. 2006, OCamCalib).

For a planar board (Z = 0) and a pixel at ideal coordinates (x, y) with rho = |(x, y)|, the
ray (x, y, w), w = -f(rho), is parallel to P = R [X, Y, 0] + t. The third row of
(x, y, w) x P = 0 does not involve f:

    x (r21 X + r22 Y + t2) - y (r11 X + r12 Y + t1) = 0

so each view gives (r11, r12, r21, r22, t1, t2) up to scale (smallest singular vector);
orthonormality gives r31, r32 up to a sign; the other two rows are then linear in the
polynomial a0, a2..aN (a1 = 0, as OCamCalib) shared by all views and one t3 per view.
The distortion centre is found by a coarse-to-fine grid search on the linear solution's
angular error. Everything is vectorised over views (batched 6x6 eigenproblems).

The search starts from two places: the declared image's centre and a centre computed from the
corners alone (radial_center), so that a wrong but plausible --image-size cannot steer it: with
a few large boards the linear error has a pit only ~10 px wide at the true centre, ringed by
errors above a broad false valley, and a grid started 20 px away misses it (issue 20: 550 px
declared for a 512 px image gave a converged fit 150 px off). The corners-only centre is the
common point of every view's radial lines (Hartley and Kang 2007, "Parameter-free radial
distortion correction with center of distortion estimation"): each view's pixels u and board
points X obey u^T F X = 0 with F = [e]_x H, and e^T F = 0. It is accurate where that pit is
narrow (large boards) and poor with small boards, where the search from the image centre does
well; the candidate with the smaller linear error wins.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lens_models.poly import horner

from common.rotations import matrix_to_rodrigues

from .blocks import Groups


@dataclass
class CentralInit:
    center: np.ndarray          # (2,)
    poly: np.ndarray            # a0, a1 = 0, a2..aN
    rvecs: np.ndarray           # (K, 3)
    tvecs: np.ndarray           # (K, 3)
    error_rad: float            # RMS angle between model rays and board points
    sign: np.ndarray            # chosen sign of (r31, r32) per view


def _view_sums(view, rows, K):
    """sum over each view's observations of rows[i]^T rows[i]: (K, m, m); view sorted, every view present."""
    return Groups(view, K).gram(rows)


def _view_total(view, values, K):
    return Groups(view, K).total(values)


def _partial_extrinsics(view, Xb, x, y, K):
    """(r11, r12, r21, r22, t1, t2) per view, scale |r1| = |r2| = 1 once r31, r32 are found."""
    s = np.max(np.abs(Xb[:, :2])) or 1.0
    X, Y = Xb[:, 0] / s, Xb[:, 1] / s
    A = np.stack([-y * X, -y * Y, x * X, x * Y, -y, x], axis=1)
    A /= np.linalg.norm(A, axis=1, keepdims=True) + 1e-300
    _, vecs = np.linalg.eigh(_view_sums(view, A, K))
    h = vecs[:, :, 0]                                   # (K, 6) smallest eigenvector
    r11, r12, r21, r22, t1, t2 = h.T
    t1, t2 = t1 * s, t2 * s
    # r31, r32 from r1 . r2 = 0 and |r1| = |r2|
    Aa, Bb, Cc = r11 ** 2 + r21 ** 2, r12 ** 2 + r22 ** 2, r11 * r12 + r21 * r22
    dBA = Bb - Aa
    r31sq = np.maximum(0.5 * (dBA + np.sqrt(dBA ** 2 + 4 * Cc ** 2)), 0.0)
    r31 = np.sqrt(r31sq)
    r32sq = np.maximum(r31sq + dBA, 0.0)
    r32 = np.where(r31 > 1e-12 * np.sqrt(Aa + Bb), -Cc / np.where(r31 > 0, r31, 1), np.sqrt(r32sq))
    lam = 1.0 / np.sqrt(Aa + r31 ** 2)
    M = np.stack([r11, r12, r21, r22, t1, t2, r31, r32], axis=1) * lam[:, None]
    # overall sign: each point's (Px, Py) must point along its pixel's (x, y)
    Px = M[view, 0] * Xb[:, 0] + M[view, 1] * Xb[:, 1] + M[view, 4]
    Py = M[view, 2] * Xb[:, 0] + M[view, 3] * Xb[:, 1] + M[view, 5]
    agree = _view_total(view, x * Px + y * Py, K)
    return M * np.where(agree < 0, -1.0, 1.0)[:, None]


def _poly_rows(view, Xb, x, y, rho, M, sign, order, rho_scale):
    """Linear equations in (a0, a2..aN [scaled], t3 per view) of the two remaining rows."""
    X, Y = Xb[:, 0], Xb[:, 1]
    m = M[view]
    C = m[:, 0] * X + m[:, 1] * Y + m[:, 4]
    B = m[:, 2] * X + m[:, 3] * Y + m[:, 5]
    D = sign[view] * (m[:, 6] * X + m[:, 7] * Y)
    pw = np.stack([np.ones_like(rho)] + [(rho / rho_scale) ** i for i in range(2, order + 1)], axis=1)
    # y (D + t3) + f B = 0  and  -f C - x (D + t3) = 0,  f = sum a_i rho^i
    rows1, rhs1 = np.hstack([B[:, None] * pw, y[:, None]]), -y * D
    rows2, rhs2 = np.hstack([-C[:, None] * pw, -x[:, None]]), x * D
    return rows1, rhs1, rows2, rhs2


def _choose_signs(view, Xb, x, y, rho, M, K, rho_scale):
    """Per view, the r3 sign whose own low-order fit has a0 < 0 and the smaller residual."""
    best = np.ones(K)
    cost = np.full((2, K), np.inf)
    for j, sgn in enumerate((1.0, -1.0)):
        sign = np.full(K, sgn)
        r1, b1, r2, b2 = _poly_rows(view, Xb, x, y, rho, M, sign, 2, rho_scale)
        S = _view_sums(view, np.hstack([r1, b1[:, None]]), K) + _view_sums(view, np.hstack([r2, b2[:, None]]), K)
        N, g = S[:, :-1, :-1], S[:, :-1, -1]
        try:
            sol = np.linalg.solve(N + 1e-12 * np.eye(3) * np.trace(N, axis1=1, axis2=2)[:, None, None], g[:, :, None])[..., 0]
        except np.linalg.LinAlgError:
            continue
        res = S[:, -1, -1] - 2 * np.einsum("ki,ki->k", sol, g) + np.einsum("ki,kij,kj->k", sol, N, sol)
        cost[j] = np.where(sol[:, 0] < 0, res, np.inf)
    best[cost[1] < cost[0]] = -1.0
    return best


def linear_init(view, Xb, uv, center, order, K, sign=None) -> CentralInit | None:
    """Scaramuzza's linear estimate for one centre guess; None when no consistent solution."""
    x, y = uv[:, 0] - center[0], uv[:, 1] - center[1]
    rho = np.hypot(x, y)
    rho_scale = float(np.max(rho)) or 1.0
    M = _partial_extrinsics(view, Xb, x, y, K)
    if sign is None:
        sign = _choose_signs(view, Xb, x, y, rho, M, K, rho_scale)
    r1, b1, r2, b2 = _poly_rows(view, Xb, x, y, rho, M, sign, order, rho_scale)
    npoly = order
    # normal equations with the per-view t3 eliminated (Schur complement): no dense 2n x (N + K) matrix
    S = _view_sums(view, np.hstack([r1, b1[:, None]]), K) + _view_sums(view, np.hstack([r2, b2[:, None]]), K)
    Saa, ga = S[:, :npoly, :npoly].sum(axis=0), S[:, :npoly, -1].sum(axis=0)
    Sat, Dt, gt = S[:, :npoly, npoly], S[:, npoly, npoly], S[:, npoly, -1]
    if np.any(Dt <= 0):
        return None
    lhs = Saa - np.einsum("ki,kj->ij", Sat / Dt[:, None], Sat)
    rhs = ga - np.einsum("ki,k->i", Sat / Dt[:, None], gt)
    d = np.sqrt(np.abs(np.diag(lhs))) + 1e-300
    try:
        av = np.linalg.solve(lhs / np.outer(d, d), rhs / d) / d
    except np.linalg.LinAlgError:
        return None
    sol = np.concatenate([av, (gt - Sat @ av) / Dt])
    a = sol[:npoly] / rho_scale ** np.array([0] + list(range(2, order + 1)))
    if not (a[0] < 0) or not np.all(np.isfinite(sol)):
        return None
    t3 = sol[npoly:]
    poly = np.concatenate([[a[0], 0.0], a[1:]])
    R = np.zeros((K, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = M[:, 0], M[:, 1], M[:, 2], M[:, 3]
    R[:, 2, 0], R[:, 2, 1] = sign * M[:, 6], sign * M[:, 7]
    R[:, :, 2] = np.cross(R[:, :, 0], R[:, :, 1])
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt                                            # nearest rotation
    tv = np.stack([M[:, 4], M[:, 5], t3], axis=1)
    # angular error between model rays and board points
    f = horner(poly, rho)
    ray = np.stack([x, y, -f], axis=1)
    P = np.einsum("nij,nj->ni", R[view], Xb) + tv[view]
    cosang = np.einsum("ni,ni->n", ray, P) / (np.linalg.norm(ray, axis=1) * np.linalg.norm(P, axis=1))
    err = float(np.sqrt(np.mean(np.arccos(np.clip(cosang, -1, 1)) ** 2)))
    return CentralInit(np.asarray(center, float), poly, matrix_to_rodrigues(R), tv, err, sign)


def _normaliser(p) -> np.ndarray:
    """Hartley's similarity: centroid to 0, mean distance sqrt(2)."""
    m = p.mean(axis=0)
    d = np.sqrt(((p - m) ** 2).sum(axis=1)).mean()
    s = np.sqrt(2) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1.0]])


def radial_center(view, Xb, uv, K, min_points=12) -> np.ndarray | None:
    """The distortion centre from the corners alone: the common left null vector of the views'
    radial fundamental matrices (see the module docstring); None when fewer than two views
    have min_points corners or the centre is at infinity."""
    rows = []
    for k in range(K):
        sel = view == k
        n = int(sel.sum())
        if n < min_points:
            continue
        Tu, Tx = _normaliser(uv[sel]), _normaliser(Xb[sel, :2])
        u = np.column_stack([uv[sel], np.ones(n)]) @ Tu.T
        X = np.column_stack([Xb[sel, :2], np.ones(n)]) @ Tx.T
        _, _, Vt = np.linalg.svd((u[:, :, None] * X[:, None, :]).reshape(n, 9), full_matrices=False)
        F = Tu.T @ Vt[-1].reshape(3, 3) @ Tx
        rows.append(F.T / np.linalg.norm(F))
    if len(rows) < 2:
        return None
    _, _, Vt = np.linalg.svd(np.vstack(rows))
    e = Vt[-1]
    if not np.all(np.isfinite(e)) or abs(e[2]) < 1e-12 * np.abs(e).max():
        return None
    return e[:2] / e[2]


def _grid_search(view, Xb, uv, start, half, order, K, levels, grid) -> CentralInit | None:
    best = linear_init(view, Xb, uv, start, order, K)
    offs = np.linspace(-1, 1, grid)
    for _ in range(levels):
        base = best.center if best is not None else start
        for ox in offs:
            for oy in offs:
                cand = linear_init(view, Xb, uv, base + half * (ox, oy), order, K)
                if cand is not None and (best is None or cand.error_rad < best.error_rad):
                    best = cand
        half = half * 2.0 / (grid - 1)
    return best


def search_center(view, Xb, uv, image_size, order, K, levels=4, grid=5, window=0.1) -> CentralInit | None:
    """Coarse-to-fine grid search of the distortion centre on the linear solution's angular error,
    from the image centre and from the corners' own radial centre; the smaller error wins."""
    w, h = image_size
    c0 = np.array([(w - 1) / 2, (h - 1) / 2])
    half = window * np.array([w, h])
    best = _grid_search(view, Xb, uv, c0, half, order, K, levels, grid)
    rc = radial_center(view, Xb, uv, K)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    near = best is not None and rc is not None and \
        np.hypot(*(rc - best.center)) < window * min(w, h) / 2 ** levels      # the search's last step
    if rc is not None and not near and np.all(np.abs(rc - (lo + hi) / 2) <= (hi - lo)):   # near the corners
        # where it matters the radial centre sits within a few px of the truth: a small local search
        cand = _grid_search(view, Xb, uv, rc, half / 5, order, K, 3, 3)
        if cand is not None and (best is None or cand.error_rad < best.error_rad):
            best = cand
    return best
