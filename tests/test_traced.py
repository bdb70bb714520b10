"""The traced lens (issue 15): prescriptions, the sequential tracer, the traced model.

References, none of them the code under test: the table of ../shared/data/lenses/README.md
(two independent tracers), optiland (an optical design library, tracing the same given rays
surface by surface), Dr.Jit against numpy (the same equations on another back-end), the full
trace against its own tabulation, two-ray intersections against the caustic formula, a real
near-axis ray against the paraxial focus, and project <-> unproject round trips.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import replace

import numpy as np
import pytest

import lens_models as lm
from lens_models import prescription as P
from lens_models import tolerance
from lens_models.ops import NUMPY, DrJitOps
from lens_models.placement import frames
from lens_models.trace import LENS, System, step, to_lens
from lens_models.traced import TracedModel

from conftest import SHARED

NIKKOR = SHARED / "data" / "lenses" / "nikkor_6mm_f2.8.toml"
pytestmark = pytest.mark.skipif(not NIKKOR.is_file(), reason=f"{NIKKOR} not found (../shared/data/lenses)")

# the shared README's table: field deg -> (pupil z mm, image height mm)
README = {1: (51.741, 0.1100), 30: (50.015, 3.2845), 60: (43.797, 6.4994), 90: (28.831, 9.6384),
          100: (20.060, 10.6724), 110: (7.928, 11.6901)}


@pytest.fixture(scope="module")
def presc():
    return P.load(NIKKOR)


@pytest.fixture(scope="module")
def lens(presc):
    """The Nikkor at 2048 px, 0.0115 mm pixels (SPEC 3.1's example), the full 110 degrees."""
    return TracedModel((2048, 2048), None, 110.0, presc, 0.0115, name="nikkor6")


@pytest.fixture(scope="module")
def draw(presc, tmp_path_factory):
    """A manufactured copy: every element decentred 0.02-0.05 mm and tilted 1-3 arcmin, sensor tilted."""
    d = tolerance.draw(presc, seed=3)
    return d.save(tmp_path_factory.mktemp("draw") / "nikkor_draw3.toml")


@pytest.fixture(scope="module")
def drawn(draw):
    return TracedModel((2048, 2048), None, 110.0, draw, 0.0115, name="nikkor6_draw3")


def disc_pixels(m, n, rng, frac=0.999):
    rho = m.rho_max * frac * np.sqrt(rng.uniform(0, 1, n))
    rho[:16] = m.rho_max * frac * np.linspace(0, 1, 16)
    phi = rng.uniform(0, 2 * np.pi, n)
    return m.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)


# --- prescription files --------------------------------------------------------------------------

def test_shared_file_reads_and_round_trips(presc, tmp_path):
    assert len(presc.surfaces) == 24 and presc.stop_index == 17 and presc.symmetric
    assert presc.surfaces[18].radius == 45.0 and presc.surfaces[10].kind == "filter"
    back = P.loads(P.dumps(presc))
    assert back == presc
    # the extensions round-trip too: conic, asphere, surface and group placement, sensor, draw metadata
    s = list(presc.surfaces)
    s[12] = replace(s[12], conic=-0.75, asphere=(1.5e-6, -2.25e-9), decenter=(0.01, -0.02), tilt=(1.5, -0.5))
    ext = replace(tolerance.draw(presc, 11), surfaces=tuple(s))
    path = tmp_path / "ext.toml"
    again = ext.save(path)
    assert again == ext and again.path == str(path.resolve())
    assert P.dumps(again) == P.dumps(ext)


def _rows_text(edit):
    text = NIKKOR.read_text()
    return edit(text)


