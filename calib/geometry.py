"""Board poses: Rodrigues rotations with their Jacobian, board -> camera points.

d(R(v) X)/dv = -R [X]_x J_r(v), with J_r the right Jacobian of SO(3) (R(v + dv) ~ R Exp(J_r dv)).
"""
from __future__ import annotations

import numpy as np

from .tables import rodrigues_to_matrix


def skew(a: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with skew(a) @ b = a x b."""
    k = np.zeros(a.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    return k - np.swapaxes(k, -1, -2)


def right_jacobian(v: np.ndarray) -> np.ndarray:
    """(..., 3) Rodrigues vectors -> (..., 3, 3) right Jacobians of SO(3)."""
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24, (1 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6 - th ** 2 / 120, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3) - a * K + b * (K @ K)


def transform(rvecs, tvecs, pose_idx, Xb, jac=False):
    """Camera-frame points of board points Xb (n, 3) under poses (K, 3), (K, 3) indexed by pose_idx.

    With jac=True also returns dP/d(rvec, t) as (n, 3, 6).
    """
    R = rodrigues_to_matrix(rvecs)
    Rn = R[pose_idx]
    P = np.einsum("nij,nj->ni", Rn, Xb) + tvecs[pose_idx]
    if not jac:
        return P
    Jr = right_jacobian(rvecs)[pose_idx]
    D = np.empty((len(Xb), 3, 6))
    D[:, :, :3] = -Rn @ skew(Xb) @ Jr
    D[:, :, 3:] = np.eye(3)
    return P, D


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) Rodrigues vectors (robust near pi)."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))
