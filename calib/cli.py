"""hhcal calibrate: fit a lens model to a corners table (SPEC 8).

    hhcal calibrate CORNERS.csv --model ocam|ame|kb|pinhole --image-size W H [--order N] [--board-affine] [--out R.toml]

Writes R.toml (the lens with its [fit] table), R.poses.csv and R.residuals.csv. Bad input and
a fit that did not converge end with a one-line reason and a non-zero exit; nothing is written.
An output that is the corners table itself or a data set's file is refused before the fit; the
three files are written under temporary names and renamed into place together, so a failed
write (a read-only folder, a full disk) leaves neither new files nor a mix of old and new.
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from .api import calibrate
from .checks import MODELS
from .pupil import fit_limit, fit_limit_text
from .result import _sidecars, write_result
from .solver import LOSSES
from common.outputs import check_output_files
from common.tables import read_corners


def add_arguments(p):
    p.add_argument("corners", help="corners table (CSV: pose, corner, X, Y, Z, u, v)")
    p.add_argument("--model", required=True, choices=MODELS)
    p.add_argument("--image-size", required=True, nargs=2, type=int, metavar=("W", "H"))
    p.add_argument("--order", type=int, help="polynomial order (ocam, ame; default 4)")
    p.add_argument("--out", help="result lens file (default: <corners stem>.<model>.toml beside the table)")
    p.add_argument("--loss", default="linear", choices=LOSSES, help="robust loss (default linear)")
    p.add_argument("--f-scale", type=float, default=1.0, help="residual norm (px) where the robust loss bends")
    p.add_argument("--rho-s", type=float, help="ame: fixed rho_s in px (default: searched)")
    p.add_argument("--pupil-bound-mm", type=float, default=50.0, help="ame: bound on the pupil shift (lens size)")
    p.add_argument("--no-nested", action="store_true", help="ame: skip the no-pupil fit and its test")
    p.add_argument("--board-affine", action="store_true",
                   help="ocam: also fit the printed board's Y scale and shear (a target printed skewed)")
    p.add_argument("--no-center-search", action="store_true", help="start the centre at the image centre")
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run(args) -> int:
    out = Path(args.out) if args.out else Path(args.corners).with_suffix(f".{args.model}.toml")
    check_output_files([out, *_sidecars(out)], inputs=[args.corners])
    corners = read_corners(args.corners)
    opts = dict(loss=args.loss, f_scale=args.f_scale, max_iter=args.max_iter, progress=not args.quiet,
                center_search=not args.no_center_search)
    if args.board_affine:
        opts["board_affine"] = True
    if args.model == "ame":
        opts.update(rho_s=args.rho_s, pupil_bound_mm=args.pupil_bound_mm, nested=not args.no_nested)
    result = calibrate(corners, args.model, tuple(args.image_size), order=args.order, **opts)
    write_result_together(result, out)
    f = result.fit
    print(f"{args.model}: rms {f['rms_coord']:.4f} px per coordinate, {f['rms_point']:.4f} px per point, "
          f"{f['n_points']} corners, {f['iterations']} iterations, {f['seconds']:.2f} s -> {out}")
    lim = fit_limit(result.residuals)      # the residual against the detector's own sigma_px (calib.pupil)
    if lim is not None:
        print(fit_limit_text(lim))
    if "verdict" in f:
        print(f["verdict"])
    sys.stdout.flush()
    warn = centre_warning(result.lens, tuple(args.image_size))
    if warn:
        print(f"hhcal calibrate: warning: {warn}", file=sys.stderr)
    return 0


CENTRE_OFF = 0.1     # a lens centre this far (fraction of the shorter side) from the image's is implausible


def centre_warning(lens, image_size) -> str | None:
    """A line when the fitted centre sits implausibly far from the declared image's centre
    (the usual sign of a wrong --image-size), else None."""
    c = getattr(lens, "center", None)
    if c is None:
        return None
    w, h = image_size
    off = float(np.hypot(c[0] - (w - 1) / 2, c[1] - (h - 1) / 2))
    if off <= CENTRE_OFF * min(w, h):
        return None
    return (f"the fitted centre ({c[0]:.1f}, {c[1]:.1f}) lies {off:.0f} px from the centre of the declared "
            f"{w}x{h} image ({100 * off / min(w, h):.0f}% of its shorter side): is --image-size right?")


def write_result_together(result, out: Path) -> None:
    """write_result under a temporary stem beside `out`, then the three renamed (the lens last)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".toml", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp)
    staged = [*_sidecars(tmp), tmp]
    try:
        write_result(result, tmp)
        for src, dst in zip(staged, [*_sidecars(out), out]):
            os.replace(src, dst)
    finally:
        for f in staged:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
