"""Compare a calibrated lens with its known truth (SPEC 7); `hhcal compare R.toml --truth L`.

Everything here takes lens objects (any lens_models model, or anything with the same
project/unproject interface), so it is testable without a calibrator. The pieces:

- ray_error: over a dense pixel grid inside both image circles, the angle between the
  recovered and the true ray of each pixel after the best-fit rigid alignment of the two
  camera frames (mrcal's projection-difference idea), binned by true zenith; also the
  reprojection error (px) of truth points at 1 m and 10 m along the true rays, projected
  with the aligned result lens, and the ray-to-ray distance (mm).
- residual tables: du, dv, |d| against the corner's true zenith, binned, with both RMS
  conventions (SPEC 7) and the paper's Table 1 statistics; NF/HF split at the AME rho_s.
- param_errors: recovered minus truth with the calibrator's std and the z-score.
- held_out: poses re-fitted with the intrinsics fixed (calib.fit_poses), reprojection RMS.
- radial_curves, pupil_curves: zenith(rho), IFOV(rho), r_o(rho), z_o(rho) with bands.

Alignment (documented choice). The result frame maps into the truth frame by
X_truth = R X_result + t.
- "rotation" (default for two central lenses): R from the Kabsch/Wahba solution on the ray
  directions (minimises sum |R d_result - d_truth|^2, i.e. the squared angles for small
  errors), t puts the result's projection centre on the truth's.
- "rigid" (default when either lens is non-central): R, t by Gauss-Newton from the Kabsch
  start, minimising the perpendicular distance of truth points at 1 m and 10 m (along the
  true rays) from the aligned result ray of the same pixel, divided by the point's distance
  (so each term is an angle in radians and near and far points weigh alike).
- "none": identity.

Ray-to-ray distance: the distance from the true ray's origin (its entrance-pupil point)
to the aligned recovered ray; for parallel rays it is the distance between the lines.

Calibrated field. A fit knows nothing beyond the zenith its corners reach, and letting the
extrapolated rim pull the alignment would spread its error over the whole field. When the
fitted residuals are given, the alignment uses only pixels whose true zenith lies within the
calibrated field (up to the 99th percentile of the fitted corners' true zenith), and the
summary reports the statistics inside that field (*_field_*) beside the whole-circle ones.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm
from common.atomic import atomic_path
from common.errors import HhcalError
from common.jsonfile import write_json
from common.rotations import kabsch, rodrigues_to_matrix, skew

DISTANCES_MM = (1000.0, 10000.0)
DEFAULT_GRID = 128          # grid points along the longer sensor side
DEFAULT_BIN_DEG = 5.0
ALIGN_MODES = ("auto", "rotation", "rigid", "none")
FIELD_QUANTILE = 0.99       # calibrated field: this quantile of the fitted corners' true zenith


class CompareError(HhcalError):
    """Inputs that cannot be compared (different sensors, nothing in common, bad tables)."""


# --- helpers --------------------------------------------------------------------------------

def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (..., 3), accurate near 0 (atan2 of |a x b| and a.b)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def zenith_of(direction: np.ndarray) -> np.ndarray:
    return lm.point_zenith_deg(direction)


def is_central(lens) -> bool:
    return bool(getattr(lens, "central", True))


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


# --- frame alignment -------------------------------------------------------------------------

@dataclass
class Alignment:
    """X_truth = R @ X_result + t (mm); mode and the final rms of the fitted residual (rad)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mode: str = "none"
    iterations: int = 0

    @property
    def angle_deg(self) -> float:
        R = self.R
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])   # 2 sin(theta) * axis
        return float(np.degrees(np.arctan2(np.linalg.norm(axis), np.trace(R) - 1.0)))

    def apply(self, origin, direction):
        return origin @ self.R.T + self.t, direction @ self.R.T


def _line_residual(P, o, d, s):
    """Perpendicular offset of points P from lines (o, d), divided by s: (n, 3) and w = P - o."""
    w = P - o
    return (w - np.sum(w * d, -1, keepdims=True) * d) / s[:, None], w


