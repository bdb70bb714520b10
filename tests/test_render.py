"""The Mitsuba harness (issue 3): sensor rays, an independent renderer, image geometry against
truth, one kernel for all poses, determinism and the cache, data set files and errors.

Small on purpose (lens scaled to 256-1024 px, few poses): the whole file runs in about a minute
on 2 cores.
"""
import argparse
import copy
import json
import time

import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from common.rotations import rodrigues_to_matrix
from harness import render as hr
from harness import sensor as hs
from harness.dataset import DatasetError, load_dataset, read_image
from harness.numpy_render import render_reference
from scenes.scene import load_scene
from lens_models.examples import example_lens

from conftest import ROOT

pytestmark = pytest.mark.mitsuba
mi = pytest.importorskip("mitsuba")
dr = pytest.importorskip("drjit")

CI_SMALL = ROOT / "scenes" / "ci_small.toml"


def scene_variant(**overrides):
    """ci_small with dotted overrides, e.g. render__spp=64."""
    d = load_scene(CI_SMALL).to_dict()
    for key, v in overrides.items():
        table, name = key.split("__")
        d[table][name] = v
    return load_scene(d)


def pose_rt(poses, k):
    row = poses.iloc[k]
    return rodrigues_to_matrix(row[["rx", "ry", "rz"]].to_numpy(float)), row[["tx", "ty", "tz"]].to_numpy(float)


@pytest.fixture(scope="module")
def small_dataset(render_cache):
    """ci_small, rendered once per run (the session's content-addressed cache); read only."""
    return hr.render_cached(None, CI_SMALL, render_cache, progress=False)


# --- sensor ----------------------------------------------------------------------------------

LENSES = {"ame_strong": lambda: lm.resolve("pancam_strong@0.25"), "raytable": lambda: example_lens("raytable").scaled(0.5),
          "ocam": lambda: example_lens("ocam").scaled(0.25), "kb": lambda: example_lens("kb").scaled(0.25), "pinhole": lambda: example_lens("pinhole").scaled(0.25)}


@pytest.mark.parametrize("name", list(LENSES))
def test_sensor_rays_equal_unproject(name, rng):
    """Film sample -> (u, v) = (s W - 0.5, s H - 0.5) -> the lens's own ray, moved by the pose."""
    lens = LENSES[name]()
    hs.set_variant("llvm_ad_rgb")
    scene = mi.load_dict({"type": "scene", "sensor": hs.sensor_dict(lens, 1, "independent")})
    sensor = hs.lens_sensor(scene)
    w, h = lens.image_size
    # every pixel centre of a coarse grid, plus random film positions
    gx, gy = np.meshgrid((np.arange(0, w, 7) + 0.5) / w, (np.arange(0, h, 5) + 0.5) / h)
    s = np.concatenate([np.stack([gx.ravel(), gy.ravel()], -1), rng.uniform(0, 1, (4000, 2))]).astype(np.float32)
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([120.0, -40.0, 900.0])
    sensor.set_pose(R, t)
    ray, weight = sensor.sample_ray(0.0, 0.5, mi.Point2f(s[:, 0], s[:, 1]), mi.Point2f(0.5, 0.5))
    o = np.array(ray.o).T
    d = np.array(ray.d).T
    wgt = np.array(weight)[0]
    q = np.stack([s[:, 0].astype(np.float64) * w - 0.5, s[:, 1].astype(np.float64) * h - 0.5], -1)
    ref = lens.unproject(q)
    assert ref.valid.any() and (~ref.valid).any()
    np.testing.assert_array_equal(wgt, ref.valid.astype(np.float32))       # zero weight outside the image circle
    v = ref.valid
    o_ref = (ref.origin[v] - t) @ R            # camera -> board frame: R^T (o - t)
    d_ref = ref.direction[v] @ R
    assert np.abs(d[v] - d_ref).max() < 2e-6                              # float32 direction
    assert np.abs(o[v] - o_ref).max() < 2e-4                              # mm: float32 at ~1 m from the board origin
    if not lens.central:
        # the pupil moves (mm): a sensor ignoring it would be off by far more than the tolerance
        assert np.abs(ref.origin[v]).max() > 0.5


