"""CI accuracy gates (issues 6 and 14): the whole chain, render -> blind detection -> calibrate ->
compare, on small known-truth lenses, with bounds that a bias of the detector cannot loosen.

The noise of the corners is the detector's own claim: the RMS of the sigma_px it reports for the
corners the fits kept, computed from each corner's image alone (harness.detect's edge model). It
needs no truth, so a detector bias (a shift that its sigma does not see) cannot widen a bound. It
is capped in absolute terms (SIGMA_CAP_PX) so that a detector claiming a large noise cannot widen
one either.

The noise bound of a fitted lens: the calibrator's intrinsics covariance, (J^T J)^-1 (poses
marginalised) times that sigma^2, propagated to the pixel of a truth point at 1 m,
sqrt(trace(J_t Sigma J_t^T)) per grid pixel inside the calibrated field. That is the error the
corner noise alone explains; the frame alignment only lowers the measured error, so the bound is
conservative. A correct model must stay within K_NOISE x of it (p95 against p95); a model that
cannot represent the truth must exceed it.

The truth enters only as the reference to measure against, never into a bound: the detector's error
against the truth must lie within K_RESID x its own sigma_px (a bias shows here), and AME's pupil
coefficient c2 within K_Z of its std (at the detector's sigma) of the truth's (a fit without pupil
terms claims c2 = 0 exactly).

Each gate must bite: MUTATIONS break the chain in four ways (AME replaced by the central model;
the detector's corners shifted 0.05 px radially; the truth swapped for a slightly different lens,
c2 x 1.5; AME's pupil terms held at zero) and every mutation must fail at least one gate
(test_every_mutation_fails_a_gate, which prints the gate table with -s). The mutations re-use the
gate studies' renders and corners: they only re-fit or re-compare.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import calib
import lens_models as lm
from common.tables import board_to_camera
from harness.pipeline import StudyConfig, run_study
from lens_models.examples import raytable_from
from reports import compare as C
from tests.conftest import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]

SCENE = str(ROOT / "scenes" / "gate_nearfar.toml")
ORDER = 4                  # the studies' central_order (StudyConfig default), also for the re-fits
GRID = 64                  # ray-error grid (points along the sensor side) of every gate figure
BOUND_GRID = 48            # grid of the noise bound

# Bounds, each with its reason.
SIGMA_CAP_PX = 0.08        # issue 4's corner target (RMS per coordinate to 120 deg): a detector
                           # claiming more noise than that is broken, and must not widen a bound
K_RESID = 1.5              # residual of a model that matches the truth: the corner noise, within the
                           # calibration of sigma_px against true errors (0.87-1.27x per zenith bin,
                           # tests/test_detect.py) and the fit's degrees of freedom
K_NOISE = 3.0              # p95 against p95: the measured error is one draw of the parameter error, so
                           # its p95 over the field may exceed the predicted one by up to 2.24x when one
                           # direction dominates (chi with 1 degree of freedom at 97.5%), times 1.27 for
                           # sigma_px's calibration: 2.85, so 3x
REPROJ_CAP_PX = SIGMA_CAP_PX   # a calibration from ~1000 corners must predict a point at 1 m better
                               # than one corner is measured
ALPHA = 0.01               # the nested test's level: on a central truth it rejects "no pupil" with
                           # this probability when the fit reaches the noise
HF_RATIO, REPROJ_RATIO = 3.0, 5.0   # "visibly worse": two fits that both reach the noise differ by
                                    # less than K_RESID in residual and K_NOISE in 1 m p95; twice
                                    # K_RESID, and K_NOISE + 2, are beyond what noise explains
K_Z = 3.0                  # a fitted parameter of an exact model lies within 3 std of the truth
RADIAL_BIAS_PX = 0.05
FIELD_QUANTILE = 0.99      # the calibrated field: this quantile of the fitted corners' true zenith
                           # (reports.compare's definition)


# --- the studies ---------------------------------------------------------------------------------

@dataclasses.dataclass
class GateRun:
    name: str
    summary: dict
    fits: dict                   # model -> calib.CalibResult (ame, ocam)
    truth: object                # the truth as rendered (scaled)
    kept: pd.DataFrame           # the corners the fits kept, with the detector's sigma_px
    truth_table: pd.DataFrame    # the data set's truth.csv (exact projections) and poses.csv
    poses: pd.DataFrame
    mutated: dict = dataclasses.field(default_factory=dict)   # cache of re-fits

    @property
    def sigma(self) -> float:
        """The detector's own noise claim on the kept corners: RMS of sigma_px."""
        return float(np.sqrt(np.mean(self.kept["sigma_px"].to_numpy() ** 2)))


