"""Cross-validation of a calibration without truth (issue 18): disjoint subsets of the views,
one calibration each, and their projection difference beside the difference their covariances
predict.

    cv = crossval(corners, "ocam", (W, H), folds=2, order=5, board_affine=True)
    cv.table            # one row per (distance, zenith bin): diff_p50_px, pred_p50_px, ratio_p50, ...

Views are assigned to folds in a seeded, field-balanced way: sorted by how far their corners
lie from the image centre, then each run of K neighbours dealt one to each fold in a seeded
random order, so every fold sees the centre and the rim alike. For each pair of folds (a, b)
and each distance D, calib.uncertainty.projection_difference gives the measured difference
over a pixel grid of the field both calibrated, the implied frame change fitted (a rotation for
central pairs and at infinity, a rigid transform otherwise). The prediction is the same
statistics of the predicted difference M (dp_b - dp_a) (calib.uncertainty: M at fold a's fit,
dp_f drawn from fold f's covariance), over many draws: pred_* is the mean over draws of each
statistic (its expected value: measured / predicted is 1 on average when model and noise are
right) and pred_p50_lo/hi its 5 and 95 % points, so a measured median outside [lo, hi] is a
difference that the fits' own uncertainty does not explain (a model that does not fit, or noise
that is not what was assumed). Statistics of all pairs are pooled per bin.

One cross-validation is one draw of the parameter differences, and a zenith bin's statistics
follow the few parameter combinations that move it, so one run's ratio scatters widely (the
band says how widely: typically a factor 3 between lo and hi for two folds); only the band, or
ratios pooled over repeated sets, can call a model consistent or not.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from . import CalibError, calibrate     # the public API only: calib's internals are being split
from .uncertainty import (difference_operator, fit_covariance, is_infinite, pixel_grid, projection_difference,
                          rigid_alignment)

DEFAULT_DISTANCES_MM = (1000.0, 10000.0, math.inf)
MIN_VIEWS_PER_FOLD = 3
COLUMNS = ["distance_mm", "zenith_lo_deg", "zenith_hi_deg", "n", "n_corners", "diff_p50_px", "diff_p95_px",
           "pred_p50_px", "pred_p95_px", "pred_p50_lo_px", "pred_p50_hi_px", "ratio_p50", "ratio_p95"]


def assign_folds(corners: pd.DataFrame, folds: int, image_size, seed: int = 0) -> dict:
    """pose -> fold (0..K-1): views sorted by their corners' mean distance from the image centre, each
    run of K dealt to the K folds in a seeded random order (module docstring)."""
    if not (isinstance(folds, (int, np.integer)) and folds >= 2):
        raise CalibError(f"folds must be an integer >= 2, got {folds!r}")
    w, h = image_size
    mean = corners.groupby("pose")[["u", "v"]].mean()
    r = np.hypot(mean["u"].to_numpy() - (w - 1) / 2, mean["v"].to_numpy() - (h - 1) / 2)
    poses = mean.index.to_numpy()[np.argsort(r, kind="stable")]
    if poses.size < folds * MIN_VIEWS_PER_FOLD:
        raise CalibError(f"{poses.size} views cannot make {folds} folds of at least {MIN_VIEWS_PER_FOLD} views")
    rng = np.random.default_rng(seed)
    out = {}
    for start in range(0, poses.size, folds):
        chunk = poses[start:start + folds]
        for pose, f in zip(chunk, rng.permutation(folds)[:chunk.size]):
            out[int(pose)] = int(f)
    return out


@dataclass
class PairDiff:
    """One pair of folds at one distance: the grid, its zenith (fold a's), measured and predicted-operator."""

    a: int
    b: int
    distance_mm: float
    q: np.ndarray
    zenith_deg: np.ndarray
    diff: np.ndarray            # (N, 2) measured, px
    M: np.ndarray               # (N, 2, P) aligned difference per parameter change (at fold a)
    rigid: bool


@dataclass
class CrossVal:
    table: pd.DataFrame
    fits: list
    fold_of_pose: dict
    pairs: list = field(default_factory=list)
    draws: int = 0


def _draw(cov, n, rng):
    """n draws (n, P) of N(0, cov), cov positive semi-definite (fixed parameters: zero rows)."""
    w, V = np.linalg.eigh(cov)
    return (rng.standard_normal((n, w.size)) * np.sqrt(np.maximum(w, 0.0))) @ V.T


def crossval(corners, model, image_size, *, folds=2, distances_mm=DEFAULT_DISTANCES_MM, seed=0, bin_deg=10.0,
             step=None, draws=200, **options) -> CrossVal:
    """K calibrations of `model` on disjoint view subsets and their projection differences (module docstring).

    options go to calib.calibrate (order, board_affine, ...).
    """
    size = tuple(int(x) for x in image_size)
    fold_of = assign_folds(corners, folds, size, seed)
    fits = []
    for f in range(folds):
        sub = corners[corners["pose"].map(fold_of) == f]
        try:
            fits.append(calibrate(sub, model, size, **options))
        except CalibError as exc:
            raise CalibError(f"fold {f + 1} of {folds} ({sub['pose'].nunique()} views): {exc}") from None
    covs = [fit_covariance(r) for r in fits]
    names = covs[0][1]
    if any(c[1] != names for c in covs):
        raise CalibError("the folds' fits have different parameters; cross-validation needs the same model")
    rng = np.random.default_rng(seed + 1)
    dp = [_draw(c[0], draws, rng) for c in covs]                   # (draws, P) per fold
    zmax = [float(np.nanmax(r.residuals["zenith_deg"])) for r in fits]
    zen_corners = np.concatenate([r.residuals["zenith_deg"].to_numpy() for r in fits])
    pairs, rows, done = [], [], {}
    for D in distances_mm:
        D = float(D)
        here = []
        for a, b in itertools.combinations(range(folds), 2):
            la, lb = fits[a].lens, fits[b].lens
            rigid = rigid_alignment(la, lb, D)
            key = (a, b, D if rigid else None)     # a rotation alone: the same at every distance
            if key not in done:
                q, zen = pixel_grid(la, step, min(zmax[a], zmax[b]))
                diff, _, _ = projection_difference(la, lb, q, D, rigid=rigid)
                done[key] = (q, zen, diff, difference_operator(la, names, q, D, rigid))
            q, zen, diff, M = done[key]
            here.append(PairDiff(a, b, D, q, zen, diff, M, rigid))
        pairs.extend(here)
        rows.extend(_bin_rows(here, dp, D, bin_deg, zen_corners))
    return CrossVal(pd.DataFrame(rows, columns=COLUMNS), fits, fold_of, pairs, draws)


def _predicted_norms(M, dz):
    """(draws, N) norms of M dz per draw (float32: only percentiles of them are taken)."""
    n = M.shape[0]
    d = (np.nan_to_num(M).reshape(2 * n, -1) @ dz.T).astype(np.float32).reshape(n, 2, -1)
    out = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2).T
    out[:, ~np.all(np.isfinite(M.reshape(n, -1)), axis=1)] = np.nan
    return out


