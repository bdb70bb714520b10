"""Lens models against themselves, against SPEC's independent vectors, and against OpenCV."""
import json

import cv2
import numpy as np
import pytest

import lens_models as lm
from lens_models.examples import example_lens, pixels_in_view, points_in_view
from lens_models.lensfile import world2cam

MODELS = lm.registered_models()
CALIB = [n for n in MODELS if lm.model_class(n).calibratable]


def test_registry_has_the_six_models():
    assert set(MODELS) == {"ocam", "ame", "kb", "pinhole", "raytable", "traced", "axial"}


@pytest.mark.parametrize("name", MODELS)
def test_project_lands_on_unprojected_ray(name, rng):
    m = example_lens(name)
    p = points_in_view(m, 4000, rng)
    q, ok = m.project(p)
    assert ok.mean() > 0.99
    rays = m.unproject(q[ok])
    assert rays.valid.all()
    miss = np.linalg.norm(np.cross(p[ok] - rays.origin, rays.direction), axis=-1)
    assert np.all(miss < 1e-9 * np.linalg.norm(p[ok], axis=-1))
    # and in front of the origin
    assert np.all(np.einsum("ij,ij->i", p[ok] - rays.origin, rays.direction) > 0)


@pytest.mark.parametrize("name", MODELS)
def test_unproject_then_project_returns_pixel(name, rng):
    m = example_lens(name)
    q = pixels_in_view(m, 4000, rng)   # includes the hyper-hemispherical edge of the circle
    rays = m.unproject(q)
    assert rays.valid.all()
    for dist in (30.0, 1000.0, 1e5):
        q2, ok = m.project(rays.point_at(np.full(len(q), dist)))
        assert ok.all(), f"{name}: {np.count_nonzero(~ok)} invalid at {dist} mm"
        assert np.max(np.abs(q2 - q)) < 1e-7


@pytest.mark.parametrize("name", ["ocam", "ame", "raytable"])
def test_project_fast_path_equals_guarded_solver(name, rng):
    """The fast root finder (table guess + plain Newton) gives the guarded solver's root."""
    m = example_lens(name)
    p = np.concatenate([points_in_view(m, 3000, rng, dist=(5.0, 20000.0)),
                        rng.normal(size=(1000, 3)) * 3000.0])     # also behind / outside the circle
    r, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    rho_f, ok_f = m._solve_rho(r, z)
    rho_g, ok_g = m._solve_rho_guarded(r, z)
    assert np.array_equal(ok_f, ok_g)
    assert 0.3 < ok_f.mean() < 1.0
    assert np.max(np.abs(rho_f[ok_f] - rho_g[ok_f])) < 1e-8


@pytest.mark.parametrize("name", MODELS)
def test_invalid_inputs_flagged_never_garbage(name):
    m = example_lens(name)
    zmax = np.radians(m.max_zenith_deg)
    beyond = min(zmax + np.radians(3), np.pi)
    p = np.array([
        [np.sin(beyond), 0.0, np.cos(beyond)],   # outside the declared image circle
        [0.0, 0.0, -1.0],                         # straight behind
        [np.nan, 0.0, 1.0],                       # not a number
        [1.0, np.inf, 1.0],
    ]) * 1000.0
    q, ok = m.project(p)
    assert not ok.any()
    assert np.all(np.isnan(q))          # never a wrong finite pixel
    far_pixel = np.array([[m.image_size[0] * 5.0, m.image_size[1] * 5.0]])
    assert not m.unproject(far_pixel).valid.any()
    rays = m.unproject(far_pixel)
    assert np.all(np.isfinite(rays.direction))


@pytest.mark.parametrize("name", MODELS)
def test_shapes_broadcast_over_leading_axes(name, rng):
    m = example_lens(name)
    p = points_in_view(m, 24, rng).reshape(2, 3, 4, 3)
    q, ok = m.project(p)
    assert q.shape == (2, 3, 4, 2) and ok.shape == (2, 3, 4)
    rays = m.unproject(q)
    assert rays.origin.shape == (2, 3, 4, 3) and rays.direction.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(np.linalg.norm(rays.direction, axis=-1), 1.0, atol=1e-14)


