"""Lateral colour of the traced lens (issue 17 part 4): dispersion from nd and vd, the tracer per
wavelength, the RGB render and its detection.

References, none of them the code under test: the definition of the rule (nd at the d line, the
F - C difference (nd - 1) / vd); Schott's Sellmeier formula of N-BK7 (the public datasheet's
coefficients); a paraxial y-nu trace written here from the prescription file's numbers, per
wavelength, against real rays of 1e-3 mm height through the tracer; the lens without colour (the
d channel must be it, bit for bit); single-channel renders made separately through the renderer's
own lens at each wavelength; each channel's own chief-ray truth for its seeded corners.
"""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from lens_models import aperture as A
from lens_models import glass
from lens_models import prescription as P
from lens_models.errors import LensFileError
from lens_models.traced import TracedModel

from conftest import ROOT, SHARED

NIKKOR = SHARED / "data" / "lenses" / "nikkor_6mm_f2.8.toml"
pytestmark = pytest.mark.skipif(not NIKKOR.is_file(), reason=f"{NIKKOR} not found (../shared/data/lenses)")
H110 = 11.69026          # chief-ray image height at 110 deg (mm), the shared README
LINES = {"C": 656.2725, "d": 587.5618, "F": 486.1327}


@pytest.fixture(scope="module")
def presc():
    return P.load(NIKKOR)


# --- the dispersion rule ---------------------------------------------------------------------------

def test_dispersion_rule_meets_its_definition_on_random_glasses():
    """n(d) = nd bit for bit, n(F) - n(C) = (nd - 1) / vd, n - A proportional to 1 / l^2 (Cauchy),
    air stays 1, and a glass without vd or a wavelength out of range is refused."""
    rng = np.random.default_rng(11)
    for nd, vd in zip(rng.uniform(1.42, 2.0, 200), rng.uniform(18.0, 95.0, 200)):
        assert glass.index(nd, vd, LINES["d"]) == nd
        dF_C = glass.index(nd, vd, LINES["F"]) - glass.index(nd, vd, LINES["C"])
        assert dF_C == pytest.approx((nd - 1) / vd, rel=1e-12)
        l = rng.uniform(400.0, 800.0, 3)
        n = np.array([glass.index(nd, vd, x) for x in l])
        slope = np.diff(n) / np.diff(l ** -2.0)             # A + B / l^2: the same B between any two
        assert slope[0] == pytest.approx(slope[1], rel=1e-9)
    assert glass.index(1.0, 0.0, 486.1327) == 1.0
    with pytest.raises(LensFileError, match="Abbe"):
        glass.index(1.5, 0.0, 486.1327)
    with pytest.raises(LensFileError, match="outside"):
        glass.index(1.5, 60.0, 2000.0)


def _schott_n_bk7(nm):
    """N-BK7 from Schott's Sellmeier coefficients (SCHOTT optical glass datasheet N-BK7; the same
    numbers as refractiveindex.info's SCHOTT catalogue page), l in um."""
    B = (1.03961212, 0.231792344, 1.01046945)
    C = (0.00600069867, 0.0200179144, 103.560653)
    l2 = (nm / 1000.0) ** 2
    return math.sqrt(1.0 + sum(b * l2 / (l2 - c) for b, c in zip(B, C)))


