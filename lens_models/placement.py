"""Where each row of a prescription sits: its frame in lens coordinates (issue 15, SPEC 3.1).

The tracer (trace.py) meets every surface in its frame; prescription.py holds the rows and their
decentres / tilts. Apart from both, so that the tracer needs nothing of the file format.

Placement: a surface's own frame is its vertex moved by its decentre, then rotated about that
point by R = Ry(ay) Rx(ax) (tilt about x first, then about y; positive angles by the right-hand
rule). A group moves its surfaces rigidly the same way about the vertex of its first row (the
sensor about the image point on the axis). So a point x in a surface's local frame sits at
    x_lens = P_g + D_g + R_g (V + D_s + R_s x - P_g)
with V = (0, 0, z_vertex), D = (dx, dy, 0), P_g = (0, 0, z_first_vertex_of_the_group).
"""
from __future__ import annotations

import math

import numpy as np

ARCMIN = math.pi / (180.0 * 60.0)


def rotation(tilt_arcmin) -> np.ndarray:
    """R = Ry(ay) Rx(ax), angles in arcmin (tilt about x first, then about y)."""
    ax, ay = (float(a) * ARCMIN for a in tilt_arcmin)
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return Ry @ Rx


def frames(p, image_z: float):
    """(R, T) per row of prescription p (a prescription.Prescription) and for the sensor:
    x_lens = R x_local + T (see the module docstring)."""
    z = p.vertices
    out = []
    group_of = {}
    for g in p.groups:
        for i in range(g.first - 1, g.last):
            group_of[i] = g
    for i, s in enumerate(p.surfaces):
        R = rotation(s.tilt)
        T = np.array([s.decenter[0], s.decenter[1], z[i]])
        g = group_of.get(i)
        if g is not None:
            Rg = rotation(g.tilt)
            P = np.array([0.0, 0.0, z[g.first - 1]])
            T = P + np.array([g.decenter[0], g.decenter[1], 0.0]) + Rg @ (T - P)
            R = Rg @ R
        out.append((R, T))
    Rs = rotation(p.sensor_tilt)
    Ts = np.array([p.sensor_decenter[0], p.sensor_decenter[1], image_z])
    return out, (Rs, Ts)
