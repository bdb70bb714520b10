"""hhcal crossval and hhcal report: trust without truth (issue 18).

    hhcal crossval CORNERS --model M --image-size W H [--folds K] [--distance-mm D ...]
                   [--order N] [--board-affine] [--seed S] --out DIR
    hhcal report   CORNERS --model M --image-size W H [--folds K] [--order N] [--board-affine]
                   [--image IMG] --out DIR

crossval writes DIR/crossval.csv (one row per distance and zenith bin: the measured projection
difference between fold fits and the difference their covariances predict, calib.crossval), a
map of the difference over the image per alignment, and the plot against zenith. report
calibrates the whole set and writes the real-set report (reports.realset): residuals, per-view
residuals, the model-adequacy verdict, the uncertainty maps at 1 m and infinity (CSV + PNG),
the cross-validation, and one image remapped to a panorama and to a perspective view of its
board (the first image of the corners table's <stem>_images.csv when --image is not given).
"""
from __future__ import annotations

import math
import shlex
import sys
from pathlib import Path

import pandas as pd

from common.errors import HhcalError
from common.tables import read_corners

MODELS = ("ocam", "ame", "kb", "pinhole")


def _distance(text):
    if text.strip().lower() in ("inf", "infinity"):
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise HhcalError(f"--distance-mm {text}: must be a number of mm or 'inf'") from None
    if not (v > 0 and math.isfinite(v)):
        raise HhcalError(f"--distance-mm {text}: must be > 0 (or 'inf')")
    return v


def _common(p):
    p.add_argument("corners", help="corners table (CSV: pose, corner, X, Y, Z, u, v[, sigma_px])")
    p.add_argument("--model", required=True, choices=MODELS)
    p.add_argument("--image-size", required=True, nargs=2, type=int, metavar=("W", "H"))
    p.add_argument("--order", type=int, help="polynomial order (ocam, ame; default 4)")
    p.add_argument("--board-affine", action="store_true", help="ocam: also fit the printed board's Y scale and shear")
    p.add_argument("--folds", type=int, default=2, help="disjoint view subsets (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fold assignment and the predicted draws")
    p.add_argument("--bin-deg", type=float, default=10.0, help="zenith bin width (deg, default 10)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no summary lines on stdout")


def add_arguments(p):
    _common(p)
    p.add_argument("--distance-mm", nargs="+", type=str, default=["1000", "10000", "inf"], metavar="D",
                   help="object distances (mm, or 'inf'; default 1000 10000 inf)")


def add_report_arguments(p):
    _common(p)
    p.add_argument("--image", help="an image of the set to remap (default: from <corners stem>_images.csv)")


def _options(args) -> dict:
    if not (isinstance(args.folds, int) and args.folds >= 2):
        raise HhcalError(f"--folds {args.folds}: must be an integer >= 2")
    if not (args.bin_deg > 0 and math.isfinite(args.bin_deg)):
        raise HhcalError(f"--bin-deg {args.bin_deg}: must be a number of degrees > 0")
    opts = {"order": args.order}
    if args.board_affine:
        opts["board_affine"] = True
    return opts


def _check_out(args):
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise HhcalError(f"--out {out}: exists and is not a folder")
    if out.resolve() == Path(args.corners).resolve():
        raise HhcalError(f"--out {out}: is the corners table")
    try:
        from common.outputs import check_output_dir
    except ImportError:              # pragma: no cover - the output checks land with issue 20
        return
    check_output_dir(out, [args.corners])


def _title(args):
    extra = (f" order {args.order}" if args.order else "") + (" board-affine" if args.board_affine else "")
    return f"{Path(args.corners).stem} {args.model}{extra}"


def _print_table(t, quiet):
    if quiet:
        return
    cols = ["distance_mm", "zenith_lo_deg", "zenith_hi_deg", "n_corners", "diff_p50_px", "pred_p50_px",
            "pred_p50_lo_px", "pred_p50_hi_px", "ratio_p50"]
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(t[cols].to_string(index=False, float_format=lambda x: f"{x:.4g}"))


def run(args) -> int:
    from calib.crossval import crossval
    from reports.realset import crossval_verdict, write_crossval

    opts = _options(args)
    distances = [_distance(d) for d in args.distance_mm]
    _check_out(args)
    corners = read_corners(args.corners)
    cv = crossval(corners, args.model, tuple(args.image_size), folds=args.folds, distances_mm=distances,
                  seed=args.seed, bin_deg=args.bin_deg, **opts)
    files = write_crossval(cv, args.out, _title(args))
    table = cv.table
    if not any(p.rigid for p in cv.pairs):      # a rotation alone: every distance gives the same rows
        table = table[table["distance_mm"] == table["distance_mm"].iloc[-1]]
        if not args.quiet:
            print("central pair: the frame change is a rotation, the same at every distance")
    _print_table(table, args.quiet)
    if not args.quiet:
        for lab, v in crossval_verdict(table).items():
            print(f"{_title(args)} at {lab}: {v['bins_above_band']} of {v['bins']} bins above the predicted band, "
                  f"median ratio {v['ratio_p50_median']:.2f}: {'consistent' if v['consistent'] else 'NOT consistent'}")
        print(f"-> {Path(args.out) / 'crossval.csv'} ({len(files)} files)")
    sys.stdout.flush()
    return 0


def _image_for(args):
    """(image path, its pose in the corners table or None): --image, else the corners table's <stem>_images.csv."""
    p = Path(args.corners)
    listing = p.with_name(p.stem + "_images.csv")
    t = pd.read_csv(listing) if listing.is_file() else pd.DataFrame(columns=["pose", "path"])
    if not {"pose", "path"} <= set(t.columns):
        t = pd.DataFrame(columns=["pose", "path"])
    if args.image:
        if not Path(args.image).is_file():
            raise HhcalError(f"--image {args.image}: no such file")
        same = [int(r.pose) for r in t.itertuples() if Path(str(r.path)).resolve() == Path(args.image).resolve()]
        return args.image, (same[0] if same else None)
    ok = t[t["ok"].astype(str).str.lower() == "true"] if "ok" in t.columns else t
    found = [(int(r.pose), str(r.path)) for r in ok.itertuples() if Path(str(r.path)).is_file()]
    return (found[0][1], found[0][0]) if found else (None, None)


def run_report(args) -> int:
    import calib
    from calib.crossval import crossval
    from reports.realset import write_report

    opts = _options(args)
    _check_out(args)
    corners = read_corners(args.corners)
    image, image_pose = _image_for(args)
    size = tuple(args.image_size)
    result = calib.calibrate(corners, args.model, size, **opts)
    cv = crossval(corners, args.model, size, folds=args.folds, seed=args.seed, bin_deg=args.bin_deg, **opts)
    command = "hhcal report " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
    s = write_report(result, corners, args.out, crossval=cv, image=image, image_pose=image_pose, title=_title(args),
                     command=command)
    if not args.quiet:
        print(f"{_title(args)}: rms {result.fit['rms_coord']:.4f} px per coordinate; {s['adequacy']['verdict']}")
        for lab, u in s["uncertainty"].items():
            print(f"  uncertainty at {lab}: median {u['sigma_p50_px']:.3g} px, p95 {u['sigma_p95_px']:.3g} px")
        _print_table(cv.table, False)
        print(f"-> {Path(args.out) / 'report.md'}")
    sys.stdout.flush()
    return 0