def _vectors(shared):
    return json.loads((shared / "vectors" / "ame_vectors.json").read_text())


@pytest.mark.parametrize("lens", ["pancam_like", "pancam_like_perturbed"])
def test_agrees_with_independent_vectors(shared, lens):
    v = _vectors(shared)[lens]
    m = lm.loads(v["lens_toml"])
    q = np.array([e["q"] for e in v["unproject"]])
    rays = m.unproject(q)
    np.testing.assert_array_equal(rays.valid, [e["valid"] for e in v["unproject"]])
    np.testing.assert_allclose(rays.direction, [e["direction"] for e in v["unproject"]], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rays.origin, [e["origin"] for e in v["unproject"]], rtol=0, atol=1e-9)
    p = np.array([e["p"] for e in v["project"]])
    qq, ok = m.project(p)
    assert ok.all()
    np.testing.assert_allclose(qq, [e["q"] for e in v["project"]], rtol=0, atol=1e-6)


def test_builtin_pancam_like_matches_vectors_file(shared):
    v = _vectors(shared)["pancam_like"]
    a, b = lm.builtin("pancam_like"), lm.loads(v["lens_toml"])
    np.testing.assert_array_equal(a.params, b.params)
    assert a.rho_s == b.rho_s


def test_pancam_like_facts_from_spec():
    m = lm.builtin("pancam_like")
    assert m.zenith(700.0) == pytest.approx(82.65, abs=0.005)
    # SPEC quotes 913.7 px; the polynomial (and SPEC's own vectors) put Z = 135 deg at 913.64
    assert 913.6 < m.rho_max < 913.7
    assert m.ifov(0.0) == pytest.approx(0.092, abs=0.0005)
    assert m.ifov(700.0) == pytest.approx(0.177, abs=0.0005)
    ro, zo, _, _ = m.meridian(np.array([m.rho_max]))
    assert ro[0] == pytest.approx(-4.1, abs=0.05) and zo[0] == pytest.approx(0.56, abs=0.01)
    s = lm.builtin("pancam_strong")
    ro, zo, _, _ = s.meridian(np.array([s.rho_max]))
    # SPEC: "about -20 mm radial and +5.3 mm axial"
    assert ro[0] == pytest.approx(-20.08, abs=0.01) and zo[0] == pytest.approx(5.25, abs=0.01)


def test_kb_equals_cv2_fisheye(rng):
    m = example_lens("kb")
    p = points_in_view(m, 5000, rng)
    p = p[p[:, 2] > 0]
    q, ok = m.project(p)
    assert ok.all()
    K = np.array([[m.fx, 0, m.center[0]], [0, m.fy, m.center[1]], [0, 0, 1.0]])
    qc, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, m.k)
    assert np.max(np.abs(q - qc.reshape(-1, 2))) < 1e-9


def test_pinhole_equals_cv2_projectpoints(rng):
    m = example_lens("pinhole")
    p = points_in_view(m, 5000, rng)
    q, ok = m.project(p)
    assert ok.all()
    K = np.array([[m.fx, 0, m.center[0]], [0, m.fy, m.center[1]], [0, 0, 1.0]])
    qc, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, m.dist)
    assert np.max(np.abs(q - qc.reshape(-1, 2))) < 1e-9


