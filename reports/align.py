"""Best-fit alignment of a result lens's camera frame with the truth's (SPEC 7).

The result frame maps into the truth frame by X_truth = R X_result + t.
- "rotation" (default for two central lenses): R from the Kabsch/Wahba solution on the ray
  directions (minimises sum |R d_result - d_truth|^2, i.e. the squared angles for small
  errors), t puts the result's projection centre on the truth's.
- "rigid" (default when either lens is non-central): R, t by Gauss-Newton from the Kabsch
  start, minimising the perpendicular distance of truth points at 1 m and 10 m (along the
  true rays) from the aligned result ray of the same pixel, divided by the point's distance
  (so each term is an angle in radians and near and far points weigh alike).
- "none": identity.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.rotations import kabsch, rodrigues_to_matrix, skew

from . import CompareError

DISTANCES_MM = (1000.0, 10000.0)
ALIGN_MODES = ("auto", "rotation", "rigid", "none")


@dataclass
class Alignment:
    """X_truth = R @ X_result + t (mm); mode and the Gauss-Newton iterations it took."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mode: str = "none"
    iterations: int = 0

    @property
    def angle_deg(self) -> float:
        R = self.R
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])   # 2 sin(theta) * axis
        return float(np.degrees(np.arctan2(np.linalg.norm(axis), np.trace(R) - 1.0)))

    def apply(self, origin, direction):
        return origin @ self.R.T + self.t, direction @ self.R.T


def _line_residual(P, o, d, s):
    """Perpendicular offset of points P from lines (o, d), divided by s: (n, 3) and w = P - o."""
    w = P - o
    return (w - np.sum(w * d, -1, keepdims=True) * d) / s[:, None], w


def align_rigid(rt, rr, distances=DISTANCES_MM, R0=None, max_iter=30):
    """Gauss-Newton for (R, t) on the point-to-ray residuals described in the module doc."""
    R = kabsch(rr.direction, rt.direction) if R0 is None else R0
    t = np.mean(rt.origin, 0) - R @ np.mean(rr.origin, 0)
    s = np.concatenate([np.full(len(rt.origin), float(x)) for x in distances])
    P = np.concatenate([rt.origin + float(x) * rt.direction for x in distances])
    o_r = np.tile(rr.origin, (len(distances), 1))
    d_r = np.tile(rr.direction, (len(distances), 1))
    it = 0
    for it in range(1, max_iter + 1):
        a = o_r @ R.T
        d = d_r @ R.T
        e, w = _line_residual(P, a + t, d, s)
        dw = np.sum(d * w, -1)
        I3 = np.eye(3)
        proj = I3 - d[:, :, None] * d[:, None, :]
        # d e / d omega (left perturbation R -> exp(omega) R) and d e / d t, per point (3 x 6)
        J_w = proj @ skew(a) + dw[:, None, None] * skew(d) + d[:, :, None] * np.cross(w, d)[:, None, :]
        J = np.concatenate([J_w, -proj], axis=2) / s[:, None, None]
        A = np.einsum("nki,nkj->ij", J, J)
        g = np.einsum("nki,nk->i", J, e)
        step = -np.linalg.lstsq(A, g, rcond=None)[0]
        R = rodrigues_to_matrix(step[:3]) @ R
        t = t + step[3:]
        if np.linalg.norm(step[:3]) < 1e-13 and np.linalg.norm(step[3:]) < 1e-10:
            break
    return Alignment(R, t, "rigid", it)


def align_frames(rr, rt, mode: str, central_pair: bool) -> Alignment:
    """Best-fit frame alignment of result rays rr onto truth rays rt (see the module doc)."""
    if mode not in ALIGN_MODES:
        raise CompareError(f"unknown alignment {mode!r} (known: {', '.join(ALIGN_MODES)})")
    if mode == "auto":
        mode = "rotation" if central_pair else "rigid"
    if mode == "none":
        return Alignment()
    if mode == "rotation":
        R = kabsch(rr.direction, rt.direction)
        t = np.mean(rt.origin, 0) - R @ np.mean(rr.origin, 0)
        return Alignment(R, t, "rotation", 1)
    return align_rigid(rt, rr)
