"""The report for a real image set, which has no truth (issue 18).

    write_report(result, corners, out_dir, crossval=cv, image=path)

What it holds, each as a CSV beside its figure:
- residuals against zenith (binned RMS per coordinate) and over the sensor, per-view residuals;
- the model-adequacy verdict (calib.pupil.fit_limit): the residual RMS per coordinate against
  twice the median sigma_px the detector reported for the corners the fit used (when it wrote one): a
  model that fits leaves residuals of the detector's size, a misfit leaves more;
- the cross-validation (calib.crossval): measured difference of fold fits against the
  difference their covariances predict, per zenith bin;
- the projection uncertainty maps (calib.uncertainty) at 1 m and at infinity;
- one image remapped with the fitted model to an equirectangular panorama (longitude about the
  image's vertical axis, so lines parallel to it stay straight and vertical) and to a perspective
  view centred on one board, where every straight line of the board must come out straight; the
  straightness of the board's rows and columns there is measured from the corners.
The same figure writers serve `hhcal crossval`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from calib.crossval import distance_label  # noqa: E402
from calib.pupil import fit_limit  # noqa: E402
from calib.uncertainty import FAR_MM, projection_uncertainty  # noqa: E402
from common.atomic import atomic_path, atomic_write_text  # noqa: E402
from common.errors import HhcalError  # noqa: E402
from common.tables import write_table  # noqa: E402

DPI = 110
UNCERTAINTY_DISTANCES_MM = (1000.0, math.inf)


def _save(fig, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
    plt.close(fig)
    return path


def _csv(df, path) -> Path:
    write_table(df, path)
    return Path(path)


def _raster(q, values, size):
    """Values on pixel_grid's regular grid as an image (NaN where no grid point), and its extent."""
    us, vs = np.unique(q[:, 0]), np.unique(q[:, 1])
    step = float(np.min(np.diff(us))) if us.size > 1 else 1.0
    u0, v0 = us.min(), vs.min()
    nu, nv = int(round((us.max() - u0) / step)) + 1, int(round((vs.max() - v0) / step)) + 1
    img = np.full((nv, nu), np.nan)
    img[np.rint((q[:, 1] - v0) / step).astype(int), np.rint((q[:, 0] - u0) / step).astype(int)] = values
    h = step / 2
    return img, (u0 - h, u0 + (nu - 1) * step + h, v0 + (nv - 1) * step + h, v0 - h)


def _heatmap(q, values, size, title, label, path, vmax=None) -> Path:
    img, ext = _raster(q, values, size)
    w, h = size
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w + 0.6))
    vmax = float(np.nanpercentile(values, 99)) if vmax is None else vmax
    im = ax.imshow(img, extent=ext, origin="upper", cmap="viridis", vmin=0.0, vmax=vmax if vmax > 0 else None)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label=label, shrink=0.8)
    return _save(fig, path)


# --- cross-validation -------------------------------------------------------------------------

def write_crossval(cv, out_dir, title="") -> list[Path]:
    """crossval.csv, one difference map per distinct alignment, the plot against zenith."""
    out = Path(out_dir)
    files = [_csv(cv.table, out / "crossval.csv")]
    seen = set()
    for p in cv.pairs:
        if (p.a, p.b) != (cv.pairs[0].a, cv.pairs[0].b):
            continue
        key = p.distance_mm if p.rigid else None
        if key in seen:
            continue
        seen.add(key)
        lab = distance_label(p.distance_mm) if p.rigid else "rotation"
        d = np.linalg.norm(p.diff, axis=1)
        what = f"at {distance_label(p.distance_mm)} (rigid frame change)" if p.rigid else "(rotation fitted: any distance)"
        files.append(_heatmap(p.q, d, cv.fits[p.a].lens.image_size,
                              f"{title} fold {p.a + 1} vs {p.b + 1}: projection difference {what}",
                              "|difference| (px)", out / f"crossval_map_{lab}.png"))
    table = cv.table
    if not any(p.rigid for p in cv.pairs):       # a rotation alone: every distance gives the same curve
        table = table[table["distance_mm"] == table["distance_mm"].iloc[-1]]
    files.append(plot_crossval_zenith(table, out / "crossval_vs_zenith.png", title))
    return files


