"""Decentred / tilted traced lenses in a render (Dr.Jit): a table of their corrections (issue 15).

render_table_px > 0 in the lens file: instead of the full trace in the render kernel, the
full-trace chief rays minus the nominal lens's tabulated ones, tabulated on a uniform pixel grid
and read back by a bicubic (Catmull-Rom) filter (node spacing 4 px: within 5e-5 px of the full
trace, tests/test_traced.py).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import LensFileError
from .ops import NUMPY


def build(m) -> dict:
    """Traced lens m's Catmull-Rom (bicubic) tables, on a uniform pixel grid of spacing
    m.render_table_px, of the full-trace ray minus the nominal lens's tabulated ray (origin and
    direction: small and smooth; the origin correction is normal to the ray, both origins being the points nearest
    the nominal pupil point), and of the cells whose 16 nodes the full trace reaches (nodes
    past the reach are filled from their nearest valid one)."""
    from scipy import ndimage

    h = m.render_table_px
    R = m._table.rho_end + 3.0 * h
    n = int(math.ceil(2.0 * R / h)) + 1
    ku = m.center[0] - R + h * np.arange(n)
    kv = m.center[1] - R + h * np.arange(n)
    U, V = np.meshgrid(ku, kv)
    full = m.trace_pixels(U.ravel(), V.ravel(), NUMPY, ignore_circle=True)
    nom = m._table.unproject_components(U.ravel(), V.ravel())
    ok = np.asarray(full[6]).reshape(n, n)
    if not ok.any():
        raise LensFileError("render_table_px: no node of the table could be traced")
    near = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    tabs = []
    for k in range(6):
        c = (np.asarray(full[k]) - np.asarray(nom[k])).reshape(n, n)
        tabs.append(np.ascontiguousarray(c[near[0], near[1]].ravel()))
    # cell (i, j) uses nodes i-1..i+2, j-1..j+2: all traced?
    held = ndimage.minimum_filter(ok.astype(np.uint8), size=4, origin=(-1, -1), mode="constant", cval=0) > 0
    return {"h": h, "n": n, "ku": ku, "kv": kv, "corr": tabs, "held": held.ravel().astype(np.float64)}


def pixels(m, t: dict, u, v, ops=NUMPY):
    """Chief rays of traced lens m from the nominal table plus the tabulated correction t (build)
    of its prescription (render_table_px > 0; error measured in tests/test_traced.py)."""
    inv, n = 1.0 / t["h"], t["n"]
    # cell [i, i+1] with its neighbours i-1, i+2 inside the grid: i in [1, n-3]
    i = ops.uniform_interval(u, float(t["ku"][1]), inv, n - 2) + 1
    j = ops.uniform_interval(v, float(t["kv"][1]), inv, n - 2) + 1
    a = (u - ops.gather(t["ku"], i)) * inv
    b = (v - ops.gather(t["kv"], j)) * inv

    def weights(x):   # Catmull-Rom, nodes -1, 0, 1, 2
        x2 = x * x
        x3 = x2 * x
        return (0.5 * (-x3 + 2.0 * x2 - x), 0.5 * (3.0 * x3 - 5.0 * x2) + 1.0,
                0.5 * (-3.0 * x3 + 4.0 * x2 + x), 0.5 * (x3 - x2))

    wa, wb = weights(a), weights(b)
    base = (j - 1) * n + (i - 1)             # node (i-1, j-1): unsigned offsets from there
    idx = [[base + (dj * n + di) for di in range(4)] for dj in range(4)]

    def bicubic(tab):
        acc = None
        for dj in range(4):
            row = (ops.gather(tab, idx[dj][0]) * wa[0] + ops.gather(tab, idx[dj][1]) * wa[1]
                   + ops.gather(tab, idx[dj][2]) * wa[2] + ops.gather(tab, idx[dj][3]) * wa[3])
            acc = row * wb[dj] if acc is None else acc + row * wb[dj]
        return acc

    nom = m._table.unproject_components(u, v, ops)
    o = [nom[k] + bicubic(t["corr"][k]) for k in range(3)]
    d = [nom[3 + k] + bicubic(t["corr"][3 + k]) for k in range(3)]
    inv_n = 1.0 / ops.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    d = [x * inv_n for x in d]
    held = ops.gather(t["held"], base + (n + 1)) > 0.5
    inside = d[2] >= math.cos(math.radians(m.max_zenith_deg))
    in_grid = (a >= 0.0) & (a <= 1.0) & (b >= 0.0) & (b <= 1.0)
    return o[0], o[1], o[2], d[0], d[1], d[2], held & inside & in_grid


__all__ = ["build", "pixels"]
