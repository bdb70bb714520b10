"""Relative illumination of a traced lens from object space (issue 17): a second code path
beside the aperture sampler (aperture.py), which works from the film.

For a distant uniform scene of radiance L, the flux from the directions d(omega) around field
angle theta that gets through the lens is L A(theta) d(omega), A the area, normal to the beam,
of the parallel beam that passes every clear aperture (counted on a dense grid of rays through
the entrance pupil, traced forward with trace.System.from_object to the sensor). The beam lands
in a spot around the radius H(theta) of its rays' centroid on the sensor (not quite the chief ray's
height: 27 um inside it at 110 degrees for the Nikkor, a 2% change of dH/dtheta there). With
d(omega) = sin(theta) dtheta dphi on the image annulus H dH dphi, the irradiance at the film
radius H(theta) is E = L A sin(theta) / (H H'), on the axis L A(0) / H'(0)^2, and the relative
illumination RI = E / E(0). (The spot's spread smooths E over ~30 um: a 1e-4 effect.) Object at
infinity: compare with a lens focused at infinity.
"""
from __future__ import annotations

import math

import numpy as np

from .chief_ray_table import meridional
from .trace import System

_COARSE = 40
_FINE = 120
_BACK = 400.0            # mm: the grid's plane this far out along the chief ray, in front of the lens


def _beam(sysm, p0, dout, half, n, centre=(0.0, 0.0)):
    """Rays of a parallel beam (direction -dout) on an n x n grid of its normal plane, centred
    around the chief line through p0: transmitted mask, the grid's offsets, the landing x (the
    meridional beam's radial direction; its chief ray lands at +x)."""
    ex = np.cross(dout, [0.0, 1.0, 0.0])
    ex /= np.linalg.norm(ex)
    ey = np.cross(dout, ex)
    t = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    a, b = np.meshgrid(centre[0] + half[0] * t, centre[1] + half[1] * t, indexing="ij")
    a, b = a.ravel(), b.ravel()
    o = p0 + _BACK * dout + a[:, None] * ex + b[:, None] * ey
    d = np.broadcast_to(-dout, o.shape)
    q, _, ok = sysm.from_object(tuple(o.T), tuple(d.T))
    return np.asarray(ok) & np.ones(a.shape, bool), a, b, q[0]


def beam(sysm: System, w: float):
    """The parallel beam along the object-space chief ray of stop direction (w, 0): the area (mm^2,
    normal to the beam) the lens transmits to the sensor, and the radius of its rays' centroid there (mm)."""
    p, d, ok = sysm.to_object(np.array([w]), np.zeros(1))
    p0 = np.array([p[0][0], p[1][0], p[2][0]])
    dout = np.array([d[0][0], d[1][0], d[2][0]])
    half = np.array([4.0, 4.0])
    for _ in range(8):
        ok, a, b, _ = _beam(sysm, p0, dout, half, _COARSE)
        if ok.sum() >= 40:
            break
        half = half / 2.5
    cell = 2.0 * half / _COARSE
    lo = np.array([a[ok].min(), b[ok].min()]) - cell
    hi = np.array([a[ok].max(), b[ok].max()]) + cell
    ok, _, _, r = _beam(sysm, p0, dout, (hi - lo) / 2.0, _FINE, (lo + hi) / 2.0)
    return float(ok.sum() * np.prod(hi - lo) / _FINE ** 2), abs(float(np.mean(r[ok])))


def relative_illumination(sysm: System, w_of_field, fields_deg, eps_deg: float = 0.5):
    """RI at field angles fields_deg (deg, >= 0) of system sysm (clear apertures and stop as
    clipped there); w_of_field: field angles (rad) -> the chief rays' stop directions. Returns
    RI, the film radii H(theta) (mm) it belongs to and the beam areas A(theta) (mm^2)."""
    th = np.radians(np.asarray(fields_deg, dtype=np.float64))
    e = math.radians(eps_deg)
    k = th.size
    allw = w_of_field(np.concatenate([th, np.abs(th - e), th + e, [e]]))
    st = np.array([beam(sysm, float(w)) for w in allw])
    area, H = st[:k, 0], st[:k, 1]
    dH = (st[2 * k:3 * k, 1] - np.where(th >= e, st[k:2 * k, 1], -st[k:2 * k, 1])) / (2 * e)
    f0 = st[-1, 1] / e                     # H'(0)
    a0 = area[th == 0][0] if np.any(th == 0) else beam(sysm, 0.0)[0]
    ratio = np.where(th > 0, np.sin(th) / np.where(th > 0, H * dH, 1.0), 1.0 / f0 ** 2)
    return area * ratio / (a0 / f0 ** 2), np.where(th > 0, H, 0.0), area


__all__ = ["beam", "relative_illumination"]
