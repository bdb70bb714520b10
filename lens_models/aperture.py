"""Aperture sampling of a traced lens (issue 17, SPEC 3.1 sampling = "aperture").

A film point receives light through the whole exit pupil, not through one chief ray. For every
film sample the sensor picks a point on a sampling plane (the vertex plane of the last row, a
distance zs in front of the image plane), uniformly inside an ellipse bounding the light bundle
that reaches this film radius through every clear aperture, rotated to the film point's azimuth,
and traces the ray film point -> plane point back through the lens to object space
(trace.System.from_sensor). Blocked by any clear aperture, missing a surface or totally
reflected: weight 0 (vignetting). This is the approach of pbrt's RealisticCamera (exit pupil
bounds per film radius, rotated by azimuth), written here on the ops back-ends so the Mitsuba
sensor runs the same equations as numpy.

Radiometry. The irradiance of a film point is E = integral of L cos(theta) d(omega) over the
image-side bundle; with d(omega) = cos^3(theta) dA / zs^2 for a point of the plane, each sample
carries cos^4(theta) A / zs^2, A the area of its ellipse (a uniform density 1 / A).
Divided by the on-axis value E_0 (the same integral at the centre, by quadrature at build), a
uniformly lit white scene renders 1 at the centre and its relative illumination elsewhere.
Media on both sides are air (no n^2 factor); Fresnel and absorption losses are left out.

Bounds (bundle_bounds): per film radius, a grid around the chief ray's crossing of the plane
(zoomed until enough rays pass), then a fine grid over the box of the passing rays; a table cell
[r_k, r_k+1] takes the union of its two ends' boxes and the ellipse inscribed in it, grown until
it holds both ends' passing rays and widened by BOX_MARGIN (tests check that no passing ray
falls outside). Samples are uniform in that ellipse (the concentric disc map): a stop-limited
pupil fills it nearly (fewer rejected samples than a box, so less noise per sample).

Clear apertures (clear_apertures): the shared prescription's semi-diameters are a renderer's and
clip the chief rays beyond about 80 degrees at rows 2, 4 and 6. The rule: trace the full bundle
of the design's stop (its stored semi-diameter, the design's f-number) to every image height up to
the design's half field (110 deg for the Nikkor), only the stop clipping; a row's clear
semi-diameter is the larger of its stored value and (1 + CLEAR_MARGIN) times the largest height
any of those rays has on it. So the f/2.8 bundle passes to 110 degrees and only the stop limits it.
"""
from __future__ import annotations

import math

import numpy as np

from .chief_ray_table import meridional
from .errors import LensFileError
from .ops import NUMPY
from .trace import System

CELLS = 64              # pupil-bounds table cells over the film radius
_COARSE = 32            # grid of the first search per radius
_FINE = 48              # grid over the box of the passing rays
_NORM = 256             # grid of the on-axis integral E_0
_MIN_PASS = 24          # fewer passing rays than this on the coarse grid: zoom in
BOX_MARGIN = (0.03, 0.02)   # a cell's ellipse widened by 3% of its semi-axes + 0.02 mm
CLEAR_MARGIN = 0.01     # clear semi-diameter: 1% beyond the largest ray height of the design bundle
_FIELDS = 40            # image heights of the clear-aperture trace
_CLEAR: dict = {}


def plane_distance(sysm: System) -> float:
    """Distance (mm) from the image plane to the sampling plane (the last row's vertex plane)."""
    zs = float(sysm.image_z - sysm.presc.vertices[-2])
    if not zs > 0:
        raise LensFileError(f"the image plane lies {zs:g} mm behind the last surface's vertex: nothing to sample")
    return zs


def film_rays(sysm: System, zs: float, xs, ys, px, py, ops=NUMPY, heights=None):
    """Rays from film points (xs, ys) to plane points (px, py, -zs) (sensor frame), traced back to
    object space: (point, direction) in row 1's frame, valid, and cos(theta) at the film."""
    dx, dy = px - xs, py - ys
    inv = 1.0 / ops.sqrt(dx * dx + dy * dy + zs * zs)
    p, d, ok = sysm.from_sensor((xs, ys, xs * 0.0), (dx * inv, dy * inv, -zs * inv), ops, heights)
    return p, d, ok, zs * inv