def study(tmp_path_factory, name, lens) -> GateRun:
    out = tmp_path_factory.mktemp(name)
    cfg = StudyConfig(lens=lens, scene=SCENE, corners="blind", held_out_every=0, central_order=ORDER)
    summary, fits = run_study(cfg, out, quiet=True, return_results=True)
    detected = pd.read_csv(out / "corners_blind.csv")
    assert "sigma_px" in detected, "the detector's corners table must carry its sigma_px"
    kept = detected.merge(fits["ame"].residuals[["pose", "corner"]], on=["pose", "corner"])
    assert len(kept) == len(fits["ame"].residuals)
    truth = lm.load(out / "dataset" / "lens.toml")
    table = pd.read_csv(out / "dataset" / "truth.csv")
    poses = pd.read_csv(out / "dataset" / "poses.csv")
    return GateRun(name, summary, fits, truth, kept, table[table["visible"] > 0].reset_index(drop=True), poses)


@dataclasses.dataclass
class View:
    """What the gates read, possibly mutated: the fits, the truth lens, its projections, the corners."""
    fits: dict
    truth: object
    truth_table: pd.DataFrame
    corners: pd.DataFrame

    @property
    def detector_rms(self) -> float:
        """The detector's error against the truth, RMS per coordinate, on the corners the fits kept."""
        m = self.corners.merge(self.truth_table[["pose", "corner", "u", "v"]], on=["pose", "corner"],
                               suffixes=("", "_true"))
        assert len(m) == len(self.corners)
        return rms_coord((m["u"] - m["u_true"]).to_numpy(), (m["v"] - m["v_true"]).to_numpy())


@pytest.fixture(scope="module")
def ame_truth(tmp_path_factory):
    return study(tmp_path_factory, "ame", "pancam_like")


@pytest.fixture(scope="module")
def central_truth(tmp_path_factory):
    base = lm.builtin("pancam_like")
    central = lm.OcamModel(base.image_size, base.center, base.affine, base.poly, 135.0, name="pancam_central")
    path = tmp_path_factory.mktemp("central_lens") / "central.toml"
    lm.save(central, path)
    return study(tmp_path_factory, "central", str(path))


@pytest.fixture(scope="module")
def strong_truth(tmp_path_factory):
    return study(tmp_path_factory, "strong", "pancam_strong")


@pytest.fixture(scope="module")
def wobble_truth(tmp_path_factory):
    """A raytable truth with a 0.5 deg zenith ripple no polynomial model matches."""
    rt = raytable_from(lm.builtin("pancam_like"), n=64, wobble_deg=0.5, name="pancam_wobble")
    path = tmp_path_factory.mktemp("wobble_lens") / "wobble.toml"
    lm.save(rt, path)
    return study(tmp_path_factory, "wobble", str(path))


# --- the figures a gate reads ---------------------------------------------------------------------

def noise_bound_px(fit, truth, field_deg, sigma_px, dist_mm=1000.0, grid=BOUND_GRID):
    """Per-pixel predicted reprojection error (px) of the fitted lens at truth points at dist_mm, for
    corner noise sigma_px: the calibrator's covariance rescaled from its own residual sigma (which a
    misfit or a bias inflates) to the detector's claimed sigma."""
    w, h = truth.image_size
    step = (max(w, h) - 1) / (grid - 1)
    q = np.stack(np.meshgrid(np.arange(0.0, w - 1 + 1e-9, step), np.arange(0.0, h - 1 + 1e-9, step)), -1)
    rays = truth.unproject(q.reshape(-1, 2))
    zenith = np.degrees(np.arccos(np.clip(rays.direction[..., 2], -1.0, 1.0)))
    ok = rays.valid & (zenith <= field_deg)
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


def true_zenith(fit, truth):
    return truth.zenith_deg_of_pixel(fit.residuals[["u", "v"]].to_numpy(dtype=float))


def rms_coord(du, dv) -> float:
    return float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2))


