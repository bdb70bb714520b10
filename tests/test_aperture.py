"""Aperture sampling of the traced lens (issue 17): clear apertures, pupil bounds, radiometry,
the Mitsuba sensor, determinism and the chief-ray limit.

References, none of them the sampler's own integral: the forward trace of parallel beams through
the entrance pupil (lens_models/illumination.py: transmitted area, landing centroid, counted
from object space), a brute-force search of the sampling plane for rays the bounds would miss,
numpy against Dr.Jit for the same samples, and the chief-ray render (sampling = "chief", the
truth) that a closing stop must converge to.
"""
from __future__ import annotations

import numpy as np
import pytest

from lens_models import aperture as A
from lens_models import illumination as I
from lens_models import prescription as P
from lens_models import tolerance
from lens_models.trace import System
from lens_models.traced import TracedModel

from conftest import ROOT, SHARED

NIKKOR = SHARED / "data" / "lenses" / "nikkor_6mm_f2.8.toml"
pytestmark = pytest.mark.skipif(not NIKKOR.is_file(), reason=f"{NIKKOR} not found (../shared/data/lenses)")
H110 = 11.69026          # chief-ray image height at 110 deg (mm), the shared README


@pytest.fixture(scope="module")
def presc():
    return P.load(NIKKOR)


@pytest.fixture(scope="module")
def f28(presc):
    m = TracedModel((256, 256), None, 110.0, presc, H110 / 124.0, sampling="aperture", f_number=2.8)
    m.pupil
    return m


def test_clear_apertures_pass_the_design_bundle_to_110_deg(presc, f28):
    """The stored semi-diameters cut the f/2.8 bundle at high field (rows 2, 4, 6 among them); the
    derived ones pass it: traced from object space, the beam at 90-110 deg is the same with the
    derived clear apertures as with the stop alone, and smaller with the stored ones."""
    clear = A.clear_apertures(presc)
    stored = [s.semi_diameter for s in presc.surfaces]
    enlarged = {i + 1 for i, (c, s) in enumerate(zip(clear, stored)) if c > s}
    assert {2, 4, 6} <= enlarged and clear[presc.stop_index] == stored[presc.stop_index]
    assert all(c >= s for c, s in zip(clear, stored))
    k = presc.stop_index
    stop_only = System(presc, 0.0, apertures=[stored[k] if i == k else None for i in range(len(stored))])
    with_stored = System(presc, 0.0, apertures=stored)
    for th in (90.0, 110.0):
        w = float(f28.w_of_field(np.radians([th]))[0])
        a_clear, _ = I.beam(f28.pupil.sysm, w)
        a_free, _ = I.beam(stop_only, w)
        assert a_clear == pytest.approx(a_free, rel=1e-9)
        p, d, ok = with_stored.to_object(np.array([w]), np.zeros(1))
        # the stored apertures lose the chief ray itself at 90 and 110 degrees
        assert not ok[0]