def plot_crossval_zenith(table, path, title="") -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    for i, (D, t) in enumerate(table.groupby("distance_mm", sort=False)):
        mid = 0.5 * (t["zenith_lo_deg"] + t["zenith_hi_deg"])
        c = f"C{i}"
        lab = distance_label(D)
        ax.plot(mid, t["diff_p50_px"], "o-", color=c, label=f"measured p50, {lab}")
        ax.plot(mid, t["diff_p95_px"], "o:", color=c, ms=3, label=f"measured p95, {lab}")
        ax.plot(mid, t["pred_p50_px"], "s--", color=c, mfc="none", label=f"predicted p50, {lab}")
        ax.fill_between(mid, t["pred_p50_lo_px"], t["pred_p50_hi_px"], color=c, alpha=0.15)
    ax.set_xlabel("zenith (deg)")
    ax.set_ylabel("projection difference between folds (px)")
    ax.set_yscale("log")
    ax.set_title((title + ": " if title else "") + "cross-validation (band: 5-95 % of the predicted median)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def crossval_verdict(table) -> dict:
    """Per distance: the bins whose measured median lies above the predicted band's 95 % point."""
    out = {}
    for D, t in table.groupby("distance_mm", sort=False):
        t = t[t["n_corners"] > 0]
        above = t[t["diff_p50_px"] > t["pred_p50_hi_px"]]
        out[distance_label(D)] = {
            "bins": int(len(t)), "bins_above_band": int(len(above)),
            "ratio_p50_median": float(np.median(t["ratio_p50"])) if len(t) else float("nan"),
            "ratio_p50_max": float(np.max(t["ratio_p50"])) if len(t) else float("nan"),
            "consistent": bool(len(above) == 0)}
    return out


# --- uncertainty ------------------------------------------------------------------------------

def write_uncertainty(result, out_dir, distances_mm=UNCERTAINTY_DISTANCES_MM, step=None) -> tuple[list[Path], dict]:
    """uncertainty_<D>.csv and .png per distance; returns (files, summary per distance)."""
    out = Path(out_dir)
    files, summary = [], {}
    for D in distances_mm:
        lab = distance_label(D)
        u = projection_uncertainty(result, D, step=step)
        files.append(_csv(u, out / f"uncertainty_{lab}.csv"))
        files.append(_heatmap(u[["u", "v"]].to_numpy(), u["sigma_px"].to_numpy(), result.lens.image_size,
                              f"{result.fit['model']}: 1-sigma projection uncertainty at {lab} (worst direction)",
                              "sigma (px)", out / f"uncertainty_{lab}.png"))
        summary[lab] = {"sigma_p50_px": float(u["sigma_px"].median()), "sigma_p95_px": float(u["sigma_px"].quantile(0.95)),
                        "sigma_max_px": float(u["sigma_px"].max())}
    return files, summary


# --- residuals --------------------------------------------------------------------------------

def residual_bins(residuals, bin_deg=10.0) -> pd.DataFrame:
    r = residuals
    z = r["zenith_deg"].to_numpy()
    e2 = (r["du"] ** 2 + r["dv"] ** 2).to_numpy()
    edges = np.arange(0.0, np.nanmax(z) + bin_deg, bin_deg)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (z >= lo) & (z < hi)
        if m.any():
            rows.append([lo, hi, int(m.sum()), float(np.sqrt(e2[m].mean() / 2)), float(np.sqrt(np.percentile(e2[m], 95)))])
    return pd.DataFrame(rows, columns=["zenith_lo_deg", "zenith_hi_deg", "n", "rms_coord_px", "norm_p95_px"])


def per_view(residuals) -> pd.DataFrame:
    r = residuals.assign(e2=residuals["du"] ** 2 + residuals["dv"] ** 2)
    g = r.groupby("pose")
    return pd.DataFrame({"pose": list(g.groups), "n": g.size().to_numpy(),
                         "rms_coord_px": np.sqrt(g["e2"].mean().to_numpy() / 2),
                         "zenith_max_deg": g["zenith_deg"].max().to_numpy()})


def adequacy(result, corners=None) -> dict:
    """calib.pupil.fit_limit on the fit's own residual rows (the corners it used, with the sigma_px the
    detector reported for them): one rule and one call for the verdict everywhere. corners: unused,
    kept for the callers' signature."""
    lim = fit_limit(result.residuals)
    if lim is None:
        return {"rms_coord_px": float(result.fit["rms_coord"]), "detector_sigma_px": None, "adequate": None,
                "verdict": "no detector sigma_px in the corners table: adequacy not judged"}
    ok = not lim["model_limited"]
    rms, sig = lim["rms_coord_px"], lim["detector_sigma_px"]
    verdict = (f"residual {rms:.3g} px per coordinate {'within' if ok else 'above'} {lim['factor']:g} x the detector's "
               f"median sigma {sig:.3g} px ({lim['ratio']:.1f}x): "
               + ("the model fits to the detector's noise" if ok else "the model (or the target) leaves a misfit"))
    return {"rms_coord_px": rms, "detector_sigma_px": sig, "ratio": lim["ratio"], "adequate": bool(ok), "verdict": verdict}


def _residual_figures(result, out) -> list[Path]:
    r = result.residuals
    files = []
    b = residual_bins(r)
    files.append(_csv(b, out / "residuals_vs_zenith.csv"))
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.scatter(r["zenith_deg"], np.hypot(r["du"], r["dv"]), s=3, alpha=0.4, color="0.4", label="|residual| per corner")
    ax.plot(0.5 * (b["zenith_lo_deg"] + b["zenith_hi_deg"]), b["rms_coord_px"], "o-", color="tab:red",
            label="RMS per coordinate")
    ax.set_xlabel("zenith (deg)")
    ax.set_ylabel("residual (px)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    files.append(_save(fig, out / "residuals_vs_zenith.png"))
    w, h = result.lens.image_size
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w + 0.6))
    e = np.hypot(r["du"], r["dv"])
    sc = ax.scatter(r["u"], r["v"], c=e, s=6, cmap="viridis", vmin=0, vmax=float(np.percentile(e, 99)))
    scale = 0.05 * w / max(float(np.percentile(e, 95)), 1e-9)
    ax.quiver(r["u"], r["v"], r["du"] * scale, r["dv"] * scale, angles="xy", scale_units="xy", scale=1, width=0.002)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(f"residuals over the sensor (arrows x{scale:.0f})", fontsize=9)
    fig.colorbar(sc, ax=ax, label="|residual| (px)", shrink=0.8)
    files.append(_save(fig, out / "residuals_sensor.png"))
    pv = per_view(r)
    files.append(_csv(pv, out / "residuals_per_view.csv"))
    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    ax.bar(pv["pose"].astype(str), pv["rms_coord_px"], color="tab:red")
    ax.set_xlabel("view (pose)")
    ax.set_ylabel("RMS per coordinate (px)")
    files.append(_save(fig, out / "residuals_per_view.png"))
    return files