def figures(run: GateRun, fit, truth, cache: dict) -> dict:
    """The gate figures of one fitted lens against one truth (memoised on the pair)."""
    key = (id(fit), id(truth))
    if key not in cache:
        z = true_zenith(fit, truth)
        field = float(np.quantile(z, FIELD_QUANTILE))
        ray = C.ray_error(fit.lens, truth, grid=GRID, field_deg=field).summary()
        bound = float(np.quantile(noise_bound_px(fit, truth, field, run.sigma), 0.95))
        r = fit.residuals
        out = {"rms": fit.fit["rms_coord"], "p95": ray["reproj_1m_field_p95_px"], "bound": bound,
               "ratio": ray["reproj_1m_field_p95_px"] / bound, "field": field}
        rho_s = getattr(truth, "rho_s", None)
        if rho_s is not None:            # the HF region: beyond the truth's rho_s
            hf = z >= float(truth.zenith(rho_s))
            out["hf"] = rms_coord(r["du"][hf].to_numpy(), r["dv"][hf].to_numpy())
        # the radial pupil coefficient: a fit without it (central, or held at zero) claims c2 = 0 exactly
        c2 = lm.to_dict(fit.lens).get("ame", {}).get("c2", 0.0)
        c2_std = fit.std.get("c2", 0.0) * run.sigma / fit.lens.fit["sigma_px"]
        c2_truth = lm.to_dict(truth).get("ame", {}).get("c2", 0.0)
        out["c2_z"] = abs(c2 - c2_truth) / c2_std if c2_std > 0 else (0.0 if c2 == c2_truth else np.inf)
        out["c2_text"] = (f"c2 {c2:.3g} +- {c2_std:.2g}" if c2_std > 0 else "c2 held at 0") + f" vs truth {c2_truth:.3g}"
        nested = fit.fit.get("nested") or {}
        out["p_nested"] = nested.get("p_value") if nested.get("available") else None
        cache[key] = out
    return cache[key]


# --- the mutations: each returns the View the gates then read -----------------------------------

def _unmutated(run: GateRun) -> View:
    return View(run.fits, run.truth, run.truth_table, run.kept)


def _central_as_ame(run: GateRun) -> View:
    return dataclasses.replace(_unmutated(run), fits={"ame": run.fits["ocam"], "ocam": run.fits["ocam"]})


def _radial_bias(run: GateRun) -> View:
    """The detector's corners moved 0.05 px away from the image centre, then fitted again."""
    if "radial_bias" not in run.mutated:
        c = run.kept.copy()
        w, h = run.truth.image_size
        du, dv = c["u"] - (w - 1) / 2, c["v"] - (h - 1) / 2
        r = np.hypot(du, dv)
        c["u"] += RADIAL_BIAS_PX * du / r
        c["v"] += RADIAL_BIAS_PX * dv / r
        cols = ["pose", "corner", "X", "Y", "Z", "u", "v"]
        fits = {m: calib.calibrate(c[cols], m, run.truth.image_size, order=ORDER) for m in ("ame", "ocam")}
        run.mutated["radial_bias"] = View(fits, run.truth, run.truth_table, c)
    return run.mutated["radial_bias"]


def _swapped_truth(run: GateRun) -> View:
    """The truth lens, and so its exact projections, swapped for one with c2 x 1.5."""
    if "truth" not in run.mutated:
        d = lm.to_dict(run.truth)
        if "ame" in d:
            d["ame"]["c2"] *= 1.5
        elif "raytable" in d:            # the tabulated radial pupil offset, the raytable's c2 t^2
            d["raytable"]["pupil_r"] = [1.5 * x for x in d["raytable"]["pupil_r"]]
        truth = lm.from_dict(d)
        t = run.truth_table.copy()
        q, ok = truth.project(board_to_camera(run.poses, t))
        t["u"], t["v"] = q[:, 0], q[:, 1]
        run.mutated["truth"] = View(run.fits, truth, t[ok].reset_index(drop=True), run.kept)
    return run.mutated["truth"]


def _no_pupil(run: GateRun) -> View:
    """AME with its pupil terms held at zero: the nested fit of the AME pipeline (fitted again)."""
    assert run.fits["ame"].nested is not None, "the AME fit has no nested no-pupil fit"
    return dataclasses.replace(_unmutated(run), fits={"ame": run.fits["ame"].nested, "ocam": run.fits["ocam"]})