@pytest.mark.parametrize("which", ["f/2.8", "draw at f/11 focused at 0.3 m"])
def test_pupil_bounds_hold_every_ray_that_passes(which, presc, f28, rng):
    """No ray from a film point to the sampling plane passes the lens outside that point's ellipse:
    a random search over a box three times the ellipse's size, at random radii and azimuths."""
    if which == "f/2.8":
        m = f28
    else:
        m = TracedModel((256, 256), None, 110.0, tolerance.draw(presc, 3), H110 / 124.0, sampling="aperture", f_number=11.0,
                        focus_mm=300.0)
    pu = m.pupil
    n_film, n_plane = 40, 3000
    r = pu.r_end * np.sqrt(rng.uniform(0, 1, n_film))
    phi = rng.uniform(0, 2 * np.pi, n_film)
    k = np.minimum((r * pu.inv_dr).astype(int), A.CELLS - 1)
    cx, cy, ax, ay = pu.cx[k][:, None], pu.cy[k][:, None], pu.ax[k][:, None], pu.ay[k][:, None]
    a = cx + 1.5 * ax * rng.uniform(-1, 1, (n_film, n_plane))
    b = cy + 1.5 * ay * rng.uniform(-1, 1, (n_film, n_plane))
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    xs, ys = np.broadcast_to(r[:, None] * c, a.shape), np.broadcast_to(r[:, None] * s, a.shape)
    _, _, ok, _ = A.film_rays(pu.sysm, pu.zs, xs.ravel(), ys.ravel(), (c * a - s * b).ravel(), (s * a + c * b).ravel())
    ok = ok.reshape(a.shape)
    inside = ((a - cx) / ax) ** 2 + ((b - cy) / ay) ** 2 <= 1.0
    assert ok.sum() > 0.05 * ok.size
    assert not np.any(ok & ~inside), f"{np.sum(ok & ~inside)} passing rays outside their box"
    # and the ellipse is not loose: passing rays fill most of it
    frac = ok.sum(1) / np.maximum(inside.sum(1), 1)
    print(which, "fraction of the ellipse passing: median", np.median(frac).round(3), "min", frac.min().round(3))
    assert np.median(frac) > 0.75


def test_relative_illumination_agrees_with_the_forward_integral(f28):
    """The sampler's expected white-scene value at film radius H(theta) against the beam traced
    from object space, counted on a grid through the entrance pupil: within 1% (issue 17)."""
    fields = np.array([0.0, 60.0, 90.0, 110.0])
    ref, H, area = I.relative_illumination(f28.pupil.sysm, f28.w_of_field, fields)
    got = f28.pupil.illumination(H, 160)
    print("RI sampler", got.round(4), "forward", ref.round(4), "beam area mm^2", area.round(3))
    assert np.all(np.abs(got / ref - 1) < 0.01), f"sampler {got} forward {ref}"
    assert ref[-1] < 0.97          # the field does fall off: the check is not of a flat 1


def test_stop_scales_with_f_number(presc):
    """f_number scales the stop: near the paraxial limit (f/16, f/32) the transmitted on-axis beam's
    area goes as 1 / N^2 and the entrance pupil's diameter is EFL / N (traced from object space)."""
    area = {}
    for n in (16.0, 32.0):
        m = TracedModel((64, 64), None, 110.0, presc, H110 / 30.0, sampling="aperture", f_number=n)
        area[n], _ = I.beam(A.aperture_system(presc, m.shift, n), 0.0)
    assert area[16.0] / area[32.0] == pytest.approx(4.0, rel=5e-3)
    assert 2 * np.sqrt(area[32.0] / np.pi) == pytest.approx(presc.efl() / 32.0, rel=5e-3)


@pytest.mark.mitsuba
def test_sensor_rays_and_weights_equal_numpy(f28, rng):
    """Film and pupil samples -> the same rays and weights in the Mitsuba sensor (Dr.Jit, float32)."""
    mi = pytest.importorskip("mitsuba")
    from harness import sensor as hs

    hs.set_variant("llvm_ad_rgb")
    scene = mi.load_dict({"type": "scene", "sensor": hs.sensor_dict(f28, 1, "independent")})
    sensor = hs.lens_sensor(scene)
    assert sensor.needs_aperture_sample()
    s = rng.uniform(0, 1, (20000, 2)).astype(np.float32)
    t = rng.uniform(0, 1, (20000, 2)).astype(np.float32)
    ray, weight = sensor.sample_ray(0.0, 0.5, mi.Point2f(s[:, 0], s[:, 1]), mi.Point2f(t[:, 0], t[:, 1]))
    d, wgt = np.array(ray.d).T, np.array(weight)[0]
    q = s.astype(np.float64) * 256 - 0.5
    ox, oy, oz, dx, dy, dz, w = f28.aperture_rays(q[:, 0], q[:, 1], t[:, 0].astype(np.float64), t[:, 1].astype(np.float64))
    both = (w > 0) & (wgt > 0)
    assert np.mean((w > 0) == (wgt > 0)) > 0.999 and np.mean(w > 0) > 0.4
    assert np.max(np.abs(d - np.stack([dx, dy, dz], -1))[both]) < 2e-5
    assert np.max(np.abs(wgt - w)[both]) < 1e-5


