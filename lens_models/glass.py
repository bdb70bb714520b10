"""Glass dispersion from a prescription's nd and vd (issue 17 part 4: lateral colour).

A prescription gives each glass only its index at the helium d line (nd, 587.5618 nm) and its
Abbe number vd = (nd - 1) / (nF - nC) (F: 486.1327 nm, C: 656.2725 nm, the hydrogen lines).
The rule used here is the two-term Cauchy law

    n(l) = A + B / l^2,   fixed by   n(l_d) = nd   and   n(l_F) - n(l_C) = (nd - 1) / vd,

so B = (nd - 1) / vd / (l_F^-2 - l_C^-2) and n(l) = nd + B (l^-2 - l_d^-2) (written from nd
so that n(l_d) is nd bit for bit: the d channel of a colour render is today's lens exactly).
Both conditions hold by construction; air (nd = 1) stays 1 at every wavelength.

Limits. Two numbers cannot fix a glass's partial dispersion: the Cauchy law gives every glass
the same relative partial dispersion P_F,d = (l_F^-2 - l_d^-2) / (l_F^-2 - l_C^-2) = 0.699
(a "normal line" glass has about 0.69-0.71; N-BK7: 0.692), so nF and nC each carry an error of
order 1e-4 while their difference is exact (N-BK7: nF 1.52238 from Schott's Sellmeier
formula, 1.52243 here; tests/test_colour.py). The secondary spectrum of an apochromat, and
anomalous glasses (fluor crowns, KzFS), are beyond it. Outside about 400-750 nm the law drifts
from the measured index (no infrared or ultraviolet absorption terms); index() refuses
wavelengths outside 300-1100 nm. Absorption, Fresnel losses and the detector's spectral
response are not modelled: a channel is one wavelength.
"""
from __future__ import annotations

import math

from .errors import LensFileError

C_NM = 656.2725          # Fraunhofer C (H alpha)
D_NM = 587.5618          # Fraunhofer d (He)
F_NM = 486.1327          # Fraunhofer F (H beta)
RGB_NM = (C_NM, D_NM, F_NM)      # the default R, G, B channels of a colour render
RANGE_NM = (300.0, 1100.0)


def check_wavelength(nm, what: str = "wavelength") -> float:
    if isinstance(nm, bool) or not isinstance(nm, (int, float)):
        raise LensFileError(f"{what} must be a number of nm, got {nm!r}")
    x = float(nm)
    if not (math.isfinite(x) and RANGE_NM[0] <= x <= RANGE_NM[1]):
        raise LensFileError(f"{what} = {nm!r} nm lies outside {RANGE_NM[0]:g}-{RANGE_NM[1]:g} nm, where the Cauchy "
                            "law from nd and vd does not hold")
    return x


def cauchy_b(nd: float, vd: float) -> float:
    """B (nm^2) of the glass (nd, vd): the Cauchy term fixed by its F - C difference (nd - 1) / vd."""
    return (nd - 1.0) / vd / (F_NM ** -2 - C_NM ** -2)


def index(nd: float, vd: float, nm: float | None, what: str = "glass") -> float:
    """Refractive index of the glass (nd, vd) at nm (None or the d line: nd itself); air (nd = 1) is
    1 everywhere; a glass without a positive vd has no dispersion to take: LensFileError."""
    if nm is None or nd == 1.0:
        return nd
    nm = check_wavelength(nm)
    if nm == D_NM:
        return nd
    if not (vd > 0 and math.isfinite(vd)):
        raise LensFileError(f"{what}: nd = {nd:g} needs a positive Abbe number vd for its index at {nm:g} nm, "
                            f"got vd = {vd:g}")
    return nd + cauchy_b(nd, vd) * (nm ** -2 - D_NM ** -2)


__all__ = ["C_NM", "D_NM", "F_NM", "RGB_NM", "check_wavelength", "cauchy_b", "index"]
