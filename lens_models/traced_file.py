"""The lens-file schema of traced lenses (issue 15, SPEC 3.1): the [traced] table, read and
written (traced.TracedModel.from_file_dict / to_file_dict use these).

Lens file ([traced] table; SPEC 3.1's keys plus three this module adds):

    prescription = "nikkor_6mm_f2.8.toml"   # absolute, or relative to the lens file (prescription.py)
    prescription_sha256 = "..."             # written on save; a changed prescription is refused on load
    pixel_pitch_mm = 0.0115
    image_plane_shift_mm = 0.0              # from the paraxial focus, + away from the lens
    sampling = "chief"                      # "chief": the chief ray per film sample (the truth; unproject
                                            # is always this); "aperture": rays over the exit pupil, clear
                                            # apertures derived from a trace (lens_models/aperture.py)
    f_number = 2.8                          # scales the stop radius by design f-number / f_number
                                            # ("aperture" sampling; default: the design's stop)
    focus_mm = 2000.0                       # object distance from the entrance pupil in focus: sets
                                            # the image plane by a paraxial solve (overrides the shift)
    clip_semi_diameters = false             # true: chief rays clipped by the stored semi-diameters
                                            # (the shared Nikkor's are a renderer's, not clear apertures:
                                            # they clip beyond 76.5 deg, so false by default)
    render_table_px = 0.0                   # decentred lenses in a render (Dr.Jit): 0 traces every ray
                                            # in full; > 0 a bicubic table of their corrections with that
                                            # node spacing (4: within 5e-5 px of the full trace)
    # lateral colour (issue 17 part 4; each glass's index from its nd and vd, lens_models/glass.py):
    colour = "rgb"                          # an R, G, B render, each channel through its own wavelength's
                                            # rays; the truth (project, unproject) stays the d line's.
                                            # Absent or "none": one channel at the d line, as before
    wavelengths_nm = [656.2725, 587.5618, 486.1327]   # R, G, B (default: the C, d, F lines)
    wavelength_nm = 656.2725                # instead of colour: one channel, lens and truth at this
                                            # wavelength (default the d line: nd as given)
The image plane and the camera frame stay the d line's at every wavelength.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import glass
from .errors import LensFileError
from .prescription import load as load_prescription

SAMPLINGS = ("chief", "aperture")
COLOURS = ("none", "rgb")
CHANNELS = ("R", "G", "B")
TABLE_KEYS = {"prescription", "prescription_sha256", "pixel_pitch_mm", "image_plane_shift_mm", "sampling", "f_number",
              "focus_mm", "clip_semi_diameters", "render_table_px", "colour", "wavelengths_nm", "wavelength_nm"}


def finite(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise LensFileError(f"{what} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise LensFileError(f"{what} is not finite ({v!r})")
    return x


def positive(v, what):
    x = finite(v, what)
    if not x > 0:
        raise LensFileError(f"{what} must be positive, got {v!r}")
    return x


def resolve_prescription(path_text, source: str) -> Path:
    """A prescription path from a lens file: absolute, or relative to the lens file's folder
    (to the working directory when the text did not come from a file)."""
    if not isinstance(path_text, str) or not path_text:
        raise LensFileError(f"traced.prescription must be a path, got {path_text!r}")
    p = Path(path_text)
    if p.is_absolute():
        return p
    src = Path(str(source))
    if src.is_file():
        return src.resolve().parent / p
    if str(source).startswith("builtin:"):
        from importlib import resources
        return Path(str(resources.files("lens_models").joinpath("data"))) / p
    return p.resolve()


def colour_settings(colour, wavelengths_nm, wavelength_nm):
    """(colour, R G B wavelengths or None, single wavelength or None) checked: LensFileError otherwise."""
    if colour not in COLOURS:
        raise LensFileError(f"traced.colour must be one of {', '.join(map(repr, COLOURS))}, got {colour!r}")
    one = None if wavelength_nm is None else glass.check_wavelength(wavelength_nm, "traced.wavelength_nm")
    if colour == "none":
        if wavelengths_nm is not None:
            raise LensFileError("traced.wavelengths_nm needs colour = \"rgb\"")
        return colour, None, one
    if one is not None:
        raise LensFileError("traced.wavelength_nm is for a one-channel lens; with colour = \"rgb\" give wavelengths_nm")
    wl = glass.RGB_NM if wavelengths_nm is None else wavelengths_nm
    if not isinstance(wl, (list, tuple)) or len(wl) != len(CHANNELS):
        raise LensFileError(f"traced.wavelengths_nm must be {len(CHANNELS)} wavelengths (R, G, B), got {wl!r}")
    return colour, tuple(glass.check_wavelength(x, "traced.wavelengths_nm") for x in wl), None


def lens_settings(tab: dict, source: str) -> dict:
    """The [traced] table read into TracedModel's keyword arguments (its prescription loaded and
    checked against the recorded sha256)."""
    for k in tab:
        if k not in TABLE_KEYS:
            raise LensFileError(f"unknown key traced.{k}")
    for k in ("prescription", "pixel_pitch_mm"):
        if k not in tab:
            raise LensFileError(f"missing key traced.{k}")
    path = resolve_prescription(tab["prescription"], source)
    presc = load_prescription(path)
    want = tab.get("prescription_sha256")
    if want is not None and want != presc.sha256:
        raise LensFileError(f"traced.prescription {path} has changed since this lens file was written "
                            f"(sha256 {presc.sha256[:12]}..., the file records {str(want)[:12]}...)")
    clip = tab.get("clip_semi_diameters", False)
    if not isinstance(clip, bool):
        raise LensFileError(f"traced.clip_semi_diameters must be true or false, got {clip!r}")
    sampling = tab.get("sampling", "chief")
    if not isinstance(sampling, str):
        raise LensFileError(f"traced.sampling must be a string, got {sampling!r}")
    return {"prescription": presc, "pixel_pitch_mm": tab["pixel_pitch_mm"],
            "image_plane_shift_mm": tab.get("image_plane_shift_mm", 0.0), "sampling": sampling,
            "f_number": tab.get("f_number"), "focus_mm": tab.get("focus_mm"), "clip_semi_diameters": clip,
            "render_table_px": tab.get("render_table_px", 0.0), "colour": tab.get("colour", "none"),
            "wavelengths_nm": tab.get("wavelengths_nm"), "wavelength_nm": tab.get("wavelength_nm")}


def to_lens_dict(m) -> dict:
    """Traced lens m as the lens file's entries: its centre and the [traced] table."""
    if not m.prescription.path:
        raise LensFileError("this traced lens's prescription has no file: write it first (Prescription.save) "
                            "and build the lens from that file")
    tab = {"prescription": str(Path(m.prescription.path).resolve()), "prescription_sha256": m.prescription.sha256,
           "pixel_pitch_mm": m.pitch,
           "image_plane_shift_mm": m.image_plane_shift_mm, "sampling": m.sampling}
    if m.f_number is not None:
        tab["f_number"] = m.f_number
    if m.focus_mm is not None:
        tab["focus_mm"] = m.focus_mm
    if m.clip:
        tab["clip_semi_diameters"] = True
    if m.render_table_px:
        tab["render_table_px"] = m.render_table_px
    if m.colour != "none":
        tab["colour"] = m.colour
        tab["wavelengths_nm"] = list(m.wavelengths_nm)
    if m.wavelength_nm is not None:
        tab["wavelength_nm"] = m.wavelength_nm
    return {"center": m.center.tolist(), "traced": tab}


def shared_lenses_dir() -> Path:
    """../shared/data/lenses beside the repository (or $HHCAL_SHARED/data/lenses)."""
    import os

    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("HHCAL_SHARED", root.parent / "shared")) / "data" / "lenses"


__all__ = ["SAMPLINGS", "COLOURS", "CHANNELS", "TABLE_KEYS", "colour_settings", "finite", "positive", "resolve_prescription", "lens_settings", "to_lens_dict",
           "shared_lenses_dir"]