MUTATIONS = {
    "none": _unmutated,
    "a: AME replaced by central": _central_as_ame,
    "b: corners +0.05 px radially": _radial_bias,
    "c: truth c2 x 1.5": _swapped_truth,
    "d: pupil terms zeroed": _no_pupil,
}


# --- the gates: (study, name, bound, check(figures, run) -> (measured text, passed)) --------------

def _detector_gate(study_name):
    return (study_name, "detector error vs its sigma_px", f"RMS against truth < {K_RESID}x sigma_px",
            lambda f, run: (f"{f['detector']:.4f} px = {f['detector'] / run.sigma:.2f}x",
                            f["detector"] < K_RESID * run.sigma))


def _pupil_gate(study_name):
    return (study_name, "AME pupil c2 vs truth", f"within {K_Z:g} std (std at sigma_px)",
            lambda f, run: (f"{f['ame']['c2_z']:.1f} std: {f['ame']['c2_text']}" if "+-" in f["ame"]["c2_text"]
                            else f["ame"]["c2_text"], f["ame"]["c2_z"] < K_Z))


GATES = [
    ("ame", "outliers", "< 2% of corners rejected",
     lambda f, run: (f"{run.summary['outliers']['rejected_fraction']:.1%}",
                     run.summary["outliers"]["rejected_fraction"] < 0.02)),
    ("ame", "detector sigma_px (cap)", f"RMS sigma_px < {SIGMA_CAP_PX} px",
     lambda f, run: (f"{run.sigma:.4f} px", run.sigma < SIGMA_CAP_PX)),
    _detector_gate("ame"),
    ("ame", "AME residual", f"< {K_RESID}x sigma_px",
     lambda f, run: (f"{f['ame']['rms']:.4f} px = {f['ame']['rms'] / run.sigma:.2f}x",
                     f["ame"]["rms"] < K_RESID * run.sigma)),
    ("ame", "AME 1 m p95 vs noise bound", f"< {K_NOISE:g}x the bound",
     lambda f, run: (f"{f['ame']['ratio']:.2f}x ({f['ame']['p95']:.4f} / {f['ame']['bound']:.4f} px)",
                     f["ame"]["ratio"] < K_NOISE)),
    ("ame", "AME 1 m p95 (cap)", f"< {REPROJ_CAP_PX} px",
     lambda f, run: (f"{f['ame']['p95']:.4f} px", f["ame"]["p95"] < REPROJ_CAP_PX)),
    _pupil_gate("ame"),
    ("central", "central 1 m p95 vs noise bound", f"< {K_NOISE:g}x the bound",
     lambda f, run: (f"{f['ocam']['ratio']:.2f}x", f["ocam"]["ratio"] < K_NOISE)),
    ("central", "AME 1 m p95 vs noise bound", f"< {K_NOISE:g}x the bound (AME nests central)",
     lambda f, run: (f"{f['ame']['ratio']:.2f}x", f["ame"]["ratio"] < K_NOISE)),
    ("central", "AME finds no pupil", f"nested F-test p >= {ALPHA:g}",
     lambda f, run: ("no pupil terms" if f["ame"]["p_nested"] is None else f"p = {f['ame']['p_nested']:.3g}",
                     f["ame"]["p_nested"] is None or f["ame"]["p_nested"] >= ALPHA)),
    _pupil_gate("central"),
    _detector_gate("strong"),
    ("strong", "HF residual central vs AME", f"central > {HF_RATIO:g}x AME",
     lambda f, run: (f"{f['ocam']['hf']:.3f} vs {f['ame']['hf']:.4f} px", f["ocam"]["hf"] > HF_RATIO * f["ame"]["hf"])),
    ("strong", "1 m p95 central vs AME", f"central > {REPROJ_RATIO:g}x AME",
     lambda f, run: (f"{f['ocam']['p95']:.3f} vs {f['ame']['p95']:.4f} px",
                     f["ocam"]["p95"] > REPROJ_RATIO * f["ame"]["p95"])),
    ("strong", "AME 1 m p95 vs noise bound", f"< {K_NOISE:g}x the bound",
     lambda f, run: (f"{f['ame']['ratio']:.2f}x", f["ame"]["ratio"] < K_NOISE)),
    _pupil_gate("strong"),
    ("wobble", "central shows the mismatch", f"1 m p95 > {K_NOISE:g}x the bound",
     lambda f, run: (f"{f['ocam']['ratio']:.1f}x", f["ocam"]["ratio"] > K_NOISE)),
    ("wobble", "AME shows the mismatch", f"1 m p95 > {K_NOISE:g}x the bound",
     lambda f, run: (f"{f['ame']['ratio']:.1f}x", f["ame"]["ratio"] > K_NOISE)),
]