def _white(m, spp, seed):
    import mitsuba as mi

    from harness import sensor as hs

    hs.set_variant("llvm_ad_rgb")
    sc = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 1}, "sensor": hs.sensor_dict(m, spp),
                       "background": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}})
    return np.array(mi.render(sc, seed=seed, spp=spp))[:, :, 0]


@pytest.mark.mitsuba
def test_white_scene_render_gives_the_illumination_and_is_deterministic(presc):
    """A uniformly lit white scene rendered through the aperture (128 px, 64 spp): ring means equal
    the sampler's expected value within their noise, and the render repeats for a seed."""
    pytest.importorskip("mitsuba")
    m = TracedModel((128, 128), None, 110.0, presc, H110 / 62.0, sampling="aperture")
    img = _white(m, 64, 5)
    # same seed: the same samples; Mitsuba's film sums them with atomics, in thread order, so
    # repeats agree to float32 rounding (bit for bit in one thread), another seed differs by noise
    again, other = _white(m, 64, 5), _white(m, 64, 6)
    assert np.max(np.abs(again - img)) <= 4 * np.finfo(np.float32).eps * np.max(img)
    assert np.max(np.abs(other - img)) > 1e-3
    v, u = np.mgrid[:128, :128]
    rho = np.hypot(u - m.center[0], v - m.center[1])
    rr = np.linspace(0.0, 61.0, 16)
    ri = m.pupil.illumination(rr * m.pitch, 128)
    for r0 in (4.0, 20.0, 40.0, 55.0, 59.0):
        ring = np.abs(rho - r0) < 1.5
        want = np.interp(rho[ring], rr, ri).mean()
        err = img[ring].std() / np.sqrt(ring.sum())
        assert abs(img[ring].mean() - want) < 4 * err + 1e-4, (r0, img[ring].mean(), want, err)
    assert np.all(img[rho > m.rho_max + 0.75] == 0) and img[rho < 60].min() > 0


def test_closing_the_stop_converges_to_the_chief_ray(presc, f28):
    """Ray level: the weighted mean direction of a film point's aperture rays against its chief ray
    (unproject, the truth), in pixels (angle / IFOV): within 0.01 px at f/32, and the f/2.8 bundle's
    offset (the aperture bias issue 17 studies) several times larger. The render
    check (seeded corners of f/32 renders against the chief render) is in benchmarks/bench_aperture.py."""
    a, b = np.meshgrid((np.arange(32) + 0.5) / 32, (np.arange(32) + 0.5) / 32, indexing="ij")
    a, b = a.ravel(), b.ravel()
    off = {}
    for n in (2.8, 32.0):
        m = f28 if n == 2.8 else TracedModel((256, 256), None, 110.0, presc, H110 / 124.0, sampling="aperture", f_number=n)
        rho = m.rho_max * np.sqrt(np.random.default_rng(3).uniform(0.0, 0.97 ** 2, 16))
        phi = np.random.default_rng(4).uniform(0, 2 * np.pi, rho.size)
        q = m.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
        u, v = np.repeat(q[:, 0], a.size), np.repeat(q[:, 1], a.size)
        _, _, _, dx, dy, dz, w = m.aperture_rays(u, v, np.tile(a, rho.size), np.tile(b, rho.size))
        d = (np.stack([dx, dy, dz], -1) * w[:, None]).reshape(rho.size, a.size, 3).sum(1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        chief = m.unproject(q).direction
        ang = np.degrees(np.arccos(np.clip(np.sum(d * chief, -1), -1, 1)))
        off[n] = ang / m.ifov(rho)
    print("bundle mean direction minus chief ray, px (max):", {n: round(float(o.max()), 5) for n, o in off.items()})
    assert off[32.0].max() < 0.01
    assert off[2.8].max() > 3 * off[32.0].max()
