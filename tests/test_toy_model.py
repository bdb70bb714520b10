"""A new lens model needs no edit outside its own file (issue 13 item 4; the checklist is in
lens_models' package docstring).

The toy model, defined here and nowhere else: an equidistant fisheye with one distortion term,

    rho = f (theta + k1 theta^3),  theta = atan2(|(X, Y)|, Z),  (u, v) = c + rho (cos phi, sin phi)

registers itself, then goes through a lens file, project / unproject, calibrate (calib's
generic pipeline for a model with init_from_points), compare and the report. Its checks are
against independent references: the closed form above written again in the test, central
differences for the Jacobians, and the known truth of a synthetic calibration set.
"""
import json

import numpy as np
import pytest

import calib
import lens_models as lm
from calib.synthetic import synthetic_set
from lens_models.base import LensFileError, LensModel, newton_increasing, register, table_float, unregister
from lens_models.ops import NUMPY

NAME = "toy_equidistant"


def _define():
    @register(NAME)
    class ToyModel(LensModel):
        central = True
        param_names = ("f", "cx", "cy", "k1")

        def __init__(self, image_size, center, f, k1, max_zenith_deg, name="", fit=None, check=True):
            super().__init__(image_size, max_zenith_deg, name, fit)
            self.center = np.array(center, dtype=np.float64).reshape(2)
            self.f, self.k1 = float(f), float(k1)
            if not self.f > 0:
                raise LensFileError(f"toy.f must be positive, got {f}")
            zmax = np.radians(self.max_zenith_deg)
            self.problem = None
            if not 1.0 + 3.0 * self.k1 * zmax ** 2 > 0:           # d rho / d theta > 0 up to zmax
                self.problem = f"zenith map not monotonic before max_zenith_deg = {self.max_zenith_deg:g}"
                if check:
                    raise LensFileError(self.problem)
            self.theta_max = zmax

        # --- parameters ---
        @property
        def params(self):
            return np.array([self.f, *self.center, self.k1])

        def with_params(self, p, check=False, max_zenith_deg=None):
            zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
            return type(self)(self.image_size, p[1:3], p[0], p[3], zen, self.name, None, check)

        def param_groups(self):
            return {"focal": slice(0, 1), "center": slice(1, 3), "radial": slice(3, 4)}

        def scaled(self, s):
            size, center, name = self._scaled_frame(s)
            return type(self)(size, center, self.f * s, self.k1, self.max_zenith_deg, name)

        # --- equations ---
        def unproject_components(self, u, v, ops=NUMPY):
            du, dv = u - float(self.center[0]), v - float(self.center[1])
            rd = ops.sqrt(du * du + dv * dv) / self.f
            th = ops.minimum(rd, self.theta_max)
            for _ in range(30):                                       # Newton on th + k1 th^3 = rd
                th = th - (th + self.k1 * th ** 3 - rd) / (1.0 + 3.0 * self.k1 * th * th)
            s = ops.sin(th)
            cphi, sphi = ops.safe_div(du, rd * self.f), ops.safe_div(dv, rd * self.f)
            zero = 0.0 * du
            return zero, zero, zero, s * cphi, s * sphi, ops.cos(th), th <= self.theta_max

        @np.errstate(invalid="ignore", divide="ignore")
        def project(self, p, jac=False):
            p = np.asarray(p, dtype=np.float64)
            shape = p.shape[:-1]
            X, Y, Z = (p[..., i].ravel() for i in range(3))
            r = np.hypot(X, Y)
            th = np.arctan2(r, Z)
            valid = np.isfinite(th) & (th <= self.theta_max) & (r > 0)
            rs = np.where(r > 0, r, 1.0)
            g = th + self.k1 * th ** 3
            cphi, sphi = X / rs, Y / rs
            q = np.stack([self.center[0] + self.f * g * cphi, self.center[1] + self.f * g * sphi], -1)
            q[~valid] = np.nan
            if not jac:
                return q.reshape(shape + (2,)), valid.reshape(shape)
            n = X.size
            g1 = 1.0 + 3.0 * self.k1 * th * th
            rho2 = r * r + Z * Z
            dth = np.stack([Z * X / (rs * rho2), Z * Y / (rs * rho2), -r / rho2], -1)          # d theta / d P
            dc = np.stack([(Y * Y) / rs ** 3, -X * Y / rs ** 3, 0 * r], -1)                    # d cos(phi) / d P
            ds = np.stack([-X * Y / rs ** 3, (X * X) / rs ** 3, 0 * r], -1)                    # d sin(phi) / d P
            J_p = np.empty((n, 2, 3))
            J_p[:, 0] = self.f * (g1[:, None] * dth * cphi[:, None] + g[:, None] * dc)
            J_p[:, 1] = self.f * (g1[:, None] * dth * sphi[:, None] + g[:, None] * ds)
            J_t = np.zeros((n, 2, 4))
            J_t[:, 0, 0], J_t[:, 1, 0] = g * cphi, g * sphi
            J_t[:, 0, 1], J_t[:, 1, 2] = 1.0, 1.0
            J_t[:, 0, 3], J_t[:, 1, 3] = self.f * th ** 3 * cphi, self.f * th ** 3 * sphi
            J_p[~valid], J_t[~valid] = np.nan, np.nan
            return q.reshape(shape + (2,)), valid.reshape(shape), J_p.reshape(shape + (2, 3)), J_t.reshape(shape + (2, 4))

        # --- lens file ---
        @classmethod
        def file_keys(cls):
            return {"center"}, "toy", {"f", "k1"}

        def to_file_dict(self):
            return {"center": self.center.tolist(), "toy": {"f": self.f, "k1": self.k1}}

        @classmethod
        def from_file_dict(cls, d, table, image_size, common, source="lens"):
            center = lm.base.file_floats(lm.base.need(d, "center"), "center", 2)
            return cls(image_size, center, table_float(table, "toy", "f"), table_float(table, "toy", "k1"), **common)

        # --- calibration: a first model from camera-frame points and pixels ---
        @classmethod
        def init_from_points(cls, image_size, center, P, uv, max_zenith_deg):
            th = np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2])
            rho = np.hypot(uv[:, 0] - center[0], uv[:, 1] - center[1])
            (f, fk), *_ = np.linalg.lstsq(np.stack([th, th ** 3], 1), rho, rcond=None)
            return cls(image_size, center, f, fk / f, max_zenith_deg, check=False) if f > 0 else None

    return ToyModel


