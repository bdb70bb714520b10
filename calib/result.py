"""A finished calibration: the lens with its [fit] table (SPEC 8), poses, residuals, covariance.

write_result(result, R.toml) writes the lens file and, beside it, R.poses.csv and
R.residuals.csv (each atomically); read_result(R.toml) reads the three back.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

import lens_models as lm

from .checks import CalibError, check_determined
from .problem import BundleProblem, Observations
from .pupil import fit_limit
from .solver import covariance
from common.tables import CORNER_COLUMNS, POSE_COLUMNS, read_corners, read_poses, write_table


@dataclass
class CalibResult:
    lens: object                    # lens_models model; lens.fit is the [fit] table
    poses: pd.DataFrame             # POSE_COLUMNS
    residuals: pd.DataFrame         # corners table + du, dv, zenith_deg
    std: dict                       # one standard deviation per fitted intrinsic
    cov: np.ndarray                 # intrinsics covariance, param_names order (0 for fixed ones)
    param_names: tuple
    stages: list = field(default_factory=list)
    central: "CalibResult | None" = None      # ame: the central fit it started from
    nested: "CalibResult | None" = None       # ame: the no-pupil fit of the nested test

    @property
    def fit(self) -> dict:
        return self.lens.fit

    @property
    def converged(self) -> bool:
        return bool(self.lens.fit["converged"])


def declared_lens(final_model, work, intr, obs_zenith_max):
    """The fitted lens with a declared image circle: observed zenith + 5 deg, inside the monotonic range."""
    zen = min(obs_zenith_max + 5.0, work.monotonic_zenith_deg() - 1e-6, 180.0)
    # rounded down to 1e-6 deg, not 0.01: where the monotonic limit binds just past the outermost
    # corner, a coarser floor declared a circle that left out a corner the lens was fitted to
    zen = np.floor(zen * 1e6) / 1e6
    for _ in range(20):
        try:
            return final_model(intr, zen)
        except lm.LensFileError:
            zen = np.floor((zen - 0.5) * 100) / 100
    return final_model(intr, zen)


def poses_frame(obs: Observations, problem: BundleProblem, x) -> pd.DataFrame:
    _, rv, tv = problem.split(x)
    return pd.DataFrame(np.column_stack([obs.pose_ids, rv, tv]), columns=POSE_COLUMNS).astype({"pose": int})


def residuals_frame(table: pd.DataFrame, obs: Observations, lens, r, P) -> pd.DataFrame:
    """The input corners (sorted by pose, corner) with du, dv and the zenith of each corner's ray."""
    out = table.iloc[obs.order].reset_index(drop=True).copy()
    if "zenith_deg" in out.columns:             # keep a zenith the input carried (e.g. truth's)
        out = out.rename(columns={"zenith_deg": "zenith_input_deg"})
    d = r.reshape(-1, 2)
    out["du"], out["dv"] = d[:, 0], d[:, 1]
    zen = lens.zenith_deg_of_pixel(obs.uv)
    rays_ok = lens.unproject(obs.uv).valid
    zen_p = lm.point_zenith_deg(P)
    out["zenith_deg"] = np.where(rays_ok & np.isfinite(zen), zen, zen_p)
    return out


def fit_table(model, res, n_points, n_params, iterations, seconds, std, sigma, loss) -> dict:
    d = res.residuals.reshape(-1, 2)
    msq = float(np.mean(np.sum(d ** 2, axis=1)))
    return {"model": model, "rms_coord": float(np.sqrt(msq / 2)), "rms_point": float(np.sqrt(msq)),
            "n_points": int(n_points), "n_params": int(n_params), "iterations": int(iterations),
            "seconds": float(seconds), "converged": bool(res.converged), "message": res.message,
            "sigma_px": float(sigma), "loss": loss, "std": std}


def finalize(model_name, fit, obs, table, seconds, opts, res=None, free_intr=None, extra_dof=None) -> CalibResult:
    """Covariance, std, the declared lens, poses and residual tables of a pipeline's final solve."""
    res = fit.res if res is None else res
    free_intr = fit.free_intr if free_intr is None else free_intr
    prob = fit.problem
    P_intr = prob.P
    n_free = int(np.count_nonzero(res.free)) + (fit.n_hyper if extra_dof is None else extra_dof)
    cov_full, sigma = covariance(res, dof_params=n_free)
    cov = cov_full[:P_intr, :P_intr]
    names = tuple(fit.names)
    check_determined(cov[np.ix_(free_intr, free_intr)], [n for n, f in zip(names, free_intr) if f])
    std = {n: float(np.sqrt(cov[i, i])) for i, n in enumerate(names) if free_intr[i]}
    intr = res.x[:P_intr]
    work = prob.make(intr)
    Pc = prob.points(res.x)
    zen_obs = lm.point_zenith_deg(Pc)
    lens = declared_lens(fit.final_model, work, intr, float(np.max(zen_obs)))
    lens.name = f"{model_name} fit"
    iterations = sum(s["iterations"] for s in fit.stages)
    lens.fit = fit_table(model_name, res, obs.view.size, n_free, iterations, seconds, std, sigma, opts.loss)
    if fit.lower is not None:
        held = [n for i, n in enumerate(names) if free_intr[i] and (res.x[i] <= fit.lower[i] or res.x[i] >= fit.upper[i])]
        if held:                    # a parameter on its bound: its std describes the boundary, not the data
            lens.fit["at_bound"] = held
    if prob.nb:                     # the printed board's fitted scale and shear (calib.problem)
        s, k = intr[P_intr - prob.nb:]
        lens.fit["board"] = {"scale_y": float(1.0 + s), "shear": float(k), "std_scale_y": std.get("board_sy", 0.0),
                             "std_shear": std.get("board_shear", 0.0)}
    residuals = residuals_frame(table, obs, lens, res.residuals, Pc)
    limit = fit_limit(residuals)        # residual against the detector's own sigma_px (when the table has it)
    if limit is not None:
        lens.fit["fit_limit"] = limit
    return CalibResult(lens, poses_frame(obs, prob, res.x), residuals, std, cov, names, fit.stages)


def _sidecars(out_toml):
    p = Path(out_toml)
    stem = p.with_suffix("") if p.suffix == ".toml" else p
    return Path(f"{stem}.poses.csv"), Path(f"{stem}.residuals.csv")


def write_result(result: CalibResult, out_toml, force: bool = False) -> None:
    """Lens file with [fit], plus <stem>.poses.csv and <stem>.residuals.csv, all atomic."""
    if not result.converged and not force:
        raise CalibError(f"refusing to write a fit that did not converge ({result.fit.get('message')})")
    poses_csv, resid_csv = _sidecars(out_toml)
    write_table(result.poses, poses_csv)
    write_table(result.residuals, resid_csv)
    lm.save(result.lens, out_toml)          # last: a lens file present means its tables are too


def read_result(toml_path):
    """(lens, poses, residuals) of a written calibration."""
    lens = lm.load(toml_path)
    poses_csv, resid_csv = _sidecars(toml_path)
    return lens, read_poses(poses_csv), read_corners(resid_csv)


__all__ = ["CalibResult", "write_result", "read_result", "CORNER_COLUMNS"]
