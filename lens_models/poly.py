"""Polynomial helpers (Horner), for numpy and Dr.Jit arrays alike."""
from __future__ import annotations


def horner(coeffs, x):
    """sum_i coeffs[i] x^i, coefficients as Python floats so any array type works."""
    acc = 0.0 * x + float(coeffs[-1])
    for a in reversed(coeffs[:-1]):
        acc = acc * x + float(a)
    return acc


def horner_d(coeffs, x):
    """(p(x), p'(x)) in one pass."""
    p = 0.0 * x + float(coeffs[-1])
    dp = 0.0 * x
    for a in reversed(coeffs[:-1]):
        dp = dp * x + p
        p = p * x + float(a)
    return p, dp


def powers(x, n):
    """[x^0, ..., x^(n-1)] stacked on the last axis (numpy)."""
    import numpy as np

    out = np.empty(x.shape + (n,))
    out[..., 0] = 1.0
    for i in range(1, n):
        out[..., i] = out[..., i - 1] * x
    return out
