"""AME's outer search over rho_s (a configuration value of the model, not a parameter):
joint fits at given rho_s, each warm-started from the nearest fit already made, the whole
grid then Brent in the best cell, and the final joint fit with rho_s free inside its bracket."""
from __future__ import annotations

import numpy as np
import scipy.optimize

from ..checks import CalibError
from ..problem import BundleProblem
from .stages import STAGE_FTOL, WORK_ZENITH, run_stage

# The grid's joint fits only rank grid cells, whose costs differ by many chi^2 units: they stop
# when a step lowers the cost by less than this fraction, i.e. by less than SCAN_FTOL x (m - p)
# in chi^2 units (0.006 on 6,000 residuals), instead of running to the solver's 1e-12 (issue 19:
# so run they took 17-25 iterations each, most of the pipeline's time). Brent's points, 1 px
# apart inside the best cell, differ by far less, and the best of them starts the final fit
# (where the profile is flat, e.g. a central truth, that start decides where the final fit
# stops): they keep the full tolerance, FINE_FTOL.
SCAN_FTOL = STAGE_FTOL
FINE_FTOL = 1e-12


class AmeSearch:
    """Joint AME fits at given rho_s, warm-started from the nearest fit already made.

    template: an AmeModel of the fitted order; its param_groups and fixed_mask say which
    slots are the pupil (bounded, or held at 0 without pupil), the hh extension and the gauge.
    board: names of the board terms appended to the intrinsics (calib.problem), or ().
    """

    def __init__(self, obs, template, opts, pupil: bool, board=()):
        self.obs, self.template, self.opts, self.pupil = obs, template, opts, pupil
        self.board = tuple(board)
        self.P = template.params.size            # the model's own parameters
        self.groups = template.param_groups()
        self.cache: dict[float, tuple] = {}
        self.stages = []
        self.rho_edge = 0.0
        # valid range just past the observed field: beyond it a trial pupil polynomial would
        # grow a caustic that makes every projection take the slow bracketing path
        self.work_zenith = WORK_ZENITH
        self.x_central = None

    @property
    def names(self):
        return self.template.param_names

    def model(self, p, rho_s, zen=None, check=False):
        """The AME of parameters p (a trailing rho_s entry is used when rho_s is None)."""
        zen = self.work_zenith if zen is None else zen
        rs = p[self.P] if rho_s is None else rho_s
        return self.template.with_params(p[:self.P], check=check, max_zenith_deg=zen, rho_s=rs)

    def make(self, rho_s, zen=None, check=False):
        return lambda p: self.model(p, rho_s, zen, check)

    def free(self, pupil=None, hh=None):
        """Free intrinsics (the model's, then the board terms): the gauge held, pupil and hh per variant."""
        hh = self.opts.hh if hh is None else (hh and self.opts.hh)
        f = ~self.template.fixed_mask()
        if not (self.pupil if pupil is None else pupil):
            f[self.groups["pupil"]] = False
        if not hh:
            f[self.groups["hh"]] = False
        return np.concatenate([f, np.ones(len(self.board), bool)])

    def with_rho_s_slot(self, a, value):
        """A vector of the model's intrinsics, board terms and poses with rho_s inserted after the model's."""
        return np.concatenate([a[:self.P], [value], a[self.P:]])

    def bounds(self, prob, rho_s):
        """Pupil shift at the outermost observed radius bounded by the lens size (the paper's bound)."""
        lo = np.full(prob.shape[1], -np.inf)
        hi = np.full(prob.shape[1], np.inf)
        t = max(self.rho_edge - rho_s, 1.0)
        b = self.opts.pupil_bound_mm / t ** 2
        lo[self.groups["pupil"]], hi[self.groups["pupil"]] = -b, b
        return lo, hi

    def problem(self, rho_s):
        return BundleProblem(self.obs, self.make(rho_s), self.P + len(self.board), board_affine=bool(self.board))

    def heuristic(self, rho_s, x_central):
        """The paper's sequence at one rho_s, from the central fit."""
        prob = self.problem(rho_s)
        lo, hi = self.bounds(prob, rho_s)
        o, st = self.opts, self.stages
        x = self.x_central = x_central
        tol = dict(ftol=STAGE_FTOL, max_iter=o.search_iter)
        if self.pupil:
            x = run_stage(prob, x, self.free(hh=False), False, o, st, "ame intrinsics + pupil", lo, hi, **tol).x
        x = run_stage(prob, x, self.free(), False, o, st, "ame intrinsics + hh extension", lo, hi, **tol).x
        for k in range(o.alternations):
            x = run_stage(prob, x, self.free() & False, True, o, st, f"ame extrinsics {k + 1}", lo, hi, **tol).x
            x = run_stage(prob, x, self.free(), False, o, st, f"ame intrinsics {k + 1}", lo, hi, **tol).x
        res = run_stage(prob, x, self.free(), True, o, st, "ame joint", lo, hi, ftol=SCAN_FTOL)
        self.cache[float(rho_s)] = (res, prob, lo, hi)
        return res

    def joint(self, rho_s, ftol=SCAN_FTOL):
        rho_s = float(rho_s)
        if rho_s in self.cache:
            return self.cache[rho_s][0]
        near = min(self.cache, key=lambda r: abs(r - rho_s))
        x0 = self.cache[near][0].x
        prob = self.problem(rho_s)
        lo, hi = self.bounds(prob, rho_s)
        label = f"ame{'' if self.pupil else ' no-pupil'} at rho_s {rho_s:.4f}"
        # the neighbour's polynomial re-fitted to this rho_s first (poses held), then everything
        r0 = run_stage(prob, np.clip(x0, lo, hi), self.free(), False, self.opts, self.stages, label + ": intrinsics",
                       lo, hi, max_iter=self.opts.search_iter, ftol=STAGE_FTOL)
        x1 = r0.x if np.isfinite(r0.cost) else np.clip(x0, lo, hi)
        res = run_stage(prob, x1, self.free(), True, self.opts, self.stages, label + ": joint", lo, hi,
                        max_iter=self.opts.search_iter, ftol=ftol)
        if not np.isfinite(res.cost) and self.x_central is not None:
            # the neighbour's solution leaves a corner outside this rho_s's valid range: restart
            res = run_stage(prob, np.clip(self.x_central, lo, hi), self.free(), True, self.opts, self.stages,
                            f"ame{'' if self.pupil else ' no-pupil'} joint at rho_s {rho_s:.4f} from the central fit",
                            lo, hi, max_iter=self.opts.search_iter, ftol=ftol)
        self.cache[rho_s] = (res, prob, lo, hi)
        return res

    def cost(self, rho_s, ftol=SCAN_FTOL):
        res = self.joint(rho_s, ftol)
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
            scipy.optimize.minimize_scalar(lambda r: self.cost(r, FINE_FTOL), bounds=(lo, hi), method="bounded",
                                           options={"xatol": self.opts.rho_s_xtol, "maxiter": self.opts.rho_s_brent_iter})
        rs = np.array(sorted(self.cache))
        best = min(rs, key=self.cost)
        i = int(np.searchsorted(rs, best))
        return float(best), (float(rs[max(i - 1, 0)]), float(rs[min(i + 1, rs.size - 1)]))

    def refine(self, x0, rho_s, bracket, lo, hi, label):
        """Final joint refinement; with a bracket, rho_s itself is free (its column by central differences).

        x0 holds the AME intrinsics, then rho_s when a bracket is given, then the board terms
        and the poses.
        """
        P = self.P
        free = self.free()
        if bracket is None:
            prob = self.problem(rho_s)
            res = run_stage(prob, np.clip(x0, lo, hi), free, True, self.opts, self.stages, label, lo, hi)
            return res, prob, lo, hi
        make = self.make(None)

        def extra(p, pts):
            h = 1e-5 * max(p[P], 1.0)
            up, dn = p.copy(), p.copy()
            up[P] += h
            dn[P] -= h
            return ((make(up).project(pts)[0] - make(dn).project(pts)[0]) / (2 * h))[:, :, None]

        prob = BundleProblem(self.obs, make, P + 1 + len(self.board), extra, board_affine=bool(self.board))
        lo, hi = self.with_rho_s_slot(lo, bracket[0]), self.with_rho_s_slot(hi, bracket[1])
        res = run_stage(prob, np.clip(x0, lo, hi), self.with_rho_s_slot(free, True), True, self.opts, self.stages,
                        label, lo, hi)
        return res, prob, lo, hi

    def curve(self):
        rs = sorted(self.cache)
        n = self.obs.view.size * 2
        return rs, [float(np.sqrt(self.cache[r][0].ssr / n)) for r in rs]
