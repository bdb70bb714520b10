"""Linear initialisation of a central radially symmetric camera (Scaramuzza et al. 2006, OCamCalib).

For a planar board (Z = 0) and a pixel at ideal coordinates (x, y) with rho = |(x, y)|, the
ray (x, y, w), w = -f(rho), is parallel to P = R [X, Y, 0] + t. The third row of
(x, y, w) x P = 0 does not involve f:

    x (r21 X + r22 Y + t2) - y (r11 X + r12 Y + t1) = 0

so each view gives (r11, r12, r21, r22, t1, t2) up to scale (smallest singular vector);
orthonormality gives r31, r32 up to a sign; the other two rows are then linear in the
polynomial a0, a2..aN (a1 = 0, as OCamCalib) shared by all views and one t3 per view.
The distortion centre is found by a coarse-to-fine grid search on the linear solution's
angular error. Everything is vectorised over views (batched 6x6 eigenproblems) and over the
candidate centres of a search level (issue 19: one batch of candidates, the numbers of each
the same, bit for bit, as when they are taken one by one; the winner's rotations alone become
Rodrigues vectors).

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

import hashlib
import threading
from collections import OrderedDict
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


class _Batch:
    """Per-view sums for C centre candidates at once, (C, n, ...) -> (C, K, ...).

    Candidate c's view k is group c K + k of one calib.blocks.Groups, so every sum runs over the
    same rows in the same order as _view_sums of that candidate alone: the same numbers, bit for
    bit, in one sparse product instead of C."""

    def __init__(self, view, K, C):
        self.C, self.K = C, K
        self.groups = Groups((np.arange(C)[:, None] * K + view[None, :]).ravel(), C * K)

    def gram(self, A):
        C, n, a = A.shape
        return self.groups.gram(A.reshape(C * n, a)).reshape(C, self.K, a, a)

    def total(self, v):
        C, n = v.shape
        return self.groups.total(v.reshape(C * n)).reshape(C, self.K)


def _partial_extrinsics(batch, view, Xb, x, y):
    """(r11, r12, r21, r22, t1, t2, r31, r32) (C, K, 8) per candidate and view, scale |r1| = |r2| = 1.

    x, y: (C, n) ideal coordinates of each candidate centre."""
    s = np.max(np.abs(Xb[:, :2])) or 1.0
    X, Y = Xb[:, 0] / s, Xb[:, 1] / s
    A = np.stack([-y * X, -y * Y, x * X, x * Y, -y, x], axis=-1)
    A /= np.linalg.norm(A, axis=-1, keepdims=True) + 1e-300
    _, vecs = np.linalg.eigh(batch.gram(A))
    h = vecs[..., 0]                                    # (C, K, 6) smallest eigenvector
    r11, r12, r21, r22, t1, t2 = np.moveaxis(h, -1, 0)
    t1, t2 = t1 * s, t2 * s
    # r31, r32 from r1 . r2 = 0 and |r1| = |r2|
    Aa, Bb, Cc = r11 ** 2 + r21 ** 2, r12 ** 2 + r22 ** 2, r11 * r12 + r21 * r22
    dBA = Bb - Aa
    r31sq = np.maximum(0.5 * (dBA + np.sqrt(dBA ** 2 + 4 * Cc ** 2)), 0.0)
    r31 = np.sqrt(r31sq)
    r32sq = np.maximum(r31sq + dBA, 0.0)
    r32 = np.where(r31 > 1e-12 * np.sqrt(Aa + Bb), -Cc / np.where(r31 > 0, r31, 1), np.sqrt(r32sq))
    lam = 1.0 / np.sqrt(Aa + r31 ** 2)
    M = np.stack([r11, r12, r21, r22, t1, t2, r31, r32], axis=-1) * lam[..., None]
    # overall sign: each point's (Px, Py) must point along its pixel's (x, y)
    m = M[:, view]
    Px = m[..., 0] * Xb[:, 0] + m[..., 1] * Xb[:, 1] + m[..., 4]
    Py = m[..., 2] * Xb[:, 0] + m[..., 3] * Xb[:, 1] + m[..., 5]
    agree = batch.total(x * Px + y * Py)
    return M * np.where(agree < 0, -1.0, 1.0)[..., None]


def _poly_rows(view, Xb, x, y, rho, M, sign, order, rho_scale):
    """Linear equations in (a0, a2..aN [scaled], t3 per view) of the two remaining rows, with their
    right-hand side as the last column: two (C, n, order + 2) arrays, written in place."""
    X, Y = Xb[:, 0], Xb[:, 1]
    col = [M[:, :, j][:, view] for j in range(8)]        # (C, n) each
    C = col[0] * X + col[1] * Y + col[4]
    B = col[2] * X + col[3] * Y + col[5]
    D = sign[:, view] * (col[6] * X + col[7] * Y)
    rs = rho / rho_scale[:, None]
    # y (D + t3) + f B = 0  and  -f C - x (D + t3) = 0,  f = sum a_i rho^i
    E1, E2 = np.empty(x.shape + (order + 2,)), np.empty(x.shape + (order + 2,))
    mC = -C
    E1[..., 0], E2[..., 0] = B, mC                       # the a0 column: B * 1, -C * 1
    for k, i in enumerate(range(2, order + 1), start=1):
        pw = rs ** i
        np.multiply(B, pw, out=E1[..., k])
        np.multiply(mC, pw, out=E2[..., k])
    E1[..., order], E2[..., order] = y, -x
    np.multiply(-y, D, out=E1[..., order + 1])
    np.multiply(x, D, out=E2[..., order + 1])
    return E1, E2


def _sums(batch, E1, E2):
    """(C, K, m + 1, m + 1): both rows' [equations | rhs] summed over each view."""
    return batch.gram(E1) + batch.gram(E2)