def test_cauchy_from_nd_vd_reproduces_schott_n_bk7():
    """N-BK7 (datasheet nd 1.51680, vd 64.17): the Sellmeier formula gives nd to 1e-6 (the
    datasheet's rounding) and nF - nC to the rounding of vd (0.005 in 64.17: 6e-7 of 0.00805).
    Between F and C each index may be off by the partial dispersion two numbers cannot fix: the
    Cauchy law's P_F,d is 0.699, normal glasses lie within +-0.015 of it (Schott's normal line), so
    within 0.015 (nF - nC) = 1.2e-4 at F, e (546.07 nm) and C; g (435.8 nm), outside, is not judged."""
    nd, vd = 1.51680, 64.17
    assert _schott_n_bk7(LINES["d"]) == pytest.approx(nd, abs=1e-5)
    span = _schott_n_bk7(LINES["F"]) - _schott_n_bk7(LINES["C"])
    cauchy = glass.index(nd, vd, LINES["F"]) - glass.index(nd, vd, LINES["C"])
    assert cauchy == pytest.approx(span, abs=1e-6)
    for nm in (LINES["F"], 546.07, LINES["C"]):
        err = glass.index(nd, vd, nm) - _schott_n_bk7(nm)
        print(f"N-BK7 at {nm} nm: Cauchy {glass.index(nd, vd, nm):.6f}, Schott {_schott_n_bk7(nm):.6f}, {err:+.2e}")
        assert abs(err) < 0.015 * span


# --- the tracer per wavelength ---------------------------------------------------------------------

def _ynu(rows, nm):
    """Paraxial y-nu trace of the file's rows at nm (indices from the Cauchy rule written here as
    A + B / l^2, solved from nd and vd): (EFL, BFL) in mm."""
    lF, lC, ld = LINES["F"], LINES["C"], LINES["d"]

    def n_of(nd, vd):
        if nd == 1.0:
            return 1.0
        B = (nd - 1.0) / vd / (lF ** -2 - lC ** -2)
        return (nd - B * ld ** -2) + B * nm ** -2

    y, nu, n = 1.0, 0.0, 1.0
    for k, (r, t, nd, vd, _, _) in enumerate(rows):
        n2 = n_of(nd, vd)
        nu = nu - y * (n2 - n) * (0.0 if r == 0 else 1.0 / r)
        n = n2
        if k < len(rows) - 1:
            y = y + t * nu / n
    u = nu / n
    return -1.0 / u, -y / u


def test_per_wavelength_trace_gives_the_paraxial_chromatic_focal_shift(presc):
    """Real rays 1e-3 mm off the axis through the tracer at C, d and F land where an independent
    paraxial y-nu trace puts the focus (BFL) and give its focal length (EFL), to 1e-6 relative
    (the rays' aberration at that height is ~1e-9); the chromatic focal shift C - F is the
    paraxial one; every wavelength keeps the d line's image plane and camera origin."""
    from lens_models.trace import System

    rows = tomllib.loads(NIKKOR.read_text())["surfaces"]
    base = System(presc)
    got = {}
    for name, nm in LINES.items():
        sysm = base.at_wavelength(nm)
        assert sysm.image_z == base.image_z and sysm.z_pupil == base.z_pupil
        h = 1e-3
        p, d, ok = sysm.from_object((np.array([0.0]), np.array([h]), np.array([-5.0])),
                                    (np.zeros(1), np.zeros(1), np.ones(1)))
        assert ok.all()
        zc = -p[1][0] / d[1][0] * d[2][0]             # past the sensor plane (sensor frame: z toward the image)
        bfl = sysm.image_z + zc - sysm.presc.vertices[-2]
        efl = -h / (d[1][0] / math.hypot(d[1][0], d[2][0]))
        efl0, bfl0 = _ynu(rows, nm)
        got[name] = (efl, bfl)
        print(f"{name} {nm} nm: EFL {efl:.6f} (y-nu {efl0:.6f}), BFL {bfl:.6f} (y-nu {bfl0:.6f})")
        assert efl == pytest.approx(efl0, rel=1e-6) and bfl == pytest.approx(bfl0, rel=1e-6)
    shift = got["C"][1] - got["F"][1]
    assert shift == pytest.approx(_ynu(rows, LINES["C"])[1] - _ynu(rows, LINES["F"])[1], abs=1e-5)
    assert abs(shift) > 1e-3          # a real shift (63 um on this lens), not a copy of the d line


