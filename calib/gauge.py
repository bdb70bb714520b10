"""The rotation gauge of the OCamCalib affine, and the equivalent lens that calibrators report.

The affine [[1, e], [d, c]] followed by a radially symmetric model is unchanged, up to a
rotation of the camera frame about the optical axis, when the ideal plane is rotated by
phi and rescaled: A' = s A R(phi) keeps A'[0, 0] = 1 for s = 1 / (cos phi + e sin phi). So
board images determine only two of c, d, e; the poses absorb the third. The calibrators fix
e = 0 (tan phi = e). This module maps any ocam / ame lens to that gauge: same pixels for
every point once the point is rotated by rotation() (about +z), so truths can be compared
with fits parameter by parameter.
"""
from __future__ import annotations

import numpy as np


def _angle_scale(lens):
    e = float(lens.affine[2])
    phi = np.arctan(e)
    return phi, 1.0 / (np.cos(phi) + e * np.sin(phi))


def rotation(lens) -> np.ndarray:
    """R (3, 3): a point P in the lens's frame is R @ P in the frame of gauge_fixed(lens)."""
    phi, _ = _angle_scale(lens)
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def gauge_fixed(lens):
    """The same ocam or ame lens expressed with e = 0 (ideal plane rotated, radial terms rescaled)."""
    phi, s = _angle_scale(lens)
    c0, d0, e0 = lens.affine
    cp, sp_ = np.cos(phi), np.sin(phi)
    d1 = s * (d0 * cp + c0 * sp_)
    c1 = s * (c0 * cp - d0 * sp_)
    return lens.rescaled_ideal(s, affine=(c1, d1, 0.0), check=True)
