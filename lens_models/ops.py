"""Array back-ends for the lens equations.

The unprojection equations of every model are written once against this small set of
operations, so the same code runs on numpy arrays (calibration, truth, comparisons) and on
Dr.Jit arrays (the Mitsuba sensor traces it into its kernel). Only what the equations use
is here.
"""
from __future__ import annotations

import numpy as np


class NumpyOps:
    name = "numpy"
    eps = float(np.finfo(np.float64).eps)     # machine epsilon of the float type
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    atan2 = staticmethod(np.arctan2)
    abs = staticmethod(np.abs)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def safe_div(a, b):
        """a / b where b != 0, else 0 (the limit every caller wants: a vanishes with b)."""
        nz = b != 0
        return np.where(nz, a / np.where(nz, b, 1.0), 0.0)

    @staticmethod
    def interval(knots: np.ndarray, x):
        """Index i of the knot interval [knots[i], knots[i+1]) holding x, clamped to the table."""
        return np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)

    @staticmethod
    def uniform_interval(x, x0: float, inv_step: float, n: int):
        """Index i of the cell [x0 + i h, x0 + (i+1) h) of a uniform table of n knots holding x, clamped."""
        s = np.clip(np.nan_to_num((np.asarray(x) - x0) * inv_step), 0.0, n - 2.0)
        return np.floor(s).astype(np.intp)

    @staticmethod
    def gather(table: np.ndarray, idx):
        return table[idx]

    @staticmethod
    def zeros_like(x):
        return np.zeros_like(x)


class DrJitOps:
    """The same operations on Dr.Jit arrays (mitsuba must have a variant set)."""

    name = "drjit"

    def __init__(self, Float=None, UInt=None):
        import drjit as dr
        import mitsuba as mi

        self.dr = dr
        self.Float = Float or mi.Float
        self.UInt = UInt or mi.UInt32
        self.sqrt = dr.sqrt
        self.sin = dr.sin
        self.cos = dr.cos
        self.atan2 = dr.atan2
        self.abs = dr.abs
        self.maximum = dr.maximum
        self.minimum = dr.minimum
        self.eps = 2.0 ** -52 if dr.type_v(self.Float) == dr.VarType.Float64 else 2.0 ** -23
        self._tables = {}

    def where(self, cond, a, b):
        return self.dr.select(cond, a, b)

    def safe_div(self, a, b):
        nz = b != 0
        return self.dr.select(nz, a / self.dr.select(nz, b, 1.0), 0.0)

    def _table(self, table):
        key = id(table)
        hit = self._tables.get(key)
        if hit is None or hit[0] is not table:
            hit = (table, self.Float(np.asarray(table, dtype=np.float64)))
            self._tables[key] = hit
        return hit[1]

    def interval(self, knots, x):
        dr = self.dr
        kt = self._table(knots)
        n = len(knots)
        # largest i in [0, n-2] with knots[i] <= x
        idx = dr.binary_search(0, n - 1, lambda i: dr.gather(self.Float, kt, i) <= x)
        # binary_search returns the first i with knots[i] > x (n-1 if none): step back one
        return dr.select(idx > 0, idx - 1, 0)

    def uniform_interval(self, x, x0: float, inv_step: float, n: int):
        dr = self.dr
        s = dr.minimum(dr.maximum((x - x0) * inv_step, 0.0), n - 2.0)
        return self.UInt(dr.floor(s))

    def gather(self, table, idx):
        return self.dr.gather(self.Float, self._table(table), idx)

    def zeros_like(self, x):
        return self.dr.zeros(self.Float, self.dr.width(x))


NUMPY = NumpyOps()
