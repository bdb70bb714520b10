"""hhcal lens: show a lens (zenith map, IFOV, pupil), convert between TOML and OCamCalib, scale it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import lens_models as lm


def add_arguments(p):
    p.add_argument("lens", help="lens file, OCamCalib calib_results.txt, or built-in name (name@scale)")
    p.add_argument("--out", help="write the lens here (.toml, or .txt for OCamCalib; ocam only)")
    p.add_argument("--scale", type=float, help="scale the lens to a sensor this many times the size")
    p.add_argument("--plot-dir", help="traced lenses: write <name>_facts.png (image height, pupil, caustic) and <name>_illumination.csv/.png (relative illumination, issue 17) here")


def run(args):
    m = lm.resolve(args.lens)
    if args.scale:
        m = lm.scale(m, args.scale)
    print(f"{m.model_name} {m.name!r} {m.image_size[0]}x{m.image_size[1]}, max zenith {m.max_zenith_deg:g} deg")
    for k, v in m.param_dict().items():
        print(f"  {k:>4} = {v:.10g}")
    if hasattr(m, "rho_max"):
        print(f"  image circle: rho_max = {m.rho_max:.3f} px")
        print("   rho px   zenith deg   IFOV deg/px   pupil r mm   pupil z mm")
        for rho in np.linspace(0, m.rho_max, 11):
            ro, zo, _, _ = m.meridian(np.array([rho]))
            print(f"  {rho:7.1f}   {m.zenith(rho):10.4f}   {m.ifov(rho):11.5f}   {ro[0]:10.4f}   {zo[0]:10.4f}")
    if m.model_name == "traced":
        from harness import traced_report

        print(traced_report.facts_text(m))
        if m.samples_aperture or args.plot_dir:
            print(traced_report.apertures_text(m))
        if args.plot_dir:
            print(f"wrote {traced_report.plot_facts(m, Path(args.plot_dir) / f'{m.name or m.prescription.name}_facts.png')}")
            for f in traced_report.write_illumination(m, args.plot_dir):
                print(f"wrote {f}")
    if args.out:
        lm.save(m, args.out)
        print(f"wrote {args.out}")
    return 0
