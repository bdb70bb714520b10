"""`hhcal detect` (SPEC 8): a rendered data set or a folder of images -> corners table (SPEC 6)
and the per-image report beside it."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.tables import write_table

from .batch import detect_dataset, detect_images, load_dataset, run_images
from .blind import detect_blind
from .images import BOARD_SPEC, DetectError, board_from_spec, image_paths
from .region import region_rule


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="a rendered data set (SPEC 5) or a folder of images")
    p.add_argument("--mode", choices=("blind", "seeded"), default="blind",
                   help="blind: no knowledge of the truth; seeded: refine truth + offset (data sets only)")
    p.add_argument("--out", default="corners.csv", help="corners table to write (default corners.csv); "
                   "the per-image report goes beside it as <name>_images.csv")
    p.add_argument("--inner", nargs=2, type=int, metavar=("NX", "NY"),
                   help="inner corners of the board (a folder of real images)")
    p.add_argument("--square-mm", type=float, help="square size in mm (a folder of real images)")
    p.add_argument("--board", metavar="SPEC", help=f"a ChArUco board (a folder of images): {BOARD_SPEC}, e.g. "
                   "charuco:8x6:40:30:DICT_4X4_50 (squares, square and marker side in mm, cv2.aruco dictionary)")
    p.add_argument("--seed-offset-px", type=float, default=0.5, help="seeded mode: start offset from the truth, px")
    p.add_argument("--seed", type=int, default=0, help="seeded mode: seed of the random offset directions")
    p.add_argument("--mask", metavar="FILE", help="blind: the valid pixels (an image, nonzero = valid; "
                   "default: measured from each image)")
    p.add_argument("--circle", nargs=3, type=float, metavar=("CX", "CY", "R"),
                   help="blind: the valid pixels are the disc of radius R px about (CX, CY) (default: measured)")
    p.add_argument("--report-dir", help="data sets: write the per-zenith-bin detector report (CSV + PNG) here")
    p.add_argument("--channel", choices=("mean", "R", "G", "B"), help="RGB EXR images: detect this channel (default "
                   "mean, the average of R, G, B; sets HHCAL_DETECT_CHANNEL for the worker processes)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    d = Path(args.dir)
    if not d.is_dir():
        raise DetectError(f"{d}: no such folder")
    if args.mode != "blind" and (args.mask is not None or args.circle is not None):
        raise DetectError("--mask and --circle give blind detection its valid pixels; seeded mode uses the truth lens's")
    region = region_rule(args.mask, args.circle)
    if args.channel is not None:
        import os

        os.environ["HHCAL_DETECT_CHANNEL"] = args.channel
    is_dataset = (d / "scene.toml").is_file() or (d / "truth.csv").is_file()
    if args.board is not None:
        if args.inner is not None or args.square_mm is not None:
            raise DetectError("--board names the whole board; give it without --inner and --square-mm")
        if args.mode != "blind":
            raise DetectError(f"images without truth can only be detected blind, not {args.mode!r}")
        board = board_from_spec(args.board)
        corners, report = run_images(image_paths(d), board, lambda i, img: detect_blind(img, board, region(img)),
                                     args.quiet)
        is_dataset = False
    elif is_dataset and args.inner is None:
        corners, report = detect_dataset(d, args.mode, args.seed_offset_px, args.seed, quiet=args.quiet,
                                         region=region)
    else:
        if args.inner is None or args.square_mm is None:
            raise DetectError(f"{d}: not a data set (no scene.toml); give --inner NX NY and --square-mm S "
                              "(or --board SPEC) for a folder of images")
        corners, report = detect_images(image_paths(d), args.inner, args.square_mm, args.mode, quiet=args.quiet,
                                        region=region)
    out = Path(args.out)
    write_table(corners, out)
    write_table(report, out.with_name(out.stem + "_images.csv"))
    n_ok = int(report["ok"].sum())
    if args.report_dir and is_dataset:
        from .report import write_zenith_report, zenith_report

        write_zenith_report(zenith_report(corners, load_dataset(d).truth), args.report_dir)
    if n_ok == 0:
        print(f"hhcal detect: no image had a board ({len(report)} images; reasons in "
              f"{out.with_name(out.stem + '_images.csv')})", file=sys.stderr)
        return 1
    print(f"hhcal detect: board found in {n_ok} of {len(report)} images, {len(corners)} corners -> {out}",
          file=sys.stderr)
    return 0
