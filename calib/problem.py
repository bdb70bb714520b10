"""The calibration problem as the solver sees it: intrinsics plus one pose per board view.

x = [intrinsics (P), rvec_0, t_0, rvec_1, t_1, ...]. Each corner's two residuals depend on
the intrinsics and on its own pose only, so the Jacobian has P + 6 non-zeros per row; it is
assembled in arrowhead form (calib.solver.ArrowJacobian) from the model's analytic Jacobians and the pose chain rule.

Optionally the target itself is not taken as exact: with board_affine the last two intrinsics are the
printed board's Y scale error s and its shear k (X' = X + k Y, Y' = (1 + s) Y; the X scale is the unit,
any common scale is the poses' gauge). Printers and screens skew a target by a few 0.1 %: on the
OCamCalib Fisheye1 board k = -0.003 and fitting it takes the RMS from 0.39 to 0.30 px per point.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .blocks import Groups
from .geometry import transform
from .solver import ArrowJacobian
from common.rotations import rodrigues_to_matrix

BOARD_NAMES = ("board_sy", "board_shear")     # trailing intrinsics of a board_affine problem


@dataclass
class Observations:
    """Corners as arrays, sorted by view: view index (n,), board points (n, 3), pixels (n, 2)."""

    view: np.ndarray
    Xb: np.ndarray
    uv: np.ndarray
    pose_ids: np.ndarray        # original pose id of each view
    corner_ids: np.ndarray      # original corner id of each row
    order: np.ndarray           # row of the input table for each observation

    @property
    def n_views(self) -> int:
        return int(self.pose_ids.size)

    def subset(self, mask):
        return Observations(self.view[mask], self.Xb[mask], self.uv[mask], self.pose_ids, self.corner_ids[mask],
                            self.order[mask])


def observations_from_table(corners) -> Observations:
    pose = corners["pose"].to_numpy()
    order = np.lexsort((corners["corner"].to_numpy(), pose))
    pose_ids, view = np.unique(pose[order], return_inverse=True)
    Xb = corners[["X", "Y", "Z"]].to_numpy(dtype=np.float64)[order]
    uv = corners[["u", "v"]].to_numpy(dtype=np.float64)[order]
    return Observations(view, Xb, uv, pose_ids, corners["corner"].to_numpy()[order], order)


class BundleProblem:
    """Residuals q(model(x_intr), pose(x)) - uv and their sparse Jacobian.

    make(intrinsics) -> lens model (the caller decides what the vector means, e.g. a fixed rho_s).
    extra(intrinsics, P) -> (n, 2, E): Jacobian columns of trailing intrinsics that the model's
    own parameter vector does not hold (e.g. AME's rho_s); the model's columns come first.
    board_affine: two more intrinsics after those, the board's (s, k) (module docstring); n_intr
    counts them, make and extra see the intrinsics without them.
    """

    def __init__(self, obs: Observations, make: Callable, n_intr: int, extra: Callable | None = None,
                 board_affine: bool = False):
        self._make, self.P, self.extra = make, int(n_intr), extra
        self.obs, self.nb = obs, len(BOARD_NAMES) if board_affine else 0
        self.K = obs.n_views
        n = obs.view.size
        self._row_view = np.repeat(obs.view, 2)
        self._groups = Groups(self._row_view, self.K)      # the Jacobian's block structure, every evaluation
        self.shape = (2 * n, self.P + 6 * self.K)

    def make(self, intr):
        return self._make(intr[:self.P - self.nb])

    def split(self, x):
        poses = x[self.P:].reshape(self.K, 6)
        return x[:self.P], poses[:, :3], poses[:, 3:]

    def pack(self, intr, rvecs, tvecs):
        return np.concatenate([np.asarray(intr, float), np.hstack([rvecs, tvecs]).ravel()])

    def board(self, intr):
        """Board points (n, 3) under the board terms of intr (the table's points without them)."""
        if not self.nb:
            return self.obs.Xb
        s, k = intr[self.P - self.nb:self.P]
        Xb = self.obs.Xb.copy()
        Xb[:, 0] += k * self.obs.Xb[:, 1]
        Xb[:, 1] *= 1.0 + s
        return Xb

    def _board_columns(self, rv, dq_dp):
        """(n, 2, 2): d q / d (s, k) = dq/dP R dXb/d(s, k), dXb/ds = (0, Y, 0), dXb/dk = (Y, 0, 0)."""
        R = rodrigues_to_matrix(rv)[self.obs.view]
        Y = self.obs.Xb[:, 1:2]
        return dq_dp @ np.stack([R[:, :, 1] * Y, R[:, :, 0] * Y], axis=-1)

    def points(self, x):
        intr, rv, tv = self.split(x)
        return transform(rv, tv, self.obs.view, self.board(intr))

    def __call__(self, x, with_jac=True):
        intr, rv, tv = self.split(x)
        try:
            m = self.make(intr)
        except ValueError:          # parameters the model refuses (e.g. a0 >= 0): not a valid point
            return np.full(self.shape[0], np.nan), None
        Xb = self.board(intr)
        if not with_jac:
            P = transform(rv, tv, self.obs.view, Xb)
            q, _ = m.project(P)
            return (q - self.obs.uv).ravel(), None
        P, D = transform(rv, tv, self.obs.view, Xb, jac=True)
        q, valid, dq_dp, dq_dt = m.project(P, jac=True)
        r = (q - self.obs.uv).ravel()
        if not valid.all():
            return r, None
        dq_dpose = dq_dp @ D                                   # (n, 2, 6)
        if self.extra is not None:
            dq_dt = np.concatenate([dq_dt, self.extra(intr[:self.P - self.nb], P)], axis=2)
        if self.nb:
            dq_dt = np.concatenate([dq_dt, self._board_columns(rv, dq_dp)], axis=2)
        J = ArrowJacobian(dq_dt.reshape(-1, self.P), dq_dpose.reshape(-1, 6), self._row_view, self.K, self._groups)
        return r, J
