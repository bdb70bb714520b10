"""CI accuracy gates (issue 6): the whole chain, render -> blind detection -> calibrate ->
compare, on small known-truth lenses, with bounds derived from the noise of the data.

The noise bound of a fitted lens: the calibrator's intrinsics covariance (sigma^2 (J^T J)^-1,
sigma from the residuals, poses marginalised) propagated to the pixel of a truth point at 1 m,
sqrt(trace(J_t Sigma J_t^T)) per grid pixel inside the calibrated field. That is the error the
detector noise alone explains; the frame alignment only lowers the measured error, so the
bound is conservative. A correct model must stay within 3x of it (p95 against p95); a model
that cannot represent the truth must exceed it.
"""
import numpy as np
import pytest

import lens_models as lm
from harness.pipeline import StudyConfig, run_study
from lens_models.examples import raytable_from
from reports import stats as S
from tests.conftest import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]

SCENE = str(ROOT / "scenes" / "gate_nearfar.toml")


def study(tmp_path_factory, name, lens):
    cfg = StudyConfig(lens=lens, scene=SCENE, corners="blind", held_out_every=0)
    summary, fits = run_study(cfg, tmp_path_factory.mktemp(name), quiet=True, return_results=True)
    return summary, fits


def noise_bound_px(fit, truth, field_deg, sigma_px, dist_mm=1000.0, grid=48):
    """Per-pixel predicted reprojection error (px) of the fitted lens at truth points at dist_mm,
    for corner noise sigma_px (the calibrator's covariance rescaled from its own sigma, which a
    misfit would inflate, to the detector's measured error)."""
    _, _, q = S.pixel_grid(truth, fit.lens, grid)
    rays = truth.unproject(q.reshape(-1, 2))
    ok = rays.valid & (S.zenith_of(rays.direction) <= field_deg)
    P = rays.origin[ok] + dist_mm * rays.direction[ok]
    _, valid, _, J = fit.lens.project(P, jac=True)
    if "rho_s" in fit.param_names:           # rho_s is fitted too; project has no analytic d/d rho_s
        m, h = fit.lens, 1e-3
        qp, _ = m.with_params(m.params, rho_s=m.rho_s + h).project(P)
        qm, _ = m.with_params(m.params, rho_s=m.rho_s - h).project(P)
        J = np.concatenate([J, ((qp - qm) / (2 * h))[..., None]], axis=-1)
    assert J.shape[-1] == len(fit.param_names)
    J = J[valid]
    cov = fit.cov * (sigma_px / fit.lens.fit["sigma_px"]) ** 2
    S = np.einsum("nij,jk,nlk->nil", J, cov, J)
    return np.sqrt(np.trace(S, axis1=1, axis2=2))


def ratio_to_noise(summary, fits, model, truth):
    ray = summary["ray_error"][model]
    sigma = summary["detector"]["blind"]["rms_coord_kept_px"]
    bound = noise_bound_px(fits[model], truth, ray["field_deg"], sigma)
    return ray["reproj_1m_field_p95_px"] / np.quantile(bound, 0.95), ray, bound


@pytest.fixture(scope="module")
def ame_truth(tmp_path_factory):
    return study(tmp_path_factory, "ame", "pancam_like")


@pytest.fixture(scope="module")
def strong_truth(tmp_path_factory):
    return study(tmp_path_factory, "strong", "pancam_strong")


def scaled_truth(spec):
    return lm.scale(lm.resolve(spec), 0.5)


def test_gate_ame_recovers_the_ame_truth_within_detector_noise(ame_truth):
    s, fits = ame_truth
    assert s["outliers"]["rejected_fraction"] < 0.02, f"{s['outliers']['rejected']} corners rejected as outliers"
    sigma = s["detector"]["blind"]["rms_coord_kept_px"]
    assert sigma < 0.1, f"detector RMS {sigma:.3f} px per coordinate on the kept corners"
    assert s["rms_ame"] < 1.5 * sigma, f"AME residual {s['rms_ame']:.3f} px vs detector {sigma:.3f} px"
    r, ray, bound = ratio_to_noise(s, fits, "ame", scaled_truth("pancam_like"))
    print(f"ame truth, ame: 1 m reprojection p95 = {r:.2f}x the noise bound")
    assert r < 3.0, (f"AME 1 m reprojection p95 {ray['reproj_1m_field_p95_px']:.3f} px is {r:.1f}x "
                     f"the noise bound {np.quantile(bound, 0.95):.3f} px (field to {ray['field_deg']:.0f} deg)")