def align_rigid(rt, rr, distances=DISTANCES_MM, R0=None, max_iter=30):
    """Gauss-Newton for (R, t) on the point-to-ray residuals described in the module doc."""
    R = kabsch(rr.direction, rt.direction) if R0 is None else R0
    t = np.mean(rt.origin, 0) - R @ np.mean(rr.origin, 0)
    s = np.concatenate([np.full(len(rt.origin), float(x)) for x in distances])
    P = np.concatenate([rt.origin + float(x) * rt.direction for x in distances])
    o_r = np.tile(rr.origin, (len(distances), 1))
    d_r = np.tile(rr.direction, (len(distances), 1))
    it = 0
    for it in range(1, max_iter + 1):
        a = o_r @ R.T
        d = d_r @ R.T
        e, w = _line_residual(P, a + t, d, s)
        dw = np.sum(d * w, -1)
        I3 = np.eye(3)
        proj = I3 - d[:, :, None] * d[:, None, :]
        # d e / d omega (left perturbation R -> exp(omega) R) and d e / d t, per point (3 x 6)
        J_w = proj @ skew(a) + dw[:, None, None] * skew(d) + d[:, :, None] * np.cross(w, d)[:, None, :]
        J = np.concatenate([J_w, -proj], axis=2) / s[:, None, None]
        A = np.einsum("nki,nkj->ij", J, J)
        g = np.einsum("nki,nk->i", J, e)
        step = -np.linalg.lstsq(A, g, rcond=None)[0]
        R = rodrigues_to_matrix(step[:3]) @ R
        t = t + step[3:]
        if np.linalg.norm(step[:3]) < 1e-13 and np.linalg.norm(step[3:]) < 1e-10:
            break
    return Alignment(R, t, "rigid", it)


def align_frames(rr, rt, mode: str, central_pair: bool) -> Alignment:
    """Best-fit frame alignment of result rays rr onto truth rays rt (see the module doc)."""
    if mode not in ALIGN_MODES:
        raise CompareError(f"unknown alignment {mode!r} (known: {', '.join(ALIGN_MODES)})")
    if mode == "auto":
        mode = "rotation" if central_pair else "rigid"
    if mode == "none":
        return Alignment()
    if mode == "rotation":
        R = kabsch(rr.direction, rt.direction)
        t = np.mean(rt.origin, 0) - R @ np.mean(rr.origin, 0)
        return Alignment(R, t, "rotation", 1)
    return align_rigid(rt, rr)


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
    central_pair = is_central(result) and is_central(truth)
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


def split_zenith(lens, truth=None) -> float | None:
    """Zenith (deg) of the NF/HF boundary: the AME rho_s of the lens, else of the truth."""
    for m in (lens, truth):
        if m is not None and getattr(m, "rho_s", None) is not None:
            return float(m.zenith(m.rho_s))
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


def param_errors(result, truth) -> pd.DataFrame | None:
    """Recovered minus truth per parameter, the calibrator's std and z = error / std.

    Only for same-family pairs (same model and parameter names); None otherwise. A
    parameter the calibrator held fixed (no std, e.g. the gauge z_a) gets NaN std and z.
    ocam / ame truths are first expressed in the calibrators' affine gauge (e = 0,
    calib.gauge): images fix only two of c, d, e, so the raw truth is not comparable.
    """
    if result.model_name != truth.model_name or tuple(result.param_names) != tuple(truth.param_names):
        return None
    if truth.model_name in ("ocam", "ame") and result.affine[2] == 0.0:
        from calib.gauge import gauge_fixed

        truth = gauge_fixed(truth)
    std = fit_std(result)
    df = pd.DataFrame({"param": list(result.param_names), "truth": truth.params, "recovered": result.params})
    df["error"] = df.recovered - df.truth
    df["std"] = [float(std[p]) if p in std else np.nan for p in df.param]
    with np.errstate(divide="ignore", invalid="ignore"):
        df["z"] = np.where(df["std"] > 0, df.error / df["std"], np.nan)
    if getattr(result, "rho_s", None) is not None:
        s_rho = float(std["rho_s"]) if "rho_s" in std else np.nan
        err = result.rho_s - truth.rho_s
        extra = {"param": "rho_s", "truth": truth.rho_s, "recovered": result.rho_s, "error": err,
                 "std": s_rho, "z": err / s_rho if s_rho > 0 else np.nan}
        df = pd.concat([df, pd.DataFrame([extra])], ignore_index=True)
    return df


# --- held-out poses ----------------------------------------------------------------------------

def held_out(result, corners: pd.DataFrame) -> dict:
    """Poses of held-out corners re-fitted with the intrinsics fixed; reprojection statistics."""
    from calib import fit_poses

    _, res = fit_poses(result, corners)
    out = residual_stats(res["du"], res["dv"])
    out["n_poses"] = int(res["pose"].nunique()) if "pose" in res.columns else 0
    return out


