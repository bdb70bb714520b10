"""`hhcal bench` (what `make synth-bench` runs): one known-truth study, render to report.

    hhcal bench [--config scenes/bench_default.toml] [--out reports/out/synth-bench]

The config is a study config or a plain scene file (harness.pipeline); `--config
scenes/pancam_60.toml` runs the paper-scale study. The rendered data set is cached by content,
so a second run only re-detects, re-fits and re-reports.
"""
from __future__ import annotations

import sys
from pathlib import Path

from calib.pupil import fit_limit_text
from harness.pipeline import load_config, run_study

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "scenes" / "bench_default.toml"
DEFAULT_OUT = Path("reports/out/synth-bench")


def add_arguments(p):
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="study config or scene file (default: scenes/bench_default.toml)")
    p.add_argument("--out", default=None, help="report folder (default reports/out/synth-bench, "
                   "or reports/out/<config name> for another config)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args) -> int:
    cfg = load_config(args.config)
    out = Path(args.out) if args.out else (
        DEFAULT_OUT if Path(args.config).resolve() == DEFAULT_CONFIG else Path("reports/out") / Path(args.config).stem)
    s = run_study(cfg, out, quiet=args.quiet)
    print(headline(s, out))
    return 0


def headline(s: dict, out: Path) -> str:
    """The few numbers a user looks at first, from summary.json."""
    lines = [f"report: {out / 'report.md'}"]
    for key in ("rms_central", "rms_ame", "improvement_percent"):
        if key in s:
            lines.append(f"  {key} = {s[key]:.4g}")
    for model, err in s.get("ray_error", {}).items():
        lines.append(f"  ray error {model} in the calibrated field (to {_g(err.get('field_deg'))} deg): p50 "
                     f"{_g(err.get('angle_field_p50_deg'))} deg, p95 {_g(err.get('angle_field_p95_deg'))} deg; 1 m / 10 m "
                     f"reprojection p95 {_g(err.get('reproj_1m_field_p95_px'))} / {_g(err.get('reproj_10m_field_p95_px'))} px"
                     f" (whole circle: p95 {_g(err.get('angle_p95_deg'))} deg)")
    for mode, d in s.get("detector", {}).items():
        lines.append(f"  detector {mode}: {d['detected']}/{d['visible']} corners, {_g(d['rms_coord_px'])} px RMS per coordinate")
    for model, lim in s.get("fit_limit", {}).items():
        lines.append(f"  {model}: {fit_limit_text(lim)}")
    if s.get("pupil"):
        lines.append(f"  pupil: {s['pupil']['verdict_text']}")
    return "\n".join(lines)


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


if __name__ == "__main__":
    from harness.cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
