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
        self._layout = {}           # a -> (column of each entry, row pointers): the same for every A

    def _structure(self, a):
        if a not in self._layout:
            cols = (self.group[:, None] * a + np.arange(a)).ravel()
            self._layout[a] = (cols, np.arange(0, self.n * a + 1, a))
        return self._layout[a]

    def spread(self, A) -> sp.csr_matrix:
        """(n, K*a) sparse: row i holds A[i] in its group's a columns."""
        A = np.asarray(A, dtype=np.float64)
        cols, ptr = self._structure(A.shape[1])
        return sp.csr_matrix((A.ravel(), cols, ptr), shape=(self.n, self.K * A.shape[1]))

    def spread_t(self, A) -> sp.csc_matrix:
        """spread(A).T, built as such (the same arrays read column-wise; S^T @ B is the same
        product, summed in the same order, without a transpose object per product)."""
        A = np.asarray(A, dtype=np.float64)
        cols, ptr = self._structure(A.shape[1])
        return sp.csc_matrix((A.ravel(), cols, ptr), shape=(self.K * A.shape[1], self.n))

    def gram(self, A, B=None) -> np.ndarray:
        """(K, a, b): sum over each group's rows of A[i]^T B[i] (B = A when not given)."""
        A = np.asarray(A, dtype=np.float64)
        B = A if B is None else np.asarray(B, dtype=np.float64)
        out = self.spread_t(A) @ B                       # (K*a, b)
        return np.asarray(out).reshape(self.K, A.shape[1], B.shape[1])

    def total(self, v) -> np.ndarray:
        """(K, ...) sum of v's rows over each group."""
        v = np.asarray(v, dtype=np.float64)
        return np.asarray(self.spread_t(np.ones((self.n, 1))) @ v.reshape(self.n, -1)).reshape((self.K,) + v.shape[1:])
