"""A Mitsuba 3 sensor that traces any lens_models lens, central or not (issue 3, SPEC 1, 10).

For every film sample s in [0, 1]^2 the sensor takes the pixel (u, v) = (s_x W - 0.5,
s_y H - 0.5) (SPEC 1: pixel centres at integers; Mitsuba's box filter gives pixel i the
samples s_x W in [i, i + 1)), asks the lens for its ray with the very equations numpy uses
(`unproject_components(u, v, ops=DrJitOps())`), and moves origin and direction from the
camera frame to the world (= board) frame. Samples outside the image circle get weight 0.

The camera pose is held in opaque Dr.Jit variables (dr.make_opaque), so moving the camera
between renders changes data, not the kernel: one compilation serves every pose (SPEC 10).
The lens parameters are baked into the kernel as constants; a new lens compiles once.

    import harness.sensor as hs
    hs.set_variant("llvm_ad_rgb")
    d = hs.sensor_dict(lens, spp=16)           # a Mitsuba dict entry, with film and sampler
    scene = mi.load_dict({... "sensor": d ...})
    hs.lens_sensor(scene).set_pose(R, t)       # board -> camera, as in poses.csv

Colour (a traced lens with [traced] colour = "rgb", issue 17 part 4): channels(lens) gives one
lens per image channel, each the same lens traced at that channel's wavelength; the renderer
(harness/render.py) renders one pass per channel, each through its own sensor and kernel, with
the same seed (so the channels share their sample positions and differ only by their rays), and
stacks them into an R, G, B image; channel_truth gives each channel's own projections. Any other
lens has the one channel "Y", itself.
"""
from __future__ import annotations

import itertools

import numpy as np

from common.errors import HhcalError

PLUGIN = "hhcal_lens"
_LENSES: dict[str, object] = {}   # lens_key -> model: Mitsuba Properties cannot carry Python objects
_counter = itertools.count()
_REGISTERED: set[str] = set()


class VariantError(HhcalError):
    """A Mitsuba variant that cannot run this sensor."""


def set_variant(variant: str = "llvm_ad_rgb"):
    """Select a JIT variant (scalar ones refused), register the sensor for it, return mitsuba."""
    import mitsuba as mi

    if variant.startswith("scalar"):
        raise VariantError(f"variant {variant!r} is refused: a Python sensor in a scalar variant is called per "
                           "sample (about 100x slower); use llvm_ad_rgb, or cuda_ad_rgb on a GPU")
    if variant not in mi.variants():
        raise VariantError(f"Mitsuba variant {variant!r} is not available (built: {', '.join(mi.variants())})")
    try:
        mi.set_variant(variant)
    except Exception as exc:  # e.g. cuda variants without a GPU
        raise VariantError(f"cannot use Mitsuba variant {variant!r}: {str(exc).splitlines()[0]}") from None
    if variant not in _REGISTERED:
        mi.register_sensor(PLUGIN, lambda props: _make_sensor_class(mi)(props))
        _REGISTERED.add(variant)
    return mi


def default_variant() -> str:
    """cuda_ad_rgb when a CUDA device works, else llvm_ad_rgb."""
    import drjit as dr

    try:
        return "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_rgb"
    except Exception:
        return "llvm_ad_rgb"


_CLASSES: dict[str, type] = {}