# --- remapped images --------------------------------------------------------------------------

def _remap(image, lens, directions):
    """Sample the image where the lens sees `directions` (..., 3) (points at infinity)."""
    import cv2

    q, ok = lens.project(directions * FAR_MM)
    ok &= np.all(np.isfinite(q), axis=-1) & lens.in_sensor(q)
    mx = np.where(ok, q[..., 0], -1).astype(np.float32)
    my = np.where(ok, q[..., 1], -1).astype(np.float32)
    return cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0), ok


def equirectangular(image, lens, width=1440):
    """Longitude about the image's vertical (-v) axis, 0 at the boresight, latitude up; cropped to what the lens sees."""
    h = width // 2
    lon = np.radians(np.linspace(-180, 180, width, endpoint=False) + 180.0 / width)
    lat = np.radians(90 - (np.arange(h) + 0.5) * 180.0 / h)
    LON, LAT = np.meshgrid(lon, lat)
    d = np.stack([np.cos(LAT) * np.sin(LON), -np.sin(LAT), np.cos(LAT) * np.cos(LON)], axis=-1)
    pano, ok = _remap(image, lens, d)
    rows, cols = np.nonzero(ok.any(axis=1))[0], np.nonzero(ok.any(axis=0))[0]
    if rows.size == 0:
        raise HhcalError("the fitted lens sees none of the panorama's directions")
    return pano[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]