def _unit_grid(n):
    t = (np.arange(n) + 0.5) / n
    a, b = np.meshgrid(t, t, indexing="ij")
    return a.ravel(), b.ravel()


def _trace_boxes(sysm, zs, r, box, n, heights=None):
    """An n x n grid of plane points over each box (m, 4: x0, x1, y0, y1) from film points (r, 0)."""
    a, b = _unit_grid(n)
    px = box[:, 0:1] + a * (box[:, 1:2] - box[:, 0:1])
    py = box[:, 2:3] + b * (box[:, 3:4] - box[:, 2:3])
    rr = np.broadcast_to(np.asarray(r, dtype=np.float64)[:, None], px.shape).ravel()
    _, _, ok, cos = film_rays(sysm, zs, rr, 0.0 * rr, px.ravel(), py.ravel(), NUMPY, heights)
    return ok.reshape(px.shape), px, py, cos.reshape(px.shape)


def _chief_crossing(sysm, zs, w):
    """Where the chief rays of stop directions (w, 0) cross the sampling plane (sensor frame)."""
    p, d, ok = sysm.to_sensor_ray(w, 0.0 * w)
    if not np.all(ok):
        raise LensFileError("a chief ray of the pupil-bounds table does not reach the image (internal)")
    s = (-zs - p[2]) / d[2]
    return p[0] + s * d[0], p[1] + s * d[1]


def bundle_bounds(sysm: System, zs: float, r, w, heights=None, points=None):
    """Boxes (m, 4: x0, x1, y0, y1) on the sampling plane holding the rays from film points (r, 0)
    (sensor frame) that pass the lens; w: the stop directions of those points' chief rays.
    heights (a list): gets the hit radius^2 of the fine grid's rays per row, and the mask last;
    points (a list): gets the fine grid (mask, x, y)."""
    r = np.asarray(r, dtype=np.float64)
    cx, cy = _chief_crossing(sysm, zs, np.asarray(w, dtype=np.float64))
    half = np.full(r.shape, 1.2 * max(s.semi_diameter for s in sysm.presc.surfaces[sysm.stop + 1:]))
    ok = np.zeros((r.size, _COARSE * _COARSE), bool)
    px, py = np.zeros(ok.shape), np.zeros(ok.shape)
    todo = np.arange(r.size)
    for _ in range(12):         # only the radii whose grid does not hold the bundle yet
        box = np.stack([cx[todo] - half[todo], cx[todo] + half[todo], cy[todo] - half[todo], cy[todo] + half[todo]], -1)
        ok[todo], px[todo], py[todo], _ = _trace_boxes(sysm, zs, r[todo], box, _COARSE)
        g = ok[todo].reshape(-1, _COARSE, _COARSE)
        few = g.sum((1, 2)) < _MIN_PASS
        edge = g[:, 0, :].any(1) | g[:, -1, :].any(1) | g[:, :, 0].any(1) | g[:, :, -1].any(1)
        half[todo] = np.where(few, half[todo] / 3.0, np.where(edge, half[todo] * 1.5, half[todo]))
        todo = todo[few | edge]
        if todo.size == 0:
            break
    else:
        raise LensFileError("the light bundle of a film radius was not found on the sampling plane (internal)")
    cell = 2.0 * half / _COARSE
    inf = np.inf
    box = np.stack([np.where(ok, px, inf).min(1) - cell, np.where(ok, px, -inf).max(1) + cell,
                    np.where(ok, py, inf).min(1) - cell, np.where(ok, py, -inf).max(1) + cell], -1)
    ok, px, py, _ = _trace_boxes(sysm, zs, r, box, _FINE, heights)
    if heights is not None:
        heights.append(ok.ravel())
    if points is not None:
        points.append((ok, px, py))
    fx = (box[:, 1] - box[:, 0]) / _FINE
    fy = (box[:, 3] - box[:, 2]) / _FINE
    return np.stack([np.where(ok, px, inf).min(1) - fx, np.where(ok, px, -inf).max(1) + fx,
                     np.where(ok, py, inf).min(1) - fy, np.where(ok, py, -inf).max(1) + fy], -1)


