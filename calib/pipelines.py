"""The calibration pipelines: every model fitted through the same sparse core (calib.solver).

ocam    Scaramuzza 2006 / OCamCalib: linear extrinsics and polynomial with a centre search,
        then poses-only and joint Levenberg-Marquardt refinement (a1 = 0).
ame     Simioni et al. 2024, section 3.3: the central fit first; AME intrinsics refined from
        it with the pupil shift added (bounded to the lens size); then the hyper-hemispherical
        polynomial extension; alternating extrinsic / intrinsic refinement; a final joint
        refinement. z_a = 0 (gauge, SPEC 2.2). rho_s by an outer 1-D search (every grid point a joint fit, Brent in the best cell, then
        a joint LM with rho_s free inside the best grid cell), its curve kept. The same final
        fit without the pupil terms gives the nested model for the pupil test (calib.pupil).
kb      Kannala-Brandt: poses from the central linear init, a linear fit of theta_d, joint LM.
pinhole Zhang's closed form, then joint LM.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.optimize

from lens_models import AmeModel, KbModel, OcamModel, PinholeModel, point_zenith_deg

from .checks import CalibError
from .init_central import linear_init, search_center
from .init_poses import poses_from_rays, zhang_init
from .problem import BOARD_NAMES, BundleProblem, Observations
from .solver import LOSSES, SolveResult, solve

WORK_ZENITH = 179.0          # working models: valid range = monotonic range, not a declared circle
PINHOLE_WORK_ZENITH = 89.0
DEFAULT_ORDER = {"ocam": 4, "ame": 4}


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
    board_affine: bool = False       # ocam: also fit the printed board's Y scale and shear (calib.problem)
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
    final_model: object              # callable intr -> lens model with a declared image circle
    stages: list = field(default_factory=list)
    n_hyper: int = 0                 # hyperparameters chosen by outer search (counted in dof)
    extra: dict = field(default_factory=dict)
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None


def _say(opts, msg):
    if opts.progress:
        print(f"calibrate: {msg}", file=sys.stderr, flush=True)


STAGE_FTOL = 1e-6     # intermediate stages only bring the next one into its basin


def _run(problem, x0, free_intr, poses_free, opts, stages, name, lower=None, upper=None, max_iter=None,
         ftol=1e-12):
    free = np.concatenate([free_intr, np.full(6 * problem.K, bool(poses_free))])
    t0 = time.perf_counter()
    res = solve(problem, x0, free=free, lower=lower, upper=upper, loss=opts.loss, f_scale=opts.f_scale, group=2,
                n_global=problem.P, block=6, max_iter=max_iter or opts.max_iter, ftol=ftol)
    rms = np.sqrt(res.ssr / max(res.residuals.size, 1)) if np.isfinite(res.ssr) else np.inf
    stages.append({"stage": name, "iterations": res.iterations, "rms_coord": float(rms), "converged": res.converged,
                   "seconds": time.perf_counter() - t0})
    _say(opts, f"{name}: {res.iterations} iterations, rms {rms:.4g} px/coord, {res.message}")
    return res


def _require_start(res, what):
    if not np.isfinite(res.cost):
        raise CalibError(f"{what}: {res.message}")


# --- ocam ------------------------------------------------------------------------------------

def _ocam_make(image_size, zen=WORK_ZENITH, check=False):
    return lambda p: OcamModel(image_size, p[0:2], p[2:5], p[5:], zen, check=check)


def central_init(obs: Observations, image_size, order, opts):
    w, h = image_size
    if opts.center_search:
        init = search_center(obs.view, obs.Xb, obs.uv, image_size, order, obs.n_views)
    else:
        init = linear_init(obs.view, obs.Xb, obs.uv, np.array([(w - 1) / 2, (h - 1) / 2]), order, obs.n_views)
    if init is None:
        raise CalibError("linear initialisation failed: no consistent central solution (degenerate views?)")
    return init


def fit_ocam(obs, image_size, order, opts) -> Fit:
    init = central_init(obs, image_size, order, opts)
    _say(opts, f"ocam linear init: centre ({init.center[0]:.2f}, {init.center[1]:.2f}), "
               f"angular error {np.degrees(init.error_rad):.3g} deg")
    n = init.poly.size
    nb = len(BOARD_NAMES) if opts.board_affine else 0
    intr0 = np.concatenate([init.center, [1.0, 0.0, 0.0], init.poly, np.zeros(nb)])
    prob = BundleProblem(obs, _ocam_make(image_size), intr0.size, board_affine=opts.board_affine)
    free = np.ones(intr0.size, bool)
    free[4] = False                                     # e = 0: rotation gauge (calib.gauge)
    free[6] = False                                     # a1 = 0 (OCamCalib)
    stages = []
    x0 = prob.pack(intr0, init.rvecs, init.tvecs)
    r1 = _run(prob, x0, free & False, True, opts, stages, "ocam poses", max_iter=30, ftol=STAGE_FTOL)
    _require_start(r1, "ocam refinement")
    r2 = _run(prob, r1.x, free, True, opts, stages, "ocam joint")
    names = OcamModel(image_size, intr0[:2], intr0[2:5], intr0[5:5 + n], WORK_ZENITH, check=False).param_names
    names += BOARD_NAMES[:nb]
    return Fit(prob, r2, names, free, lambda p, zen: OcamModel(image_size, p[0:2], p[2:5], p[5:5 + n], zen), stages)


# --- ame -------------------------------------------------------------------------------------

def ame_model(size, n, p, rho_s, zen, check=False):
    """AmeModel from the flat vector (cx, cy, c, d, e, a0..a_{n-1}, z_a, b2, c2, h3, h4[, rho_s])."""
    rs = p[10 + n] if rho_s is None else rho_s
    return AmeModel(size, p[0:2], p[2:5], p[5:5 + n], rs, (p[8 + n], p[9 + n]), p[5 + n], p[6 + n], p[7 + n],
                    zen, check=check)


class _AmeSearch:
    """Joint AME fits at given rho_s, warm-started from the nearest fit already made."""

    def __init__(self, obs, image_size, n_poly, opts, pupil: bool, names):
        self.obs, self.size, self.n, self.opts, self.pupil = obs, image_size, n_poly, opts, pupil
        self.names = names
        self.cache: dict[float, tuple] = {}
        self.stages = []
        self.rho_edge = 0.0
        # valid range just past the observed field: beyond it a trial pupil polynomial would
        # grow a caustic that makes every projection take the slow bracketing path
        self.work_zenith = WORK_ZENITH
        self.x_central = None

    def make(self, rho_s, zen=None, check=False):
        n, size = self.n, self.size
        zen = self.work_zenith if zen is None else zen
        return lambda p: ame_model(size, n, p, rho_s, zen, check)

    def free(self, pupil=None, hh=None):
        n = self.n
        hh = self.opts.hh if hh is None else (hh and self.opts.hh)
        f = np.ones(10 + n, bool)
        f[4] = False                                   # e = 0: rotation gauge (calib.gauge)
        f[6] = False                                   # a1 = 0
        f[5 + n] = False                               # z_a = 0: gauge (SPEC 2.2)
        if not (self.pupil if pupil is None else pupil):
            f[6 + n:8 + n] = False
        if not hh:
            f[8 + n:10 + n] = False
        return f

    def bounds(self, prob, rho_s):
        """Pupil shift at the outermost observed radius bounded by the lens size (the paper's bound)."""
        lo = np.full(prob.shape[1], -np.inf)
        hi = np.full(prob.shape[1], np.inf)
        t = max(self.rho_edge - rho_s, 1.0)
        b = self.opts.pupil_bound_mm / t ** 2
        lo[6 + self.n:8 + self.n], hi[6 + self.n:8 + self.n] = -b, b
        return lo, hi

    def problem(self, rho_s):
        return BundleProblem(self.obs, self.make(rho_s), 10 + self.n)

    def heuristic(self, rho_s, x_central):
        """The paper's sequence at one rho_s, from the central fit."""
        prob = self.problem(rho_s)
        lo, hi = self.bounds(prob, rho_s)
        o, st = self.opts, self.stages
        x = self.x_central = x_central
        tol = dict(ftol=STAGE_FTOL, max_iter=o.search_iter)
        if self.pupil:
            x = _run(prob, x, self.free(hh=False), False, o, st, "ame intrinsics + pupil", lo, hi, **tol).x
        x = _run(prob, x, self.free(), False, o, st, "ame intrinsics + hh extension", lo, hi, **tol).x
        for k in range(o.alternations):
            x = _run(prob, x, self.free() & False, True, o, st, f"ame extrinsics {k + 1}", lo, hi, **tol).x
            x = _run(prob, x, self.free(), False, o, st, f"ame intrinsics {k + 1}", lo, hi, **tol).x
        res = _run(prob, x, self.free(), True, o, st, "ame joint", lo, hi)
        self.cache[float(rho_s)] = (res, prob, lo, hi)
        return res

    def joint(self, rho_s):
        rho_s = float(rho_s)
        if rho_s in self.cache:
            return self.cache[rho_s][0]
        near = min(self.cache, key=lambda r: abs(r - rho_s))
        x0 = self.cache[near][0].x
        prob = self.problem(rho_s)
        lo, hi = self.bounds(prob, rho_s)
        label = f"ame{'' if self.pupil else ' no-pupil'} at rho_s {rho_s:.4f}"
        # the neighbour's polynomial re-fitted to this rho_s first (poses held), then everything
        r0 = _run(prob, np.clip(x0, lo, hi), self.free(), False, self.opts, self.stages, label + ": intrinsics", lo, hi,
                  max_iter=self.opts.search_iter, ftol=STAGE_FTOL)
        x1 = r0.x if np.isfinite(r0.cost) else np.clip(x0, lo, hi)
        res = _run(prob, x1, self.free(), True, self.opts, self.stages, label + ": joint", lo, hi,
                   max_iter=self.opts.search_iter)
        if not np.isfinite(res.cost) and self.x_central is not None:
            # the neighbour's solution leaves a corner outside this rho_s's valid range: restart
            res = _run(prob, np.clip(self.x_central, lo, hi), self.free(), True, self.opts, self.stages,
                       f"ame{'' if self.pupil else ' no-pupil'} joint at rho_s {rho_s:.4f} from the central fit", lo, hi,
                       max_iter=self.opts.search_iter)
        self.cache[rho_s] = (res, prob, lo, hi)
        return res

    def cost(self, rho_s):
        res = self.joint(rho_s)
        return res.cost if np.isfinite(res.cost) else np.inf

    def search(self, grid, start_index):
        """The whole grid, then a bounded Brent search inside the best grid cell; (best rho_s, its bracket).

        The rho_s profile is not unimodal (each point is itself a local optimum of the joint
        fit), so every grid point is fitted: outward from the heuristic's rho_s, each fit
        warm-started from its neighbour with capped iterations. Brent then refines the best
        point between its two grid neighbours; the bracket returned is the evaluated points
        on either side of the best one.
        """
        n = len(grid)
        for k in [start_index, *range(start_index + 1, n), *range(start_index - 1, -1, -1)]:
            self.cost(grid[k])
        costs = np.array([self.cost(g) for g in grid])
        if not np.isfinite(costs).any():
            raise CalibError("ame rho_s search: no grid value of rho_s gives a finite fit")
        k = int(np.argmin(costs))
        lo, hi = float(grid[max(k - 1, 0)]), float(grid[min(k + 1, n - 1)])
        if hi > lo:
            scipy.optimize.minimize_scalar(self.cost, bounds=(lo, hi), method="bounded",
                                           options={"xatol": self.opts.rho_s_xtol, "maxiter": self.opts.rho_s_brent_iter})
        rs = np.array(sorted(self.cache))
        best = min(rs, key=self.cost)
        i = int(np.searchsorted(rs, best))
        return float(best), (float(rs[max(i - 1, 0)]), float(rs[min(i + 1, rs.size - 1)]))

    def refine(self, x0, rho_s, bracket, lo, hi, label):
        """Final joint refinement; with a bracket, rho_s itself is free (its column by central differences).

        x0 holds the AME intrinsics, then rho_s when a bracket is given, then the poses.
        """
        P = 10 + self.n
        free = self.free()
        if bracket is None:
            prob = self.problem(rho_s)
            res = _run(prob, np.clip(x0, lo, hi), free, True, self.opts, self.stages, label, lo, hi)
            return res, prob, lo, hi
        n, size, zen = self.n, self.size, self.work_zenith

        def make(p):
            return ame_model(size, n, p, None, zen)

        def extra(p, pts):
            h = 1e-5 * max(p[P], 1.0)
            up, dn = p.copy(), p.copy()
            up[P] += h
            dn[P] -= h
            return ((make(up).project(pts)[0] - make(dn).project(pts)[0]) / (2 * h))[:, :, None]

        prob = BundleProblem(self.obs, make, P + 1, extra)
        lo = np.concatenate([lo[:P], [bracket[0]], lo[P:]])
        hi = np.concatenate([hi[:P], [bracket[1]], hi[P:]])
        res = _run(prob, np.clip(x0, lo, hi), np.append(free, True), True, self.opts, self.stages, label, lo, hi)
        return res, prob, lo, hi

    def curve(self):
        rs = sorted(self.cache)
        n = self.obs.view.size * 2
        return rs, [float(np.sqrt(self.cache[r][0].ssr / n)) for r in rs]


def ame_from_central(x_central, n, K):
    """AME vector (cx..e, a0..aN, z_a, b2, c2, h3, h4, poses) from a central ocam fit."""
    intr = x_central[:5 + n]
    return np.concatenate([intr, [0.0, 0.0, 0.0, 0.0, 0.0], x_central[5 + n:]])


def fit_ame(obs, image_size, order, opts) -> Fit:
    n = order + 1
    central = fit_ocam(obs, image_size, order, opts)
    if not central.res.converged:
        _say(opts, f"central fit did not converge ({central.res.message}); continuing from it")
    mc = OcamModel(image_size, central.res.x[:2], central.res.x[2:5], central.res.x[5:5 + n], WORK_ZENITH, check=False)
    x_ideal, y_ideal = mc.to_ideal(obs.uv[:, 0], obs.uv[:, 1])
    rho = np.hypot(x_ideal, y_ideal)
    names = AmeModel(image_size, mc.center, mc.affine, mc.poly, 1.0, (0, 0), 0, 0, 0, WORK_ZENITH, check=False).param_names
    x_c = ame_from_central(central.res.x, n, obs.n_views)
    work_zenith = min(WORK_ZENITH, float(np.max(mc.zenith(rho))) + 5.0)
    if opts.rho_s is not None:
        grid = np.array([float(opts.rho_s)])
        if not (0 < grid[0] < np.max(rho)):
            raise CalibError(f"rho_s = {opts.rho_s:g} px leaves no corner beyond it (outermost corner at {np.max(rho):.1f} px)")
    else:
        # rho_s keeps at least 5% of the corners (or 30) beyond it: h3, h4, b2, c2 need them
        hi_q = min(0.85, 1.0 - 30.0 / rho.size)
        grid = np.quantile(rho, np.linspace(0.3, hi_q, opts.rho_s_grid))
    start = len(grid) // 2
    full = _AmeSearch(obs, image_size, n, opts, opts.pupil, names)
    x_alt = _inner_start(obs, image_size, order, opts, grid[start])
    if x_alt is not None:           # its poses may see the outermost corners at a larger zenith
        P_alt = BundleProblem(obs, None, 0).points(x_alt[10 + n:])
        zen_alt = float(np.max(point_zenith_deg(P_alt)))
        work_zenith = min(WORK_ZENITH, max(work_zenith, zen_alt + 5.0))
    full.rho_edge, full.work_zenith = float(np.max(rho)), work_zenith
    _best_heuristic(full, grid[start], [x_c, x_alt], opts)
    searched = opts.rho_s is None
    if searched:
        rho_s, bracket = full.search(grid, start)
        _say(opts, f"ame: best grid rho_s = {rho_s:.4f} px")
    else:
        rho_s, bracket = float(grid[0]), None
    res0, _, lo, hi = full.cache[rho_s]
    P = 10 + n
    x0 = np.concatenate([res0.x[:P], [rho_s], res0.x[P:]]) if searched else res0.x
    res, prob, lo_f, hi_f = full.refine(x0, rho_s, bracket, lo, hi,
                                        "ame final joint" + (" with rho_s free" if searched else ""))
    while searched and res.converged:
        # rho_s stopped on its bracket: the profile's minimum lies in the next grid cell
        k_lo, k_hi = np.searchsorted(grid, bracket[0]), np.searchsorted(grid, bracket[1])
        at_lo, at_hi = res.x[P] <= bracket[0] and k_lo > 0, res.x[P] >= bracket[1] and k_hi < len(grid) - 1
        if not (at_lo or at_hi):
            break
        bracket = (float(grid[k_lo - 1]) if at_lo else bracket[0], float(grid[k_hi + 1]) if at_hi else bracket[1])
        res, prob, lo_f, hi_f = full.refine(res.x, rho_s, bracket, lo, hi, "ame final joint, rho_s bracket widened")
    all_names = names + (("rho_s",) if searched else ())
    free = np.append(full.free(), True) if searched else full.free()
    final = _ame_final(image_size, n, None if searched else rho_s)
    fit = Fit(prob, res, all_names, free, final, central.stages + full.stages, lower=lo_f, upper=hi_f)
    rs, rms = full.curve()
    fit.extra.update(rho_s=float(res.x[P]) if searched else rho_s, rho_s_curve={"rho_s": rs, "rms_coord": rms},
                     rho_edge=full.rho_edge, central=central)
    if opts.nested and opts.pupil:
        # the same fit with b2 = c2 = 0 held, from the full solution: rho_s free again (when the
        # hh extension still depends on it), so the full model nests it exactly and the F-test
        # compares optimum against optimum
        nest = _AmeSearch(obs, image_size, n, opts, False, names)
        nest.rho_edge, nest.work_zenith = full.rho_edge, work_zenith
        n_free_rho = searched and opts.hh
        rho_n = float(res.x[P]) if searched else rho_s
        nres, nprob, reason = _fit_nested(nest, res.x, x_c, P, n, rho_n, searched, n_free_rho, bracket, lo, hi)
        if reason is not None:
            _say(opts, f"nested no-pupil fit unavailable: {reason}")
            fit.extra["nested_unavailable"] = reason
            return fit
        fit.extra["nested"] = {"res": nres, "problem": nprob, "rho_s": float(nres.x[P]) if n_free_rho else rho_n,
                               "free": np.append(nest.free(), True) if n_free_rho else nest.free(),
                               "stages": nest.stages,
                               "final_model": _ame_final(image_size, n, None if n_free_rho else rho_n)}
        fit.extra["nested_names"] = names + (("rho_s",) if n_free_rho else ())
    return fit


def _inner_start(obs, image_size, order, opts, rho_s):
    """A second AME start: a central fit of higher order, its polynomial reduced to `order` inside rho_s.

    A central polynomial of the AME's own order has to bend to follow the hyper-hemispherical
    region too, which can pull a0 far from the inner lens (a0 off by 20% on boards at
    1.5-3.5 m, ablation cell d11bed812b161297) and leave AME in a poor basin. Two more
    orders follow that region; the inner part is then what AME's polynomial describes.
    None when that fit fails.
    """
    n, nh = order + 1, min(order + 2, 9) + 1
    try:
        hi = fit_ocam(obs, image_size, nh - 1, opts)
    except CalibError:
        return None
    x = hi.res.x
    if not np.isfinite(hi.res.cost):
        return None
    mh = OcamModel(image_size, x[:2], x[2:5], x[5:5 + nh], WORK_ZENITH, check=False)
    rho = np.hypot(*mh.to_ideal(obs.uv[:, 0], obs.uv[:, 1]))
    # AME's f at this rho_s (polynomial, plus t^3 (h3 + h4 t) beyond it) fitted to the higher-order f
    r = np.linspace(0.0, float(np.max(rho)), 512)
    t = np.maximum(r - rho_s, 0.0)
    powers = np.r_[0, 2:n]                                   # a1 = 0
    V = np.column_stack([r[:, None] ** powers, t ** 3, t ** 4])
    c, *_ = np.linalg.lstsq(V, -mh.meridian(r)[3], rcond=None)      # f(r) of the higher-order lens
    poly = np.zeros(n)
    poly[powers] = c[:-2]
    xa = ame_from_central(np.concatenate([x[:5], poly, x[5 + nh:]]), n, obs.n_views)
    xa[8 + n:10 + n] = c[-2:] if opts.hh else 0.0
    return xa

def _best_heuristic(search, rho_s, starts, opts):
    """The paper's heuristic at rho_s from each start; the lowest cost is kept (and its start)."""
    best = None
    for x0 in starts:
        if x0 is None:
            continue
        res = search.heuristic(rho_s, x0)
        entry = search.cache[float(rho_s)]
        if best is None or (np.isfinite(res.cost) and res.cost < best[0][0].cost):
            best = (entry, x0)
    search.cache[float(rho_s)], search.x_central = best
    _say(opts, f"ame heuristic: best of {sum(x is not None for x in starts)} starts, "
               f"rms {np.sqrt(best[0][0].ssr / best[0][0].residuals.size):.4g} px/coord")


def _fit_nested(nest, x_full, x_central, P, n, rho_n, searched, n_free_rho, bracket, lo, hi):
    """The no-pupil fit for the nested test: (res, problem, None), or (None, None, reason).

    The same fit with b2 = c2 = 0 held, rho_s free again when the hh extension still depends
    on it, so the full model nests it exactly and the F-test compares optimum against optimum.
    Started from the full solution with the pupil terms zeroed; when that leaves a corner
    outside the valid range, from the central fit (b2 = c2 = h3 = h4 = 0, valid wherever the
    central fit was). A fit that neither start makes finite, or that does not converge, is
    reported unavailable rather than tested.
    """
    def start(x):
        x = x.copy()
        x[6 + n:8 + n] = 0.0
        if searched and not n_free_rho:           # rho_s fixed at the full fit's value
            x = np.concatenate([x[:P], x[P + 1:]])
        return x

    xc = np.concatenate([x_central[:P], [rho_n], x_central[P:]]) if searched else x_central
    tried = []
    for label, x0 in (("full fit without pupil", start(x_full)), ("central fit", start(xc))):
        nres, nprob, _, _ = nest.refine(x0, rho_n, bracket if n_free_rho else None, lo, hi,
                                        f"ame without pupil: final joint from the {label}")
        if np.isfinite(nres.cost) and nres.converged:
            return nres, nprob, None
        tried.append(f"from the {label}: {nres.message}")
    return None, None, "the no-pupil fit failed (" + "; ".join(tried) + ")"


def _ame_final(image_size, n, rho_s):
    """intr -> declared AmeModel; rho_s from the vector's last entry unless fixed."""
    return lambda p, zen: ame_model(image_size, n, p, rho_s, zen, check=True)


# --- kb --------------------------------------------------------------------------------------

def fit_kb(obs, image_size, order, opts) -> Fit:
    init = central_init(obs, image_size, 4, opts)
    prob0 = BundleProblem(obs, None, 0)
    P = prob0.points(np.concatenate([np.hstack([init.rvecs, init.tvecs]).ravel()]))
    theta = np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2])
    rho = np.hypot(obs.uv[:, 0] - init.center[0], obs.uv[:, 1] - init.center[1])
    V = np.stack([theta ** (2 * i + 1) for i in range(5)], axis=1)
    c, *_ = np.linalg.lstsq(V, rho, rcond=None)
    f = c[0]
    if not (f > 0):
        raise CalibError("kb initialisation failed: no positive focal length fits the linear init")
    intr0 = np.concatenate([[f, f], init.center, c[1:] / f])
    make = lambda p: KbModel(image_size, p[2:4], p[0], p[1], p[4:8], WORK_ZENITH, check=False)  # noqa: E731
    prob = BundleProblem(obs, make, 8)
    free = np.ones(8, bool)
    stages = []
    x0 = prob.pack(intr0, init.rvecs, init.tvecs)
    r1 = _run(prob, x0, free & False, True, opts, stages, "kb poses", max_iter=30, ftol=STAGE_FTOL)
    _require_start(r1, "kb refinement")
    r2 = _run(prob, r1.x, free, True, opts, stages, "kb joint")
    return Fit(prob, r2, KbModel.param_names, free,
               lambda p, zen: KbModel(image_size, p[2:4], p[0], p[1], p[4:8], zen), stages)


