"""Physical facts of a traced lens's nominal design (issue 15): paraxial data, the chief
rays' image height, entrance pupil and caustic by field angle (`hhcal lens` prints them,
harness/traced_report.py)."""
from __future__ import annotations

import numpy as np

from .chief_ray_table import bisect_w, meridional
from .trace import System


def facts(m, fields_deg=(1, 30, 60, 90, 100, 110)):
    """Paraxial and chief-ray facts of traced lens m's (nominal) prescription, lens-frame z (mm)."""
    pr = m.prescription.nominal()
    sysm = m.nominal_system
    fields = np.asarray(fields_deg, dtype=np.float64)
    w = w_of_field(sysm, m.w_end, np.radians(fields))
    h, zen, zo_cam, ok = meridional(sysm, w)
    pupil_z = sysm.z_pupil - zo_cam
    cx, cz = caustic(sysm, w)
    f = pr.efl()
    return {"efl_mm": f, "bfl_mm": pr.bfl(), "stop_z_mm": float(pr.vertices[pr.stop_index]),
            "stop_semi_diameter_mm": float(pr.surfaces[pr.stop_index].semi_diameter),
            "paraxial_image_z_mm": pr.paraxial_image_z(), "image_plane_z_mm": m.system.image_z,
            "entrance_pupil_z_mm": pr.entrance_pupil_z(), "field_deg": fields, "image_height_mm": h,
            "f_theta_mm": f * np.radians(fields), "pupil_z_mm": pupil_z, "caustic_x_mm": cx, "caustic_z_mm": cz,
            "valid": ok}


def w_of_field(sysm: System, w_end: float, theta):
    """Stop directions (up to w_end) of the meridional chief rays of sysm at field angles theta (rad)."""
    theta = np.atleast_1d(np.asarray(theta, dtype=np.float64))
    return bisect_w(sysm, 1, theta, 0.0, w_end, 60)


def caustic(sysm: System, w, eps=1e-6):
    """Meridional caustic (envelope) of the object-space chief rays at stop directions w, in
    the lens frame: x (mm, negative: the object side of a ray landing at +x) and z (mm)."""
    w = np.asarray(w, dtype=np.float64)

    def line(wv):
        p, d, _ = sysm.to_object(wv, 0.0 * wv)
        zc = p[2] - p[0] * d[2] / d[0]
        return zc, d[0], d[2]

    z0, ex, ez = line(w)
    za, exa, eza = line(w - eps)
    zb, exb, ezb = line(w + eps)
    dz0 = (zb - za) / (2 * eps)
    dex, dez = (exb - exa) / (2 * eps), (ezb - eza) / (2 * eps)
    # X(s) = (0, z0) + s (ex, ez); envelope: cross(A' + s e', e) = 0, cross(a, b) = a_x b_z - a_z b_x
    cross_Ae = 0.0 * ez - dz0 * ex
    cross_ee = dex * ez - dez * ex
    s = -cross_Ae / cross_ee
    return s * ex, z0 + s * ez


__all__ = ["facts", "w_of_field", "caustic"]
