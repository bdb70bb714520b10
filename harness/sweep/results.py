"""Results of a sweep: cell records and outcomes, plan.csv, results.csv and timings.csv."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd

from common.atomic import atomic_write_text
from harness.sweep.cells import CELL_VERSION, Cell, expand, fmt_level
from harness.sweep.factors import CONFIG_FACTORS, FACTORS
from harness.sweep.spec import Sweep

SUMMARY = "summary.json"


def is_done(cell_dir: Path) -> bool:
    return (cell_dir / SUMMARY).is_file()


def record_outcome(cell_dir: Path, outcome) -> None:
    """After a cell: make sure its summary is there (workers on another file system), or log the error."""
    status = outcome[0]
    if status == "ok":
        if not is_done(cell_dir):
            atomic_write_text(cell_dir / SUMMARY, json.dumps(outcome[1], indent=2) + "\n")
        (cell_dir / "error.txt").unlink(missing_ok=True)
    else:
        atomic_write_text(cell_dir / "error.txt", f"{outcome[1]}\n\n{outcome[2]}")


def cell_record(c: Cell) -> dict:
    return {"cell_id": c.id, "cell_version": CELL_VERSION, "part": c.part, "seed": c.seed, "levels": c.levels,
            "effective": c.effective, "study": c.study}


def sweep_info(sweep: Sweep, cells: list, failed: list) -> dict:
    return {"name": sweep.name, "description": sweep.description, "path": sweep.path, "seeds": sweep.seeds,
            "constants": sweep.constants, "n_cells": len({c.id for c in cells}), "failed": failed,
            "parts": [{"name": p.name, "constants": p.constants, "factors": p.factors,
                       "n_cells": sum(c.part == p.name for c in cells)} for p in sweep.parts],
            "models": list(cells[0].study["models"]) if cells else []}


def write_plan(sweep: Sweep, cells: list, out: Path) -> None:
    """DIR/plan.csv: every cell of the sweep with its id and levels (what the sweep will run)."""
    rows = [{"part": c.part, "cell_id": c.id, "seed": c.seed, **{k: fmt_level(v) for k, v in c.levels.items()}}
            for c in cells]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "plan.csv", pd.DataFrame(rows).to_csv(index=False))


# --- results -----------------------------------------------------------------------------------------

RAY_KEYS = ("angle_p50_deg", "angle_p95_deg", "angle_max_deg", "angle_nf_p95_deg", "angle_hf_p95_deg",
            "reproj_1m_p95_px", "reproj_10m_p95_px", "ray_dist_p95_mm")
PUPIL_KEYS = ("c2", "std_c2", "rel_std_c2", "b2", "std_b2", "truth_c2", "truth_b2", "z_c2", "z_b2", "r_o_edge_mm",
              "std_r_o_edge_mm", "truth_r_o_edge_mm", "test_test", "test_statistic", "test_p_value",
              "test_rms_no_pupil", "verdict")
TOP_SKIP = {"central_label", "ame_label", "rms_convention"}


def _scalar(v) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def summary_row(s: dict) -> dict:
    """The figures of one summary.json as flat columns (labels of the summary's models as suffixes)."""
    row = {k: v for k, v in s.items() if k not in TOP_SKIP and _scalar(v) and not isinstance(v, str)}
    for label in s.get("models", {}):
        reg = (s.get("regions") or {}).get(label, {})
        for region in ("NF", "HF"):
            if region in reg:
                row[f"rms_{region.lower()}_{label}"] = reg[region].get("rms_coord")
        t1 = (s.get("table1") or {}).get(label, {})
        if "rms_coord" in t1:
            row[f"rms_{label}"] = t1["rms_coord"]
        ray = (s.get("ray_error") or {}).get(label, {})
        for k in RAY_KEYS:
            if k in ray:
                row[f"{k}_{label}"] = ray[k]
        held = (s.get("held_out") or {}).get(label, {})
        if "rms_coord" in held:
            row[f"held_out_rms_{label}"] = held["rms_coord"]
        fit = (s.get("fit") or {}).get(label, {})
        for k in ("converged", "iterations", *CONFIG_FACTORS):
            if k in fit:
                row[f"fit_{k}_{label}"] = fit[k]
    for mode, det in (s.get("detector") or {}).items():
        for k in ("rms_coord_px", "detection_rate"):
            if k in det:
                row[f"detector_{k}_{mode}"] = det[k]
    pupil = s.get("pupil") or {}
    for k in PUPIL_KEYS:
        if k in pupil and _scalar(pupil[k]):
            row[f"pupil_{k}"] = pupil[k]
    return row


def corner_noise(row: dict) -> float:
    """The corner error the fits see (px per coordinate): noise_px, combined with the detector's
    error against truth for rendered corners."""
    if row["corners"] == "truth":
        return float(row["noise_px"])
    det = row.get(f"detector_rms_coord_px_{row['corners']}")
    return math.hypot(det, row["noise_px"]) if det is not None and math.isfinite(det) else math.nan


def factor_columns(c: Cell) -> dict:
    e = c.effective
    row = {"part": c.part, "cell_id": c.id, "seed": c.seed}
    for k in FACTORS:
        v = e[k]
        row[k] = fmt_level(v) if k in ("distance_mm", "tilt_deg") else v
    row["distance_ranges_mm"] = fmt_level(e["distance_ranges_mm"])
    row["distance_spread"] = e["distance_spread"]
    return row


def read_summary(cell_dir: Path) -> dict | None:
    try:
        return json.loads((cell_dir / SUMMARY).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_results(sweep: Sweep, cells: list, out: Path) -> pd.DataFrame:
    """results.csv and timings.csv from every finished cell, in the sweep's order (atomic)."""
    rows, times, seen = [], [], set()
    for c in cells:
        s = read_summary(out / "cells" / c.id)
        if s is None:
            continue
        row = {**factor_columns(c), **summary_row(s)}
        row["corner_noise_px"] = corner_noise(row)
        rows.append(row)
        if c.id not in seen:
            seen.add(c.id)
            times.append({"cell_id": c.id, **{k: v for k, v in (s.get("timings") or {}).items() if _scalar(v)}})
    cols = list(dict.fromkeys(k for r in rows for k in r))
    df = pd.DataFrame(rows, columns=cols or ["part", "cell_id", "seed", *FACTORS])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.csv", df.to_csv(index=False))
    atomic_write_text(out / "timings.csv", pd.DataFrame(times).to_csv(index=False))
    return df


def clean_orphans(sweep: Sweep, out: Path) -> list:
    """Cell folders in DIR/cells that this sweep does not use (kept by default: other sweeps may)."""
    ids = {c.id for c in expand(sweep)}
    d = out / "cells"
    return sorted(p.name for p in d.iterdir() if p.is_dir() and p.name not in ids) if d.is_dir() else []