def _choose_signs(batch, view, Xb, x, y, rho, M, rho_scale):
    """Per candidate and view, the r3 sign whose own low-order fit has a0 < 0 and the smaller residual.

    The other sign only negates the right-hand side, so its sums are those of sign +1 with the
    rhs row and column negated (exactly: every product and sum changes sign alone)."""
    C, K = M.shape[:2]
    S = _sums(batch, *_poly_rows(view, Xb, x, y, rho, M, np.ones((C, K)), 2, rho_scale))
    Sm = S.copy()
    Sm[..., -1, :-1] *= -1.0
    Sm[..., :-1, -1] *= -1.0
    best = np.ones((C, K))
    for c in range(C):
        cost = np.full((2, K), np.inf)
        for j, Sj in enumerate((S[c], Sm[c])):
            N, g = Sj[:, :-1, :-1], Sj[:, :-1, -1]
            try:
                sol = np.linalg.solve(N + 1e-12 * np.eye(3) * np.trace(N, axis1=1, axis2=2)[:, None, None],
                                      g[:, :, None])[..., 0]
            except np.linalg.LinAlgError:
                continue
            res = Sj[:, -1, -1] - 2 * np.einsum("ki,ki->k", sol, g) + np.einsum("ki,kij,kj->k", sol, N, sol)
            cost[j] = np.where(sol[:, 0] < 0, res, np.inf)
        best[c, cost[1] < cost[0]] = -1.0
    return best


@dataclass
class _Candidate:
    center: np.ndarray
    poly: np.ndarray
    R: np.ndarray               # (K, 3, 3): rotations, turned into Rodrigues vectors for the one kept
    tvecs: np.ndarray
    error_rad: float
    sign: np.ndarray

    def result(self) -> CentralInit:
        return CentralInit(self.center, self.poly, matrix_to_rodrigues(self.R), self.tvecs, self.error_rad, self.sign)


_BATCH_ROWS = 16384      # candidates x corners per batch: larger batches leave the cache (slower per candidate)
_MEMO_SETS = 2           # corner sets whose per-centre extrinsics and signs are kept (_extrinsics_memo)
_MEMO: OrderedDict = OrderedDict()
_MEMO_LOCK = threading.Lock()


def _extrinsics_memo(view, Xb, uv, K) -> dict:
    """centre bytes -> (M, sign) of _partial_extrinsics and _choose_signs for these corners.

    Neither depends on the polynomial's order, and a pipeline searches the centre of the same
    corners more than once (AME: its central fit, then a central fit two orders higher, whose
    search visits the same centres, bit for bit, nearly everywhere), so the second search reuses
    them: the same numbers, not recomputed. Keyed by the corners' bytes; the latest sets only."""
    h = hashlib.blake2b(digest_size=16)
    for a in (view, Xb, uv):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    h.update(str(int(K)).encode())
    key = h.digest()
    with _MEMO_LOCK:                # calibrations may run in threads (dask workers)
        memo = _MEMO.pop(key, None)
        _MEMO[key] = memo = {} if memo is None else memo
        while len(_MEMO) > _MEMO_SETS:
            _MEMO.popitem(last=False)
    return memo