def _view_frame(axis):
    z = axis / np.linalg.norm(axis)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])           # rows: the view's x, y, z in camera coordinates


def perspective(image, lens, axis, half_fov_deg, size=600):
    """A pinhole view along `axis` covering half_fov_deg each side; returns (image, frame, focal px)."""
    F = _view_frame(axis)
    f = (size / 2) / math.tan(math.radians(half_fov_deg))
    j, i = np.mgrid[0:size, 0:size]
    d = np.stack([(i - (size - 1) / 2) / f, (j - (size - 1) / 2) / f, np.ones(i.shape)], axis=-1) @ F
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    img, _ = _remap(image, lens, d)
    return img, F, f


def straightness(corners_view, lens, F, f, size, inner):
    """RMS distance (px, in the perspective view) of the board's corners from the line through each row and column."""
    rays = lens.unproject(corners_view[["u", "v"]].to_numpy())
    d = rays.direction @ F.T
    xy = f * d[:, :2] / d[:, 2:3] + (size - 1) / 2
    nx, ny = inner
    cid = corners_view["corner"].to_numpy()
    dev = []
    for key in (cid // nx, cid % nx):                  # rows, then columns
        for k in np.unique(key):
            p = xy[key == k]
            if len(p) < 3:
                continue
            c = p - p.mean(axis=0)
            dev.append(np.linalg.svd(c, compute_uv=False)[-1] ** 2 / len(p) * np.ones(len(p)))
    return float(np.sqrt(np.mean(np.concatenate(dev)))) if dev else float("nan")


def remapped_images(result, corners, image_path, out, pose=None) -> tuple[list[Path], dict]:
    import cv2

    img = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if img is None:
        raise HhcalError(f"{image_path}: not an image OpenCV can read")
    lens = result.lens
    if tuple(img.shape[1::-1]) != tuple(lens.image_size):
        raise HhcalError(f"{image_path}: {img.shape[1]}x{img.shape[0]} px, the calibration is {lens.image_size[0]}x"
                         f"{lens.image_size[1]}")
    files = []
    pano = equirectangular(img, lens)
    files.append(_write_png(out / "panorama_equirectangular.png", pano))
    info = {"image": str(image_path)}
    if pose is not None and (corners["pose"] == pose).any():
        cv_ = corners[corners["pose"] == pose]
        rays = lens.unproject(cv_[["u", "v"]].to_numpy())
        axis = rays.direction[rays.valid].mean(axis=0)
        ang = np.degrees(np.arccos(np.clip(rays.direction[rays.valid] @ (axis / np.linalg.norm(axis)), -1, 1)))
        half = min(float(ang.max()) * 1.3 + 2.0, 75.0)
        size = 600
        view, F, f = perspective(img, lens, axis, half, size)
        files.append(_write_png(out / "perspective_board.png", view))
        inner = (int(cv_["corner"].max()) + 1, 1)
        nx = _inner_x(corners)
        if nx:
            inner = (nx, int(cv_["corner"].max()) // nx + 1)
            info["straightness_px"] = straightness(cv_, lens, F, f, size, inner)
        info.update(pose=int(pose), half_fov_deg=half)
    return files, info


def _inner_x(corners):
    """Inner corners along a board row: the number of distinct X per distinct Y of the board points."""
    y0 = corners["Y"].min()
    n = corners.loc[corners["Y"] == y0, "X"].nunique()
    return int(n) if n >= 3 else None


def _write_png(path, img) -> Path:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise HhcalError(f"{path}: PNG encoding failed")
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(buf.tobytes())
    return Path(path)


# --- the report -------------------------------------------------------------------------------

def _table_md(df, cols, fmt="{:.3g}"):
    lines = ["| " + " | ".join(cols) + " |", "|" + "---:|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(fmt.format(r[c]) if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def write_report(result, corners, out_dir, crossval=None, image=None, image_pose=None, title="", command="") -> dict:
    """report.md, summary.json and every table and figure of the module docstring; returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    f = result.fit
    files = _residual_figures(result, out)
    unc_files, unc = write_uncertainty(result, out)
    files += unc_files
    ad = adequacy(result, corners)
    summary = {"title": title, "command": command, "model": f["model"], "rms_coord_px": f["rms_coord"],
               "rms_point_px": f["rms_point"], "n_points": f["n_points"], "n_views": int(result.poses.shape[0]),
               "adequacy": ad, "uncertainty": unc}
    if "board" in f:
        summary["board"] = f["board"]
    if crossval is not None:
        files += write_crossval(crossval, out, title)
        summary["crossval"] = {"folds": len(crossval.fits), "verdict": crossval_verdict(crossval.table)}
    if image is not None:
        img_files, info = remapped_images(result, corners, image, out, image_pose)
        files += img_files
        summary["images"] = info
    md = [f"# {title or 'Real-set report'}: {f['model']}", ""]
    if command:
        md += ["    " + command, ""]
    md += [f"{summary['n_views']} views, {f['n_points']} corners; residual RMS {f['rms_coord']:.4f} px per coordinate "
           f"({f['rms_point']:.4f} per point).", "", f"**Model adequacy:** {ad['verdict']}.", ""]
    md += ["## Residuals", "", _table_md(residual_bins(result.residuals), ["zenith_lo_deg", "zenith_hi_deg", "n", "rms_coord_px"]),
           "", "![](residuals_vs_zenith.png)", "![](residuals_sensor.png)", "![](residuals_per_view.png)", ""]
    md += ["## Projection uncertainty (1 sigma, worst direction, poses marginalised)", ""]
    if bool(result.lens.central):
        md += ["A central model: the implied frame change is a rotation, so 1 m and infinity coincide.", ""]
    for lab, s in unc.items():
        md.append(f"- at {lab}: median {s['sigma_p50_px']:.3g} px, p95 {s['sigma_p95_px']:.3g}, max {s['sigma_max_px']:.3g}"
                  f" (uncertainty_{lab}.csv)")
    md += [""] + [f"![](uncertainty_{lab}.png)" for lab in unc] + [""]
    if crossval is not None:
        md += [f"## Cross-validation ({len(crossval.fits)} folds)", "",
               "Measured projection difference between fold fits against the difference their covariances predict "
               "(pred_p50_lo/hi: 5-95 % of the predicted median); a measured median above the band is a difference the "
               "fits' own uncertainty does not explain.", ""]
        t = crossval.table
        md += [_table_md(t, ["distance_mm", "zenith_lo_deg", "zenith_hi_deg", "n_corners", "diff_p50_px", "pred_p50_px",
                             "pred_p50_lo_px", "pred_p50_hi_px", "ratio_p50"]), ""]
        for lab, v in summary["crossval"]["verdict"].items():
            md.append(f"- {lab}: {v['bins_above_band']} of {v['bins']} bins with corners above the predicted band, "
                      f"median ratio {v['ratio_p50_median']:.2f} -> "
                      + ("consistent with its uncertainty" if v["consistent"] else "NOT consistent with its uncertainty"))
        md += ["", "![](crossval_vs_zenith.png)", ""]
    if image is not None:
        md += ["## Remapped image", "", f"{summary['images']['image']} through the fitted model: an equirectangular "
               "panorama (longitude about the image's vertical axis: lines parallel to it stay straight)"
               + (" and a perspective view centred on its board, where every line of the board must be straight."
                  if "pose" in summary["images"] else " (its board is not known: no perspective view)."), ""]
        if "straightness_px" in summary["images"]:
            md.append(f"Straightness of that board's rows and columns in the perspective view: "
                      f"{summary['images']['straightness_px']:.3g} px RMS from their best-fit lines.")
        md += ["", "![](panorama_equirectangular.png)", "![](perspective_board.png)", ""]
    md += ["Files: " + ", ".join(sorted({p.name for p in files})), ""]
    atomic_write_text(out / "report.md", "\n".join(md))
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=_json) + "\n")
    return summary


def _json(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(type(o).__name__)


__all__ = ["adequacy", "crossval_verdict", "equirectangular", "per_view", "perspective", "plot_crossval_zenith",
           "remapped_images", "residual_bins", "straightness", "write_crossval", "write_report", "write_uncertainty"]