def test_scalar_variant_refused():
    with pytest.raises(hs.VariantError, match="scalar"):
        hs.set_variant("scalar_rgb")


# --- an independent renderer -------------------------------------------------------------------

@pytest.mark.parametrize("spec", ["pancam_strong@0.125", "raytable"])
def test_numpy_reference_agrees_pixel_by_pixel(spec):
    lens = lm.resolve(spec) if spec != "raytable" else example_lens("raytable").scaled(0.25)
    sc = scene_variant(render__sampler="grid", render__spp=16, poses__count=3)
    poses = hr.generate_poses(sc, lens)
    rnd = hr.BoardRenderer(lens, sc)
    for k in range(3):
        R, t = pose_rt(poses, k)
        img = rnd.render(R, t, hr.pose_seed(sc.seed, k))
        ref = render_reference(lens, sc.board, R, t, 16, sc.render["background"])
        board_px = np.mean(np.abs(ref - sc.render["background"]) > 0.05)
        assert board_px > 0.01, "the board must be in the picture"
        assert np.mean(np.abs(img - ref)) < 1e-3
    # the comparison has teeth: the same reference half a pixel off differs by far more
    lens_shifted = lens.scaled(1.0)
    lens_shifted.center = lens_shifted.center + 0.5
    ref_off = render_reference(lens_shifted, sc.board, R, t, 16, sc.render["background"])
    assert np.mean(np.abs(img - ref_off)) > 3e-3


def test_poses_do_not_recompile_the_kernel():
    lens = lm.resolve("pancam_like@0.125")
    sc = scene_variant(poses__count=4)
    poses = hr.generate_poses(sc, lens)
    rnd = hr.BoardRenderer(lens, sc)
    compiled = []
    for k in range(4):
        R, t = pose_rt(poses, k)
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            rnd.render(R, t, hr.pose_seed(sc.seed, k))
            hist = dr.kernel_history([dr.KernelType.JIT])
        compiled.append(sum(1 for e in hist if not e.get("cache_hit", 0)))
    assert compiled[1:] == [0, 0, 0], f"kernels compiled per pose: {compiled}"


# --- image geometry against truth --------------------------------------------------------------

def local_spacing(uv):
    """(ny, nx) distance from each corner to its nearest of the 8 grid neighbours (px)."""
    ny, nx, _ = uv.shape
    pad = np.full((ny + 2, nx + 2, 2), np.nan)
    pad[1:-1, 1:-1] = uv
    out = np.full((ny, nx), np.inf)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            if dj or di:
                out = np.fmin(out, np.linalg.norm(pad[1 + dj:ny + 1 + dj, 1 + di:nx + 1 + di] - uv, axis=-1))
    return out


def refine_from_truth(img, truth_pose, board, lens, rng):
    """The project's seeded refinement (harness.detect: cornerSubPix, then the edge model) from
    truth + U(-0.5, 0.5) px per coordinate, windows from the truth grid's local spacing."""
    from harness import detect as D

    nx, ny = board.inner
    uv = truth_pose[["u", "v"]].to_numpy()
    vis = truth_pose["visible"].to_numpy() == 1
    seed = np.where(vis[:, None], uv, np.nan)
    start = seed + rng.uniform(-0.5, 0.5, uv.shape)
    res = D.detect_seeded(img, D.board_from_inner((nx, ny), board.square_mm), seed, start,
                          valid=D.image_circle_mask(lens))
    return res.uv[vis]


RIM_PX = 3.0