def test_real_ocamcalib_file_matches_its_world2cam(shared):
    path = shared / "data" / "ocamcalib" / "calib_results.txt"
    m = lm.load(path)
    assert m.model_name == "ocam" and m.image_size == (748, 480)
    assert m.center.tolist() == [385.783141, 241.019976]          # (column, row)
    u, v = np.meshgrid(np.arange(0, 748, 4.0), np.arange(0, 480, 4.0))
    q = np.stack([u.ravel(), v.ravel()], -1)
    rays = m.unproject(q)
    q = q[rays.valid]
    d = rays.direction[rays.valid]
    assert len(q) > 0.9 * u.size
    p_ocam = np.stack([d[:, 1], d[:, 0], -d[:, 2]], -1)            # OCamCalib frame: (row, column, -boresight)
    row, col = world2cam(m.ocamcalib_invpol, m.center[::-1], m.affine, p_ocam)
    ours, ok = m.project(d)
    assert ok.all()
    err = np.hypot(ours[:, 0] - col, ours[:, 1] - row)
    assert err.max() < 0.1, err.max()


def test_ocamcalib_export_round_trip(tmp_path):
    m = example_lens("ocam")
    lm.save(m, tmp_path / "calib_results.txt")
    m2 = lm.load(tmp_path / "calib_results.txt")
    np.testing.assert_allclose(m2.params, m.params, rtol=1e-6, atol=1e-6)
    rng = np.random.default_rng(3)
    q = pixels_in_view(m, 2000, rng)
    d = m.unproject(q).direction
    row, col = world2cam(m2.ocamcalib_invpol, m2.center[::-1], m2.affine, np.stack([d[:, 1], d[:, 0], -d[:, 2]], -1))
    assert np.max(np.hypot(col - q[:, 0], row - q[:, 1])) < 0.02


def _interior_points(m, n, rng):
    p = points_in_view(m, 3 * n, rng, dist=(300.0, 5000.0))
    zen = np.degrees(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))
    return p[zen < m.max_zenith_deg - 1.0][:n]


def _central_difference(f, x, h):
    J = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h[i]
        J.append((f(x + e) - f(x - e)) / (2 * h[i]))
    return np.stack(J, axis=-1)


def _example_with_jacobians(name, n, rng):
    """The example lens, n interior points and its project(jac=True) there (every point valid)."""
    m = example_lens(name)
    p = _interior_points(m, n, rng)
    q, ok, J_p, J_t = m.project(p, jac=True)
    assert ok.all()
    return m, p, J_p, J_t


@pytest.mark.parametrize("name", CALIB)
def test_point_jacobian_matches_central_differences(name, rng):
    m, p, J_p, _ = _example_with_jacobians(name, 200, rng)
    for k in range(len(p)):
        h = np.full(3, 1e-4 * np.linalg.norm(p[k]))
        num = _central_difference(lambda x: m.project(x)[0], p[k], h)
        scale = np.abs(J_p[k]).max()
        assert np.max(np.abs(num - J_p[k])) < 1e-6 * scale, (k, num, J_p[k])


@pytest.mark.parametrize("name", CALIB)
def test_parameter_jacobian_matches_central_differences(name, rng):
    m, p, _, J_t = _example_with_jacobians(name, 300, rng)
    theta = m.params
    scale = np.abs(J_t).max(axis=(0, 1))
    assert np.all(scale > 0), "a parameter with no effect on any pixel"
    # step each parameter by what moves a pixel about 1e-3 px: a4 and b2 are tiny numbers
    h = 1e-3 / scale
    num = _central_difference(lambda t: m.with_params(t).project(p)[0], theta, h)
    rel = np.max(np.abs(num - J_t), axis=(0, 1)) / scale
    bad = {n: r for n, r in zip(m.param_names, rel) if r > 1e-6}
    assert not bad, bad


def test_ame_without_shift_and_hh_equals_ocam(rng):
    a = example_lens("ame")
    a0 = lm.AmeModel(a.image_size, a.center, a.affine, a.poly, a.rho_s, (0, 0), 0.0, 0.0, 0.0, a.max_zenith_deg)
    assert_same_as_ocam(a0, rng)


