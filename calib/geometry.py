"""Board poses: board -> camera points with their Jacobian in the pose (rotations: common.rotations)."""
from __future__ import annotations

import numpy as np

from common.rotations import right_jacobian, rodrigues_to_matrix


def transform(rvecs, tvecs, pose_idx, Xb, jac=False):
    """Camera-frame points of board points Xb (n, 3) under poses (K, 3), (K, 3) indexed by pose_idx.

    With jac=True also returns dP/d(rvec, t) as (n, 3, 6).
    """
    R = rodrigues_to_matrix(rvecs)
    a = np.einsum("nij,nj->ni", R[pose_idx], Xb)             # R X
    P = a + tvecs[pose_idx]
    if not jac:
        return P
    # dP/drvec = -R [X]_x J_r = -[R X]_x (R J_r): R J_r once per pose, then cross products
    M = (R @ right_jacobian(rvecs))[pose_idx]                 # (n, 3, 3)
    D = np.empty((len(Xb), 3, 6))
    D[:, 0, :3] = a[:, 2, None] * M[:, 1] - a[:, 1, None] * M[:, 2]
    D[:, 1, :3] = a[:, 0, None] * M[:, 2] - a[:, 2, None] * M[:, 0]
    D[:, 2, :3] = a[:, 1, None] * M[:, 0] - a[:, 0, None] * M[:, 1]
    D[:, :, 3:] = np.eye(3)
    return P, D