def _candidates(view, Xb, uv, centers, order, K, sign=None):
    """Scaramuzza's linear estimate at each centre guess (C, 2): a _Candidate or None each.

    The n-sized work runs for a batch of candidates at once; each candidate's numbers are those
    of a search that took them one by one (the same operations on the same values)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    memo = _extrinsics_memo(view, Xb, uv, K) if sign is None else None
    step = max(1, _BATCH_ROWS // max(len(view), 1))
    out = []
    for i in range(0, centers.shape[0], step):
        out += _batch_candidates(view, Xb, uv, centers[i:i + step], order, K, sign, memo)
    return out


def _batch_candidates(view, Xb, uv, centers, order, K, sign, memo):
    C = centers.shape[0]
    batch = _Batch(view, K, C)
    x, y = uv[None, :, 0] - centers[:, 0, None], uv[None, :, 1] - centers[:, 1, None]
    rho = np.hypot(x, y)
    rho_scale = np.max(rho, axis=1)
    rho_scale = np.where(rho_scale != 0, rho_scale, 1.0)
    if memo is None:
        M = _partial_extrinsics(batch, view, Xb, x, y)
        sign = np.broadcast_to(np.asarray(sign, dtype=np.float64), (C, K))
    else:
        keys = [c.tobytes() for c in centers]
        todo = [i for i, k in enumerate(keys) if k not in memo]
        if todo:
            sub = _Batch(view, K, len(todo)) if len(todo) < C else batch
            Mt = _partial_extrinsics(sub, view, Xb, x[todo], y[todo])
            st = _choose_signs(sub, view, Xb, x[todo], y[todo], rho[todo], Mt, rho_scale[todo])
            for j, i in enumerate(todo):
                memo[keys[i]] = (Mt[j], st[j])
        M = np.stack([memo[k][0] for k in keys])
        sign = np.stack([memo[k][1] for k in keys])
    npoly = order
    # normal equations with the per-view t3 eliminated (Schur complement): no dense 2n x (N + K) matrix
    S_all = _sums(batch, *_poly_rows(view, Xb, x, y, rho, M, sign, order, rho_scale))
    scale = np.array([0] + list(range(2, order + 1)))
    out = []
    for c in range(C):
        out.append(_solve_candidate(view, Xb, x[c], y[c], rho[c], M[c], sign[c], S_all[c], centers[c], npoly,
                                    float(rho_scale[c]) ** scale))
    return out


def _solve_candidate(view, Xb, x, y, rho, M, sign, S, center, npoly, poly_scale):
    """One candidate's polynomial and t3 from its per-view sums S (K, m + 1, m + 1), its rotations and
    its RMS angular error; None when no consistent solution."""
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
    a = sol[:npoly] / poly_scale
    if not (a[0] < 0) or not np.all(np.isfinite(sol)):
        return None
    t3 = sol[npoly:]
    poly = np.concatenate([[a[0], 0.0], a[1:]])
    K = M.shape[0]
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
    return _Candidate(np.array(center, dtype=np.float64), poly, R, tv, err, np.array(sign))


def linear_init(view, Xb, uv, center, order, K, sign=None) -> CentralInit | None:
    """Scaramuzza's linear estimate for one centre guess; None when no consistent solution."""
    cand = _candidates(view, Xb, uv, np.asarray(center, float)[None], order, K, sign)[0]
    return None if cand is None else cand.result()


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


def _grid_search(view, Xb, uv, start, half, order, K, levels, grid) -> _Candidate | None:
    """Coarse-to-fine: each level's grid x grid centres around the best so far, all in one batch;
    a candidate replaces the best only with a strictly smaller error, the first such in grid order
    (what evaluating them one by one gives)."""
    best = _candidates(view, Xb, uv, np.asarray(start, float)[None], order, K)[0]
    offs = np.linspace(-1, 1, grid)
    for _ in range(levels):
        base = best.center if best is not None else start
        # the grid's centre is the best so far (base + 0 exactly): it cannot beat itself
        centers = [base + half * (ox, oy) for ox in offs for oy in offs if ox != 0 or oy != 0]
        for cand in _candidates(view, Xb, uv, np.array(centers), order, K):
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
    return None if best is None else best.result()