def evaluate(run: GateRun, mutation: str, cache: dict):
    """[(gate name, bound, measured, passed)] of the run's gates under one mutation."""
    v = MUTATIONS[mutation](run)
    f = {m: figures(run, fit, v.truth, cache) for m, fit in v.fits.items()}
    f["detector"] = v.detector_rms
    return [(name, bound, *check(f, run)) for s, name, bound, check in GATES if s == run.name]


def assert_gates_pass(run: GateRun, cache: dict):
    rows = evaluate(run, "none", cache)
    for name, bound, measured, _ in rows:
        print(f"{run.name}: {name}: {measured} (bound {bound})")
    failed = [f"{name}: {measured} (bound {bound})" for name, bound, measured, ok in rows if not ok]
    assert not failed, "; ".join(failed)


@pytest.fixture(scope="module")
def figure_cache():
    return {}


# --- the gates on the unmutated chain ---------------------------------------------------------------

def test_gate_ame_recovers_the_ame_truth_within_detector_noise(ame_truth, figure_cache):
    assert_gates_pass(ame_truth, figure_cache)


def test_gate_on_a_central_truth_both_models_reach_the_noise_and_ame_finds_no_pupil(central_truth, figure_cache):
    assert_gates_pass(central_truth, figure_cache)


def test_gate_central_visibly_worse_than_ame_in_the_hh_field_on_pancam_strong(strong_truth, figure_cache):
    assert_gates_pass(strong_truth, figure_cache)


def test_gate_a_truth_no_model_matches_shows_errors_noise_cannot_explain(wobble_truth, figure_cache):
    """Measured 8.3x the noise bound for AME (central 286x), the bound at the detector's own sigma_px
    (0.018 px); 6.5x when the bound took the detector's error against truth (0.020 px), 2.4x with the
    cornerSubPix-only detector (0.06 px corners), whose noise let AME's pupil and HH terms absorb most of
    the ripple."""
    assert_gates_pass(wobble_truth, figure_cache)


# --- every mutation must fail a gate ---------------------------------------------------------------

def test_every_mutation_fails_a_gate(ame_truth, central_truth, strong_truth, wobble_truth, figure_cache):
    runs = [ame_truth, central_truth, strong_truth, wobble_truth]
    table = {(run.name, row[0]): {"bound": row[1], "measured": {}, "caught": []} for run in runs
             for row in evaluate(run, "none", figure_cache)}
    caught_by = {m: [] for m in MUTATIONS if m != "none"}
    for mutation in caught_by:
        for run in runs:
            for name, _, measured, ok in evaluate(run, mutation, figure_cache):
                entry = table[(run.name, name)]
                entry["measured"][mutation] = measured
                if not ok:
                    entry["caught"].append(mutation[0])
                    caught_by[mutation].append(f"{run.name}: {name}")
    lines = ["| study | gate | bound | measured | catches |", "|---|---|---|---|---|"]
    for (study_name, name), e in table.items():
        base = evaluate(next(r for r in runs if r.name == study_name), "none", figure_cache)
        measured = next(m for n, _, m, _ in base if n == name)
        lines.append(f"| {study_name} | {name} | {e['bound']} | {measured} | {', '.join(e['caught']) or '-'} |")
    lines.append("")
    for mutation, gates in caught_by.items():
        lines.append(f"mutation {mutation}: fails {len(gates)} gate(s): {'; '.join(gates) or 'NONE'}")
        for (study_name, name), e in table.items():
            lines.append(f"    {study_name}: {name}: {e['measured'][mutation]}")
    print("\n" + "\n".join(lines))
    missed = [m for m, gates in caught_by.items() if not gates]
    assert not missed, f"mutations no gate catches: {missed}"