BAD = [
    (lambda t: t.replace('"stop"]', '"glass"]'), r"no aperture stop"),
    (lambda t: t.replace('9.0, "glass"],   # 13', '9.0, "stop"],   # 13'), r"two aperture stops \(surface rows 13, 18\)"),
    (lambda t: t.replace("[  76.4,    3.8,", "[  76.4,   -3.8,"), r"surface row 3: thickness -3.8 mm makes it cross row 4 on the axis"),
    (lambda t: t.replace("[  52.5,   28.0,", "[  40.0,   28.0,"),
     r"a chief ray at 110 deg cannot reach the stop: beyond 99.37 deg, traced back from the stop centre it misses surface row 2"),
    (lambda t: t.replace("full_field_deg = 220.0", "full_field_deg = 220.0\nfocal = 6.3"), r"unknown key 'focal'"),
    (lambda t: t.replace('106.5, "glass"],', '106.5, "glass", {conic = 0.0, tilt = [1.0, 0.0]}],'), r"surface row 1: unknown key 'tilt'"),
    (lambda t: t.replace("[ 143.47,   7.0,", "[ nan,   7.0,"), r"surface row 1: radius is not finite"),
    (lambda t: t.replace("[  52.5,   28.0,", "[  52.5,   inf,"), r"surface row 2: thickness is not finite"),
    (lambda t: t.replace('64.2, 106.5, "glass"]', '64.2, 106.5, "lens"]'), r"kind must be one of glass, stop, filter"),
    (lambda t: t + "\n[[groups]]\nsurfaces = [3, 4]\ndecenter_mm = [0.01, 0.0]\nrotation = 1\n", r"groups entry 1: unknown key 'rotation'"),
    (lambda t: t + "\n[sensor]\ntilt_arcmin = [1.0]\n", r"sensor.tilt_arcmin must be two numbers"),
]


