"""A generic sparse Levenberg-Marquardt solver: residuals and a sparse Jacobian in, parameters out.

It knows nothing about lenses. The caller gives ``fun(x, with_jac) -> (r, J)`` with r (m,)
and J an (m, n) scipy.sparse matrix, a dense array or an ArrowJacobian (None when with_jac is
false, or when the point has no usable Jacobian); the solver forms the normal equations
J^T J (small: intrinsics plus six numbers per pose), damps them with Marquardt's diagonal,
and keeps only steps that lower the cost. It supports

- fixed parameters (``free`` mask) and box bounds (steps are projected into the box and a
  parameter held at a bound by its gradient is frozen for that step),
- robust losses by iteratively reweighted least squares, weights per residual group
  (a corner's u and v share one weight),
- honest diagnostics: converged is true only when a convergence test fired, never when the
  iteration budget ran out or no step could lower the cost,
- the covariance sigma^2 (J^T J)^-1 of the free parameters with sigma^2 = SSR / (m - p).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from .blocks import Groups

LOSSES = ("linear", "huber", "soft_l1", "cauchy")


@dataclass
class SolveResult:
    x: np.ndarray
    cost: float                 # 0.5 * sum(loss(r^2)) at x (robust cost when a loss is used)
    ssr: float                  # plain sum of squared residuals at x
    residuals: np.ndarray
    jac: object                 # Jacobian at x (sparse or dense)
    weights: np.ndarray         # IRLS weight per residual at x (ones for the linear loss)
    iterations: int
    n_eval: int
    converged: bool
    message: str
    free: np.ndarray = field(repr=False, default=None)
    n_global: int | None = None
    block: int = 0


def _loss_weights(s, loss: str, f_scale: float):
    """(rho(s), rho'(s)) for squared group norms s, scipy.optimize's definitions scaled by f_scale."""
    z = s / f_scale ** 2
    if loss == "linear":
        return s, np.ones_like(s)
    if loss == "huber":
        rho = np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
        w = np.where(z <= 1, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    elif loss == "soft_l1":
        rho = 2 * (np.sqrt(1 + z) - 1)
        w = 1.0 / np.sqrt(1 + z)
    elif loss == "cauchy":
        rho = np.log1p(z)
        w = 1.0 / (1 + z)
    else:
        raise ValueError(f"unknown loss {loss!r} (known: {', '.join(LOSSES)})")
    return rho * f_scale ** 2, w


@dataclass
class ArrowJacobian:
    """A Jacobian with arrowhead structure: dense columns for the global parameters (m, G), and
    one block of `b` columns per row group (m, b), row i belonging to block `block_of_row[i]`
    (sorted, every block present). J^T W J is then formed block by block, never as a matrix."""

    Jg: np.ndarray
    Jb: np.ndarray
    block_of_row: np.ndarray
    n_blocks: int
    groups: Groups | None = None        # Groups(block_of_row, n_blocks), kept by the caller across evaluations

    @property
    def shape(self):
        return (self.Jg.shape[0], self.Jg.shape[1] + self.Jb.shape[1] * self.n_blocks)

    def tocsr(self):
        m, G = self.Jg.shape
        b = self.Jb.shape[1]
        cols = np.empty((m, G + b), dtype=np.int64)
        cols[:, :G] = np.arange(G)
        cols[:, G:] = G + b * self.block_of_row[:, None] + np.arange(b)
        data = np.hstack([self.Jg, self.Jb]).ravel()
        return sp.csr_matrix((data, cols.ravel(), np.arange(0, m * (G + b) + 1, G + b)), shape=self.shape)

    def normal(self, w, r):
        """(Agg, Agp (G, K*b), App (K, b, b), g) of J^T W J and J^T W r.

        The block rows spread block-diagonally into one sparse matrix S (calib.blocks), so
        Agp = (S^T W Jg)^T, App = S^T W Jb and the blocks' gradient S^T W r are three sparse
        products: no (m, G, b) array of outer products."""
        groups = self.groups if self.groups is not None else Groups(self.block_of_row, self.n_blocks)
        St = groups.spread_t(self.Jb)
        wJg = self.Jg * w[:, None]
        b = self.Jb.shape[1]
        wr = w * r
        Agg = wJg.T @ self.Jg
        Agp = np.asarray(St @ wJg).T
        App = np.asarray(St @ (self.Jb * w[:, None])).reshape(self.n_blocks, b, b)
        g = np.concatenate([self.Jg.T @ wr, St @ wr])
        return Agg, np.ascontiguousarray(Agp), App, g


def _as_csr(J):
    if isinstance(J, ArrowJacobian):
        return J.tocsr()
    return J.tocsr() if sp.issparse(J) else sp.csr_matrix(J)


class _Problem:
    """One evaluation of the (possibly reweighted) problem at a point."""

    def __init__(self, fun, loss, f_scale, group):
        self.fun, self.loss, self.f_scale, self.group = fun, loss, f_scale, group
        self.n_eval = 0

    def evaluate(self, x, with_jac=True):
        self.n_eval += 1
        r, J = self.fun(x, with_jac)
        r = np.asarray(r, dtype=np.float64)
        if not np.all(np.isfinite(r)):
            return None
        s = np.sum(r.reshape(-1, self.group) ** 2, axis=1)
        rho, w = _loss_weights(s, self.loss, self.f_scale)
        return r, J, 0.5 * float(np.sum(rho)), np.repeat(w, self.group)


class _Normal:
    """J^T W J and J^T W r, dense or in arrowhead form: global parameters, then equal blocks.

    With blocks, the damped system is solved by the Schur complement on the global part
    (batched block inverses, one small dense solve): bundle adjustment's structure, and no
    large LAPACK call (those thrash when cores are shared).
    """

    def __init__(self, J, w, r, n_global, block):
        if isinstance(J, ArrowJacobian) and block == J.Jb.shape[1] and n_global == J.Jg.shape[1]:
            self.Agg, self.Agp, self.App, self.g = J.normal(w, r)
            self.G, self.K, self.block = n_global, J.n_blocks, block
            self.n = self.g.size
            self.diag = np.concatenate([np.diag(self.Agg), np.einsum("kii->ki", self.App).ravel()])
            return
        Jc = _as_csr(J)
        Jw = sp.diags(np.sqrt(w)) @ Jc
        A = (Jw.T @ Jw).tocsr()
        self.g = Jw.T @ (np.sqrt(w) * r)
        self.n = A.shape[0]
        self.block = block
        if block:
            G = n_global
            K = (self.n - G) // block
            self.G, self.K = G, K
            self.Agg = A[:G, :G].toarray()
            self.Agp = A[:G, G:].toarray()
            Bpp = A[G:, G:].tocoo()
            keep = (Bpp.row // block) == (Bpp.col // block)
            self.App = np.zeros((K, block, block))
            self.App[Bpp.row[keep] // block, Bpp.row[keep] % block, Bpp.col[keep] % block] = Bpp.data[keep]
            self.diag = np.concatenate([np.diag(self.Agg), np.einsum("kii->ki", self.App).ravel()])
        else:
            self.A = A.toarray()
            self.diag = np.diag(self.A).copy()

    def _schur(self, active, lam, D):
        """The damped system reduced to the global parameters (blocked form only).

        Inactive parameters get a unit diagonal and no coupling (their step is 0); the blocks
        are damped by lam D. Returns S = Agg - Agp App^-1 Apg, W = Agp App^-1, App^-1, Agp by
        block (G, K, b) and the activity of the global and block parameters. Raises
        LinAlgError when a block is singular.
        """
        G, K, b = self.G, self.K, self.block
        a = active.astype(float)
        ag, ap = a[:G], a[G:].reshape(K, b)
        Agg = self.Agg * np.outer(ag, ag) + np.diag(lam * D[:G] * ag + (1 - ag))
        Agp = self.Agp * np.outer(ag, ap.ravel())
        App = self.App * (ap[:, :, None] * ap[:, None, :])
        App = App + np.einsum("ki,ij->kij", lam * D[G:].reshape(K, b) * ap + (1 - ap), np.eye(b))
        Pinv = np.linalg.inv(App)
        Agp_b = Agp.reshape(G, K, b)
        W = np.einsum("gkb,kbc->gkc", Agp_b, Pinv)                 # Agp App^-1
        S = Agg - np.einsum("gkc,hkc->gh", W, Agp_b)
        return S, W, Pinv, Agp_b, ag, ap

    def solve(self, lam, active, rhs=None):
        """Solve (A + lam D) dx = -g on the active parameters (others: dx = 0); None if singular."""
        g = self.g if rhs is None else rhs
        D = np.where(self.diag > 0, self.diag, 1.0)
        if not self.block:
            idx = np.nonzero(active)[0]
            M = self.A[np.ix_(idx, idx)] + lam * np.diag(D[idx])
            try:
                sol = scipy.linalg.cho_solve(scipy.linalg.cho_factor(M, check_finite=False), g[idx], check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                return None
            dx = np.zeros(self.n)
            dx[idx] = -sol
            return dx
        G, K, b = self.G, self.K, self.block
        try:
            S, W, Pinv, Agp_b, ag, ap = self._schur(active, lam, D)
        except np.linalg.LinAlgError:
            return None
        gg, gp = g[:G] * ag, g[G:].reshape(K, b) * ap
        rhs_g = gg - np.einsum("gkc,kc->g", W, gp)
        dg = np.zeros(0)
        if G:
            try:
                dg = scipy.linalg.cho_solve((np.linalg.cholesky(S), True), rhs_g, check_finite=False)
            except np.linalg.LinAlgError:
                return None
        dp = np.einsum("kbc,kc->kb", Pinv, gp - np.einsum("gkb,g->kb", Agp_b, dg))
        return -np.concatenate([dg, dp.ravel()])

    def global_inverse(self, active):
        """(A^-1) restricted to the active parameters, for the covariance (global block when blocked)."""
        if not self.block:
            idx = np.nonzero(active)[0]
            A = self.A[np.ix_(idx, idx)]
            s = np.sqrt(np.diag(A))
            s[s == 0] = 1.0
            return idx, scipy.linalg.inv(A / np.outer(s, s)) / np.outer(s, s)
        G = self.G
        S = self._schur(active, 0.0, np.ones(self.n))[0]
        idx = np.nonzero(active[:G])[0]
        S = S[np.ix_(idx, idx)]
        s = np.sqrt(np.abs(np.diag(S)))
        s[s == 0] = 1.0
        Sn = S / np.outer(s, s)
        if np.linalg.cond(Sn) > 1e14:
            raise np.linalg.LinAlgError("singular")
        return idx, np.linalg.inv(Sn) / np.outer(s, s)


def solve(fun, x0, *, free=None, lower=None, upper=None, loss="linear", f_scale=1.0, group=1, n_global=None,
          block=0, max_iter=100, ftol=1e-12, xtol=1e-12, gtol=1e-12, lam0=1e-3, atol_rms=1e-13, progress=None,
          stall_chi2=1e-3, stall_window=10):
    """Minimise 0.5 * sum(loss(|r_g|^2)) over the free parameters; see the module docstring.

    fun(x, with_jac) -> (r, J or None). With block > 0 the parameters are n_global global ones
    followed by blocks of `block` that no residual shares (solved by Schur complement).
    Returns a SolveResult; never raises on non-convergence.

    Stall test: when the cost fell by less than stall_chi2 in chi^2 units (2 dcost / sigma^2,
    sigma^2 = 2 cost / (m - p)) over the last stall_window accepted steps, the fit is creeping
    along a flat valley (a wrong model's optimum, e.g. a central fit of a non-central lens):
    what is left moves the parameters by a small fraction of their standard deviation, so it
    converged ("cost stalled"). ftol alone then ran out the iteration budget.
    """
    x = np.array(x0, dtype=np.float64, copy=True)
    n = x.size
    free = np.ones(n, bool) if free is None else np.asarray(free, bool).copy()
    lower = np.full(n, -np.inf) if lower is None else np.asarray(lower, float)
    upper = np.full(n, np.inf) if upper is None else np.asarray(upper, float)
    x = np.clip(x, lower, upper)
    prob = _Problem(fun, loss, f_scale, group)
    ev = prob.evaluate(x)
    if ev is None or ev[1] is None:
        return SolveResult(x, np.inf, np.inf, np.full(0, np.nan), None, np.zeros(0), 0, prob.n_eval, False,
                           "residuals not finite at the starting point (a corner outside the model's valid range)",
                           free, n_global, block)
    r, J, cost, w = ev
    lam = lam0
    message, converged, it = "maximum iterations reached", False, 0
    dof = max(r.size - int(np.count_nonzero(free)), 1)
    history = [cost]
    for it in range(1, max_iter + 1):
        N = _Normal(J, w, r, n_global, block)
        g = N.g
        # freeze parameters held at a bound by the gradient
        active = free & ~(((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0)))
        D = np.where(N.diag > 0, N.diag, 1.0)
        rn = np.sqrt(float(np.sum(w * r * r)))
        if rn == 0 or np.sqrt(float(r @ r)) < atol_rms * np.sqrt(r.size):
            converged, message = True, "residuals at numerical zero"
            it -= 1
            break
        gscaled = np.abs(g[active]) / (np.sqrt(D[active]) * rn)
        if gscaled.size == 0 or np.max(gscaled) <= gtol:
            converged, message = True, "gradient test: residual orthogonal to the Jacobian"
            it -= 1
            break
        accepted = False
        while lam <= 1e16:
            dx = N.solve(lam, active)
            if dx is None:
                lam *= 10
                continue
            xn = np.clip(x + dx, lower, upper)
            ev = prob.evaluate(xn)
            if ev is not None and ev[1] is not None and ev[2] < cost:
                accepted = True
                break
            lam *= 10
        if not accepted:
            converged = bool(np.max(gscaled) <= 1e-6)
            message = ("no step lowers the cost further (at the numerical minimum)" if converged
                       else "no step lowers the cost: stuck away from a minimum")
            break
        step = xn - x
        r, J, cost_new, w = ev
        dcost = cost - cost_new
        xs = np.sqrt(D)
        small_step = np.linalg.norm(step * xs) <= xtol * (np.linalg.norm(x * xs) + xtol)
        x, cost = xn, cost_new
        lam = max(lam / 10, 1e-12)
        if progress:
            progress(it, cost)
        if dcost <= ftol * cost:
            converged, message = True, "relative cost reduction below ftol"
            break
        if small_step:
            converged, message = True, "relative step below xtol"
            break
        history.append(cost)
        if len(history) > stall_window and cost > 0 and \
                (history[-1 - stall_window] - cost) * dof / cost < stall_chi2:
            converged, message = True, (f"cost stalled: reduction over {stall_window} steps below "
                                        f"{stall_chi2:g} in chi^2 units")
            break
    ssr = float(r @ r)
    return SolveResult(x, cost, ssr, r, J, w, it, prob.n_eval, converged, message, free, n_global, block)


def covariance(res: SolveResult, dof_params: int | None = None):
    """sigma^2 (J^T W J)^-1 over the free parameters (the global block when blocked), sigma from the residuals.

    sigma^2 = sum(w r^2) / (m - p), m residuals, p free parameters (dof-corrected).
    Returns (cov (n, n) with zeros outside the computed block, sigma). Singular normal
    equations give inf on the diagonal.
    """
    idx_free = np.nonzero(res.free)[0]
    p = idx_free.size if dof_params is None else dof_params
    m = res.residuals.size
    sigma2 = float(np.sum(res.weights * res.residuals ** 2)) / max(m - p, 1)
    N = _Normal(res.jac, res.weights, res.residuals, res.n_global, res.block)
    n = res.x.size
    cov = np.zeros((n, n))
    try:
        idx, inv = N.global_inverse(res.free)
        cov[np.ix_(idx, idx)] = sigma2 * inv
    except (np.linalg.LinAlgError, ValueError):
        top = res.n_global if res.block else n
        idx = idx_free[idx_free < top]
        cov[idx, idx] = np.inf
    return cov, float(np.sqrt(sigma2))