# --- radial curves ---------------------------------------------------------------------------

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


def pupil_curves(result, truth=None, n: int = 200, k_sigma: float = 2.0) -> pd.DataFrame | None:
    """r_o(rho), z_o(rho) - z_o(0) of an AME result with a +-k_sigma band, beside the truth's.

    With t = max(rho - rho_s, 0): r_o = c2 t^2 and z_o - z_a = b2 t^2, so the propagated
    standard deviations are t^2 std(c2) and t^2 std(b2). rho_s is a fixed hyperparameter of
    the fit (not estimated) and z_a is the gauge held at 0, so neither adds to the band;
    z_o is shown relative to its on-axis value for the same reason.
    """
    if getattr(result, "rho_s", None) is None:
        return None
    std = fit_std(result)
    rho = np.linspace(0.0, result.rho_max, n)
    ro, zo, _, _ = result.meridian(rho)
    t2 = np.maximum(rho - result.rho_s, 0.0) ** 2
    s_c2, s_b2 = float(std.get("c2", np.nan)), float(std.get("b2", np.nan))
    df = pd.DataFrame({"rho_px": rho, "r_o_mm": ro, "z_o_mm": zo - zo[0],
                       "r_o_std_mm": t2 * s_c2, "z_o_std_mm": t2 * s_b2})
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


# --- one result against its truth -----------------------------------------------------------

@dataclass
class Comparison:
    """All compare pieces of one result (the report assembles several of these)."""

    label: str
    lens: object
    truth: object
    ray: RayError
    residuals: pd.DataFrame | None = None       # with zenith_true and norm
    residual_bins: pd.DataFrame | None = None
    regions: pd.DataFrame | None = None
    params: pd.DataFrame | None = None
    held_out: dict | None = None
    split_deg: float | None = None
    stats: dict = field(default_factory=dict)

    def region_dict(self) -> dict:
        """{"NF": {n, rms_coord, rms_point, mean_norm}, "HF": ..., "all": ...}"""
        keys = ("n", "rms_coord", "rms_point", "mean_norm")
        return {r["region"]: {k: r[k] for k in keys} for r in self.regions.to_dict(orient="records")}

    def summary(self) -> dict:
        out = {"model": self.lens.model_name, "ray_error": self.ray.summary()}
        if self.stats:
            out["residuals"] = self.stats
        if self.regions is not None:
            out["regions"] = self.region_dict()
            out["split_zenith_deg"] = self.split_deg
        if self.held_out is not None:
            out["held_out"] = self.held_out
        if self.params is not None:
            out["params"] = {r.param: {"truth": r.truth, "recovered": r.recovered, "error": r.error, "std": r.std,
                                       "z": r.z} for r in self.params.itertuples()}
        return out


def compare(lens, truth, residuals: pd.DataFrame | None = None, held_out_corners: pd.DataFrame | None = None,
            label: str = "result", grid: int = DEFAULT_GRID, align: str = "auto", bin_deg: float = DEFAULT_BIN_DEG,
            split_deg: float | None = None) -> Comparison:
    """Every SPEC 7 comparison of one calibrated lens with its truth."""
    field = None
    if residuals is not None:
        resid = with_true_zenith(residuals, truth)
        field = float(resid["zenith_true"].quantile(FIELD_QUANTILE)) if len(resid) else None
    c = Comparison(label, lens, truth, ray_error(lens, truth, grid=grid, align=align, bin_deg=bin_deg,
                                                 field_deg=field))
    c.split_deg = split_deg if split_deg is not None else split_zenith(lens, truth)
    if residuals is not None:
        c.residuals = resid
        c.residual_bins = residuals_vs_zenith(c.residuals, bin_deg)
        c.stats = residual_stats(c.residuals["du"], c.residuals["dv"])
        if c.split_deg is not None:
            c.regions = region_stats(c.residuals, c.split_deg)
    c.params = param_errors(lens, truth)
    if held_out_corners is not None:
        c.held_out = held_out(lens, held_out_corners)
    return c


# --- files -----------------------------------------------------------------------------------

def write_csv(df: pd.DataFrame, path) -> None:
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.10g")


