"""Closed-form starting points that need no lens polynomial: poses from known rays, and Zhang's method.

poses_from_rays: with the intrinsics known, each corner's ray direction d must be parallel
to R [X, Y, 0] + t, so d x (X r1 + Y r2 + t) = 0 is linear in (r1, r2, t): one batched 9x9
eigenproblem for all views, valid at any zenith (no division by z).

zhang_init: Zhang (2000): a homography per view, the image of the absolute conic from
v12 b = 0 and (v11 - v22) b = 0, then K and the extrinsics.
"""
from __future__ import annotations

import numpy as np

from common.rotations import matrix_to_rodrigues, skew
from .init_central import _view_sums, _view_total


def _nearest_rotation(R):
    U, _, Vt = np.linalg.svd(R)
    D = np.ones(R.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def poses_from_rays(view, Xb, dirs, K):
    """(rvecs, tvecs) (K, 3) of planar boards from unit ray directions (n, 3) of their corners."""
    s = np.max(np.abs(Xb[:, :2])) or 1.0
    X, Y = Xb[:, 0] / s, Xb[:, 1] / s
    S = skew(dirs)                                             # (n, 3, 3)
    rows = np.concatenate([X[:, None, None] * S, Y[:, None, None] * S, S], axis=2)   # (n, 3, 9)
    M = sum(_view_sums(view, rows[:, i, :], K) for i in range(3))
    _, vecs = np.linalg.eigh(M)
    h = vecs[:, :, 0]
    r1, r2, t = h[:, 0:3], h[:, 3:6], h[:, 6:9]
    lam = 2.0 / (np.linalg.norm(r1, axis=1) + np.linalg.norm(r2, axis=1))
    P = r1[view] * X[:, None] + r2[view] * Y[:, None] + t[view]
    front = _view_total(view, np.einsum("ni,ni->n", P, dirs), K)
    lam = lam * np.where(front < 0, -1.0, 1.0)
    r1, r2, t = r1 * lam[:, None], r2 * lam[:, None], t * lam[:, None] * s
    R = _nearest_rotation(np.stack([r1, r2, np.cross(r1, r2)], axis=2))
    return matrix_to_rodrigues(R), t


def _normaliser(pts):
    c = pts.mean(axis=0)
    sc = np.sqrt(2) / np.mean(np.linalg.norm(pts - c, axis=1))
    return np.array([[sc, 0, -sc * c[0]], [0, sc, -sc * c[1]], [0, 0, 1]])


def homographies(view, Xb, uv, K):
    """Board (X, Y) -> pixel homographies (K, 3, 3), normalised DLT batched over views."""
    Tb, Ti = _normaliser(Xb[:, :2]), _normaliser(uv)
    b = np.column_stack([Xb[:, :2], np.ones(len(Xb))]) @ Tb.T
    q = np.column_stack([uv, np.ones(len(uv))]) @ Ti.T
    z = np.zeros_like(b)
    r1 = np.hstack([b, z, -q[:, :1] * b])
    r2 = np.hstack([z, b, -q[:, 1:2] * b])
    _, vecs = np.linalg.eigh(_view_sums(view, r1, K) + _view_sums(view, r2, K))
    Hn = vecs[:, :, 0].reshape(K, 3, 3)
    H = np.linalg.inv(Ti) @ Hn @ Tb
    return H / H[:, 2:3, 2:3]


def _v(H, i, j):
    hi, hj = H[:, :, i], H[:, :, j]
    return np.stack([hi[:, 0] * hj[:, 0], hi[:, 0] * hj[:, 1] + hi[:, 1] * hj[:, 0], hi[:, 1] * hj[:, 1],
                     hi[:, 2] * hj[:, 0] + hi[:, 0] * hj[:, 2], hi[:, 2] * hj[:, 1] + hi[:, 1] * hj[:, 2],
                     hi[:, 2] * hj[:, 2]], axis=1)


def zhang_init(view, Xb, uv, K):
    """(fx, fy, cx, cy, rvecs, tvecs) by Zhang's closed form (zero skew), or None if inconsistent."""
    H = homographies(view, Xb, uv, K)
    V = np.vstack([_v(H, 0, 1), _v(H, 0, 0) - _v(H, 1, 1)])
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    _, _, Vt = np.linalg.svd(V)
    B11, B12, B22, B13, B23, B33 = Vt[-1]
    den = B11 * B22 - B12 ** 2
    if den == 0 or B11 == 0:
        return None
    v0 = (B12 * B13 - B11 * B23) / den
    lam = B33 - (B13 ** 2 + v0 * (B12 * B13 - B11 * B23)) / B11
    if lam / B11 <= 0 or lam * B11 / den <= 0:
        return None
    fx = np.sqrt(lam / B11)
    fy = np.sqrt(lam * B11 / den)
    u0 = -B13 * fx ** 2 / lam
    Kinv = np.linalg.inv(np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1.0]]))
    A = Kinv @ H
    lam_k = 2.0 / (np.linalg.norm(A[:, :, 0], axis=1) + np.linalg.norm(A[:, :, 1], axis=1))
    lam_k = lam_k * np.sign(A[:, 2, 2])                     # boards in front: t_z > 0
    A = A * lam_k[:, None, None]
    R = _nearest_rotation(np.stack([A[:, :, 0], A[:, :, 1], np.cross(A[:, :, 0], A[:, :, 1])], axis=2))
    return fx, fy, u0, v0, matrix_to_rodrigues(R), A[:, :, 2]
