"""Physical facts of a traced lens (issue 15): what `hhcal lens` prints and plots for it.

Paraxial: effective and back focal length, stop, paraxial image plane and entrance pupil.
Chief rays (meridional, infinity focus, the lens file's image plane): image height against
field angle beside f * theta, the entrance pupil (where the object-space chief ray crosses
the axis, lens-frame z and its shift toward the object in the camera frame), and the
meridional caustic (envelope) of the object-space chief rays. For a decentred / tilted
prescription the facts are those of its nominal (centred) design.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

FIELDS_DEG = (1, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110)


def _fields(m):
    f = [x for x in FIELDS_DEG if x <= m.max_zenith_deg]
    if m.max_zenith_deg not in f:
        f.append(m.max_zenith_deg)
    return f


def facts_text(m) -> str:
    f = m.facts(_fields(m))
    pr = m.prescription
    lines = [f"  prescription: {pr.name or '?'} ({len(pr.surfaces)} surfaces, "
             f"{'rotationally symmetric' if pr.symmetric else 'decentred / tilted: facts of its nominal design'})"
             + (f", {pr.path}" if pr.path else ""),
             f"  effective focal length (paraxial)  {f['efl_mm']:.6f} mm",
             f"  back focal length                  {f['bfl_mm']:.6f} mm",
             f"  aperture stop vertex               z = {f['stop_z_mm']:.4f} mm (semi-diameter {f['stop_semi_diameter_mm']:g} mm)",
             f"  paraxial image plane               z = {f['paraxial_image_z_mm']:.6f} mm; image plane in use "
             f"z = {f['image_plane_z_mm']:.6f} mm",
             f"  paraxial entrance pupil            z = {f['entrance_pupil_z_mm']:.4f} mm (the camera-frame origin)",
             f"  pixel pitch {m.pitch:g} mm, sampling {m.sampling!r}",
             "  chief rays (lens-frame z from the vertex of surface 1; pupil shift = toward the object):",
             "   field deg   image h mm   f*theta mm     rho px   pupil z mm   shift mm   caustic x, z mm"]
    for i, th in enumerate(f["field_deg"]):
        shift = f["entrance_pupil_z_mm"] - f["pupil_z_mm"][i]
        lines.append(f"  {th:9.2f}   {f['image_height_mm'][i]:10.5f}   {f['f_theta_mm'][i]:10.5f}   "
                     f"{f['image_height_mm'][i] / m.pitch:8.2f}   {f['pupil_z_mm'][i]:10.4f}   {shift:8.4f}   "
                     f"({f['caustic_x_mm'][i]:8.3f}, {f['caustic_z_mm'][i]:7.3f})")
    if not pr.symmetric:
        q, ok = m.project(np.array([[0.0, 0.0, 1e7]]))
        if ok[0]:
            lines.append(f"  this draw: the boresight (+z, 10 km) lands at ({q[0, 0]:.3f}, {q[0, 1]:.3f}) px "
                         f"(centre {m.center[0]:g}, {m.center[1]:g})")
        rng = np.random.default_rng(0)
        rho = m._table.rho_max * 0.995 * np.sqrt(rng.uniform(0, 1, 4000))
        phi = rng.uniform(0, 2 * np.pi, rho.size)
        qq = m.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
        a, b = m._table.unproject(qq), m.unproject(qq)
        ang = np.linalg.norm(np.cross(a.direction, b.direction), axis=-1)
        dev = np.degrees(ang) / m._table.ifov(rho)
        lines.append(f"  its chief rays differ from the nominal design's by {np.median(dev):.3f} px (median), "
                     f"{np.max(dev[b.valid]):.3f} px (max) in direction over the field")
    return "\n".join(lines)


def plot_facts(m, path) -> Path:
    """Image height vs field with f*theta, pupil position vs field, and the caustic with the
    object-space chief rays, in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th = np.linspace(0.5, m.max_zenith_deg, 120)
    f = m.facts(th)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    ax[0].plot(th, f["image_height_mm"], label="chief ray")
    ax[0].plot(th, f["f_theta_mm"], "--", label=f"f theta, f = {f['efl_mm']:.3f} mm")
    ax[0].set(xlabel="field angle (deg)", ylabel="image height (mm)", title="image height")
    ax[0].legend()
    ax[1].plot(th, f["pupil_z_mm"])
    ax[1].axhline(f["entrance_pupil_z_mm"], color="gray", lw=0.8, ls=":", label="paraxial entrance pupil")
    ax[1].set(xlabel="field angle (deg)", ylabel="lens-frame z (mm)", title="entrance pupil (axis crossing)")
    ax[1].legend()
    # object-space chief rays every 10 deg from the axis crossing outward, and the caustic
    for t in np.arange(10, m.max_zenith_deg + 1e-9, 10):
        w = m.w_of_field(np.radians([t]))
        p, d, _ = m.nominal_system.to_object(w, 0.0 * w)
        s = np.linspace(0, 120, 2)
        ax[2].plot(p[0][0] + s * d[0][0], p[2][0] + s * d[2][0], color="0.75", lw=0.7)
    ax[2].plot(f["caustic_x_mm"], f["caustic_z_mm"], "r", label="caustic")
    ax[2].plot(np.zeros_like(th), f["pupil_z_mm"], "b", lw=2, label="pupil (axis crossings)")
    ax[2].set(xlabel="lens-frame x (mm)", ylabel="lens-frame z (mm)", title="object-space chief rays")
    ax[2].set_aspect("equal", adjustable="datalim")
    ax[2].invert_yaxis()
    ax[2].legend(loc="lower left")
    fig.suptitle(f"{m.prescription.name or m.name}: traced chief rays")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- the aperture: clear apertures and relative illumination (issue 17) ------------------------

