"""Example lenses of every registered model, for tests, benchmarks and demos.

Each one has every term switched on (off-centre principal point, affine, distortion,
pupil shift), so a test that passes on it exercises the whole model.
"""
from __future__ import annotations

import numpy as np

from .ame import AmeModel
from .kb import KbModel
from .lensfile import builtin
from .ocam import OcamModel
from .pinhole import PinholeModel
from .raytable import RayTableModel


def example_lens(name: str):
    if name == "ocam":
        return OcamModel((1024, 768), (515.3, 380.9), (1.0012, 0.0021, -0.0017),
                         [-309.77, 0.0, 3.0622e-3, -9.72e-6, 2.0408e-8], 120.0, name="example_ocam")
    if name == "ame":
        base = builtin("pancam_strong").scaled(0.5)
        return AmeModel(base.image_size, (509.25, 515.75), (1.002, 0.0015, -0.001), base.poly, base.rho_s,
                        base.hh, 1.5, base.b2, base.c2, 135.0, name="example_ame")
    if name == "kb":
        return KbModel((1280, 960), (641.7, 478.2), 352.1, 351.4, [0.021, -0.0043, 6.1e-4, -4.0e-5], 115.0,
                       name="example_kb")
    if name == "pinhole":
        return PinholeModel((1280, 960), (642.3, 481.1), 812.4, 809.9, [-0.21, 0.061, 3.1e-4, -2.2e-4, -0.0071],
                            40.0, name="example_pinhole")
    if name == "traced":
        from .traced import example

        return example()
    if name == "axial":
        from .axial import example as axial_example

        return axial_example()
    if name == "raytable":
        return raytable_from(builtin("pancam_strong").scaled(0.5), wobble_deg=0.05, name="example_raytable")
    raise KeyError(name)


def raytable_from(m, n: int = 48, wobble_deg: float = 0.0, name: str = ""):
    """Sample a radial lens into a raytable; wobble_deg adds a smooth zenith ripple no polynomial matches."""
    rho = np.linspace(0.0, m.rho_max * 1.02, n)
    ro, zo, dr, dz = m.meridian(rho)
    zen = np.degrees(np.arctan2(dr, dz))
    zen = zen + wobble_deg * np.sin(3 * np.pi * rho / rho[-1]) * (rho / rho[-1])
    return RayTableModel(m.image_size, m.center, m.affine, rho, zen, ro, zo, m.max_zenith_deg, name=name or m.name)


def pixels_in_view(m, n: int, rng, edge_margin: float = 1e-6):
    """Random pixels inside the image circle (uniform in the ideal disc) including its edge."""
    from .radial import RadialModel

    if isinstance(m, RadialModel) or (hasattr(m, "rho_max") and hasattr(m, "from_ideal")):   # radial, or a symmetric traced lens
        rho = m.rho_max * np.sqrt(rng.uniform(0, 1, n)) * (1 - edge_margin)
        rho[:8] = m.rho_max * (1 - edge_margin) * np.linspace(0, 1, 8)
        phi = rng.uniform(0, 2 * np.pi, n)
        u, v = m.from_ideal(rho * np.cos(phi), rho * np.sin(phi))
        return np.stack([u, v], -1)
    # kb / pinhole: through directions
    zen = np.radians(m.max_zenith_deg) * np.sqrt(rng.uniform(0, 1, n)) * (1 - edge_margin)
    zen[:8] = np.radians(m.max_zenith_deg) * (1 - edge_margin) * np.linspace(0, 1, 8)
    phi = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(zen) * np.cos(phi), np.sin(zen) * np.sin(phi), np.cos(zen)], -1)
    q, _ = m.project(d * 1000.0)
    return q


def points_in_view(m, n: int, rng, dist=(50.0, 20000.0)):
    """Random camera-frame points (mm) that the lens sees, from near to far."""
    q = pixels_in_view(m, n, rng)
    rays = m.unproject(q)
    s = np.exp(rng.uniform(np.log(dist[0]), np.log(dist[1]), n))
    return rays.point_at(s)
