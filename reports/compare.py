"""Compare a calibrated lens with its known truth (SPEC 7); `hhcal compare R.toml --truth L`.

compare() gathers every SPEC 7 piece of one result into a Comparison: the frame alignment
(reports.align), the ray error, residual tables, parameter errors, held-out poses and curves
(reports.stats); reports.write writes its tables and figures. The report (reports.report)
assembles several comparisons.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

import lens_models as lm

from .align import ALIGN_MODES
from .stats import (DEFAULT_BIN_DEG, DEFAULT_GRID, FIELD_QUANTILE, RayError, check_same_sensor, held_out,
                    param_errors, ray_error, region_stats, residual_stats, residuals_vs_zenith, split_zenith,
                    with_true_zenith)
from .write import write_comparison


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
    """Every SPEC 7 comparison of one calibrated lens with its truth.

    split_deg: the NF/HF boundary (default: the lens's field split, else the truth's)."""
    fld = None
    if residuals is not None:
        resid = with_true_zenith(residuals, truth)
        fld = float(resid["zenith_true"].quantile(FIELD_QUANTILE)) if len(resid) else None
    c = Comparison(label, lens, truth, ray_error(lens, truth, grid=grid, align=align, bin_deg=bin_deg,
                                                 field_deg=fld))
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


def load_result(path):
    """(lens, poses, residuals) of a calibration result file, via calib.read_result."""
    from calib import read_result

    return read_result(path)


def resolve_truth(spec):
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