def _make_sensor_class(mi):
    """The sensor class for the current variant (mi.Sensor differs per variant)."""
    key = mi.variant()
    if key in _CLASSES:
        return _CLASSES[key]
    import drjit as dr

    from lens_models.ops import DrJitOps

    class LensSensor(mi.Sensor):
        def __init__(self, props):
            super().__init__(props)
            lens_key = props.get("lens_key")
            if lens_key not in _LENSES:
                raise HhcalError(f"{PLUGIN}: unknown lens_key {lens_key!r}")
            self.lens = _LENSES[lens_key]
            self.ops = DrJitOps(mi.Float, mi.UInt32)
            self.size = tuple(int(x) for x in self.film().size())
            if self.size != tuple(self.lens.image_size):
                raise HhcalError(f"{PLUGIN}: film {self.size} differs from the lens image size {self.lens.image_size}")
            # a lens that samples its aperture (lens_models/aperture.py) takes a pupil sample per film
            # sample (the sampler's sample3) and gives each ray its radiometric weight
            self.through_aperture = bool(getattr(self.lens, "samples_aperture", False))
            self.m_needs_sample_3 = self.through_aperture
            self.set_pose(np.eye(3), np.zeros(3))

        def set_pose(self, R, t):
            """Board -> camera pose (X_cam = R X_board + t); the sensor stores camera -> board."""
            R = np.asarray(R, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64).reshape(3)
            Rt = R.T
            self.rot = mi.Matrix3f(Rt.astype(np.float32).tolist())
            self.trans = mi.Vector3f(*(-Rt @ t).tolist())
            dr.make_opaque(self.rot, self.trans)

        def camera_rays(self, u, v):
            """World-frame ray origin and direction of pixels (u, v) (Dr.Jit Floats), and validity."""
            ox, oy, oz, dx, dy, dz, valid = self.lens.unproject_components(u, v, ops=self.ops)
            zero = dr.zeros(mi.Float, dr.width(u))
            o = mi.Vector3f(ox + zero, oy + zero, oz + zero)
            d = mi.Vector3f(dr.select(valid, dx, 0.0), dr.select(valid, dy, 0.0), dr.select(valid, dz, 1.0))
            return mi.Point3f(self.rot @ o + self.trans), self.rot @ d, valid

        def aperture_rays(self, u, v, sample3):
            """World-frame rays of pixels (u, v) through the pupil point of sample3, and their weights."""
            ox, oy, oz, dx, dy, dz, weight = self.lens.aperture_rays(u, v, sample3.x, sample3.y, ops=self.ops)
            valid = weight > 0.0
            o = mi.Vector3f(ox, oy, oz)
            d = mi.Vector3f(dr.select(valid, dx, 0.0), dr.select(valid, dy, 0.0), dr.select(valid, dz, 1.0))
            return mi.Point3f(self.rot @ o + self.trans), self.rot @ d, weight

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            w, h = self.size
            if self.through_aperture:
                o, d, weight = self.aperture_rays(sample2.x * w - 0.5, sample2.y * h - 0.5, sample3)
                return mi.Ray3f(o, d, time, []), mi.Spectrum(weight)
            o, d, valid = self.camera_rays(sample2.x * w - 0.5, sample2.y * h - 0.5)
            ray = mi.Ray3f(o, d, time, [])
            return ray, mi.Spectrum(dr.select(valid, 1.0, 0.0))

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight

        def to_string(self):
            return f"LensSensor[{self.lens.model_name} {self.lens.name!r} {self.size[0]}x{self.size[1]}]"

    _CLASSES[key] = LensSensor
    return LensSensor


def channels(lens) -> list:
    """[(channel name, lens)] of a render: [("Y", lens)], or a colour lens's R, G, B (traced.channel_lenses)."""
    fn = getattr(lens, "channel_lenses", None)
    return [("Y", lens)] if fn is None else list(fn())


def channel_truth(lens, P) -> dict:
    """Projections of camera-frame points P (n, 3) through each channel's lens, {name: (q, valid)}; {} when
    the render has one channel (its truth is the lens's own)."""
    ch = channels(lens)
    return {} if len(ch) == 1 else {name: c.project(P) for name, c in ch}


def film_dict(size) -> dict:
    """An hdrfilm of the lens's size: box filter (each sample in its own pixel), one float channel."""
    return {"type": "hdrfilm", "width": int(size[0]), "height": int(size[1]), "rfilter": {"type": "box"},
            "pixel_format": "luminance", "component_format": "float32", "sample_border": False}


def sampler_dict(kind: str, spp: int) -> dict:
    if kind == "independent":
        return {"type": "independent", "sample_count": int(spp)}
    # stratified: jittered strata; grid: the strata centres, reproducible by the numpy reference
    return {"type": "stratified", "sample_count": int(spp), "jitter": kind != "grid"}


def sensor_dict(lens, spp: int = 16, sampler: str = "stratified") -> dict:
    """The Mitsuba dictionary of a lens sensor (register it first with set_variant)."""
    key = f"lens{next(_counter)}"
    _LENSES[key] = lens
    return {"type": PLUGIN, "lens_key": key, "film": film_dict(lens.image_size), "sampler": sampler_dict(sampler, spp)}


def lens_sensor(scene):
    """The scene's lens sensor (the Python object, with set_pose)."""
    s = scene.sensors()[0]
    if not hasattr(s, "set_pose"):
        raise HhcalError("the scene's sensor is not an hhcal lens sensor")
    return s