def write_tables(c: Comparison, out_dir) -> list[Path]:
    """The CSV tables and compare.json of one comparison, named <label>_*.csv in out_dir."""
    out = Path(out_dir)
    tables = {"ray_error_bins": c.ray.bins, "residuals_vs_zenith": c.residual_bins, "regions": c.regions,
              "params": c.params, "radial_curves": radial_curves({"truth": c.truth, c.label: c.lens}),
              "pupil": pupil_curves(c.lens, c.truth)}
    files = []
    for name, df in tables.items():
        if df is not None:
            files.append(out / f"{c.label}_{name}.csv")
            write_csv(df, files[-1])
    files.append(out / f"{c.label}_compare.json")
    write_json(c.summary(), files[-1])
    return files


def write_figures(c: Comparison, out_dir) -> list[Path]:
    """The figures of one comparison, named <label>_*.png in out_dir."""
    from . import plots

    p = lambda name: Path(out_dir) / f"{c.label}_{name}.png"  # noqa: E731
    files = plots.error_map(c.ray, p("ray_error_map"), title=f"{c.label}: ray angular error")
    files += plots.ray_error_vs_zenith({c.label: c.ray.bins}, p("ray_error_vs_zenith"), c.split_deg)
    files += plots.reprojection_error({c.label: c.ray.bins}, p("reproj_error_vs_zenith"), c.split_deg)
    if c.residuals is not None:
        files += plots.residuals_vs_zenith({c.label: c.residuals}, p("residuals_vs_zenith"), c.split_deg)
        files += plots.residuals_on_sensor({c.label: c.residuals}, c.truth.image_size, p("residuals_sensor"))
    files += plots.radial_curves(radial_curves({"truth": c.truth, c.label: c.lens}), p("radial_curves"))
    pupil = pupil_curves(c.lens, c.truth)
    if pupil is not None:
        files += plots.pupil_curves({c.label: pupil}, p("pupil"), title=f"{c.label}: pupil shift")
    return files


def write_comparison(c: Comparison, out_dir) -> list[Path]:
    """Tables and figures of one comparison (what `hhcal compare` writes)."""
    return write_tables(c, out_dir) + write_figures(c, out_dir)


def load_result(path):
    """(lens, poses, residuals) of a calibration result file, via calib.read_result."""
    from calib import read_result

    return read_result(path)


def resolve_truth(spec, like=None):
    """A truth lens from a path or built-in name (name@scale); a lens object passes through."""
    return lm.resolve(spec) if isinstance(spec, (str, Path)) else spec


# --- command line ----------------------------------------------------------------------------

def add_arguments(p):
    p.add_argument("result", help="calibration result (lens file with [fit], poses and residuals beside it)")
    p.add_argument("--truth", required=True, help="truth lens file or built-in name (name@scale)")
    p.add_argument("--out", help="output folder (default: <result stem>.compare beside the result)")
    p.add_argument("--held-out", help="corners table of held-out poses (intrinsics fixed, poses re-fitted)")
    p.add_argument("--grid", type=int, default=DEFAULT_GRID, help=f"grid points along the longer side ({DEFAULT_GRID})")
    p.add_argument("--align", choices=ALIGN_MODES, default="auto", help="frame alignment (default auto)")
    p.add_argument("--label", help="name used in file names (default: the result's model)")


def run(args) -> int:
    truth = resolve_truth(args.truth)
    lens, _, residuals = load_result(args.result)
    held = None
    if args.held_out:
        from common.tables import read_corners

        held = read_corners(args.held_out)
    check_same_sensor(lens, truth)
    out = Path(args.out) if args.out else Path(args.result).with_suffix(".compare")
    label = args.label or lens.model_name
    print(f"compare {args.result} against {args.truth} ...", file=sys.stderr)
    c = compare(lens, truth, residuals, held, label=label, grid=args.grid, align=args.align)
    files = write_comparison(c, out)
    s = c.ray.summary()
    line = (f"{label}: ray error p50 {s['angle_p50_deg']:.4g} deg, p95 {s['angle_p95_deg']:.4g} deg, "
            f"max {s['angle_max_deg']:.4g} deg; 1 m reprojection p95 {s['reproj_1m_p95_px']:.4g} px")
    if c.stats:
        line += f"; residual rms {c.stats['rms_coord']:.4g} px per coordinate ({c.stats['rms_point']:.4g} per point)"
    print(line)
    print(f"wrote {len(files)} files to {out}")
    return 0
