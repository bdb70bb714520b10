"""The aperture study's corner sources per configuration (benchmarks/bench_aperture_study.py):
every configuration gets every detection mode of the study (blind and seeded) and its models
fitted on each of them, whatever its study was run with.

Why: a configuration's study (harness.pipeline.run_study) detects only the modes of its own
config. The study run that first filled reports/out/aperture took f/11 and f/5.6 with
`--corners seeded` (blind detection of an aperture render took 10-21 min per configuration) and
a later run read them back (--only / --reuse), so those f-numbers had seeded corners only, with
no sign of it but the missing rows. complete_detection detects the missing modes on the study's
own data set (blind: the images and the board alone, as everywhere; seeded: from the truth), and
fits_on fits the study's models on a corner source its own fits did not use (outliers rejected as
run_study does, under the same judge), into <study>/<mode>_fits/.

blur_control: the chief-ray render with a Gaussian blur and no aperture, detected seeded (a
symmetric blur, to tell a detector's blur bias from the bundle's own offset)."""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import lens_models as lm
from common.atomic import atomic_write_text


def _say(msg, quiet):
    if not quiet:
        print(f"bench_aperture_study: {msg}", file=sys.stderr, flush=True)


def complete_detection(study: Path, modes, quiet=False) -> dict:
    """Detect each of modes the study lacks (no corners_<mode>.csv) on study/dataset; write
    corners_<mode>.csv and detect_<mode>_images.csv. Returns {mode: {seconds, images_ok, corners}}
    for the modes detected here (none when the study has them all)."""
    from common.tables import write_table
    from harness.detect import detect_dataset

    done = {}
    ds = study / "dataset"
    for mode in modes:
        if (study / f"corners_{mode}.csv").is_file():
            continue
        if not (ds / "manifest.json").is_file():
            raise lm.HhcalError(f"{study}: no data set to detect {mode} corners on")
        _say(f"{study.name}: {mode} corners missing: detecting them on {ds}", quiet)
        t0 = time.perf_counter()
        corners, report = detect_dataset(ds, mode=mode, quiet=quiet)
        write_table(corners, study / f"corners_{mode}.csv")
        write_table(report, study / f"detect_{mode}_images.csv")
        done[mode] = {"seconds": time.perf_counter() - t0, "images_ok": int(report["ok"].sum()),
                      "images": int(len(report)), "corners": int(len(corners))}
        _say(f"{study.name}: {mode}: {done[mode]['corners']} corners on {done[mode]['images_ok']} of "
             f"{done[mode]['images']} images in {done[mode]['seconds']:.0f} s", quiet)
    return done


def fits_on(study: Path, cfg, mode: str, quiet=False) -> Path | None:
    """The study's models (cfg.models) fitted on its corners_<mode>.csv into study/<mode>_fits/ (kept
    when all are there); None without those corners. Outliers rejected as run_study does: judged
    by the non-central model (else the first), every model then fitted to the corners it kept."""
    import calib
    from calib.fit import pipeline
    from common.tables import read_corners
    from harness.pipeline import fit_rejecting_outliers

    src, sdir = study / f"corners_{mode}.csv", study / f"{mode}_fits"
    if not src.is_file():
        return None
    if all((sdir / f"{m}.toml").is_file() for m in cfg.models):
        return sdir
    sdir.mkdir(parents=True, exist_ok=True)
    size = tuple(json.loads((study / "summary.json").read_text())["truth"]["image_size"])
    corners = read_corners(src)
    order = {m: (cfg.central_order if pipeline(m)[1] is not None else None) for m in cfg.models}
    fit = lambda m, c: calib.calibrate(c, m, size, order=order[m], **cfg.calib.get(m, {}))  # noqa: E731
    judge = next((m for m in cfg.models if not lm.model_class(m).central), cfg.models[0])
    _say(f"{study.name}: {', '.join(cfg.models)} on the {mode} corners", quiet)
    first, kept, _ = fit_rejecting_outliers(lambda c: fit(judge, c), corners, cfg.outlier_sigma)
    for m in cfg.models:
        calib.write_result(first if m == judge else fit(m, kept), sdir / f"{m}.toml", force=True)
    return sdir


def blurred_copy(src: Path, dst: Path, blur_px: float) -> Path:
    """The chief-ray data set src with a Gaussian blur (the render's own blur_px effect) on every image,
    written as a data set dst (its manifest's hashes those of the new files)."""
    from harness.dataset import load_dataset, read_image, sha256
    from harness.render import apply_effects, write_exr, write_png

    ds = load_dataset(src)
    if (dst / "manifest.json").is_file():
        return dst
    (dst / "images").mkdir(parents=True, exist_ok=True)
    for name in ("lens.toml", "scene.toml", "poses.csv", "truth.csv"):
        shutil.copyfile(src / name, dst / name)
    fx = {"blur_px": float(blur_px), "shot_noise": 0.0, "noise": 0.0, "bit_depth": "float"}
    for path in ds.image_paths:
        img = apply_effects(read_image(path), fx, 0, 0)
        write_exr(dst / "images" / path.name, img)
        write_png(dst / "images" / (path.stem + ".png"), img)
    man = json.loads((src / "manifest.json").read_text())
    man["files"] = {f: sha256(dst / f) for f in man["files"]}
    man["derived"] = {"from": str(src), "blur_px": float(blur_px)}
    atomic_write_text(dst / "manifest.json", json.dumps(man, indent=2) + "\n")
    return dst


def blur_control(out: Path, blur_px: float, quiet: bool) -> Path:
    """OUT/chief_blur<s>/: the chief data set blurred, detected seeded (corners_seeded.csv)."""
    study = out / f"chief_blur{blur_px:g}"
    if not (study / "corners_seeded.csv").is_file():
        blurred_copy(out / "chief" / "dataset", study / "dataset", blur_px)
        _say(f"chief + blur {blur_px:g} px: seeded detection", quiet)
        complete_detection(study, ["seeded"], quiet)
    return study
