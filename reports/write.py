"""The files of one comparison: CSV tables, <label>_compare.json and the figures (atomic writes)."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from common.atomic import atomic_path
from common.jsonfile import write_json

from .stats import pupil_curves, radial_curves


def write_csv(df: pd.DataFrame, path) -> None:
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.10g")


def write_tables(c, out_dir) -> list[Path]:
    """The CSV tables and compare.json of one comparison (reports.compare.Comparison), named
    <label>_*.csv in out_dir."""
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


def write_figures(c, out_dir) -> list[Path]:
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


def write_comparison(c, out_dir) -> list[Path]:
    """Tables and figures of one comparison (what `hhcal compare` writes)."""
    return write_tables(c, out_dir) + write_figures(c, out_dir)