def assert_same_as_ocam(m, rng):
    """m projects and unprojects exactly (bit for bit) as the ocam model of its affine and polynomial."""
    o = lm.OcamModel(m.image_size, m.center, m.affine, m.poly, m.max_zenith_deg)
    p = points_in_view(o, 3000, rng)
    np.testing.assert_array_equal(m.project(p)[0], o.project(p)[0])
    q = pixels_in_view(o, 3000, rng)
    rm, ro = m.unproject(q), o.unproject(q)
    np.testing.assert_array_equal(rm.direction, ro.direction)
    np.testing.assert_array_equal(rm.origin, ro.origin)


def _one_sided(fun, x0, h, side):
    """Value, slope and curvature at x0 from one side only (second-order stencils)."""
    f = [fun(np.array([x0 + side * k * h]))[0] for k in range(4)]
    d1 = side * (-3 * f[0] + 4 * f[1] - f[2]) / (2 * h)
    d2 = (2 * f[0] - 5 * f[1] + 4 * f[2] - f[3]) / h ** 2
    return f[0], d1, d2


def test_ame_continuity_at_rho_s():
    m = example_lens("ame")
    f = lambda r: -m.meridian(r)[3]          # noqa: E731
    zo = lambda r: m.meridian(r)[1]          # noqa: E731
    ro = lambda r: m.meridian(r)[0]          # noqa: E731
    h = 0.05
    fl, fr = _one_sided(f, m.rho_s, h, -1), _one_sided(f, m.rho_s, h, +1)
    # f_H meets f_N with value, slope and curvature (C2)
    assert abs(fr[0] - fl[0]) < 1e-9 * abs(fl[0])
    assert abs(fr[1] - fl[1]) < 1e-5 * abs(fl[1])
    assert abs(fr[2] - fl[2]) < 1e-3 * abs(fl[2])
    # a C1-only join (h3 t^2) would break the curvature test by far more than its tolerance
    assert 2 * abs(m.hh[0]) > 10 * 1e-3 * abs(fl[2])
    # pupil height and radial offset: value and slope (C1)
    for g, k in ((zo, m.b2), (ro, m.c2)):
        gl, gr = _one_sided(g, m.rho_s, h, -1), _one_sided(g, m.rho_s, h, +1)
        assert abs(gr[0] - gl[0]) < 1e-12 and abs(gr[1] - gl[1]) < 1e-9
        assert gr[2] == pytest.approx(2 * k, rel=1e-6)    # the parabola really starts there


@pytest.mark.parametrize("name", MODELS)
def test_scaled_lens_keeps_every_ray(name, rng):
    m = example_lens(name)
    for s in (0.25, 0.5, 2.0):
        ms = lm.scale(m, s)
        assert ms.image_size == (round(m.image_size[0] * s), round(m.image_size[1] * s))
        q = pixels_in_view(m, 2000, rng)
        qs = (q + 0.5) * s - 0.5
        a, b = m.unproject(q), ms.unproject(qs)
        np.testing.assert_allclose(b.direction, a.direction, atol=1e-12)
        np.testing.assert_allclose(b.origin, a.origin, atol=1e-9)


@pytest.mark.parametrize("name", MODELS)
def test_lens_file_round_trip(name, tmp_path, rng):
    m = example_lens(name)
    lm.save(m, tmp_path / "l.toml")
    m2 = lm.load(tmp_path / "l.toml")
    assert type(m2) is type(m)
    q = pixels_in_view(m, 500, rng)
    a, b = m.unproject(q), m2.unproject(q)
    np.testing.assert_array_equal(a.direction, b.direction)
    np.testing.assert_array_equal(a.origin, b.origin)


def test_zenith_and_ifov_are_consistent():
    m = lm.builtin("pancam_like")
    rho = np.linspace(1.0, m.rho_max - 1.0, 200)
    h = 1e-3
    num = (m.zenith(rho + h) - m.zenith(rho - h)) / (2 * h)
    np.testing.assert_allclose(m.ifov(rho), num, rtol=1e-6)
    assert np.all(np.diff(m.zenith(rho)) > 0)


