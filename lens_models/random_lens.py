"""Random truth lenses for the robustness suite nothing is tuned on (issue 16, part 3).

    from lens_models.random_lens import random_lens
    m = random_lens(seed)                          # ocam, ame or kb; 640-2048 px; 180-270 deg
    m = random_lens(seed, model="kb", size_px=(640, 800))

Every draw follows from the seed (numpy's SeedSequence), so a lens is reproducible from its seed
and, written with lens_models.save, from its file. What is drawn:

- the model (ocam, ame, kb), the image width in size_px and an aspect ratio (width / height) in
  [1, 1.5];
- the principal point off the image centre by up to CENTRE_OFFSET of the width and the height;
- the affine: ocam/ame's [c, d, e] each within AFFINE of the identity [1, 0, 0]; kb (no skew)
  fy / fx within AFFINE of 1 (non-square pixels);
- the field: a total field of view in FIELD_DEG (max_zenith_deg half of it);
- the projection: a random blend of the equidistant, equisolid and stereographic maps (each
  strictly increasing, so the blend is), fitted with the model's own parameters by least squares:
  ocam's polynomial (a1 = 0), AME's narrow-field polynomial, rho_s, its h3, h4 beyond rho_s and a
  moving pupil (radial 0-20 mm and axial 0-5 mm at the rim), kb's k1..k4;
- the image circle: inside the sensor (FIT_SHARE of the draws; 80-98% of the largest circle that
  fits) or cut by the sensor's edges as a real camera's may be (1.05-1.5x that circle).

Valid by construction: each model is built with check=True, which refuses a zenith map that is
not strictly increasing up to max_zenith_deg; a fitted map that fails (a polynomial that bends
back) is drawn again from the same stream, so the result is still a function of the seed alone.
describe(m) reads back what a test checks (the centre offset, the field, whether the circle fits)
through the model's public API (project, in_sensor, unproject), not its parameter vector.
"""
from __future__ import annotations

import numpy as np

from .ame import AmeModel
from .errors import LensFileError
from .kb import KbModel
from .ocam import OcamModel

MODELS = ("ocam", "ame", "kb")
SIZE_PX = (640, 2048)          # image width range
ASPECT = (1.0, 1.5)            # width / height
CENTRE_OFFSET = 0.10           # principal point off the image centre, fraction of width / height
AFFINE = 0.03                  # affine entries within this of the identity; kb: fy / fx within this of 1
FIELD_DEG = (180.0, 270.0)     # total field of view
FIT_SHARE = 0.6                # share of lenses whose image circle lies inside the sensor
FIT_FILL = (0.80, 0.98)        # circle radius / largest radius that fits, when it fits
CUT_FILL = (1.05, 1.50)        # the same when the sensor's edges cut it
RHO_S = (0.55, 0.80)           # AME: rho_s / image-circle radius
PUPIL_R_MM = (-20.0, 0.0)      # AME: radial pupil shift at the rim
PUPIL_Z_MM = (0.0, 5.0)        # AME: axial pupil shift at the rim
MAX_TRIES = 50


def _maps(theta):
    """The three base projections, each with slope 1 at the axis: equidistant, equisolid, stereographic."""
    return np.stack([theta, 2 * np.sin(theta / 2), 2 * np.tan(theta / 2)])


def _largest_fitting_radius(size, centre, A) -> float:
    """The largest ideal radius R whose image centre + A @ (R cos phi, R sin phi) stays on the sensor."""
    w, h = size
    phi = np.linspace(0, 2 * np.pi, 721)
    d = A @ np.stack([np.cos(phi), np.sin(phi)])
    lim = np.full(phi.shape, np.inf)
    for k, (lo, hi) in enumerate(((-0.5, w - 0.5), (-0.5, h - 0.5))):
        with np.errstate(divide="ignore"):
            lim = np.minimum(lim, np.where(d[k] > 0, (hi - centre[k]) / d[k], np.where(d[k] < 0, (lo - centre[k]) / d[k], np.inf)))
    return float(lim.min())


def _ocam_fit(rho, theta, order: int = 4):
    """a0, 0, a2..a_order with -f(rho) = rho / tan(theta) by least squares (scaled for conditioning)."""
    s = rho.max()
    target = rho * np.cos(theta) / np.sin(np.maximum(theta, 1e-9))
    target[theta < 1e-9] = target[1] if theta.size > 1 else 0
    x = rho / s
    V = np.stack([np.ones_like(x)] + [x ** i for i in range(2, order + 1)], axis=1)
    c, *_ = np.linalg.lstsq(V, -target, rcond=None)
    return np.concatenate([[c[0] * 1.0, 0.0], c[1:] / s ** np.arange(2, order + 1)])