# --- pinhole ---------------------------------------------------------------------------------

def fit_pinhole(obs, image_size, order, opts) -> Fit:
    z = zhang_init(obs.view, obs.Xb, obs.uv, obs.n_views)
    if z is None:
        raise CalibError("Zhang initialisation failed: the homographies admit no camera (degenerate views?)")
    fx, fy, cx, cy, rv, tv = z
    intr0 = np.array([fx, fy, cx, cy, 0, 0, 0, 0, 0], float)
    make = lambda p: PinholeModel(image_size, p[2:4], p[0], p[1], p[4:9], PINHOLE_WORK_ZENITH, check=False)  # noqa: E731
    prob = BundleProblem(obs, make, 9)
    free = np.ones(9, bool)
    stages = []
    x0 = prob.pack(intr0, rv, tv)
    r1 = _run(prob, x0, free & False, True, opts, stages, "pinhole poses", max_iter=30, ftol=STAGE_FTOL)
    _require_start(r1, "pinhole refinement")
    r2 = _run(prob, r1.x, free, True, opts, stages, "pinhole joint")
    return Fit(prob, r2, PinholeModel.param_names, free,
               lambda p, zen: PinholeModel(image_size, p[2:4], p[0], p[1], p[4:9], zen), stages)


PIPELINES = {"ocam": fit_ocam, "ame": fit_ame, "kb": fit_kb, "pinhole": fit_pinhole}


# --- poses with intrinsics fixed ---------------------------------------------------------------

def refit_poses(lens, obs, opts):
    """Poses of every view with the lens fixed: closed form from the rays, then LM (poses only)."""
    rays = lens.unproject(obs.uv)
    if not rays.valid.all():
        raise CalibError(f"{int((~rays.valid).sum())} corners lie outside the lens's valid image region")
    rv, tv = poses_from_rays(obs.view, obs.Xb, rays.direction, obs.n_views)
    intr = lens.params
    make = lambda p: lens       # noqa: E731  (intrinsics fixed)
    prob = BundleProblem(obs, make, intr.size)
    stages = []
    res = _run(prob, prob.pack(intr, rv, tv), np.zeros(intr.size, bool), True, opts, stages, "poses")
    _require_start(res, "pose fit")
    return prob, res
