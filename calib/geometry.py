"""Board poses: board -> camera points with their Jacobian in the pose (rotations: common.rotations)."""
from __future__ import annotations

import numpy as np

from common.rotations import right_jacobian, rodrigues_to_matrix, skew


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
