"""Stages every calibration pipeline shares: options, the finished fit, one solver run, the
central linear initialisation, moving a vector between models by parameter name, poses with
the intrinsics fixed.

A pipeline's vector is x = [intrinsics, poses]: the model's own parameters (model.params
order), then what the pipeline adds (AME's rho_s when searched, the board terms of
board_affine, calib.problem), then six numbers per view. Which slots are fixed, bounded or
zeroed comes from the model (param_groups, fixed_mask), never from indices written here.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, fields
from typing import Callable

import numpy as np

from ..checks import CalibError
from ..init_central import linear_init, search_center
from ..init_poses import poses_from_rays
from ..problem import BOARD_NAMES, BundleProblem, Observations
from ..solver import LOSSES, SolveResult, solve

WORK_ZENITH = 179.0          # working models: valid range = monotonic range, not a declared circle
STAGE_FTOL = 1e-6            # intermediate stages only bring the next one into its basin
CENTRAL_INIT_ORDER = 4       # polynomial order of the linear init that other families start from


@dataclass
class Options:
    """Calibration options (all keyword arguments of calib.calibrate)."""

    loss: str = "linear"             # robust loss: linear | huber | soft_l1 | cauchy
    f_scale: float = 1.0             # px: residual norm where the robust loss bends
    max_iter: int = 200
    center_search: bool = True
    rho_s: float | None = None       # ame: fixed rho_s (px) instead of the search
    rho_s_grid: int = 9              # ame: grid of the rho_s search (every point fitted)
    rho_s_xtol: float = 1.0          # ame: px, tolerance of the Brent refinement inside the best grid cell
    rho_s_brent_iter: int = 10       # ame: iteration cap of that Brent refinement
    search_iter: int = 25            # ame: iteration cap of each fit inside the rho_s search
    pupil_bound_mm: float = 50.0     # ame: |pupil shift| at the outermost corner bounded by this
    alternations: int = 2            # ame: extrinsic / intrinsic alternations before the joint fit
    nested: bool = True              # ame: also fit AME without pupil shift and test the pupil terms
    pupil: bool = True               # ame: fit the pupil shift (False: the two-region polynomial alone)
    hh: bool = True                  # ame: fit the hyper-hemispherical extension h3, h4 (False: pupil only)
    alpha: float = 0.01              # ame: significance level of the nested test
    pupil_tol_mm: float = 1.0        # ame: 3-sigma radial shift at the edge below this = "constrained"
    board_affine: bool = False       # also fit the printed board's Y scale and shear (calib.problem)
    allow_unconverged: bool = False  # return (not raise) a fit that did not converge
    progress: bool = False           # one line per stage on stderr

    @classmethod
    def from_kwargs(cls, kw):
        known = {f.name for f in fields(cls)}
        bad = sorted(set(kw) - known)
        if bad:
            raise CalibError(f"unknown calibration option{'s' if len(bad) > 1 else ''} {', '.join(bad)} "
                             f"(known: {', '.join(sorted(known))})")
        o = cls(**kw)
        if o.loss not in LOSSES:
            raise CalibError(f"unknown loss {o.loss!r} (known: {', '.join(LOSSES)})")
        if not (o.f_scale > 0):
            raise CalibError(f"f_scale must be positive, got {o.f_scale}")
        return o


@dataclass
class Fit:
    """A finished pipeline: the problem, the final solve, and what the result table needs."""

    problem: BundleProblem
    res: SolveResult
    names: tuple
    free_intr: np.ndarray
    final_model: Callable            # (intr, max_zenith_deg) -> lens model with a declared image circle
    stages: list = field(default_factory=list)
    n_hyper: int = 0                 # hyperparameters chosen by outer search (counted in dof)
    extra: dict = field(default_factory=dict)
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    finish: Callable | None = None   # (result, fit, obs, table, opts): the family's own result entries


def say(opts, msg):
    if opts.progress:
        print(f"calibrate: {msg}", file=sys.stderr, flush=True)


def run_stage(problem, x0, free_intr, poses_free, opts, stages, name, lower=None, upper=None, max_iter=None,
              ftol=1e-12):
    """One solver run over the free intrinsics (and every pose when poses_free), recorded in stages."""
    free = np.concatenate([free_intr, np.full(6 * problem.K, bool(poses_free))])
    t0 = time.perf_counter()
    res = solve(problem, x0, free=free, lower=lower, upper=upper, loss=opts.loss, f_scale=opts.f_scale, group=2,
                n_global=problem.P, block=6, max_iter=max_iter or opts.max_iter, ftol=ftol)
    rms = np.sqrt(res.ssr / max(res.residuals.size, 1)) if np.isfinite(res.ssr) else np.inf
    stages.append({"stage": name, "iterations": res.iterations, "rms_coord": float(rms), "converged": res.converged,
                   "seconds": time.perf_counter() - t0})
    say(opts, f"{name}: {res.iterations} iterations, rms {rms:.4g} px/coord, {res.message}")
    return res


def require_start(res, what):
    if not np.isfinite(res.cost):
        raise CalibError(f"{what}: {res.message}")


def board_terms(opts) -> tuple:
    """Names of the intrinsics board_affine appends (calib.problem), or none."""
    return BOARD_NAMES if opts.board_affine else ()


def declared(template, extra=None):
    """(intr, zen) -> the template's model with those parameters, a declared circle, checked.

    extra(intr) -> configuration values the pipeline appended to the model's parameters
    (e.g. {"rho_s": intr[P]}); trailing board terms are ignored.
    """
    P = template.params.size

    def final(intr, zen):
        cfg = extra(intr) if extra else {}
        return template.with_params(intr[:P], check=True, max_zenith_deg=zen, **cfg)

    return final


def joint_fit(prob, intr0, init_poses, free, opts, stages, label):
    """Poses alone from the initialisation, then everything: the common tail of a pipeline."""
    x0 = prob.pack(intr0, *init_poses)
    r1 = run_stage(prob, x0, free & False, True, opts, stages, f"{label} poses", max_iter=30, ftol=STAGE_FTOL)
    require_start(r1, f"{label} refinement")
    return run_stage(prob, r1.x, free, True, opts, stages, f"{label} joint")


def central_init(obs: Observations, image_size, order, opts, center=None):
    """The linear central solution: at a known centre (e.g. a fitted lens's) when given and
    consistent there, else by the centre search (or at the image centre without it)."""
    w, h = image_size
    init = None if center is None else linear_init(obs.view, obs.Xb, obs.uv, np.asarray(center, float), order,
                                                   obs.n_views)
    if init is not None:
        return init
    if opts.center_search:
        init = search_center(obs.view, obs.Xb, obs.uv, image_size, order, obs.n_views)
    else:
        init = linear_init(obs.view, obs.Xb, obs.uv, np.array([(w - 1) / 2, (h - 1) / 2]), order, obs.n_views)
    if init is None:
        raise CalibError("linear initialisation failed: no consistent central solution (degenerate views?)")
    return init


def central_start(central_fit, obs, image_size, order, opts):
    """The central fit (central_fit: calib.fit.ocam.fit) a non-central pipeline starts from, and
    its model; a fit that did not converge is said and used."""
    central = central_fit(obs, image_size, order, opts)
    if not central.res.converged:
        say(opts, f"central fit did not converge ({central.res.message}); continuing from it")
    return central, central.problem.make(central.res.x[:central.problem.P])


def carry(x, names_from, names_to):
    """x's intrinsics moved to another parameter list by name (absent ones 0), poses appended."""
    k = len(names_from)
    out = np.zeros(len(names_to))
    where = {n: i for i, n in enumerate(names_to)}
    for i, n in enumerate(names_from):
        if n in where:
            out[where[n]] = x[i]
    return np.concatenate([out, x[k:]])


def onto_ray_lines(view, Xb, rays, rv, tv, n_views, iters=50):
    """Poses of a non-central lens's views from the central closed form: each board point moved to
    the nearest point of its own ray line, the board refitted rigidly (Kabsch) to those points,
    repeated. The closed form ignores the rays' origins, which for near boards and a pupil that
    moves tens of mm can leave a corner outside the lens's valid range, where no solver can start
    (issue 15: held-out poses of the traced Nikkor's AME and axial fits)."""
    from common.rotations import kabsch, matrix_to_rodrigues, rodrigues_to_matrix

    R, t = rodrigues_to_matrix(rv), np.array(tv, dtype=np.float64, copy=True)
    o, d = rays.origin, rays.direction
    for _ in range(iters):
        P = np.einsum("nij,nj->ni", R[view], Xb) + t[view]
        Q = o + np.sum((P - o) * d, -1)[:, None] * d
        for k in range(n_views):
            m = view == k
            cx, cq = Xb[m].mean(0), Q[m].mean(0)
            R[k] = kabsch(Xb[m] - cx, Q[m] - cq)
            t[k] = cq - R[k] @ cx
    return matrix_to_rodrigues(R), t


def refit_poses(lens, obs, opts):
    """Poses of every view with the lens fixed: closed form from the rays, then LM (poses only)."""
    rays = lens.unproject(obs.uv)
    if not rays.valid.all():
        raise CalibError(f"{int((~rays.valid).sum())} corners lie outside the lens's valid image region")
    rv, tv = poses_from_rays(obs.view, obs.Xb, rays.direction, obs.n_views)
    if not lens.central:        # the closed form takes every ray through one point
        rv, tv = onto_ray_lines(obs.view, obs.Xb, rays, rv, tv, obs.n_views)
    intr = lens.params
    make = lambda p: lens       # noqa: E731  (intrinsics fixed)
    prob = BundleProblem(obs, make, intr.size)
    stages = []
    res = run_stage(prob, prob.pack(intr, rv, tv), np.zeros(intr.size, bool), True, opts, stages, "poses")
    require_start(res, "pose fit")
    return prob, res
