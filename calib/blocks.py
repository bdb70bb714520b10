"""Sums of products over groups of rows, the groups sorted and contiguous (one view's corners).

sum_{i in group k} A[i]^T B[i] for every group k at once, as one sparse-by-dense product: A's
rows are placed block-diagonally (row i in columns k*a .. k*a + a - 1 of its group k), so the
product with B sums each group's outer products without ever forming the (n, a, b) array of
them (issue 19: np.add.reduceat over those outer products was a quarter of the AME pipeline's
time). The solver's normal equations (calib.solver.ArrowJacobian) and the linear central
initialisation (calib.init_central) use it.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class Groups:
    """Row groups of a sorted group index (every group 0..K-1 present)."""

    def __init__(self, group_of_row, n_groups: int):
        self.group = np.asarray(group_of_row, dtype=np.int64)
        self.K = int(n_groups)
        self.n = self.group.size

    def spread(self, A) -> sp.csr_matrix:
        """(n, K*a) sparse: row i holds A[i] in its group's a columns."""
        A = np.asarray(A, dtype=np.float64)
        a = A.shape[1]
        cols = (self.group[:, None] * a + np.arange(a)).ravel()
        return sp.csr_matrix((A.ravel(), cols, np.arange(0, self.n * a + 1, a)), shape=(self.n, self.K * a))

    def gram(self, A, B=None) -> np.ndarray:
        """(K, a, b): sum over each group's rows of A[i]^T B[i] (B = A when not given)."""
        A = np.asarray(A, dtype=np.float64)
        B = A if B is None else np.asarray(B, dtype=np.float64)
        out = self.spread(A).T @ B                       # (K*a, b)
        return np.asarray(out).reshape(self.K, A.shape[1], B.shape[1])

    def total(self, v) -> np.ndarray:
        """(K, ...) sum of v's rows over each group."""
        v = np.asarray(v, dtype=np.float64)
        return np.asarray(self.spread(np.ones((self.n, 1))).T @ v.reshape(self.n, -1)).reshape((self.K,) + v.shape[1:])
