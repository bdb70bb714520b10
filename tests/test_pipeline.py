"""The study pipeline's own pieces: configs, truth lens, corner noise, hold-out split."""
import numpy as np
import pandas as pd
import pytest

import lens_models as lm
from harness.pipeline import (ConfigError, StudyConfig, add_noise, load_config, scene_dict, split_held_out,
                              truth_lens)
from lens_models.examples import example_lens
from tests.conftest import ROOT


def test_default_bench_config_loads():
    cfg = load_config(ROOT / "scenes" / "bench_default.toml")
    assert cfg.models == ("ocam", "ame")
    assert (ROOT / "scenes" / "synth_default.toml").samefile(cfg.scene)


@pytest.mark.parametrize("text, reason", [
    ('lens = "pancam_like"\nmodles = ["ocam"]\n', "unknown key 'modles'"),
    ('corners = "magic"\n', "corners = 'magic'"),
    ('models = ["ocam", "zeiss"]\n', "models = "),
    ('central_order = 1\n', "central_order = 1"),
    ('noise_px = -0.1\n', "noise_px = -0.1"),
    ('held_out_every = 1\n', "held_out_every = 1"),
    ('lens = \n', "not a TOML file"),
])
def test_bad_configs_name_the_key(tmp_path, text, reason):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=reason.replace("(", r"\(").replace("[", r"\[")):
        load_config(f)


def test_shift_scale_multiplies_the_pupil_only(tmp_path):
    base = lm.builtin("pancam_strong")
    m = truth_lens(StudyConfig(lens="pancam_strong", shift_scale=2.5))
    assert m.b2 == pytest.approx(2.5 * base.b2, rel=1e-15) and m.c2 == pytest.approx(2.5 * base.c2, rel=1e-15)
    assert np.array_equal(m.poly, base.poly) and m.hh.tolist() == base.hh.tolist()
    with pytest.raises(ConfigError, match="needs a truth lens with pupil terms"):
        lm.save(example_lens("ocam"), tmp_path / "ocam.toml")
        truth_lens(StudyConfig(lens=str(tmp_path / "ocam.toml"), shift_scale=2.0))


def test_scene_overrides_and_seed():
    d = scene_dict(StudyConfig(scene={"seed": 1, "render": {"spp": 16}},
                               scene_overrides={"render.spp": 4, "poses.count": 7}, seed=9))
    assert d == {"seed": 9, "render": {"spp": 4}, "poses": {"count": 7}}


def test_noise_is_reproducible_and_has_the_asked_sigma():
    c = pd.DataFrame({"pose": np.repeat(np.arange(200), 50), "u": 0.0, "v": 0.0})
    a, b = add_noise(c, 0.3, seed=4), add_noise(c, 0.3, seed=4)
    assert a.equals(b) and not a.equals(add_noise(c, 0.3, seed=5))
    sd = np.std(np.concatenate([a["u"], a["v"]]))
    assert abs(sd / 0.3 - 1) < 4 / np.sqrt(2 * len(c))      # 4 sigma of the sample SD
    # the corners' uncertainty follows: the added noise alone, or in quadrature with a detector's sigma_px
    assert np.all(a["sigma_px"] == 0.3)
    assert np.allclose(add_noise(c.assign(sigma_px=0.4), 0.3, seed=4)["sigma_px"], 0.5, rtol=1e-15)
    assert add_noise(c, 0.0, seed=4) is c


def test_held_out_split_is_by_pose():
    from calib.checks import MIN_CORNERS_PER_VIEW

    n = MIN_CORNERS_PER_VIEW + 2
    sizes = {p: (2 if p == 9 else n) for p in range(10)}       # pose 9: a board mostly not found
    c = pd.DataFrame([(p, k) for p, m in sizes.items() for k in range(m)], columns=["pose", "corner"])
    train, held = split_held_out(c, 5)
    # every 5th pose (4, 9) held out; 9 has too few corners for a pose fit, so it is in neither set
    assert sorted(held["pose"].unique()) == [4]
    assert sorted(train["pose"].unique()) == [0, 1, 2, 3, 5, 6, 7, 8]
    assert len(train) + len(held) == len(c) - sizes[9]


class _Fit:
    def __init__(self, residuals):
        self.residuals = residuals


def test_outlier_rejection_drops_gross_errors_only(rng):
    from harness.pipeline import fit_rejecting_outliers

    n = 600
    corners = pd.DataFrame({"pose": np.repeat(np.arange(20), 30), "corner": np.tile(np.arange(30), 20)})
    noise = pd.DataFrame({"du": rng.normal(0, 0.07, n), "dv": rng.normal(0, 0.07, n)})
    noise.loc[[5, 77], "dv"] = [12.0, -3.0]        # two misdetections
    calls = []

    def fit(c):          # a stand-in fit whose residuals are the noise of the corners it is given
        calls.append(len(c))
        idx = c["pose"] * 30 + c["corner"]
        return _Fit(pd.concat([c.reset_index(drop=True), noise.loc[idx].reset_index(drop=True)], axis=1))

    res, kept, rejected = fit_rejecting_outliers(fit, corners, 5.0)
    assert sorted(zip(rejected["pose"], rejected["corner"])) == [(0, 5), (2, 17)]
    assert len(kept) == n - 2 and calls == [n, n - 1, n - 2]     # the worst first, then the next
    exact = noise * 1e-9                            # round-off residuals: nothing is an outlier
    _, kept, rejected = fit_rejecting_outliers(lambda c: _Fit(pd.concat(
        [c.reset_index(drop=True), exact.loc[c["pose"] * 30 + c["corner"]].reset_index(drop=True)], axis=1)),
        corners, 5.0)
    assert len(rejected) == 0 and len(kept) == n