# --- clear apertures -----------------------------------------------------------------------------

def bundle_heights(presc, field_deg=None):
    """Per row, the largest height (mm) of the rays of the design's full bundle (stop at its stored
    semi-diameter, only the stop clipping) to image heights up to field_deg (default: the
    design's half field, else 90), image plane at the paraxial focus; and the field used."""
    nominal = presc.nominal()
    k = nominal.stop_index
    aps = [None] * len(nominal.surfaces)
    aps[k] = float(nominal.surfaces[k].semi_diameter)
    sysm = System(nominal, 0.0, apertures=aps)
    field = float(field_deg or (nominal.full_field_deg / 2 if nominal.full_field_deg else 90.0))
    wscan = np.linspace(0.0, 0.999, 4001)
    h, zen, _, ok = meridional(sysm, wscan)
    good = ok & np.concatenate([[True], (np.diff(zen) > 0) & (np.diff(h) > 0)])
    n = int(np.argmin(good)) if not good.all() else good.size
    if math.degrees(zen[n - 1]) < field:
        raise LensFileError(f"chief rays reach only {math.degrees(zen[n - 1]):.2f} deg, not {field:g}: no clear "
                            "apertures derived")
    w = np.linspace(0.0, float(np.interp(math.radians(field), zen[:n], wscan[:n])), _FIELDS)
    hx, _, _ = sysm.to_sensor(w, 0.0 * w)
    rec = []
    bundle_bounds(sysm, plane_distance(sysm), hx, w, rec)
    passed = rec.pop()
    r2 = np.stack(rec[::-1])          # rows first to last
    return np.sqrt(np.max(np.where(passed[None, :], r2, 0.0), axis=1)), field


def clear_apertures(presc, field_deg=None):
    """Clear semi-diameters (mm) per row, the stop's its stored one (module docstring's rule)."""
    key = (presc.dumps(), field_deg)
    hit = _CLEAR.get(key)
    if hit is None:
        hmax, _ = bundle_heights(presc, field_deg)
        k = presc.stop_index
        hit = tuple(float(s.semi_diameter) if i == k else max(float(s.semi_diameter), (1.0 + CLEAR_MARGIN) * float(hmax[i]))
                    for i, s in enumerate(presc.surfaces))
        _CLEAR[key] = hit
    return hit


def aperture_system(presc, shift: float, f_number=None) -> System:
    """The lens clipped by its clear apertures, the stop scaled to f_number (None: the design's)."""
    aps = list(clear_apertures(presc))
    k = presc.stop_index
    if f_number is not None and presc.f_number is not None:
        aps[k] *= presc.f_number / float(f_number)
    return System(presc, shift, apertures=aps)


# --- the sampler ---------------------------------------------------------------------------------

def concentric_disc(s1, s2, ops=NUMPY):
    """Shirley and Chiu's concentric map of the unit square onto the unit disc (area-preserving,
    so strata stay strata)."""
    a = 2.0 * s1 - 1.0
    b = 2.0 * s2 - 1.0
    first = ops.abs(a) > ops.abs(b)
    r = ops.where(first, a, b)
    phi = ops.where(first, (math.pi / 4) * ops.safe_div(b, a), math.pi / 2 - (math.pi / 4) * ops.safe_div(a, b))
    return r * ops.cos(phi), r * ops.sin(phi)