@pytest.mark.parametrize("edit, reason", BAD)
def test_bad_prescriptions_rejected_in_one_line(edit, reason, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(_rows_text(edit))
    with pytest.raises(lm.LensFileError, match=reason) as exc:
        P.load(f)
    assert "\n" not in str(exc.value)


def test_clipping_by_the_stored_semi_diameters_is_reported(presc):
    """README: the stored semi-diameters clip the chief rays beyond about 80 deg at rows 2, 4, 6."""
    with pytest.raises(lm.LensFileError, match=r"a chief ray at 110 deg cannot reach the stop: beyond (7[5-9]|8\d)\.\d+ deg, "
                       r"traced back from the stop centre it is clipped by the semi-diameter of surface row [246]$"):
        TracedModel((2048, 2048), None, 110.0, presc, 0.0115, clip_semi_diameters=True)


# --- paraxial and chief-ray facts against the shared README ----------------------------------------

def test_reference_table_of_the_shared_readme(presc):
    assert presc.efl() == pytest.approx(6.29989, abs=1e-5)
    assert presc.bfl() == pytest.approx(37.6576, abs=1e-4)
    assert presc.vertices[presc.stop_index] == pytest.approx(148.0, abs=1e-9)
    assert presc.surfaces[presc.stop_index].semi_diameter == 7.523
    assert presc.paraxial_image_z() == pytest.approx(205.857, abs=1e-3)
    assert presc.entrance_pupil_z() == pytest.approx(51.74, abs=0.005)
    # README's heights are at the file's image plane (last thickness 37.657: z = 205.857), 0.6 um
    # before the exact paraxial focus (205.8576); at that plane they agree to their 4 decimals
    shift = presc.vertices[-1] - presc.paraxial_image_z()
    m = TracedModel((2048, 2048), None, 110.0, presc, 0.0115, image_plane_shift_mm=shift)
    fields = sorted(README)
    f = m.facts(fields)
    pupil = np.array([README[k][0] for k in fields])
    height = np.array([README[k][1] for k in fields])
    assert f["valid"].all()
    np.testing.assert_allclose(f["pupil_z_mm"], pupil, atol=0.01)        # the bound ...
    np.testing.assert_allclose(f["pupil_z_mm"], pupil, atol=0.001)       # ... and what we reach
    np.testing.assert_allclose(f["image_height_mm"], height, atol=6e-5)  # README rounds to 1e-4
    np.testing.assert_allclose(f["f_theta_mm"], 6.3 * np.radians(fields) * f["efl_mm"] / 6.3, rtol=1e-12)
    # at the exact paraxial focus (shift 0, SPEC 3.1's default) the heights move by the chief ray's slope
    f0 = TracedModel((2048, 2048), None, 110.0, presc, 0.0115).facts(fields)
    np.testing.assert_allclose(f0["image_height_mm"], height, atol=2e-4)
    assert f0["image_height_mm"][-1] == pytest.approx(11.6901, abs=2e-4)


def test_caustic_against_the_readme_and_two_ray_intersections(lens):
    w = lens.w_of_field(np.radians([60.0, 110.0]))
    cx, cz = lens.caustic(w)
    assert (cx[0], cz[0]) == pytest.approx((-13.5, 36.0), abs=0.05)
    assert (cx[1], cz[1]) == pytest.approx((-71.9, 34.1), abs=1.0)      # README: "near"; 1.6 mm per deg there
    # independent: two neighbouring object-space chief rays meet (nearly) on the envelope
    for k, th in enumerate((60.0, 110.0)):
        wa, wb = lens.w_of_field(np.radians([th - 0.001, th + 0.001]))
        pa, da, _ = lens.nominal_system.to_object(np.array([wa, wb]), np.zeros(2))
        # lines p + s d in the (x, z) plane: solve pa + s da = pb + t db
        A = np.array([[da[0][0], -da[0][1]], [da[2][0], -da[2][1]]])
        s, _ = np.linalg.solve(A, [pa[0][1] - pa[0][0], pa[2][1] - pa[2][0]])
        x, z = pa[0][0] + s * da[0][0], pa[2][0] + s * da[2][0]
        assert (x, z) == pytest.approx((cx[k], cz[k]), abs=2e-3)


def test_focus_distance_sets_the_image_plane_where_a_real_axial_ray_focuses(presc):
    """focus_mm: a real ray from the axial object point, 1e-6 rad off the axis, crosses the axis
    at the image plane the paraxial solve chose (to its spherical aberration: 1.3e-3 mm at 1e-4
    rad, falling as the square of the angle, ~1e-7 mm here)."""
    m = TracedModel((512, 512), None, 100.0, presc, 0.05, focus_mm=500.0)
    assert m.shift > 0.05
    z_obj = presc.entrance_pupil_z() - 500.0
    a = 1e-6
    sysm = System(presc, m.shift)
    p, d, v = (np.zeros(1), np.zeros(1), np.full(1, z_obj)), (np.full(1, math.sin(a)), np.zeros(1), np.full(1, math.cos(a))), np.ones(1, bool)
    frame = LENS
    for s in sysm.surfs:
        p, d, v = step(s, p, d, v, frame, NUMPY, False)
        frame = s
    p, d = to_lens(frame, p, d)
    z_cross = p[2][0] - p[0][0] * d[2][0] / d[0][0]
    assert v.all() and z_cross == pytest.approx(sysm.image_z, abs=1e-6)


# --- the traced model ---------------------------------------------------------------------------------

def test_chief_ray_table_equals_the_full_trace(lens, rng):
    """The tabulated meridional chief rays (cubic splines over 1025 rho nodes) against the full
    trace of every pixel: at most 1e-4 px equivalent (issue 15). "px equivalent": the pixel
    where the table projects points of the fully traced ray, at 100 mm (near boards), 1 m and
    10 m; and the direction error over the IFOV. Measured: 2e-10 px."""
    q = np.concatenate([disc_pixels(lens, 20000, rng),
                        lens.center + np.linspace(0, lens.rho_max * 0.99999, 4001)[:, None] * [1.0, 0.0]])
    tab = lens.unproject(q)
    full = lens.trace_pixels(q[:, 0], q[:, 1])
    o, d = np.stack(full[:3], -1), np.stack(full[3:6], -1)
    assert tab.valid.all() and full[6].all()
    rho = np.hypot(*(q - lens.center).T)
    ang = np.linalg.norm(np.cross(d, tab.direction), axis=-1)
    assert np.max(ang / np.radians(lens.ifov(rho))) < 1e-4
    for dist in (100.0, 1000.0, 1e4):
        q2, ok = lens.project(o + dist * d)
        assert ok.all()
        assert np.max(np.abs(q2 - q)) < 1e-4, dist
    # and at 1e-6 of that: the table is far finer than the issue asks
    assert np.max(ang / np.radians(lens.ifov(rho))) < 1e-8


@pytest.mark.parametrize("which", ["symmetric", "draw"])
def test_unproject_project_round_trip_over_the_whole_field(which, lens, drawn, rng):
    m = lens if which == "symmetric" else drawn
    q = disc_pixels(lens, 3000, rng, 0.995)
    rays = m.unproject(q)
    assert rays.valid.all()
    assert np.all(np.isfinite(rays.origin)) and np.all(np.isfinite(rays.direction))
    zen = lm.point_zenith_deg(rays.direction)
    assert zen.max() > 109.0
    # beyond ~80 mm from its origin a point lies on one chief ray only (the caustic is 76 mm out at 110 deg)
    for dist in (100.0, 1000.0, 1e5):
        p = rays.point_at(np.full(len(q), dist))
        q2, ok = m.project(p)
        assert ok.all(), f"{np.count_nonzero(~ok)} invalid at {dist} mm"
        assert np.max(np.abs(q2 - q)) < 1e-7
        back = m.unproject(q2)
        miss = np.linalg.norm(np.cross(p - back.origin, back.direction), axis=-1)
        assert np.max(miss) < 1e-9 * dist


def test_draw_is_seeded_within_its_tolerances_and_not_axial(presc, draw, drawn, lens, rng):
    again = tolerance.draw(presc, seed=3)
    assert P.dumps(again) == P.dumps(replace(draw, path=None))          # same seed, same lens
    assert P.dumps(tolerance.draw(presc, seed=4)) != P.dumps(again)
    assert len(draw.groups) == len(tolerance.elements(presc)) == 10      # 9 air-spaced groups + the filter
    dec = np.array([math.hypot(*g.decenter) for g in draw.groups])
    tilt = np.array([math.hypot(*g.tilt) for g in draw.groups])
    assert np.all((dec >= 0.02) & (dec <= 0.05)) and np.all((tilt >= 1.0) & (tilt <= 3.0))
    assert 1.0 <= math.hypot(*draw.sensor_tilt) <= 3.0 and not draw.symmetric
    # the draw moves the rays by a fraction of a pixel to pixels, and they no longer cross the axis
    q = disc_pixels(lens, 2000, rng, 0.99)
    a, b = lens.unproject(q), drawn.unproject(q)
    ang = np.degrees(np.linalg.norm(np.cross(a.direction, b.direction), axis=-1))
    assert 0.05 < np.max(ang / lens.ifov(np.hypot(*(q - lens.center).T))) < 20.0
    skew = np.abs(np.cross(b.origin, b.direction)[:, 2]) / np.hypot(b.direction[:, 0], b.direction[:, 1])
    assert np.percentile(skew[lm.point_zenith_deg(b.direction) > 20], 50) > 1e-3   # mm from the axis: not axial


def test_invalid_rays_are_flagged_and_finite(lens):
    """Stop directions past the lens's reach: missed surfaces and total internal reflection make
    rays invalid, with finite components (never NaN)."""
    w = np.linspace(0.0, 0.999, 2001)
    why = []
    p, d, ok = lens.system.to_object(w, 0.0 * w, NUMPY, why)
    assert ok[:300].all() and not ok[-500:].any()
    assert all(np.all(np.isfinite(c)) for c in (*p, *d))
    assert any(np.any(r[1]) for r in why) and any(np.any(r[3]) for r in why)   # some missed, some TIR
    xs, ys, ok2 = lens.system.to_sensor(w, 0.0 * w)
    assert np.all(np.isfinite(xs)) and not ok2[-100:].any()
    # pixels beyond the image circle: invalid, finite
    far = np.array([[lens.center[0] + lens.rho_max + 3.0, lens.center[1]], [1e4, 1e4]])
    for m in (lens,):
        r = m.unproject(far)
        assert not r.valid.any() and np.all(np.isfinite(r.direction))


def test_lens_file_load_save_relative_path_and_errors(presc, draw, tmp_path, rng):
    rel = os.path.relpath(NIKKOR, tmp_path)
    f = tmp_path / "nikkor6.toml"
    f.write_text(f'model = "traced"\nname = "nikkor6"\nimage_size = [1024, 1024]\nmax_zenith_deg = 110.0\n'
                 f'[traced]\nprescription = "{rel}"\npixel_pitch_mm = 0.023\nsampling = "chief"\nf_number = 2.8\n')
    m = lm.load(f)
    assert isinstance(m, TracedModel) and m.center.tolist() == [511.5, 511.5] and m.f_number == 2.8
    lm.save(m, tmp_path / "again.toml")
    m2 = lm.load(tmp_path / "again.toml")
    q = disc_pixels(m, 500, rng)
    np.testing.assert_array_equal(m.unproject(q).direction, m2.unproject(q).direction)
    # a draw, its own file beside the lens file
    md = TracedModel((1024, 1024), None, 110.0, draw, 0.023, name="d3")
    lm.save(md, tmp_path / "d3.toml")
    np.testing.assert_array_equal(lm.load(tmp_path / "d3.toml").unproject(q).direction, md.unproject(q).direction)
    text = f.read_text()
    g = tmp_path / "aperture.toml"
    g.write_text(text.replace('"chief"', '"aperture"').replace("f_number = 2.8", "f_number = 5.6\nfocus_mm = 500.0"))
    ma = lm.load(g)
    assert ma.sampling == "aperture" and ma.f_number == 5.6 and ma.focus_mm == 500.0 and ma.samples_aperture
    lm.save(ma, tmp_path / "aperture_again.toml")
    mb = lm.load(tmp_path / "aperture_again.toml")
    assert (mb.sampling, mb.f_number, mb.focus_mm, mb.shift) == ("aperture", 5.6, 500.0, ma.shift) and ma.shift > 0
    cases = [(text.replace('"chief"', '"pinhole"'), r'sampling must be "chief" or "aperture"'),
             (text.replace("pixel_pitch_mm = 0.023", "pixel_pitch_mm = nan"), r"pixel_pitch_mm is not finite"),
             (text.replace("pixel_pitch_mm = 0.023", "pixel_pitch_mm = -0.023"), r"pixel_pitch_mm must be positive"),
             (text.replace("f_number = 2.8", "f_number = 0.0"), r"f_number must be positive"),
             (text.replace("f_number = 2.8", "f_nmber = 2.8"), r"unknown key traced.f_nmber"),
             (text.replace(rel, "no_such.toml"), r"no such prescription file"),
             (text.replace("max_zenith_deg = 110.0", "max_zenith_deg = 125.0"), r"a chief ray at 125 deg cannot reach the stop: beyond 1[12]\d\.\d\d deg"),
             ((tmp_path / "again.toml").read_text().replace('prescription_sha256 = "', 'prescription_sha256 = "0'),
              r"has changed since this lens file was written")]
    for k, (t, reason) in enumerate(cases):
        g = tmp_path / f"bad{k}.toml"
        g.write_text(t)
        with pytest.raises(lm.LensFileError, match=reason) as exc:
            lm.load(g)
        assert "\n" not in str(exc.value)
    with pytest.raises(lm.LensFileError, match="write it first"):
        lm.dumps(TracedModel((512, 512), None, 100.0, tolerance.draw(presc, 1), 0.05))


# --- numpy against Dr.Jit -------------------------------------------------------------------------------

def _jit_rays(m, q, Float, UInt):
    import drjit as dr

    out = m.unproject_components(Float(q[:, 0]), Float(q[:, 1]), DrJitOps(Float, UInt))
    dr.eval(*out)
    return [np.array(x, dtype=np.float64) if k < 6 else np.array(x, dtype=bool) for k, x in enumerate(out)]


def test_numpy_and_drjit_rays_agree(lens, drawn, rng):
    """The same equations on Dr.Jit. In double (llvm Float64 arrays; Mitsuba has no
    llvm_ad_rgb_double variant here) the rays agree to 1e-6 relative and far better (~1e-14).
    In float32 (llvm_ad_rgb, what renders use) "1e-6 relative" means: unit directions within
    1e-6, origins within 1e-6 of the largest origin distance, through the table (symmetric
    lens). The full trace (decentred lens) solves the stop direction from the pixel, whose
    float32 image-plane coordinates (ulp 1e-6 mm at 11.7 mm) set a floor: directions within
    1e-5 (measured 3.5e-6), i.e. at most 3e-3 px, 10x below the detector floor."""
    mi = pytest.importorskip("mitsuba")
    dr = pytest.importorskip("drjit")
    mi.set_variant("llvm_ad_rgb")
    q = disc_pixels(lens, 4000, rng, 0.998)
    for m in (lens, drawn):
        ref = m.unproject_components(q[:, 0], q[:, 1])
        o_ref, d_ref = np.stack(ref[:3], -1), np.stack(ref[3:6], -1)
        scale = np.max(np.linalg.norm(o_ref, axis=-1))
        got = _jit_rays(m, q, dr.llvm.ad.Float64, dr.llvm.ad.UInt32)
        np.testing.assert_array_equal(got[6], ref[6])
        assert np.max(np.abs(np.stack(got[3:6], -1) - d_ref)) < 1e-12
        assert np.max(np.abs(np.stack(got[:3], -1) - o_ref)) < 1e-12 * scale
        got = _jit_rays(m, q, mi.Float, mi.UInt32)
        assert np.mean(got[6] == ref[6]) > 0.999          # a rim pixel may flip at 110 deg in float32
        both = got[6] & ref[6]
        dd = np.max(np.abs(np.stack(got[3:6], -1) - d_ref)[both])
        do = np.max(np.abs(np.stack(got[:3], -1) - o_ref)[both])
        if m.symmetric:
            assert dd < 1e-6 and do < 1e-6 * scale, (dd, do)
        else:
            assert dd < 1e-5 and do < 2e-5 * scale, (dd, do)


def test_render_table_of_a_draw_equals_its_full_trace(draw, rng):
    """render_table_px (a decentred lens in a render): the nominal lens's table plus a bicubic
    table of the draw's corrections on a 4 px grid, against the full trace of every pixel:
    the pixels where the full-trace model projects points of the tabulated rays at 100 mm, 1 m and
    10 m stay within 1e-4 px (measured 4.4e-5 at 512 px, 5.6e-6 at 1024); Dr.Jit runs the
    same table (float64 to 1e-12, float32 to 1e-6), and the key round-trips through lens files."""
    mi = pytest.importorskip("mitsuba")
    dr = pytest.importorskip("drjit")
    m = TracedModel((512, 512), None, 110.0, draw, 0.046, render_table_px=4.0)
    q = disc_pixels(m._table, 4000, rng, 0.999)
    tq = m.table_pixels(q[:, 0], q[:, 1])
    fq = m.trace_pixels(q[:, 0], q[:, 1])
    np.testing.assert_array_equal(tq[6], fq[6])
    o, d = np.stack(tq[:3], -1), np.stack(tq[3:6], -1)
    for dist in (100.0, 1000.0, 1e4):
        q2, ok = m.project(o + dist * d)
        assert ok[tq[6]].all()
        assert np.max(np.abs(q2 - q)[tq[6]]) < 1e-4, dist
    mi.set_variant("llvm_ad_rgb")
    for (F, U), tol in (((dr.llvm.ad.Float64, dr.llvm.ad.UInt32), 1e-12), ((mi.Float, mi.UInt32), 1e-6)):
        got = _jit_rays(m, q, F, U)
        both = got[6] & tq[6]
        assert np.mean(got[6] == tq[6]) > 0.999
        assert np.max(np.abs(np.stack(got[3:6], -1) - d)[both]) < tol
    assert lm.loads(lm.dumps(m)).render_table_px == 4.0


# --- optiland: an independent tracer ---------------------------------------------------------------------

def optiland_optic(sysm):
    """The prescription in optiland, every surface at its absolute place (x, y, z, rx, ry, rz: its
    globalize is Rz Ry Rx then the shift, the convention of placement.rotation with rz = 0)."""
    from optiland.materials import IdealMaterial
    from optiland.optic import Optic
    from scipy.spatial.transform import Rotation

    op = Optic()
    fr, (Rs, Ts) = frames(sysm.presc, sysm.image_z)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        op.add_surface(index=0, radius=np.inf, z=-1e4)
        for i, (s, (R, T)) in enumerate(zip(sysm.presc.surfaces, fr), 1):
            rx, ry, rz = Rotation.from_matrix(R).as_euler("xyz")     # extrinsic: R = Rz Ry Rx
            kw = dict(index=i, x=float(T[0]), y=float(T[1]), z=float(T[2]), rx=rx, ry=ry, rz=rz,
                      radius=np.inf if s.radius == 0 else s.radius, conic=s.conic, is_stop=s.kind == "stop",
                      material="air" if s.nd == 1.0 else IdealMaterial(s.nd))
            if s.asphere:
                kw.update(surface_type="even_asphere", coefficients=[0.0] + list(s.asphere), tol=1e-13, max_iter=500)
            op.add_surface(**kw)
        rx, ry, rz = Rotation.from_matrix(Rs).as_euler("xyz")
        op.add_surface(index=len(sysm.presc.surfaces) + 1, x=float(Ts[0]), y=float(Ts[1]), z=float(Ts[2]),
                       rx=rx, ry=ry, rz=rz, radius=np.inf)
    return op


def _oracle(m, wx, wy):
    """Object-space chief rays of stop directions w, started 500 mm out and traced into the lens
    by both tracers: per-surface points (n_surf, n, 3) and final directions of each."""
    from optiland.rays import RealRays

    sysm = m.system
    p1, d1, ok = sysm.to_object(wx, wy)
    assert ok.all()
    start = tuple(p1[i] + 500.0 * d1[i] for i in range(3))
    din = tuple(-d1[i] for i in range(3))
    p, d, v, frame, mine = start, din, np.ones(wx.size, bool), LENS, []
    for s in sysm.surfs + [sysm.sensor]:
        p, d, v = step(s, p, d, v, frame, NUMPY, False)
        frame = s
        mine.append(np.stack(to_lens(s, p), -1))
    assert v.all()
    p, d = to_lens(frame, p, d)
    op = optiland_optic(sysm)
    rays = RealRays(*start, *din, np.ones(wx.size), np.full(wx.size, 0.5876))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sg = op.surface_group
        sg.trace(rays)
        theirs = np.stack([np.asarray(sg.x), np.asarray(sg.y), np.asarray(sg.z)], -1)[1:]
    their_d = np.stack([np.asarray(rays.L), np.asarray(rays.M), np.asarray(rays.N)], -1)
    return np.stack(mine), np.stack(d, -1), theirs, their_d


@pytest.mark.parametrize("which", ["symmetric", "draw", "asphere"])
def test_optiland_traces_the_same_rays(which, presc, lens, drawn, rng):
    """optiland 0.6.3 (test-only dependency) traces given rays surface by surface; its field
    launcher returns NaN at 110 deg, so the rays are handed over: the object-space chief rays
    from 0 to 110 deg (several azimuths). Points on every surface and the image within 1e-6 mm,
    directions within 1e-9 rad (measured: 2e-12 mm, 4e-14; optiland's asphere Newton is given
    tol 1e-13: at its default 1e-10 its hits lie 7e-7 mm off its own surface). The draw's placement goes over as
    each surface's absolute frame (x, y, z, rx, ry, rz), so optiland checks the tracing in tilted
    frames and our rotation convention against its own; the group-pivot composition is
    placement.frames (checked in test_group_placement_is_rigid)."""
    pytest.importorskip("optiland")
    if which == "asphere":       # a conic and even-asphere terms on row 13, through the Newton path
        s = list(presc.surfaces)
        s[12] = replace(s[12], conic=-2.5, asphere=(2.0e-5, -3.0e-8, 1.0e-10))
        s[15] = replace(s[15], conic=0.6)
        m = TracedModel((2048, 2048), None, 110.0, replace(presc, surfaces=tuple(s)), 0.0115)
    else:
        m = lens if which == "symmetric" else drawn
    th = np.radians(np.linspace(0.0, 110.0, 45))
    w = m.w_of_field(th) if m.symmetric else lens.w_of_field(th)
    phi = rng.uniform(0, 2 * np.pi, th.size)
    mine, my_d, theirs, their_d = _oracle(m, w * np.cos(phi), w * np.sin(phi))
    zen = np.degrees(np.arccos(np.clip(-m.system.to_object(w * np.cos(phi), w * np.sin(phi))[1][2], -1, 1)))
    assert zen.max() > 109.5
    assert np.all(np.isfinite(theirs))
    assert np.max(np.abs(mine - theirs)) < 1e-6
    assert np.max(np.linalg.norm(np.cross(my_d, their_d), axis=-1)) < 1e-9


def test_group_placement_is_rigid(presc):
    """A group's decentre and tilt move its rows as one body about its first vertex: the
    distances between the rows' vertices and their relative orientation stay those of the design."""
    g = P.Group(15, 17, (0.04, -0.03), (2.0, -1.5))
    p = replace(presc, groups=(g,))
    fr, _ = frames(p, 206.0)
    fr0, _ = frames(presc, 206.0)
    (R15, T15), (R17, T17) = fr[14], fr[16]
    assert np.linalg.norm(T17 - T15) == pytest.approx(np.linalg.norm(fr0[16][1] - fr0[14][1]), abs=1e-12)
    np.testing.assert_allclose(R15, R17, atol=1e-15)
    np.testing.assert_allclose(T15, fr0[14][1] + [0.04, -0.03, 0.0], atol=1e-15)   # the pivot only shifts
    axis = R15 @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(T17 - T15, axis * (fr0[16][1][2] - fr0[14][1][2]), atol=1e-12)
    np.testing.assert_allclose(fr[13][1], fr0[13][1]) and np.testing.assert_allclose(fr[17][1], fr0[17][1])


# --- the Mitsuba sensor ---------------------------------------------------------------------------------

@pytest.mark.mitsuba
@pytest.mark.parametrize("which", ["symmetric", "draw"])
def test_sensor_rays_equal_unproject(which, presc, draw, rng):
    """Film sample -> (u, v) -> the lens's own rays (table or full trace) in the Mitsuba sensor."""
    mi = pytest.importorskip("mitsuba")
    from harness import sensor as hs

    m = TracedModel((512, 512), None, 110.0, presc if which == "symmetric" else draw, 11.7 / 250.0)
    hs.set_variant("llvm_ad_rgb")
    scene = mi.load_dict({"type": "scene", "sensor": hs.sensor_dict(m, 1, "independent")})
    sensor = hs.lens_sensor(scene)
    s = rng.uniform(0, 1, (20000, 2)).astype(np.float32)
    ray, weight = sensor.sample_ray(0.0, 0.5, mi.Point2f(s[:, 0], s[:, 1]), mi.Point2f(0.5, 0.5))
    o, d, wgt = np.array(ray.o).T, np.array(ray.d).T, np.array(weight)[0]
    q = s.astype(np.float64) * 512 - 0.5
    ref = m.unproject(q)
    both = ref.valid & (wgt > 0)
    assert np.mean(ref.valid == (wgt > 0)) > 0.999 and ref.valid.mean() > 0.6
    assert np.max(np.abs(d - ref.direction)[both]) < (1e-6 if which == "symmetric" else 1e-5)
    # the draw's origin is its front-surface point moved ~90 mm along the ray: the float32
    # direction error (3.5e-6) times that lever; the lines themselves agree to 1e-5 mm there
    assert np.max(np.abs(o - ref.origin)[both]) < (1e-4 if which == "symmetric" else 5e-4)


# --- a render through the traced lens --------------------------------------------------------------

@pytest.mark.mitsuba
@pytest.mark.slow
def test_render_seeded_detection_lands_on_the_chief_ray_truth_in_every_zenith_bin(presc, tmp_path, rng):
    """The issue's render check, as for AME lenses (tests/test_render.py): the Nikkor at 512 px
    (0.0471 mm pixels: the 220-degree circle 248 px in radius), ci_small's boards to 110 deg, 16
    spp; seeded refinement from truth + U(-0.5, 0.5) px lands within 0.15 px of the chief-ray
    truth for >= 95% of the corners of every 20-degree bin, median below 0.05 px (a wrong sign,
    half pixel or pupil gives 0.5-1 px). Corners within 3 px of the rim are not judged."""
    pytest.importorskip("mitsuba")
    import pandas as pd

    from harness import detect as D
    from harness import render as hr
    from harness.dataset import load_dataset, read_image
    from scenes.scene import load_scene

    from conftest import ROOT

    d = load_scene(ROOT / "scenes" / "ci_small.toml").to_dict()
    d["poses"]["zenith_deg"] = [0.0, 110.0]
    d["poses"]["count"] = 8
    d["render"]["image_scale"] = 1.0
    d["render"]["spp"] = 16
    d["lens"] = ""
    sc = load_scene(d)
    lens = TracedModel((512, 512), None, 110.0, presc, 11.69026 / 248.0, name="nikkor6_512")
    ds = load_dataset(hr.render_dataset(lens, sc, tmp_path / "nikkor", progress=False))
    assert isinstance(ds.lens, TracedModel)
    rows = []
    for k, path in enumerate(ds.image_paths):
        tp = ds.truth[ds.truth["pose"] == k]
        uv = tp[["u", "v"]].to_numpy()
        vis = tp["visible"].to_numpy() == 1
        seed = np.where(vis[:, None], uv, np.nan)
        start = seed + rng.uniform(-0.5, 0.5, uv.shape)
        res = D.detect_seeded(read_image(path), D.board_from_inner(sc.board.inner, sc.board.square_mm), seed, start,
                              valid=D.image_circle_mask(ds.lens))
        err = np.linalg.norm(res.uv[vis] - uv[vis], axis=1)
        rows.append(pd.DataFrame({"zen": tp["zenith_deg"][vis], "err": np.where(np.isfinite(err), err, np.inf),
                                  "rim": ds.lens.rho_max - tp["rho_px"].to_numpy()[vis]}))
    r = pd.concat(rows)
    r = r[r["rim"] > 3.0]
    r["bin"] = (r["zen"] // 20 * 20).astype(int)
    frac = r.groupby("bin")["err"].apply(lambda e: np.mean(e < 0.15))
    median = r.groupby("bin")["err"].median()
    print("traced render check per bin: n", r.groupby("bin").size().to_dict(), "median px", median.round(4).to_dict(),
          "within 0.15 px", frac.round(3).to_dict())
    assert set(frac.index) >= {0, 20, 40, 60, 80, 100}, f"bins covered: {sorted(frac.index)}"
    assert (median < 0.05).all(), f"median error per bin: {median.round(3).to_dict()}"
    assert (frac >= 0.95).all(), f"fraction within 0.15 px per bin: {frac.round(3).to_dict()}"
