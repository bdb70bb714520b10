"""The robustness suite's cases (issue 16, part 3): a random lens and a random scene per seed,
rendered with harness.render and detected blind with harness.detect.

    from harness.robustness import run_case
    case = run_case(seed, "out/robust", boards=8, spp=16)   # Case: truth, corners, report, lens, scene

Case seed s draws its lens with lens_models.random_lens.random_lens(s, model, size_px) and its
scene with scenes.random_scene.random_scene(s, lens, boards, spp, kind); the data set goes to
out_root/seed_<s> (charuco_<s> for ChArUco boards) (a cache hit when it is there already: harness.render's cache key), so its
lens.toml and scene.toml reproduce it. Detection is blind (it reads the images and scene.toml's
board only); the truth is read afterwards, for the measurement (reports.detect_robustness).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from lens_models.random_lens import SIZE_PX, random_lens
from scenes.random_scene import random_scene
from scenes.scene import Scene

from .dataset import load_dataset
from .detect import detect_dataset
from .render import render_dataset


@dataclass
class Case:
    seed: int
    lens: object
    scene: Scene
    truth: pd.DataFrame
    corners: pd.DataFrame
    report: pd.DataFrame


def case_inputs(seed: int, boards: int = 8, spp: int = 16, size_px=SIZE_PX, model: str | None = None,
                kind: str = "chessboard"):
    """(lens, scene) of case seed."""
    lens = random_lens(seed, model=model, size_px=size_px)
    return lens, random_scene(seed, lens, boards=boards, spp=spp, kind=kind)


def run_case(seed: int, out_root, boards: int = 8, spp: int = 16, size_px=SIZE_PX, model: str | None = None,
             progress: bool = False, kind: str = "chessboard") -> Case:
    """Render (or reuse) case seed under out_root/seed_<seed> (charuco: charuco_<seed>), detect it
    blind, read its truth."""
    lens, scene = case_inputs(seed, boards, spp, size_px, model, kind)
    if progress:
        w, h = lens.image_size
        print(f"robustness: seed {seed}: {lens.model_name} {w}x{h} px, field {2 * lens.max_zenith_deg:.0f} deg, "
              f"{scene.count} boards {scene.board.squares[0]}x{scene.board.squares[1]} squares of "
              f"{scene.board.square_mm:g} mm at {scene.poses['distance_mm'][0]:g}-{scene.poses['distance_mm'][1]:g} mm",
              file=sys.stderr, flush=True)
    folder = f"seed_{seed}" if kind == "chessboard" else f"{kind}_{seed}"
    ds_dir = render_dataset(lens, scene, Path(out_root) / folder, progress=progress)
    corners, report = detect_dataset(ds_dir, mode="blind", quiet=not progress)
    truth = load_dataset(ds_dir).truth
    corners = corners.assign(seed=seed)
    report = report.assign(seed=seed)
    return Case(seed, lens, scene, truth.assign(seed=seed), corners, report)


def pooled(cases) -> tuple:
    """(truth, corners, report) of many cases, one table each (their seed column tells them apart)."""
    return tuple(pd.concat([getattr(c, k) for c in cases], ignore_index=True) for k in ("truth", "corners", "report"))
