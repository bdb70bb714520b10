"""The statistics of a calibrated lens against its truth (SPEC 7), on lens objects only.

Everything takes lens objects (any lens_models model, or anything with the same project /
unproject interface), so it is testable without a calibrator.

- ray_error: over a dense pixel grid inside both image circles, the angle between the
  recovered and the true ray of each pixel after the best-fit alignment of the two camera
  frames (reports.align; mrcal's projection-difference idea), binned by true zenith; also the
  reprojection error (px) of truth points at 1 m and 10 m along the true rays, projected with
  the aligned result lens, and the ray-to-ray distance (mm): the distance from the true ray's
  origin (its entrance-pupil point) to the aligned recovered ray (for parallel rays, the
  distance between the lines).
- residual tables: du, dv, |d| against the corner's true zenith, binned, with both RMS
  conventions (SPEC 7) and the paper's Table 1 statistics; NF/HF split at the model's
  field_split_deg() (AME: the zenith at rho_s).
- param_errors: recovered minus truth with the calibrator's std and the z-score.
- held_out: poses re-fitted with the intrinsics fixed (calib.fit_poses), reprojection RMS.
- radial_curves, pupil_curves: zenith(rho), IFOV(rho), r_o(rho), z_o(rho) with bands.

Calibrated field. A fit knows nothing beyond the zenith its corners reach, and letting the
extrapolated rim pull the alignment would spread its error over the whole field. When the
fitted residuals are given, the alignment uses only pixels whose true zenith lies within the
calibrated field (up to the 99th percentile of the fitted corners' true zenith), and the
summary reports the statistics inside that field (*_field_*) beside the whole-circle ones.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

import lens_models as lm

from . import CompareError
from .align import DISTANCES_MM, Alignment, align_frames

DEFAULT_GRID = 128          # grid points along the longer sensor side
DEFAULT_BIN_DEG = 5.0
FIELD_QUANTILE = 0.99       # calibrated field: this quantile of the fitted corners' true zenith


# --- helpers --------------------------------------------------------------------------------

def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (..., 3), accurate near 0 (atan2 of |a x b| and a.b)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def zenith_of(direction: np.ndarray) -> np.ndarray:
    return lm.point_zenith_deg(direction)


def check_same_sensor(result, truth) -> None:
    if tuple(result.image_size) != tuple(truth.image_size):
        raise CompareError(f"result lens is {result.image_size[0]}x{result.image_size[1]} px but the truth is "
                           f"{truth.image_size[0]}x{truth.image_size[1]} px: compare a result with the truth of its own "
                           "sensor (scale the truth, e.g. pancam_like@0.25)")


def zenith_bins(zenith_deg: np.ndarray, bin_deg: float = DEFAULT_BIN_DEG):
    """Bin index and the bin edges covering 0..max(zenith)."""
    top = max(float(np.nanmax(zenith_deg)) if zenith_deg.size else 0.0, bin_deg)
    edges = np.arange(0.0, np.ceil(top / bin_deg) * bin_deg + 0.5 * bin_deg, bin_deg)
    idx = np.clip(np.digitize(zenith_deg, edges) - 1, 0, len(edges) - 2)
    return idx, edges


def _binned(df: pd.DataFrame, zcol: str, metrics: list[str], bin_deg: float) -> pd.DataFrame:
    """Per zenith bin: count and p50 / p95 / max of each metric column."""
    idx, edges = zenith_bins(df[zcol].to_numpy(), bin_deg)
    g = df.assign(_bin=idx).groupby("_bin")
    out = pd.DataFrame({"zenith_lo": edges[:-1], "zenith_hi": edges[1:]})
    out["zenith_mid"] = 0.5 * (out.zenith_lo + out.zenith_hi)
    out["n"] = g.size().reindex(range(len(out)), fill_value=0).to_numpy()
    for m in metrics:
        out[f"{m}_p50"] = g[m].quantile(0.5).reindex(range(len(out))).to_numpy()
        out[f"{m}_p95"] = g[m].quantile(0.95).reindex(range(len(out))).to_numpy()
        out[f"{m}_max"] = g[m].max().reindex(range(len(out))).to_numpy()
    return out[out.n > 0].reset_index(drop=True)


# --- ray error -------------------------------------------------------------------------------

@dataclass
class RayError:
    """Per-pixel table, per-zenith-bin table, the alignment, and the grid for the error map."""

    pixels: pd.DataFrame
    bins: pd.DataFrame
    alignment: Alignment
    grid_u: np.ndarray
    grid_v: np.ndarray
    angle_map: np.ndarray       # (nv, nu) degrees, NaN outside both image circles
    central_pair: bool
    field_deg: float | None = None   # calibrated field (true zenith) the alignment was fitted in

    def summary(self) -> dict:
        px = self.pixels
        out = {"n_pixels": int(len(px)), "alignment": self.alignment.mode,
               "alignment_rotation_deg": self.alignment.angle_deg,
               "alignment_translation_mm": self.alignment.t.tolist(), "central_pair": self.central_pair}
        out["field_deg"] = self.field_deg
        for m, unit in (("angle", "deg"), ("reproj_1m", "px"), ("reproj_10m", "px"), ("ray_dist", "mm")):
            for tag, rows in (("", px), ("field_", px[px["in_field"]])):
                col = rows[f"{m}_{unit}"]
                out[f"{m}_{tag}p50_{unit}"] = float(col.quantile(0.5))
                out[f"{m}_{tag}p95_{unit}"] = float(col.quantile(0.95))
                out[f"{m}_{tag}max_{unit}"] = float(col.max())
        for m in ("reproj_1m", "reproj_10m"):   # truth points the result cannot project (outside its circle)
            out[f"{m}_invalid"] = int(px[f"{m}_px"].isna().sum())
        return out


def pixel_grid(truth, result, n: int = DEFAULT_GRID):
    """A regular grid of pixel centres over the sensor (n points along the longer side)."""
    if n < 2:
        raise CompareError(f"grid needs at least 2 points per side, got {n}")
    w, h = truth.image_size
    step = (max(w, h) - 1) / (n - 1)
    gu = np.arange(0.0, w - 1 + 1e-9, step)
    gv = np.arange(0.0, h - 1 + 1e-9, step)
    uu, vv = np.meshgrid(gu, gv)
    return gu, gv, np.stack([uu, vv], -1)


def ray_error(result, truth, grid: int = DEFAULT_GRID, align: str = "auto", bin_deg: float = DEFAULT_BIN_DEG,
              distances=DISTANCES_MM, field_deg: float | None = None) -> RayError:
    """Ray angular error, 1 m / 10 m reprojection error and ray distance of result vs truth.

    field_deg: the calibrated field (true zenith, deg); the alignment is fitted inside it.
    """
    check_same_sensor(result, truth)
    gu, gv, q = pixel_grid(truth, result, grid)
    flat = q.reshape(-1, 2)
    rt_all, rr_all = truth.unproject(flat), result.unproject(flat)
    ok = rt_all.valid & rr_all.valid
    ok &= np.all(np.isfinite(rt_all.direction), -1) & np.all(np.isfinite(rr_all.direction), -1)
    if ok.sum() < 10:
        raise CompareError("the result's and the truth's image circles share fewer than 10 grid pixels")
    sel = lambda r, m: lm.Rays(r.origin[m], r.direction[m], r.valid[m])  # noqa: E731
    rt, rr = sel(rt_all, ok), sel(rr_all, ok)
    central_pair = bool(result.central and truth.central)
    in_field = np.ones(len(rt.origin), bool) if field_deg is None else zenith_of(rt.direction) <= field_deg
    if in_field.sum() < 10:
        raise CompareError(f"fewer than 10 grid pixels inside the calibrated field ({field_deg:.1f} deg)")
    al = align_frames(sel(rr, in_field), sel(rt, in_field), align, central_pair)
    o_a, d_a = al.apply(rr.origin, rr.direction)
    px = pd.DataFrame({"u": flat[ok, 0], "v": flat[ok, 1], "zenith_deg": zenith_of(rt.direction),
                       "in_field": in_field})
    px["angle_deg"] = angle_deg(d_a, rt.direction)
    for dist, name in zip(distances, ("reproj_1m_px", "reproj_10m_px")):
        P = rt.point_at(np.full(len(px), float(dist)))
        q_r, valid = result.project((P - al.t) @ al.R)       # R^T (P - t), row-vector form
        err = np.linalg.norm(q_r - flat[ok], axis=-1)
        px[name] = np.where(valid, err, np.nan)
    w = rt.origin - o_a
    px["ray_dist_mm"] = np.linalg.norm(w - np.sum(w * d_a, -1, keepdims=True) * d_a, axis=-1)
    amap = np.full(flat.shape[0], np.nan)
    amap[ok] = px["angle_deg"].to_numpy()
    bins = _binned(px, "zenith_deg", ["angle_deg", "reproj_1m_px", "reproj_10m_px", "ray_dist_mm"], bin_deg)
    return RayError(px, bins, al, gu, gv, amap.reshape(q.shape[:2]), central_pair, field_deg)


# --- residuals -------------------------------------------------------------------------------

def residual_stats(du, dv) -> dict:
    """Both RMS conventions (SPEC 7) and the paper's Table 1 statistics of a residual set.

    mean_norm: mean of |d| (the paper's "Average [px]", OCamCalib's average error);
    sd_x, sd_y: sample standard deviations (ddof = 1) of du and dv (the paper's SD x, SD y);
    rms_coord = sqrt(mean(du^2 + dv^2) / 2); rms_point = sqrt(mean(du^2 + dv^2)) (OpenCV).
    """
    du, dv = np.asarray(du, dtype=float), np.asarray(dv, dtype=float)
    n = du.size
    sq = du * du + dv * dv
    nan = float("nan")
    return {"n": int(n),
            "rms_coord": float(np.sqrt(np.mean(sq) / 2)) if n else nan,
            "rms_point": float(np.sqrt(np.mean(sq))) if n else nan,
            "mean_norm": float(np.mean(np.sqrt(sq))) if n else nan,
            "sd_x": float(np.std(du, ddof=1)) if n > 1 else nan,
            "sd_y": float(np.std(dv, ddof=1)) if n > 1 else nan,
            "mean_du": float(np.mean(du)) if n else nan,
            "mean_dv": float(np.mean(dv)) if n else nan,
            "max_norm": float(np.max(np.sqrt(sq))) if n else nan}


def with_true_zenith(residuals: pd.DataFrame, truth=None) -> pd.DataFrame:
    """Residual table with `zenith_true` (the truth's chief-ray zenith at the observed pixel)
    and `norm` = |d|. Without a truth, the table's own zenith_deg (under the fitted model) is used."""
    missing = [c for c in ("u", "v", "du", "dv") if c not in residuals.columns]
    if missing:
        raise CompareError(f"residuals table lacks column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    df = residuals.copy()
    if truth is not None:
        df["zenith_true"] = truth.zenith_deg_of_pixel(df[["u", "v"]].to_numpy(dtype=float))
    elif "zenith_deg" in df.columns:
        df["zenith_true"] = df["zenith_deg"]
    else:
        raise CompareError("residuals table has no zenith_deg and no truth lens was given")
    df["norm"] = np.hypot(df["du"], df["dv"])
    return df


def residuals_vs_zenith(residuals: pd.DataFrame, bin_deg: float = DEFAULT_BIN_DEG) -> pd.DataFrame:
    """Per true-zenith bin: residual_stats of the corners in it (table from with_true_zenith)."""
    idx, edges = zenith_bins(residuals["zenith_true"].to_numpy(), bin_deg)
    rows = []
    for b in np.unique(idx):
        r = residuals[idx == b]
        rows.append({"zenith_lo": edges[b], "zenith_hi": edges[b + 1], "zenith_mid": 0.5 * (edges[b] + edges[b + 1]),
                     **residual_stats(r["du"], r["dv"])})
    return pd.DataFrame(rows)


def split_zenith(*lenses) -> float | None:
    """Zenith (deg) of the NF/HF boundary: the first lens's field split that has one (None: single region)."""
    for m in lenses:
        if m is not None:
            split = m.field_split_deg()
            if split is not None:
                return float(split)
    return None


def region_stats(residuals: pd.DataFrame, split_deg: float) -> pd.DataFrame:
    """residual_stats for NF (true zenith < split_deg), HF (>= split_deg) and all corners."""
    z = residuals["zenith_true"].to_numpy()
    rows = []
    for region, m in (("NF", z < split_deg), ("HF", z >= split_deg), ("all", np.ones(z.shape, bool))):
        rows.append({"region": region, "split_zenith_deg": split_deg,
                     **residual_stats(residuals["du"][m], residuals["dv"][m])})
    return pd.DataFrame(rows)


# --- parameters ------------------------------------------------------------------------------

def fit_std(lens) -> dict:
    fit = getattr(lens, "fit", None) or {}
    return dict(fit.get("std", {}) or {})


def _in_calibrators_gauge(result) -> bool:
    """The result sits in the calibrators' affine gauge: its gauge-fixed affine slots are 0."""
    aff = result.param_groups().get("affine")
    if aff is None:
        return False
    fixed = result.fixed_mask()[aff]
    return bool(fixed.any() and np.all(result.params[aff][fixed] == 0.0))


def param_errors(result, truth) -> pd.DataFrame | None:
    """Recovered minus truth per parameter, the calibrator's std and z = error / std.

    Only for same-family pairs (same model and parameter names); None otherwise. A
    parameter the calibrator held fixed (no std, e.g. the gauge z_a) gets NaN std and z.
    A result in the calibrators' affine gauge (e = 0, calib.gauge) is compared with the truth
    expressed in that gauge: images fix only two of c, d, e, so the raw truth is not
    comparable. The model's configuration values (model.config(), e.g. AME's rho_s, chosen
    by the calibrator's search) follow as rows of their own.
    """
    if result.model_name != truth.model_name or tuple(result.param_names) != tuple(truth.param_names):
        return None
    if _in_calibrators_gauge(result):
        from calib.gauge import gauge_fixed

        truth = gauge_fixed(truth)
    std = fit_std(result)
    df = pd.DataFrame({"param": list(result.param_names), "truth": truth.params, "recovered": result.params})
    df["error"] = df.recovered - df.truth
    df["std"] = [float(std[p]) if p in std else np.nan for p in df.param]
    with np.errstate(divide="ignore", invalid="ignore"):
        df["z"] = np.where(df["std"] > 0, df.error / df["std"], np.nan)
    truth_cfg = truth.config()
    extra = []
    for name, value in result.config().items():
        s = float(std[name]) if name in std else np.nan
        err = value - truth_cfg[name]
        extra.append({"param": name, "truth": truth_cfg[name], "recovered": value, "error": err,
                      "std": s, "z": err / s if s > 0 else np.nan})
    if extra:
        df = pd.concat([df, pd.DataFrame(extra)], ignore_index=True)
    return df


def held_out(result, corners: pd.DataFrame) -> dict:
    """Poses of held-out corners re-fitted with the intrinsics fixed; reprojection statistics."""
    from calib import fit_poses

    _, res = fit_poses(result, corners)
    out = residual_stats(res["du"], res["dv"])
    out["n_poses"] = int(res["pose"].nunique()) if "pose" in res.columns else 0
    return out


# --- curves ----------------------------------------------------------------------------------

def radial_curves(lenses: dict, n: int = 400) -> pd.DataFrame:
    """zenith(rho) (deg) and IFOV(rho) (deg/px) of each radial lens, on a common rho axis.

    Each curve stops (NaN) beyond its own lens's image circle.
    """
    radial = {k: m for k, m in lenses.items() if hasattr(m, "zenith") and hasattr(m, "rho_max")}
    if not radial:
        return pd.DataFrame({"rho_px": []})
    rho = np.linspace(0.0, max(m.rho_max for m in radial.values()), n)
    out = {"rho_px": rho}
    for k, m in radial.items():
        inside = rho <= m.rho_max
        r = np.where(inside, rho, 0.0)
        out[f"{k}_zenith_deg"] = np.where(inside, m.zenith(r), np.nan)
        out[f"{k}_ifov_deg_px"] = np.where(inside, m.ifov(r), np.nan)
    return pd.DataFrame(out)


def _pupil_std(result, rho, std) -> tuple[np.ndarray, np.ndarray]:
    """std of r_o(rho) and z_o(rho) from the calibrator's std of each pupil parameter.

    r_o and z_o are linear in the pupil parameters (AME: r_o = c2 t^2, z_o - z_a = b2 t^2,
    t = max(rho - rho_s, 0)), so a step of one std gives each parameter's term exactly; the
    terms add in quadrature (AME: r_o depends on c2 alone and z_o on b2 alone, so this is
    t^2 std(c2) and t^2 std(b2)). A parameter without a std gives NaN.
    """
    group = result.param_groups()["pupil"]
    ro0, zo0, _, _ = result.meridian(rho)
    var_r, var_z = np.zeros_like(rho), np.zeros_like(rho)
    for i in range(group.start, group.stop):
        s = float(std.get(result.param_names[i], np.nan))
        if s == 0.0:
            continue
        known = np.isfinite(s) and s > 0
        p = result.params.copy()
        p[i] += s if known else 1e-6 * max(abs(p[i]), 1.0)   # unknown std: only where the term is nonzero
        ro, zo, _, _ = result.with_params(p).meridian(rho)
        for var, d in ((var_r, ro - ro0), (var_z, zo - zo0)):
            var += d ** 2 if known else np.where(d != 0, np.nan, 0.0)
    return np.sqrt(var_r), np.sqrt(var_z)


def pupil_curves(result, truth=None, n: int = 200, k_sigma: float = 2.0) -> pd.DataFrame | None:
    """r_o(rho), z_o(rho) - z_o(0) of a result with pupil terms, with a +-k_sigma band, beside the truth's.

    The band propagates the calibrator's std of the pupil parameters (model.param_groups()
    ["pupil"]); the model's configuration values (model.config(), AME's rho_s) are chosen by
    the calibrator's search and z_a is the gauge held at 0, so neither adds to the band;
    z_o is shown relative to its on-axis value for the same reason.
    """
    if not result.has_pupil:
        return None
    rho = np.linspace(0.0, result.rho_max, n)
    ro, zo, _, _ = result.meridian(rho)
    s_ro, s_zo = _pupil_std(result, rho, fit_std(result))
    df = pd.DataFrame({"rho_px": rho, "r_o_mm": ro, "z_o_mm": zo - zo[0], "r_o_std_mm": s_ro, "z_o_std_mm": s_zo})
    for c in ("r_o", "z_o"):
        df[f"{c}_lo_mm"] = df[f"{c}_mm"] - k_sigma * df[f"{c}_std_mm"]
        df[f"{c}_hi_mm"] = df[f"{c}_mm"] + k_sigma * df[f"{c}_std_mm"]
    df.attrs["k_sigma"] = k_sigma
    if truth is not None and hasattr(truth, "meridian"):
        inside = rho <= truth.rho_max
        tro, tzo, _, _ = truth.meridian(np.where(inside, rho, 0.0))
        tz0 = truth.meridian(np.zeros(1))[1][0]
        df["truth_r_o_mm"] = np.where(inside, tro, np.nan)
        df["truth_z_o_mm"] = np.where(inside, tzo - tz0, np.nan)
    return df