def test_corner_geometry_matches_truth_in_every_zenith_bin(tmp_path, rng):
    """The issue's check: at 16 spp, refinement seeded from truth + random 0.5 px offsets lands
    within 0.15 px of truth for >= 95% of the visible corners in every 20-degree zenith bin, the
    hyper-hemispherical ones included, and the median error per bin stays below 0.05 px (a
    half-pixel, orientation or pupil-sign error gives 0.5-1 px).

    Measured (1024 px, this scene and seed): 100% in every bin. Plain cornerSubPix reaches only
    0.77-0.85 in the bins beyond 100 deg, from its bias on acute, curved corners (it kept the same
    errors at 256 spp); the edge model of harness.detect.subpix removes it. Pixels outside the image
    circle are left out of the fit (detect.image_circle_mask); only corners within RIM_PX of the
    circle's edge are not judged (under 2% of them): there the rim cuts the junction itself, the
    edge model does not fit and the corner is dropped.
    """
    sc = scene_variant(render__image_scale=0.5, render__spp=16)
    ds = load_dataset(hr.render_dataset(None, sc, tmp_path / "geo", progress=False))
    rows = []
    for k, path in enumerate(ds.image_paths):
        tp = ds.truth[ds.truth["pose"] == k]
        got = refine_from_truth(read_image(path), tp, sc.board, ds.lens, rng)
        g = tp[tp["visible"] == 1]
        err = np.linalg.norm(got - g[["u", "v"]].to_numpy(), axis=1)
        rows.append(pd.DataFrame({"zen": g["zenith_deg"], "err": np.where(np.isfinite(err), err, np.inf),
                                  "rim": ds.lens.rho_max - g["rho_px"].to_numpy()}))
    r = pd.concat(rows)
    assert (r["rim"] <= RIM_PX).mean() < 0.02
    r = r[r["rim"] > RIM_PX]
    r["bin"] = (r["zen"] // 20 * 20).astype(int)
    frac = r.groupby("bin")["err"].apply(lambda e: np.mean(e < 0.15))
    median = r.groupby("bin")["err"].median()
    count = r.groupby("bin").size()
    assert set(frac.index) >= {0, 20, 40, 60, 80, 100, 120}, f"bins covered: {sorted(frac.index)}"
    assert count.loc[[80, 100, 120]].min() >= 20, "too few hyper-hemispherical corners to judge"
    assert (median < 0.05).all(), f"median error per bin: {median.round(3).to_dict()}"
    assert (frac >= 0.95).all(), f"fraction within 0.15 px per bin: {frac.round(3).to_dict()}"


# --- data set, determinism, cache --------------------------------------------------------------

def test_dataset_files_and_truth(small_dataset):
    ds = load_dataset(small_dataset)
    sc = load_scene(CI_SMALL)
    assert ds.lens.image_size == (512, 512) and len(ds.poses) == sc.count == len(ds.image_paths)
    for f in ["lens.toml", "scene.toml", "poses.csv", "truth.csv", "manifest.json"]:
        assert (small_dataset / f).is_file()
    man = ds.manifest
    assert set(man["files"]) >= {"truth.csv", "images/pose_000.exr", "images/pose_000.png"}
    assert len(man["timings"]["per_pose_s"]) == sc.count and man["versions"]["mitsuba"] == mi.__version__
    assert list(ds.truth.columns[:11]) == ["pose", "corner", "X", "Y", "Z", "u", "v", "zenith_deg", "rho_px",
                                           "visible", "in_sensor"]
    vis = ds.visible
    assert len(vis) > 0.8 * len(ds.truth) and vis[["u", "v"]].notna().all().all()
    assert (ds.truth["zenith_deg"] > 90).sum() > 50, "ci_small must reach the hyper-hemispherical field"
    exr = read_image(ds.image_paths[0])
    png = read_image(ds.image_paths[0].with_suffix(".png"))
    assert exr.dtype == np.float32 and exr.shape == (512, 512)
    assert np.abs(exr - png).max() <= 0.5 / 255 + 1e-6
    # the truth pixels against the written lens and poses by the other code path: each corner, moved
    # into the camera frame by OpenCV's Rodrigues (not the project's rotations), must lie on the lens
    # ray that unproject gives for its truth pixel, in front of the ray's origin
    import cv2
    P = np.empty((len(vis), 3))
    for k, r in enumerate(vis.merge(ds.poses, on="pose").itertuples()):
        R, _ = cv2.Rodrigues(np.array([r.rx, r.ry, r.rz], float))
        P[k] = R @ np.array([r.X, r.Y, r.Z], float) + np.array([r.tx, r.ty, r.tz], float)
    rays = ds.lens.unproject(vis[["u", "v"]].to_numpy())
    w = P - rays.origin
    along = np.sum(w * rays.direction, axis=1)
    miss = np.linalg.norm(w - along[:, None] * rays.direction, axis=1)
    assert rays.valid.all() and (along > 0).all()
    # float64 projections: 1e-9 rad off the ray is under 2e-7 px (this lens has >= 0.37 deg/px); a
    # half-pixel convention slip or a wrong pose is >= 1e-3 rad
    assert (miss / along).max() < 1e-9, f"max angle off the ray {(miss / along).max():.3g} rad"


def test_same_inputs_give_identical_outputs_and_a_cache_hit(small_dataset, tmp_path):
    other = tmp_path / "again"
    hr.render_dataset(None, CI_SMALL, other, progress=False)
    a, b = json.loads((small_dataset / "manifest.json").read_text()), json.loads((other / "manifest.json").read_text())
    assert a["cache_key"] == b["cache_key"]
    assert a["files"] == b["files"]                       # every image and table bit for bit
    # a second run is a no-op
    stamp = {p: p.stat().st_mtime_ns for p in other.rglob("*") if p.is_file()}
    t0 = time.perf_counter()
    hr.render_dataset(None, CI_SMALL, other, progress=False)
    assert time.perf_counter() - t0 < 5
    assert stamp == {p: p.stat().st_mtime_ns for p in other.rglob("*") if p.is_file()}
    # a damaged file is not trusted: the folder is rendered again, identically
    (other / "images" / "pose_003.exr").write_bytes(b"broken")
    hr.render_dataset(None, CI_SMALL, other, progress=False)
    assert json.loads((other / "manifest.json").read_text())["files"] == a["files"]
    # another seed is another data set
    sc = load_scene(CI_SMALL).to_dict()
    sc["seed"] = 8
    assert hr.cache_key(lm.resolve("pancam_like@0.25"), load_scene(sc)) != a["cache_key"]


def test_image_effects_deterministic_and_as_specified():
    img = np.full((200, 200), 0.25, dtype=np.float32)
    img[:, 100:] = 0.81
    base = load_scene(CI_SMALL).render
    off = hr.apply_effects(img, base, 1, 0)
    np.testing.assert_array_equal(off, img)             # all off by default
    r = dict(base, noise=0.01, shot_noise=0.02, bit_depth=16)
    a, b = hr.apply_effects(img, r, 1, 0), hr.apply_effects(img, r, 1, 0)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, hr.apply_effects(img, r, 1, 1))        # another pose, other noise
    for level, half in ((0.25, slice(0, 100)), (0.81, slice(100, 200))):
        expect = np.sqrt(0.01 ** 2 + 0.02 ** 2 * level)
        assert abs(a[:, half].std() / expect - 1) < 0.05
    assert np.allclose(a * 65535, np.round(a * 65535), atol=2e-3)
    q8 = hr.apply_effects(img, dict(base, bit_depth=8), 1, 0)
    assert set(np.unique(np.round(q8 * 255, 3))) <= set(np.arange(256.0))
    blurred = hr.apply_effects(img, dict(base, blur_px=2.0), 1, 0)
    assert blurred[0, 99] > 0.3 and blurred[0, 100] < 0.76 and abs(blurred[:, 50:150].mean() - img[:, 50:150].mean()) < 1e-6


def test_render_cli_and_errors(small_dataset, tmp_path, capsys):
    p = argparse.ArgumentParser()
    hr.add_arguments(p)
    args = p.parse_args(["--scene", str(CI_SMALL), "--out", str(small_dataset), "--quiet"])
    assert hr.run(args) == 0
    assert str(small_dataset) in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text((CI_SMALL.read_text()).replace("[poses]", "[poses]\nzenith = 3"))
    with pytest.raises(lm.HhcalError, match="unknown key poses.zenith"):
        hr.run(p.parse_args(["--scene", str(bad), "--out", str(tmp_path / "x")]))
    assert not (tmp_path / "x" / "manifest.json").exists()
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_dataset(tmp_path)
    (tmp_path / "cut.exr").write_bytes((small_dataset / "images" / "pose_000.exr").read_bytes()[:3000])
    with pytest.raises(DatasetError, match="unreadable EXR"):
        read_image(tmp_path / "cut.exr")
    (tmp_path / "cut.png").write_bytes((small_dataset / "images" / "pose_000.png").read_bytes()[:300])
    with pytest.raises(DatasetError, match="unreadable or truncated"):
        read_image(tmp_path / "cut.png")
