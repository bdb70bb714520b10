"""Issue 17 part 4: the measured pixel response ([render] psf, scenes.psf, harness.render.apply_effects).

The reference is scipy.signal.fftconvolve (an FFT product, another code path than the direct
convolution apply_effects uses) on images padded with their edge pixels, so the whole image is
compared, borders included; a delta must come back as the normalised kernel itself, unflipped
about the delta (a convolution, not a correlation)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import fftconvolve

from harness.render import apply_effects
from scenes.scene import SceneError, load_scene

BASE = {"seed": 3, "board": {"squares": [10, 7], "square_mm": 60.0},
        "poses": {"count": 2, "distance_mm": [900.0, 1000.0]}}


def scene_with(render: dict):
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    d["render"] = render
    return load_scene(d)


def random_kernel(rng, h, w):
    k = rng.random((h, w)) ** 3          # asymmetric, positive, not normalised
    k[rng.integers(h), rng.integers(w)] += 2.0
    return k


def edge_padded_reference(img, k):
    """fftconvolve of the image extended by its nearest pixels (scipy.ndimage's mode "nearest")."""
    ph, pw = k.shape[0] // 2, k.shape[1] // 2
    pad = np.pad(img, ((ph, ph), (pw, pw)), mode="edge")
    return fftconvolve(pad, k / k.sum(), mode="valid")


def effects(img, path):
    r = scene_with({"psf": str(path)}).render
    return apply_effects(img, r, seed=3, pose=0).astype(np.float64)


def test_delta_returns_the_normalised_kernel(tmp_path, rng):
    for h, w in ((5, 7), (9, 3), (1, 11)):
        k = random_kernel(rng, h, w)
        np.save(tmp_path / "k.npy", k)
        img = np.zeros((40, 50))
        r, c = rng.integers(12, 28), rng.integers(12, 38)
        img[r, c] = 1.0
        out = effects(img.astype(np.float32), tmp_path / "k.npy")
        want = np.zeros_like(img)
        want[r - h // 2:r + h // 2 + 1, c - w // 2:c + w // 2 + 1] = k / k.sum()
        assert np.abs(out - want).max() < 1e-7           # float32 output
        assert np.abs(out - fftconvolve(img, k / k.sum(), mode="same")).max() < 1e-7
        assert abs(out.sum() - 1.0) < 1e-6


def test_edges_and_texture_match_fftconvolve_borders_included(tmp_path, rng):
    k = random_kernel(rng, 7, 5)
    np.savetxt(tmp_path / "k.csv", k, delimiter=",")
    yy, xx = np.mgrid[0:61, 0:47]
    ang = rng.uniform(0, np.pi)
    img = ((np.cos(ang) * (xx - 20.3) + np.sin(ang) * (yy - 31.7)) > 0).astype(float) * 0.8 + 0.1
    img += 0.05 * rng.random(img.shape)                # texture up to the image border
    out = effects(img.astype(np.float32), tmp_path / "k.csv")
    ref = edge_padded_reference(img.astype(np.float32).astype(np.float64), k)
    assert out.shape == img.shape
    assert np.abs(out - ref).max() < 1e-6
    # the same kernel scaled and written as .npy gives the same image (normalised, either format)
    np.save(tmp_path / "k.npy", 7.5 * k)
    assert np.abs(effects(img.astype(np.float32), tmp_path / "k.npy") - out).max() < 1e-6


def test_each_channel_alone_and_after_the_gaussian(tmp_path, rng):
    k = random_kernel(rng, 3, 5)
    np.save(tmp_path / "k.npy", k)
    img = rng.random((30, 34, 3)).astype(np.float32)
    r = scene_with({"psf": str(tmp_path / "k.npy"), "blur_px": 0.8}).render
    out = apply_effects(img, r, seed=3, pose=0).astype(np.float64)
    from scipy.ndimage import gaussian_filter

    for ch in range(3):            # no crosstalk: each channel from its own input only
        g = gaussian_filter(img[..., ch].astype(np.float64), 0.8, mode="nearest")
        assert np.abs(out[..., ch] - edge_padded_reference(g, k)).max() < 1e-6


BAD = {
    "missing.npy": (None, "no such kernel file"),
    "k.txt": (np.ones((3, 3)), "must end in .npy or .csv"),
    "even.npy": (np.ones((4, 3)), "sides must be odd"),
    "cube.npy": (np.ones((3, 3, 3)), "2-D array"),
    "neg.npy": (np.array([[0.0, -0.1, 0.0], [0.2, 1.0, 0.2], [0.0, 0.1, 0.0]]), "negative value"),
    "nan.csv": ("1,2,3\n4,nan,6\n7,8,9\n", "non-finite"),
    "zero.csv": ("0,0,0\n", "sums to 0"),
    "text.csv": ("1,2,a\n4,5,6\n7,8,9\n", "not a numeric .csv kernel"),
    "ragged.csv": ("1,2,3\n4,5\n7,8,9\n", "not a numeric .csv kernel"),
    "object.npy": (np.array([[{"a": 1}]], dtype=object), "not a numeric .npy kernel"),
    "complex.npy": (np.ones((3, 3), dtype=complex), "real numbers"),
    "garbage.npy": (b"not an npy file at all", "not a numeric .npy kernel"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_kernel_files_are_one_line(tmp_path, name):
    data, words = BAD[name]
    p = tmp_path / name
    if isinstance(data, np.ndarray):
        np.save(p, data, allow_pickle=True) if p.suffix == ".npy" else np.savetxt(p, data)
        if p.suffix == ".npy" and not p.exists():
            p.with_suffix(".npy.npy").rename(p)
    elif isinstance(data, bytes):
        p.write_bytes(data)
    elif isinstance(data, str):
        p.write_text(data)
    with pytest.raises(SceneError) as e:
        scene_with({"psf": str(p)})
    msg = str(e.value)
    assert words in msg and "\n" not in msg and "render.psf" in msg


def test_canonical_scene_pins_the_kernel(tmp_path, monkeypatch):
    import tomllib

    np.save(tmp_path / "k.npy", np.ones((3, 3)))
    monkeypatch.chdir(tmp_path)                        # relative to the working directory, like `lens`
    s = scene_with({"psf": "k.npy"})
    assert s.render["psf"] == str((tmp_path / "k.npy").resolve()) and len(s.render["psf_sha256"]) == 64
    again = load_scene(tomllib.loads(s.to_toml()))
    assert again.to_toml() == s.to_toml()
    np.save(tmp_path / "k.npy", np.ones((5, 5)))      # the kernel changed after the scene was written
    with pytest.raises(SceneError, match="has changed since this scene was written"):
        load_scene(tomllib.loads(s.to_toml()))
    with pytest.raises(SceneError, match="psf_sha256 is given without render.psf"):
        scene_with({"psf_sha256": "0" * 64})
    assert "psf" not in scene_with({}).to_toml()       # no key: the scene (and cache keys) as before


def test_cli_render_refuses_a_bad_kernel(tmp_path, capsys):
    from harness.cli import main
    from common import tomlw

    np.save(tmp_path / "even.npy", np.ones((2, 2)))
    d = dict(BASE, render={"psf": str(tmp_path / "even.npy")}, lens="pancam_like@0.125")
    (tmp_path / "scene.toml").write_text(tomlw.dumps(d))
    rc = main(["render", "--scene", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "sides must be odd" in err[0]
    assert not (tmp_path / "out").exists()