def test_d_channel_is_the_lens_without_colour_bit_for_bit(presc):
    """The G channel (the d line) of a colour lens, and the colour lens's own truth, are the plain
    lens's chief rays exactly: unproject and project at random pixels and points; the C and F
    channels differ (by the lateral colour)."""
    import lens_models as lm

    plain = lm.load(ROOT / "scenes" / "nikkor6_lens.toml")
    col = lm.load(ROOT / "scenes" / "nikkor6_colour_lens.toml")
    rng = np.random.default_rng(5)
    rho = plain.rho_max * np.sqrt(rng.uniform(0, 0.98, 500))
    phi = rng.uniform(0, 2 * np.pi, rho.size)
    q = plain.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
    ref = plain.unproject_components(q[:, 0], q[:, 1])
    pts = plain.unproject(q)
    X = pts.origin + pts.direction * rng.uniform(200, 5000, (rho.size, 1))
    names = [c for c, _ in col.channel_lenses()]
    assert names == ["R", "G", "B"]
    for name, m in [("colour lens", col)] + col.channel_lenses():
        same = all(np.array_equal(a, b) for a, b in zip(m.unproject_components(q[:, 0], q[:, 1]), ref))
        qq, ok = m.project(X)
        same_p = np.array_equal(qq, plain.project(X)[0], equal_nan=True)
        if name in ("colour lens", "G"):
            assert same and same_p, name
        else:
            assert not same and np.nanmax(np.abs(qq - q)) > 0.05, name


def test_colour_keys_read_write_and_refuse(presc, tmp_path):
    """colour / wavelengths_nm / wavelength_nm survive a write and read; a lens without them writes
    no new key (today's files and cache keys unchanged); bad values are one-line LensFileErrors."""
    import lens_models as lm

    plain = lm.load(ROOT / "scenes" / "nikkor6_lens.toml")
    assert "colour" not in lm.dumps(plain) and "wavelength" not in lm.dumps(plain)
    col = lm.load(ROOT / "scenes" / "nikkor6_colour_lens.toml")
    back = lm.loads(lm.dumps(col))
    assert back.colour == "rgb" and back.wavelengths_nm == tuple(LINES[k] for k in "CdF")
    one = col.at_wavelength(LINES["F"])
    assert lm.loads(lm.dumps(one)).wavelength_nm == LINES["F"]
    assert col.at_wavelength(LINES["d"]).wavelength_nm is None
    text = (ROOT / "scenes" / "nikkor6_colour_lens.toml").read_text().replace("../../shared", str(SHARED))
    for old, new, msg in (('colour = "rgb"', 'colour = "rgbw"', "colour must be"),
                          ("wavelengths_nm = [656.2725, 587.5618, 486.1327]", "wavelengths_nm = [656.0, 587.0]", "3 wavelengths"),
                          ("wavelengths_nm = [656.2725, 587.5618, 486.1327]", "wavelengths_nm = [656.0, 587.0, 50.0]",
                           "outside"),
                          ('colour = "rgb"', 'colour = "rgb"\nwavelength_nm = 600.0', "one-channel")):
        with pytest.raises(LensFileError, match=msg):
            lm.loads(text.replace(old, new))