def _bin_rows(pairs, dp, D, bin_deg, zen_corners):
    zen = np.concatenate([p.zenith_deg for p in pairs])
    meas = np.concatenate([np.linalg.norm(p.diff, axis=1) for p in pairs])
    # predicted difference norms, (draws, N) pooled over the pairs
    pred = np.concatenate([_predicted_norms(p.M, dp[p.b] - dp[p.a]) for p in pairs], axis=1)
    ok = np.isfinite(meas) & np.all(np.isfinite(pred), axis=0)
    edges = np.arange(0.0, float(np.max(zen[ok])) + bin_deg, bin_deg)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = ok & (zen >= lo) & (zen < hi)
        if not m.any():
            continue
        d50, d95 = np.percentile(meas[m], [50, 95])
        p50s, p95s = np.percentile(pred[:, m], [50, 95], axis=1)
        p50, p95 = float(np.mean(p50s)), float(np.mean(p95s))
        lo50, hi50 = np.percentile(p50s, [5, 95])
        nc = int(np.count_nonzero((zen_corners >= lo) & (zen_corners < hi)))
        rows.append([D, lo, hi, int(m.sum()), nc, d50, d95, p50, p95, lo50, hi50,
                     d50 / p50 if p50 > 0 else np.inf, d95 / p95 if p95 > 0 else np.inf])
    return rows


def distance_label(D) -> str:
    return "inf" if is_infinite(D) else f"{float(D) / 1000:g}m"


__all__ = ["COLUMNS", "CrossVal", "DEFAULT_DISTANCES_MM", "PairDiff", "assign_folds", "crossval", "distance_label"]
