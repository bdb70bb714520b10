"""Rotations, once: Rodrigues vectors <-> matrices, the cross-product matrix, SO(3)'s right
Jacobian and Kabsch's best rotation between two sets of directions.

d(R(v) X)/dv = -R [X]_x J_r(v), with J_r the right Jacobian of SO(3) (R(v + dv) ~ R Exp(J_r dv)).
"""
from __future__ import annotations

import numpy as np


def skew(a) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with skew(a) @ b = a x b."""
    a = np.asarray(a, dtype=np.float64)
    k = np.zeros(a.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    return k - np.swapaxes(k, -1, -2)


def _angle(v, small: float):
    """|v| as (..., 1, 1), the mask of angles below `small`, and |v| with those set to 1 (safe to divide)."""
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    tiny = th < small
    return th, tiny, np.where(tiny, 1.0, th)


def rodrigues_to_matrix(rvec) -> np.ndarray:
    """(..., 3) Rodrigues vectors -> (..., 3, 3) rotation matrices (vectorised, exact at 0)."""
    rvec = np.asarray(rvec, dtype=np.float64)
    K = skew(rvec)
    th, tiny, ths = _angle(rvec, 1e-8)
    a = np.where(tiny, 1.0 - th ** 2 / 6, np.sin(ths) / ths)
    b = np.where(tiny, 0.5 - th ** 2 / 24, (1 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_rodrigues(R) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) Rodrigues vectors (robust near 0 and pi)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))


def right_jacobian(v) -> np.ndarray:
    """(..., 3) Rodrigues vectors -> (..., 3, 3) right Jacobians of SO(3)."""
    v = np.asarray(v, dtype=np.float64)
    K = skew(v)
    th, tiny, ths = _angle(v, 1e-6)
    a = np.where(tiny, 0.5 - th ** 2 / 24, (1 - np.cos(ths)) / ths ** 2)
    b = np.where(tiny, 1.0 / 6 - th ** 2 / 120, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3) - a * K + b * (K @ K)


def kabsch(d_from: np.ndarray, d_to: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum |R d_from - d_to|^2 over rows (Wahba's problem, by SVD)."""
    H = np.asarray(d_from).T @ np.asarray(d_to)
    U, _, Vt = np.linalg.svd(H)
    s = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, s]) @ U.T
