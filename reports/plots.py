"""Report figures (matplotlib, Agg backend), one function per figure, PNG written atomically.

Each function takes the tables made by reports.compare (dicts of them keyed by model label
where a figure shows several models) and returns the list of files it wrote. Colours follow
the paper: the central (Scaramuzza/ocam) model red, AME blue, truth black.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.atomic import atomic_path

COLORS = {"ocam": "tab:red", "central": "tab:red", "ame": "tab:blue", "truth": "black"}
_CYCLE = ["tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:cyan"]
DPI = 110


def color(label: str, i: int = 0) -> str:
    return COLORS.get(label, _CYCLE[i % len(_CYCLE)])


def save(fig, path) -> list[Path]:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
    plt.close(fig)
    return [path]


def _split_line(ax, split_deg):
    if split_deg is not None:
        ax.axvline(split_deg, color="0.5", ls=":", lw=1)


def residuals_vs_zenith(res: dict, path, split_deg=None) -> list[Path]:
    """Paper Fig. 6a / 9a: du (top) and dv (bottom) of every corner against its true zenith."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, (label, df) in enumerate(res.items()):
        for ax, col in zip(axes, ("du", "dv")):
            ax.scatter(df["zenith_true"], df[col], s=3, alpha=0.5, color=color(label, i), label=label, lw=0)
    for ax, name in zip(axes, ("du (columns, x) [px]", "dv (rows, y) [px]")):
        ax.axhline(0, color="0.3", lw=0.6)
        _split_line(ax, split_deg)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(markerscale=4, loc="upper left")
    axes[1].set_xlabel("true chief-ray zenith [deg]")
    fig.suptitle("Residuals against zenith" + ("" if split_deg is None else f" (NF/HF split at {split_deg:.1f} deg)"))
    fig.tight_layout()
    return save(fig, path)


def residuals_on_sensor(res: dict, image_size, path, scale: float | None = None) -> list[Path]:
    """Paper Fig. 6b / 9b: each corner a circle at its sensor position, sized and coloured by |d|.

    One panel per model on a common colour range (the paper keeps Fig. 6's range in Fig. 9).
    """
    n = len(res)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.8), squeeze=False)
    norms = np.concatenate([df["norm"].to_numpy() for df in res.values()]) if res else np.zeros(1)
    vmax = float(np.nanmax(norms)) if norms.size and np.isfinite(norms).any() else 1.0
    vmax = vmax if vmax > 0 else 1.0
    size = scale if scale is not None else 60.0 / vmax   # the largest circle has area 60 pt^2
    w, h = image_size
    sc = None
    for ax, (label, df) in zip(axes[0], res.items()):
        sc = ax.scatter(df["u"], df["v"], s=np.maximum(df["norm"] * size, 0.5), c=df["norm"], cmap="viridis",
                        vmin=0.0, vmax=vmax, alpha=0.8, lw=0)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_title(f"{label}: |residual| on the sensor")
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
    if sc is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), label="|residual| [px]")
    return save(fig, path)


def radial_curves(curves, path) -> list[Path]:
    """Paper Fig. 8 / 11: zenith vs rho (left axis, blue) and IFOV vs rho (right axis, orange)."""
    fig, ax = plt.subplots(figsize=(8, 5))
    ax2 = ax.twinx()
    labels = [c[: -len("_zenith_deg")] for c in curves.columns if c.endswith("_zenith_deg")]
    styles = ["-", "--", ":", "-."]
    for i, label in enumerate(labels):
        ls = styles[i % len(styles)]
        lw = 2.5 if label == "truth" else 1.5
        ax.plot(curves["rho_px"], curves[f"{label}_zenith_deg"], ls, color="tab:blue", lw=lw, label=f"{label} zenith")
        ax2.plot(curves["rho_px"], curves[f"{label}_ifov_deg_px"], ls, color="tab:orange", lw=lw, label=f"{label} IFOV")
    ax.set_xlabel("rho (ideal radius) [px]")
    ax.set_ylabel("zenith [deg]", color="tab:blue")
    ax2.set_ylabel("IFOV [deg/px]", color="tab:orange")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("Zenith and IFOV against rho: truth and fitted models")
    fig.tight_layout()
    return save(fig, path)


def _log_if_positive(ax, values):
    v = np.concatenate([np.asarray(x, dtype=float).ravel() for x in values]) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    if v.size and np.all(v > 0) and v.max() / v.min() > 20:
        ax.set_yscale("log")