def test_gate_ame_no_worse_than_central_on_a_central_truth(tmp_path_factory, tmp_path):
    base = lm.builtin("pancam_like")
    central = lm.OcamModel(base.image_size, base.center, base.affine, base.poly, 135.0, name="pancam_central")
    lm.save(central, tmp_path / "central.toml")
    s, fits = study(tmp_path_factory, "central", str(tmp_path / "central.toml"))
    truth = scaled_truth(str(tmp_path / "central.toml"))
    print(f"central truth: rms central {s['rms_central']:.4f} px, AME {s['rms_ame']:.4f} px")
    assert s["rms_ame"] <= s["rms_central"] * 1.001
    r_ame, ray_ame, bound = ratio_to_noise(s, fits, "ame", truth)
    r_c, ray_c, _ = ratio_to_noise(s, fits, "ocam", truth)
    print(f"central truth: 1 m reprojection p95 = {r_c:.2f}x (central), {r_ame:.2f}x (AME) the noise bound")
    assert r_c < 3.0, f"central fit on a central truth is {r_c:.1f}x its noise bound"
    assert ray_ame["reproj_1m_field_p95_px"] <= ray_c["reproj_1m_field_p95_px"] + 3 * np.quantile(bound, 0.95)


def test_gate_central_visibly_worse_than_ame_in_the_hh_field_on_pancam_strong(strong_truth):
    s, fits = strong_truth
    hf_c, hf_a = s["regions"]["ocam"]["HF"]["rms_coord"], s["regions"]["ame"]["HF"]["rms_coord"]
    print(f"pancam_strong: HF residual central {hf_c:.4f} px, AME {hf_a:.4f} px")
    assert hf_c > 3 * hf_a, f"HF residual central {hf_c:.3f} px vs AME {hf_a:.3f} px"
    e_c = s["ray_error"]["ocam"]["reproj_1m_field_p95_px"]
    e_a = s["ray_error"]["ame"]["reproj_1m_field_p95_px"]
    print(f"pancam_strong: 1 m reprojection p95 central {e_c:.4f} px, AME {e_a:.4f} px")
    assert e_c > 5 * e_a, f"1 m reprojection p95 central {e_c:.3f} px vs AME {e_a:.3f} px"


@pytest.fixture(scope="module")
def wobble_truth(tmp_path_factory):
    """A raytable truth with a 0.5 deg zenith ripple no polynomial model matches."""
    rt = raytable_from(lm.builtin("pancam_like"), n=64, wobble_deg=0.5, name="pancam_wobble")
    path = tmp_path_factory.mktemp("wobble_lens") / "wobble.toml"
    lm.save(rt, path)
    s, fits = study(tmp_path_factory, "wobble", str(path))
    return s, fits, scaled_truth(str(path))


def test_gate_a_truth_no_model_matches_central_shows_errors_noise_cannot_explain(wobble_truth):
    s, fits, truth = wobble_truth
    r, _, _ = ratio_to_noise(s, fits, "ocam", truth)
    print(f"wobble truth, ocam: 1 m reprojection p95 = {r:.2f}x the noise bound")
    assert r > 3.0, f"ocam: 1 m reprojection p95 only {r:.1f}x its noise bound: the mismatch is hidden"


def test_gate_a_truth_no_model_matches_ame_shows_errors_noise_cannot_explain(wobble_truth):
    """Measured 6.1x the noise bound. With the cornerSubPix-only detector (0.06 px corners) it was
    2.4x: AME's pupil and HH terms absorbed most of the ripple within that noise; the edge-model
    detector (0.025 px) lowers the bound enough for the mismatch to show."""
    s, fits, truth = wobble_truth
    r, _, _ = ratio_to_noise(s, fits, "ame", truth)
    print(f"wobble truth, ame: 1 m reprojection p95 = {r:.2f}x the noise bound")
    assert r > 3.0, f"ame: 1 m reprojection p95 only {r:.1f}x its noise bound: the mismatch is hidden"