def _draw(rng, model, size_px, name):
    w = int(rng.integers(size_px[0], size_px[1] + 1))
    h = int(round(w / rng.uniform(*ASPECT)))
    centre = np.array([(w - 1) / 2 + rng.uniform(-1, 1) * CENTRE_OFFSET * w,
                       (h - 1) / 2 + rng.uniform(-1, 1) * CENTRE_OFFSET * h])
    zmax = rng.uniform(*FIELD_DEG) / 2
    fits = rng.uniform() < FIT_SHARE
    blend = rng.dirichlet(np.ones(3))
    if model == "kb":
        ratio = 1 + rng.uniform(-AFFINE, AFFINE)
        A = np.diag([1.0, ratio])
    else:
        affine = 1 + rng.uniform(-AFFINE, AFFINE), rng.uniform(-AFFINE, AFFINE), rng.uniform(-AFFINE, AFFINE)
        c, d, e = affine
        A = np.array([[1.0, e], [d, c]])
    R = _largest_fitting_radius((w, h), centre, A) * rng.uniform(*(FIT_FILL if fits else CUT_FILL))
    tmax = np.radians(zmax)
    theta = np.linspace(0, tmax * 1.03, 400)
    g = blend @ _maps(theta)
    g_max = float(blend @ _maps(np.array(tmax)))
    rho = R * g / g_max                       # the target map, rho(theta_max) = R
    common = dict(max_zenith_deg=zmax, name=name, check=True)
    if model == "kb":
        fx = R / g_max                        # every base map has slope 1 at the axis
        t = theta[1:]
        V = np.stack([t ** (2 * i) for i in range(1, 5)], axis=1)
        k, *_ = np.linalg.lstsq(V, g[1:] / t - 1, rcond=None)
        return KbModel((w, h), centre, fx, fx * ratio, k, **common)
    if model == "ocam":
        return OcamModel((w, h), centre, affine, _ocam_fit(rho, theta), **common)
    rho_s = R * rng.uniform(*RHO_S)
    narrow = rho <= rho_s
    poly = _ocam_fit(rho[narrow], theta[narrow])
    far = ~narrow & (theta > 0)
    tt = rho[far] - rho_s
    f_target = -rho[far] * np.cos(theta[far]) / np.sin(theta[far])
    f_n = np.polyval(poly[::-1], rho[far])
    hh, *_ = np.linalg.lstsq(np.stack([tt ** 3, tt ** 4], axis=1), f_target - f_n, rcond=None)
    edge = (R - rho_s) ** 2
    c2, b2 = rng.uniform(*PUPIL_R_MM) / edge, rng.uniform(*PUPIL_Z_MM) / edge
    return AmeModel((w, h), centre, affine, poly, rho_s, hh, 0.0, b2, c2, **common)


def random_lens(seed: int, model: str | None = None, size_px=SIZE_PX, name: str = ""):
    """A random ocam, ame or kb lens (model None: drawn), valid up to its max_zenith_deg; see the
    module docstring. Deterministic from (seed, model, size_px)."""
    if model is not None and model not in MODELS:
        raise LensFileError(f"random lenses are {', '.join(MODELS)}, not {model!r}")
    rng = np.random.default_rng([int(seed), 0x1E45])
    model = model or MODELS[int(rng.integers(len(MODELS)))]
    name = name or f"random_{model}_{seed}"
    for _ in range(MAX_TRIES):
        try:
            return _draw(rng, model, size_px, name)
        except LensFileError:
            continue
    raise LensFileError(f"seed {seed}: no valid {model} lens in {MAX_TRIES} draws")


def describe(m) -> dict:
    """What a draw gives, read through the model's API: the field, the centre's offset (fraction of
    the image), whether the whole rim at max_zenith_deg lies on the sensor, and the rim's extent."""
    w, h = m.image_size
    phi = np.linspace(0, 2 * np.pi, 361)
    zen = np.radians(m.max_zenith_deg - 0.01)
    dirs = np.stack([np.sin(zen) * np.cos(phi), np.sin(zen) * np.sin(phi), np.full(phi.shape, np.cos(zen))], -1)
    q, ok = m.project(dirs * 1e6)            # far: a moving pupil's parallax is negligible
    axis, _ = m.project(np.array([0.0, 0.0, 1e6]))
    rim_in = ok & m.in_sensor(np.where(ok[:, None], q, 0.0))
    return {"model": m.model_name, "image_size": (w, h), "field_deg": 2 * m.max_zenith_deg,
            "centre_offset": ((axis[0] - (w - 1) / 2) / w, (axis[1] - (h - 1) / 2) / h),
            "rim_projects": bool(ok.all()), "circle_fits": bool(rim_in.all()), "rim_share_on_sensor": float(rim_in.mean())}