class PupilSampler:
    """Pupil-bounds table of a lens over film radii [0, r_end] (mm) and the per-sample rays.

    sysm: the system traced (clear apertures, scaled stop); bounds_sysm: the nominal design it
    is built on (the same for a symmetric lens; a decentred lens uses its nominal bounds, widened
    by BOX_MARGIN); chief_w: film radius (mm) -> the nominal chief ray's stop direction."""

    def __init__(self, sysm: System, bounds_sysm: System, r_end: float, chief_w):
        self.sysm = sysm
        self.zs = plane_distance(sysm)
        self.r_end = float(r_end)
        r = np.linspace(0.0, self.r_end, CELLS + 1)
        pts = []
        b = bundle_bounds(bounds_sysm, self.zs, r, chief_w(r), points=pts)
        ok, px, py = pts[0]
        lo = np.minimum(b[:-1], b[1:])
        hi = np.maximum(b[:-1], b[1:])
        self.cx, self.cy = (lo[:, 0] + hi[:, 1]) / 2, (lo[:, 2] + hi[:, 3]) / 2
        ax, ay = (hi[:, 1] - lo[:, 0]) / 2, (hi[:, 3] - lo[:, 2]) / 2
        # the ellipse in the cell's box, grown until it holds both ends' passing rays, then widened
        scale = np.ones(CELLS)
        for end in (slice(0, CELLS), slice(1, CELLS + 1)):
            q = ((px[end] - self.cx[:, None]) / ax[:, None]) ** 2 + ((py[end] - self.cy[:, None]) / ay[:, None]) ** 2
            scale = np.maximum(scale, np.sqrt(np.max(np.where(ok[end], q, 0.0), axis=1)))
        self.ax = scale * ax * (1 + BOX_MARGIN[0]) + BOX_MARGIN[1]
        self.ay = scale * ay * (1 + BOX_MARGIN[0]) + BOX_MARGIN[1]
        self.inv_dr = CELLS / self.r_end
        # E_0: the on-axis integral of cos^4 / zs^2 over the passing rays, midpoint rule
        box0 = b[:1].copy()
        ok, _, _, cos = _trace_boxes(sysm, self.zs, np.zeros(1), box0, _NORM)
        cell = (box0[0, 1] - box0[0, 0]) * (box0[0, 3] - box0[0, 2]) / _NORM ** 2
        self.e0 = float(np.sum(np.where(ok, cos ** 4, 0.0)) * cell / self.zs ** 2)
        if not self.e0 > 0:
            raise LensFileError("no ray passes the lens on its axis: the stop is closed")
        self.scale = math.pi * self.ax * self.ay / (self.zs ** 2 * self.e0)

    def rays(self, xs, ys, s1, s2, ops=NUMPY):
        """Film points (xs, ys) (sensor frame, mm) and uniform samples s1, s2 in [0, 1): the
        object-space rays in the camera frame (origin, direction) and their weights."""
        ex, ey = concentric_disc(s1, s2, ops)
        return self.disc_rays(xs, ys, ex, ey, ops)

    def disc_rays(self, xs, ys, ex, ey, ops=NUMPY):
        """rays() for points (ex, ey) of the unit disc (the ellipse's own coordinates)."""
        r = ops.sqrt(xs * xs + ys * ys)
        pos = r > 0.0
        c = ops.where(pos, ops.safe_div(xs, r), 1.0)
        s = ops.where(pos, ops.safe_div(ys, r), 0.0)
        k = ops.uniform_interval(r, 0.0, self.inv_dr, CELLS + 1)
        a = ops.gather(self.cx, k) + ex * ops.gather(self.ax, k)
        b = ops.gather(self.cy, k) + ey * ops.gather(self.ay, k)
        p, d, ok, cos = film_rays(self.sysm, self.zs, xs, ys, c * a - s * b, s * a + c * b, ops)
        o, d = self.sysm.camera_ray(self.sysm.surfs[0], p, d)
        cos2 = cos * cos
        weight = ops.where(ok & (r <= self.r_end), cos2 * cos2 * ops.gather(self.scale, k), 0.0)
        return o, d, weight

    def illumination(self, r, n: int = 128):
        """The expected weight (relative illumination) at film radii r (mm) along +x: the mean
        of the sampler's integrand over the midpoints of an n x n grid that fall in the ellipse."""
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        a, b = _unit_grid(n)
        a, b = 2.0 * a - 1.0, 2.0 * b - 1.0
        a, b = a[a * a + b * b < 1.0], b[a * a + b * b < 1.0]
        xs = np.repeat(r, a.size)
        _, _, w = self.disc_rays(xs, 0.0 * xs, np.tile(a, r.size), np.tile(b, r.size))
        return w.reshape(r.size, -1).mean(1)


__all__ = ["PupilSampler", "aperture_system", "bundle_bounds", "bundle_heights", "clear_apertures", "film_rays",
           "plane_distance", "CELLS", "BOX_MARGIN", "CLEAR_MARGIN"]