def _bin_lines(ax, bins: dict, metric: str, unit: str):
    shown = []
    for i, (label, b) in enumerate(bins.items()):
        c = color(label, i)
        ax.plot(b["zenith_mid"], b[f"{metric}_p50"], "-o", ms=3, color=c, label=f"{label} p50")
        ax.plot(b["zenith_mid"], b[f"{metric}_p95"], "--", color=c, label=f"{label} p95")
        ax.plot(b["zenith_mid"], b[f"{metric}_max"], ":", color=c, label=f"{label} max")
        shown += [b[f"{metric}_p50"], b[f"{metric}_max"]]
    _log_if_positive(ax, shown)
    ax.set_ylabel(unit)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=max(1, len(bins)))


def ray_error_vs_zenith(bins: dict, path, split_deg=None) -> list[Path]:
    """Ray angular error after frame alignment, p50 / p95 / max per zenith bin, per model."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    _bin_lines(ax, bins, "angle_deg", "ray angular error [deg]")
    _split_line(ax, split_deg)
    ax.set_xlabel("true zenith [deg]")
    ax.set_title("Ray direction error against zenith (after frame alignment)")
    fig.tight_layout()
    return save(fig, path)


def reprojection_error(bins: dict, path, split_deg=None) -> list[Path]:
    """Reprojection error of truth points at 1 m (top) and 10 m (bottom) along the true rays."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for ax, metric, name in zip(axes, ("reproj_1m_px", "reproj_10m_px"), ("1 m", "10 m")):
        _bin_lines(ax, bins, metric, f"error at {name} [px]")
        _split_line(ax, split_deg)
    axes[1].set_xlabel("true zenith [deg]")
    fig.suptitle("Reprojection error of truth points at 1 m and 10 m (after frame alignment)")
    fig.tight_layout()
    return save(fig, path)


def error_map(ray, path, title="ray angular error") -> list[Path]:
    """The ray angular error (deg) over the sensor, NaN (white) outside both image circles."""
    fig, ax = plt.subplots(figsize=(6, 5))
    gu, gv = ray.grid_u, ray.grid_v
    step = gu[1] - gu[0] if gu.size > 1 else 1.0
    im = ax.imshow(ray.angle_map, origin="upper", cmap="magma",
                   extent=(gu[0] - step / 2, gu[-1] + step / 2, gv[-1] + step / 2, gv[0] - step / 2))
    fig.colorbar(im, ax=ax, label="angle [deg]")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title(title)
    fig.tight_layout()
    return save(fig, path)


def pupil_curves(pupil, path, title="pupil shift") -> list[Path]:
    """r_o(rho) and z_o(rho) - z_o(0) recovered (with its band) against the truth's."""
    tables = pupil if isinstance(pupil, dict) else {"ame": pupil}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, c, name in zip(axes, ("r_o", "z_o"), ("radial shift r_o", "axial shift z_o - z_o(0)")):
        truth_drawn = False
        for i, (label, df) in enumerate(tables.items()):
            col = color(label, i)
            k = df.attrs.get("k_sigma", 2.0)
            ax.plot(df["rho_px"], df[f"{c}_mm"], color=col, label=f"{label} recovered")
            ax.fill_between(df["rho_px"], df[f"{c}_lo_mm"], df[f"{c}_hi_mm"], color=col, alpha=0.25,
                            label=f"{label} +-{k:g} sigma")
            if f"truth_{c}_mm" in df.columns and not truth_drawn:
                ax.plot(df["rho_px"], df[f"truth_{c}_mm"], "k--", label="truth")
                truth_drawn = True
        ax.set_xlabel("rho [px]")
        ax.set_ylabel(f"{name} [mm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def config_search(curve: dict, name: str, path, chosen=None) -> list[Path]:
    """The calibrator's search of a configuration value `name` (model.config()): RMS per coordinate
    against it, with and without the pupil terms (curve[name], curve["rms_coord"], curve[name + "_nested"],
    curve["rms_coord_nested"])."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for xs, ys, label, c in ((curve.get(name), curve.get("rms_coord"), "AME", "tab:blue"),
                             (curve.get(f"{name}_nested"), curve.get("rms_coord_nested"), "AME without pupil", "tab:gray")):
        if xs is not None and ys is not None and len(xs) == len(ys):
            order = np.argsort(xs)
            ax.plot(np.asarray(xs)[order], np.asarray(ys)[order], "o-", ms=3, color=c, label=label)
    if chosen is not None:
        ax.axvline(chosen, color="tab:blue", ls=":", lw=1, label=f"chosen {name} = {chosen:.1f} px")
    ax.set_xlabel(f"{name} [px]")
    ax.set_ylabel("RMS per coordinate [px]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{name} search")
    fig.tight_layout()
    return save(fig, path)