def test_aperture_rays_per_wavelength_converge_to_that_wavelengths_chief_ray(presc):
    """Aperture sampling at C and F: at f/32 a film point's weighted mean ray lies within 0.01 px of
    that wavelength's chief ray (as the d line's does, tests/test_aperture.py), while the d line's
    chief ray is the lateral colour away (> 0.03 px at the rim on this 256 px lens); the clear
    apertures are the d line's."""
    a, b = np.meshgrid((np.arange(16) + 0.5) / 16, (np.arange(16) + 0.5) / 16, indexing="ij")
    a, b = a.ravel(), b.ravel()
    d_lens = TracedModel((256, 256), None, 110.0, presc, H110 / 124.0, sampling="aperture", f_number=32.0)
    rng = np.random.default_rng(8)
    rho = d_lens.rho_max * np.concatenate([[0.95], np.sqrt(rng.uniform(0.2, 0.95 ** 2, 3))])
    phi = rng.uniform(0, 2 * np.pi, rho.size)
    q = d_lens.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
    chief_d = d_lens.unproject(q).direction
    clear = A.clear_apertures(presc)            # the d line's (the stop at f/2.8 is scaled below)
    clear = clear[:presc.stop_index] + (clear[presc.stop_index] * 2.8 / 32.0,) + clear[presc.stop_index + 1:]
    for nm in (LINES["C"], LINES["F"]):
        m = d_lens.at_wavelength(nm)
        assert [s.sd for s in m.pupil.sysm.surfs] == list(clear)
        u, v = np.repeat(q[:, 0], a.size), np.repeat(q[:, 1], a.size)
        _, _, _, dx, dy, dz, w = m.aperture_rays(u, v, np.tile(a, rho.size), np.tile(b, rho.size))
        d = (np.stack([dx, dy, dz], -1) * w[:, None]).reshape(rho.size, a.size, 3).sum(1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        own = np.degrees(np.arccos(np.clip(np.sum(d * m.unproject(q).direction, -1), -1, 1))) / m.ifov(rho)
        to_d = np.degrees(np.arccos(np.clip(np.sum(d * chief_d, -1), -1, 1))) / m.ifov(rho)
        print(f"{nm} nm: mean aperture ray minus own chief ray {own.max():.4f} px, minus the d line's {to_d[0]:.4f} px")
        assert own.max() < 0.01 and to_d[0] > 0.03


# --- the RGB render ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rgb_set(presc, tmp_path_factory):
    """The colour Nikkor at 512 px (0.0471 mm: the lateral colour C - F is 0.6 px at the rim), 4
    boards at 55-105 deg, 16 spp: an RGB data set."""
    pytest.importorskip("mitsuba")
    from harness import render as hr
    from harness.dataset import load_dataset
    from scenes.scene import load_scene

    d = load_scene(ROOT / "scenes" / "ci_small.toml").to_dict()
    d["poses"].update(zenith_deg=[55.0, 105.0], count=4)
    d["render"].update(image_scale=1.0, spp=16)
    d["lens"] = ""
    sc = load_scene(d)
    lens = TracedModel((512, 512), None, 110.0, presc, H110 / 248.0, name="nikkor6_512_rgb", colour="rgb")
    return load_dataset(hr.render_dataset(lens, sc, tmp_path_factory.mktemp("rgb") / "set", progress=False)), sc


@pytest.mark.mitsuba
def test_rgb_channels_are_the_single_wavelength_renders(rgb_set):
    """Second code path: each channel of the RGB EXR against a one-channel render made separately
    (BoardRenderer on the lens at that wavelength, same pose and seed): equal to Mitsuba's film
    rounding (its atomics sum samples in thread order: a few float32 ulps); the channels differ from
    each other where the board's edges are; the detector's grey image is their mean; truth.csv's
    G columns are its d-line u, v."""
    from harness import detect as D
    from harness import render as hr
    from harness.dataset import read_image

    ds, sc = rgb_set
    t = ds.truth
    assert np.array_equal(t["u_G"], t["u"], equal_nan=True) and np.array_equal(t["v_G"], t["v"], equal_nan=True)
    R, tt = ds.poses[["rx", "ry", "rz"]].to_numpy(), ds.poses[["tx", "ty", "tz"]].to_numpy()
    from common.rotations import rodrigues_to_matrix

    k = 2
    chans = {c: read_image(ds.image_paths[k], c) for c in "RGB"}
    for c, m in ds.lens.channel_lenses():
        if c == "G":
            continue
        alone = hr.BoardRenderer(m, sc).render(rodrigues_to_matrix(R[k]), tt[k], hr.pose_seed(sc.seed, k))
        diff = np.abs(alone - chans[c])
        print(f"channel {c}: largest difference to its separate render {diff.max():.2e}")
        assert diff.max() <= 8 * np.finfo(np.float32).eps * max(1.0, float(alone.max()))
    assert np.abs(chans["R"] - chans["B"]).max() > 0.1
    grey = D.read_image(ds.image_paths[k])
    assert np.allclose(grey, (chans["R"] + chans["G"] + chans["B"]) / 3, atol=1e-6)


@pytest.mark.mitsuba
def test_seeded_corners_of_each_channel_land_on_that_channels_truth(rgb_set):
    """Each channel's corners (seeded from its own truth + U(-0.5, 0.5) px) land on that channel's
    own chief-ray truth: median error below 0.05 px per channel (the render's corner noise, as the
    d line's, tests/test_traced.py); in the B channel beyond 80 deg the d-line truth is the lateral
    colour away, so its error against the d truth is more than twice that against its own."""
    from harness import detect as D
    from harness.dataset import read_image

    ds, sc = rgb_set
    board = D.board_from_inner(sc.board.inner, sc.board.square_mm)
    rng = np.random.default_rng(21)
    valid = D.image_circle_mask(ds.lens)
    err_own, err_d, zen = {c: [] for c in "RGB"}, {c: [] for c in "RGB"}, []
    for k, path in enumerate(ds.image_paths):
        tp = ds.truth[ds.truth["pose"] == k]
        vis = (tp["visible"].to_numpy() == 1) & (ds.lens.rho_max - tp["rho_px"].to_numpy() > 3.0)
        zen.append(tp["zenith_deg"].to_numpy()[vis])
        for c in "RGB":
            own = tp[[f"u_{c}", f"v_{c}"]].to_numpy()
            seed = np.where(vis[:, None], own, np.nan)
            res = D.detect_seeded(read_image(path, c), board, seed, seed + rng.uniform(-0.5, 0.5, own.shape), valid=valid)
            for store, ref in ((err_own, own), (err_d, tp[["u", "v"]].to_numpy())):
                e = np.linalg.norm(res.uv[vis] - ref[vis], axis=1)
                store[c].append(np.where(np.isfinite(e), e, np.inf))
    zen = np.concatenate(zen)
    med = {c: float(np.median(np.concatenate(err_own[c]))) for c in "RGB"}
    rim = zen > 80.0
    own_b, d_b = np.median(np.concatenate(err_own["B"])[rim]), np.median(np.concatenate(err_d["B"])[rim])
    print(f"median error against own truth per channel {med}; B beyond 80 deg ({rim.sum()} corners): own {own_b:.4f}, "
          f"d truth {d_b:.4f} px")
    assert rim.sum() >= 30
    assert all(v < 0.05 for v in med.values()), med
    assert d_b > 2 * own_b


def test_decentred_draw_per_wavelength_round_trips_and_shows_its_colour(presc):
    """A tolerance draw (decentred and tilted: every pixel traced in full) at C, d and F: project
    inverts unproject at each wavelength to 1e-9 px, and the C and F chief rays land the lateral
    colour (> 0.03 px somewhere on this 256 px lens) away from the d line's."""
    from lens_models import tolerance

    m = TracedModel((256, 256), None, 110.0, tolerance.draw(presc, 3), H110 / 124.0, colour="rgb")
    rng = np.random.default_rng(12)
    rho = 120.0 * np.sqrt(rng.uniform(0, 0.95, 100))
    phi = rng.uniform(0, 2 * np.pi, rho.size)
    q = m.center + np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
    for c, ch in m.channel_lenses():
        assert not ch.symmetric
        rays = ch.unproject(q)
        X = rays.origin + rays.direction * rng.uniform(300, 3000, (rho.size, 1))
        qq, ok = ch.project(X)
        assert ok.all() and np.abs(qq - q).max() < 1e-9, c
        off = np.abs(m.project(X)[0] - q).max()      # the colour lens's truth: the d line
        assert (off < 1e-9) if c == "G" else (off > 0.03), (c, off)