@pytest.fixture(scope="module")
def toy():
    cls = _define()
    yield cls
    unregister(NAME)


@pytest.fixture(scope="module")
def truth(toy):
    return toy((800, 600), (402.3, 297.8), 215.0, -0.021, 100.0, name="toy truth")


def _closed_form(m, P):
    """The toy's projection written again, from the module docstring."""
    r = np.hypot(P[:, 0], P[:, 1])
    th = np.arctan2(r, P[:, 2])
    rho = m.f * (th + m.k1 * th ** 3)
    return m.center + rho[:, None] * P[:, :2] / r[:, None]


def _points(m, n, rng):
    zen = np.radians(rng.uniform(1.0, m.max_zenith_deg - 1.0, n))
    az = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(zen) * np.cos(az), np.sin(zen) * np.sin(az), np.cos(zen)], -1)
    return d * rng.uniform(200.0, 5000.0, n)[:, None]


def test_registered_and_listed(toy):
    assert NAME in lm.registered_models() and lm.model_class(NAME) is toy
    assert NAME in calib.calibration_models()


def test_lens_file_round_trip(truth, tmp_path, rng):
    lm.save(truth, tmp_path / "toy.toml")
    back = lm.load(tmp_path / "toy.toml")
    assert type(back) is type(truth) and back.name == "toy truth"
    np.testing.assert_array_equal(back.params, truth.params)
    text = (tmp_path / "toy.toml").read_text()
    with pytest.raises(lm.LensFileError, match="unknown key toy.k2"):
        lm.loads(text.replace("k1 =", "k2 ="))
    with pytest.raises(lm.LensFileError, match=r"table \[toy\] does not belong to model 'ame'"):
        lm.loads(lm.dumps(lm.builtin("pancam_like")) + "\n[toy]\nf = 1.0\n")       # an ame lens


def test_project_unproject_against_the_closed_form(truth, rng):
    P = _points(truth, 2000, rng)
    q, ok = truth.project(P)
    assert ok.all()
    np.testing.assert_allclose(q, _closed_form(truth, P), atol=1e-9)
    rays = truth.unproject(q)
    assert rays.valid.all()
    np.testing.assert_allclose(rays.direction, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-12)
    # Jacobians against central differences
    _, _, J_p, J_t = truth.project(P[:50], jac=True)
    for k in range(50):
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1e-4 * np.linalg.norm(P[k])
            num = (_closed_form(truth, (P[k] + e)[None]) - _closed_form(truth, (P[k] - e)[None]))[0] / (2 * e[i])
            np.testing.assert_allclose(J_p[k, :, i], num, rtol=1e-6, atol=1e-9)
    theta = truth.params
    for j in range(4):
        h = np.zeros(4)
        h[j] = 1e-6 * max(abs(theta[j]), 1.0)
        num = (truth.with_params(theta + h).project(P[:50])[0] - truth.with_params(theta - h).project(P[:50])[0]) / (2 * h[j])
        np.testing.assert_allclose(J_t[:, :, j], num, rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def calibrated(truth):
    poses, corners = synthetic_set(truth, 10, 3, noise_px=0.05, zenith_deg=(0.0, 90.0))
    return corners, calib.calibrate(corners, NAME, truth.image_size)


def test_calibrate_recovers_the_truth(truth, calibrated, tmp_path):
    corners, res = calibrated
    f = res.fit
    assert f["converged"] and f["model"] == NAME
    N = 2 * f["n_points"]
    assert f["rms_coord"] < 1.1 * 0.05 * np.sqrt(1 - f["n_params"] / N)      # down to the noise
    z = (res.lens.params - truth.params) / np.array([res.std[n] for n in truth.param_names])
    assert np.all(np.abs(z) < 4.5), dict(zip(truth.param_names, z))            # within the reported std
    calib.write_result(res, tmp_path / "R.toml")
    lens, poses, resid = calib.read_result(tmp_path / "R.toml")
    assert type(lens).model_name == NAME and len(resid) == f["n_points"]


def test_compare_and_report(truth, calibrated, tmp_path):
    from reports.compare import compare
    from reports.report import write_report

    corners, res = calibrated
    c = compare(res.lens, truth, res.residuals, label="toy")
    s = c.ray.summary()
    assert s["angle_p95_deg"] < 0.05                     # a fit at 0.05 px noise of a ~0.3 deg/px lens
    assert c.params is not None and set(c.params["param"]) == set(truth.param_names)
    calib.write_result(res, tmp_path / "R.toml")
    summary = write_report(tmp_path / "report", truth=truth, results={"toy": str(tmp_path / "R.toml")})
    assert (tmp_path / "report" / "report.md").is_file()
    json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary is not None