GOOD = """model = "ame"
image_size = [2048, 2048]
center = [1023.5, 1023.5]
affine = [1.0, 0.0, 0.0]
poly = [-619.543, 0.0, 1.5311e-3, -2.430e-6, 2.551e-9]
max_zenith_deg = 135.0
[ame]
rho_s = 700.0
hh = [5.7719e-5, -1.11336e-7]
z_a = 0.0
b2 = 1.217e-5
c2 = -9.017e-5
"""


@pytest.mark.parametrize("edit, reason", [
    (lambda s: s.replace("max_zenith_deg", "max_zenit_deg"), "unknown key 'max_zenit_deg'"),
    (lambda s: s.replace("b2 = ", "bb2 = "), "unknown key ame.bb2"),
    (lambda s: s + "[kb]\nfx = 1.0\n", "table [kb] does not belong to model 'ame'"),
    (lambda s: s.replace('model = "ame"', 'model = "amee"'), "unknown model 'amee'"),
    (lambda s: s.replace("poly = [-619.543, 0.0, 1.5311e-3, -2.430e-6, 2.551e-9]", "poly = [-619.543, 0.0, 1.5311e-3, -2.430e-6, -1.0e-10]"), "zenith map not monotonic"),
    (lambda s: s.replace("image_size = [2048, 2048]\n", ""), "missing key image_size"),
    (lambda s: s.replace("center = [1023.5, 1023.5]", "center = [1023.5]"), "center must have 2 values"),
    (lambda s: s.replace("[ame]", "[ame"), "not valid TOML"),
    (lambda s: s.replace("affine = [1.0, 0.0, 0.0]", "affine = [0.0, 0.0, 0.0]"), "singular"),
    (lambda s: s.replace("max_zenith_deg = 135.0", "max_zenith_deg = 179.0"), "zenith map"),
    (lambda s: s.replace("center = [1023.5, 1023.5]", "center = [5000.0, 5000.0]"), "lies outside the 2048x2048 image"),
])
def test_bad_lens_files_rejected_with_reason(edit, reason, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(edit(GOOD))
    with pytest.raises(lm.LensFileError) as exc:
        lm.load(f)
    msg = str(exc.value)
    assert reason in msg and "\n" not in msg
    assert issubclass(lm.LensFileError, ValueError)


def test_non_monotonic_message_names_the_radius(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(GOOD.replace("2.551e-9", "-1.0e-10"))
    with pytest.raises(lm.LensFileError, match=r"rho = \d+\.\d px"):
        lm.load(f)


def test_bad_kb_and_raytable_rejected():
    with pytest.raises(lm.LensFileError, match="theta_d stops increasing"):
        lm.KbModel((100, 100), (50, 50), 30, 30, [0, -0.2, 0, 0], 120.0)
    with pytest.raises(lm.LensFileError, match="not monotonic"):
        lm.RayTableModel((100, 100), (50, 50), (1, 0, 0), [0, 10, 20, 30, 40], [0, 10, 20, 19, 30],
                         [0, 0, 0, 0, 0], [0, 0, 0, 0, 0], 25.0)
    with pytest.raises(lm.LensFileError, match="no built-in lens"):
        lm.builtin("nope")


def test_builtins_and_resolve():
    assert {"pancam_like", "pancam_strong"} <= set(lm.builtin_names())
    m = lm.resolve("pancam_strong@0.25")
    assert m.image_size == (512, 512) and m.c2 == pytest.approx(-4.4e-4 / 0.0625)


# --- the model API (lens_models.base): what calib, reports and harness ask of a model ----------

# slots held by a gauge or a convention (SPEC 2.1: e = 0 rotation gauge, a1 = 0; SPEC 2.2: z_a = 0)
GAUGE_SLOTS = {"ocam": {"e", "a1"}, "ame": {"e", "a1", "z_a"}, "kb": set(), "pinhole": set(), "raytable": set(),
               "traced": set()}


@pytest.mark.parametrize("name", MODELS)
def test_param_groups_cover_params_without_overlap(name):
    m = example_lens(name)
    n = m.params.size
    assert len(m.param_names) == n
    groups = m.param_groups()
    idx = np.concatenate([np.arange(n)[s] for s in groups.values()] or [np.zeros(0, int)])
    assert sorted(idx.tolist()) == list(range(n)), groups          # every slot once
    if n:
        assert "center" in groups
        np.testing.assert_array_equal(m.params[groups["center"]], m.center)
    if "affine" in groups:
        np.testing.assert_array_equal(m.params[groups["affine"]], m.affine)
    if "focal" in groups:
        np.testing.assert_array_equal(m.params[groups["focal"]], [m.fx, m.fy])
    mask = m.fixed_mask()
    assert mask.dtype == bool and mask.shape == (n,)
    if name in GAUGE_SLOTS:
        assert {p for p, f in zip(m.param_names, mask) if f} == GAUGE_SLOTS[name]
    assert isinstance(lm.model_class(name).central, bool)         # the family's, on the class


@pytest.mark.parametrize("name", MODELS)
def test_with_config_round_trip(name, rng):
    m = example_lens(name)
    cfg = m.config()
    q = pixels_in_view(m, 300, rng)
    same = m.with_config(**cfg)
    np.testing.assert_array_equal(same.params, m.params)
    np.testing.assert_array_equal(same.unproject(q).direction, m.unproject(q).direction)
    for k, v in cfg.items():
        other = m.with_config(**{k: v * 1.01})
        assert other.config()[k] == v * 1.01
        np.testing.assert_array_equal(other.params, m.params)       # configuration is not a parameter
        back = other.with_config(**cfg)
        np.testing.assert_array_equal(back.unproject(q).direction, m.unproject(q).direction)
    with pytest.raises(lm.LensFileError, match="no configuration value"):
        m.with_config(not_a_key=1.0)


@pytest.mark.parametrize("name", MODELS)
def test_field_split_is_the_zenith_at_rho_s(name):
    m = example_lens(name)
    split = m.field_split_deg()
    if "rho_s" not in m.config():
        assert split is None
        return
    rho_s = m.config()["rho_s"]
    # SPEC 2.2: at rho_s (t = 0) the ray direction is (rho, -f_N(rho)), f_N the ocam polynomial
    f = np.polynomial.polynomial.polyval(rho_s, m.poly)
    assert split == pytest.approx(np.degrees(np.arctan2(rho_s, -f)), abs=1e-12)
    # and the pixel at ideal radius rho_s unprojects to that zenith
    u, v = m.from_ideal(np.array([rho_s]), np.array([0.0]))
    assert m.zenith_deg_of_pixel(np.stack([u, v], -1))[0] == pytest.approx(split, abs=1e-9)


@pytest.mark.parametrize("name", MODELS)
def test_pupil_zeroed_is_a_central_bundle(name, rng):
    m = example_lens(name)
    if not m.has_pupil:
        with pytest.raises(lm.LensFileError, match="no pupil"):
            m.with_pupil_zeroed()
        return
    assert not m.central
    z = m.with_pupil_zeroed()
    assert z.central and not type(z).central
    q = pixels_in_view(m, 2000, rng)
    a, b = m.unproject(q), z.unproject(q)
    assert np.ptp(a.origin, axis=0).max() > 0.1                # the example's pupil moves (mm)
    np.testing.assert_array_equal(np.ptp(b.origin, axis=0), 0.0)   # one centre of projection
    np.testing.assert_allclose(b.direction, a.direction, atol=1e-12)  # same directions, origins moved


@pytest.mark.parametrize("name", MODELS)
def test_lens_file_keys_declared_by_the_model(name):
    m = example_lens(name)
    top, table, tkeys = type(m).file_keys()
    body = m.to_file_dict()
    assert set(body) - {table} <= top
    if table:
        assert set(body[table]) <= tkeys      # optional keys (traced: focus_mm, f_number) only when set