RI_FIELDS_DEG = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110)


def _aperture_lens(m):
    """m itself when it samples the aperture, else the same lens file with sampling = "aperture"."""
    if m.samples_aperture:
        return m
    from lens_models.traced import TracedModel

    return TracedModel(m.image_size, m.center, m.max_zenith_deg, m.prescription, m.pitch, m.image_plane_shift_mm,
                       "aperture", m.f_number, m.focus_mm, m.clip, m.name)


def illumination_table(m, fields_deg=RI_FIELDS_DEG):
    """Relative illumination against field angle: the aperture sampler's expected white-scene value
    at the film radius of each field's beam, beside the object-space beam integral
    (lens_models/illumination.py), with the beam's transmitted area."""
    import pandas as pd

    from lens_models import illumination

    a = _aperture_lens(m)
    f = [x for x in fields_deg if x <= a.max_zenith_deg]
    ref, H, area = illumination.relative_illumination(a.pupil.sysm, a.w_of_field, f)
    got = a.pupil.illumination(H, 160)
    return pd.DataFrame({"field_deg": f, "film_radius_mm": H, "rho_px": H / a.pitch, "ri_sampler": got,
                         "ri_forward": ref, "sampler_minus_forward": got - ref, "beam_area_mm2": area})


def apertures_text(m) -> str:
    from lens_models import aperture

    a = _aperture_lens(m)
    pr = a.prescription
    clear = aperture.clear_apertures(pr)
    n = pr.f_number or float("nan")
    lines = [f"  clear apertures (semi-diameters, mm; rule: lens_models/aperture.py) and the stop at f/{a.f_number or n:g}:",
             "   row   stored   clear"]
    for i, (s, c) in enumerate(zip(pr.surfaces, clear), 1):
        mark = "  (stop, scaled)" if s.kind == "stop" else ("  enlarged" if c > s.semi_diameter else "")
        val = a.pupil.sysm.surfs[i - 1].sd if s.kind == "stop" else c
        lines.append(f"  {i:4d}   {s.semi_diameter:6.3f}   {val:6.3f}{mark}")
    return "\n".join(lines)


def write_illumination(m, out_dir) -> list[Path]:
    """<name>_illumination.csv and .png (relative illumination against field angle) in out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.atomic import atomic_path, atomic_write_text

    t = illumination_table(m)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = m.name or m.prescription.name
    csv = out / f"{stem}_illumination.csv"
    atomic_write_text(csv, t.to_csv(index=False, float_format="%.6g"))
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ax.plot(t["field_deg"], t["ri_forward"], "k-", label="object-space beam integral")
    ax.plot(t["field_deg"], t["ri_sampler"], "o", color="C1", label="aperture sampler (film side)")
    a = _aperture_lens(m)
    ax.set(xlabel="field angle (deg)", ylabel="relative illumination",
           title=f"{stem}: f/{a.f_number or a.prescription.f_number:g}, clear apertures derived")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    png = out / f"{stem}_illumination.png"
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return [csv, png]
