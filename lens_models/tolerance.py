"""Manufactured lenses: seeded tolerance draws of a prescription (issue 15, part 5).

Each element (a run of rows bounded by air, cemented groups as one) is decentred by a
magnitude uniform in decenter_mm at a uniform azimuth and tilted by a magnitude uniform in
tilt_arcmin about a uniformly oriented axis in the xy plane (about its first vertex); the sensor
is tilted the same way by sensor_tilt_arcmin (about the image point on the axis) and decentred
by sensor_decenter_mm. The stop stays in place. The draw is a Prescription with [[groups]] and
[sensor], written by Prescription.save so it can be rendered, reused and inspected.

    python -m lens_models.tolerance ../shared/data/lenses/nikkor_6mm_f2.8.toml --seed 3 --out draw3.toml
"""
from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np

from .prescription import Group, Prescription, load


def elements(p: Prescription) -> list[tuple[int, int]]:
    """1-based [first, last] rows of every element: glass after `first`, air after `last`."""
    out = []
    i = 0
    n = len(p.surfaces)
    while i < n:
        if p.surfaces[i].nd > 1.0:
            j = i
            while j < n and p.surfaces[j].nd > 1.0:
                j += 1
            out.append((i + 1, min(j, n - 1) + 1))
            i = j + 1
        else:
            i += 1
    return out


def _vec(rng, lo, hi):
    mag = rng.uniform(lo, hi)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    return (float(mag * math.cos(phi)), float(mag * math.sin(phi)))


def draw(p: Prescription, seed: int, decenter_mm=(0.02, 0.05), tilt_arcmin=(1.0, 3.0), sensor_tilt_arcmin=(1.0, 3.0),
         sensor_decenter_mm=(0.0, 0.0)) -> Prescription:
    """A seeded manufactured copy of the (nominal) prescription p."""
    rng = np.random.default_rng(int(seed))
    base = p.nominal()
    groups = []
    for first, last in elements(base):
        groups.append(Group(first, last, _vec(rng, *decenter_mm), _vec(rng, *tilt_arcmin)))
    s_tilt = _vec(rng, *sensor_tilt_arcmin)
    s_dec = _vec(rng, *sensor_decenter_mm) if sensor_decenter_mm[1] > 0 else (0.0, 0.0)
    meta = {"seed": int(seed), "base": base.name, "decenter_mm": [float(x) for x in decenter_mm],
            "tilt_arcmin": [float(x) for x in tilt_arcmin], "sensor_tilt_arcmin": [float(x) for x in sensor_tilt_arcmin],
            "sensor_decenter_mm": [float(x) for x in sensor_decenter_mm]}
    return replace(base, name=f"{base.name}_draw{int(seed)}", groups=tuple(groups), sensor_tilt=s_tilt,
                   sensor_decenter=s_dec, draw=meta, path=None)


def main(argv=None):
    ap = argparse.ArgumentParser(description="write a seeded tolerance draw of a prescription")
    ap.add_argument("prescription")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--decenter-mm", type=float, nargs=2, default=(0.02, 0.05))
    ap.add_argument("--tilt-arcmin", type=float, nargs=2, default=(1.0, 3.0))
    ap.add_argument("--sensor-tilt-arcmin", type=float, nargs=2, default=(1.0, 3.0))
    a = ap.parse_args(argv)
    d = draw(load(a.prescription), a.seed, a.decenter_mm, a.tilt_arcmin, a.sensor_tilt_arcmin)
    d.save(a.out)
    print(f"wrote {a.out}: {len(d.groups)} elements perturbed, sensor tilt {d.sensor_tilt} arcmin")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
