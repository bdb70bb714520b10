"""The edge model of a chessboard corner (subpix.py fits it): the image around the corner as

    I(x) = m + g . (x - x0) + a * B(x),   B = Phi(p1) Phi(q2) + Phi(q1) Phi(p2)
    p_k = (d_k - delta) / sigma,  q_k = (-d_k - delta) / sigma,
    d_k(x) = n_k . r + kappa_k / 2 * |r|^2,   r = x - c

with its analytic Jacobian (checked against finite differences in tests/test_subpix.py), for a
batch of corners at once: each corner's pixels are one row (n, M) of offsets from its centre pixel
x0, its parameters one row of p (n, P): cx, cy, phi1, kappa1, phi2, kappa2, sigma, m, gx, gy, a,
delta (see subpix.py for what they mean). The terms that depend on the geometry only (edge_terms)
are computed once per parameter vector and shared by the model's values (linear_values) and its
Jacobian (jacobian); the arithmetic is written in place where that saves memory traffic, as the
plain expressions in the comments beside it.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr

P = 12                    # cx, cy, phi1, kappa1, phi2, kappa2, sigma, m, gx, gy, a, delta
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)
# Farther than SATURATE edge widths from an edge, its profile and density take their values there:
# no product of the model's terms then underflows to subnormal numbers (each costs a microcode
# assist); ndtr(SATURATE) is 1.0 and ndtr(-SATURATE) 7.6e-24, below any pixel value's rounding, as
# the Gaussian density there is below any Jacobian entry's
SATURATE = 10.0


def model_values(p, ox, oy, x0):
    """Model values (n, M) at pixel offsets (ox, oy) (n, M) from x0 (n, 2), and the per-pixel terms
    the Jacobian reuses (jacobian): the two edges' terms, B, contrast and edge width.

    B = Phi(p1) Phi(q2) + Phi(q1) Phi(p2), p_k = (d_k - delta) / sigma, q_k = (-d_k - delta) / sigma:
    the indicator of one pair of opposite quadrants, each shrunk by delta along both edge normals
    (delta = 0: B = (1 - E1 E2) / 2 with E_k = erf(d_k / (sqrt 2 sigma))); I = m + g.o + a B."""
    terms = edge_terms(p, ox, oy, x0)
    return linear_values(p, terms), terms


def edge_terms(p, ox, oy, x0):
    """The terms of model_values that depend on the geometry only (corner, lines, edge width, bloom),
    with the contrast of p."""
    cx, cy = p[:, 0:1] - x0[:, 0:1], p[:, 1:2] - x0[:, 1:2]
    rx, ry = ox - cx, oy - cy
    sig, dl = p[:, 6:7], p[:, 11:12]
    parts = []
    for phi, kap in ((p[:, 2:3], p[:, 3:4]), (p[:, 4:5], p[:, 5:6])):
        cs, sn = np.cos(phi), np.sin(phi)
        # in place, the arithmetic of: a = n . r, b = t . r, rr = a^2 + b^2, d = a + kappa / 2 rr (0 on
        # the circle through c with normal n and curvature kappa), p = (d - delta) / sigma, q = (-d - delta) / sigma
        a_, tmp = cs * rx, sn * ry
        a_ += tmp
        b_ = -sn * rx
        np.multiply(cs, ry, out=tmp)
        b_ += tmp
        rr = a_ * a_
        np.multiply(b_, b_, out=tmp)
        rr += tmp
        d = np.multiply(0.5 * kap, rr, out=tmp)
        d += a_
        pp = np.subtract(d, dl, out=a_)
        pp /= sig
        qq = np.negative(d, out=d)
        qq -= dl
        qq /= sig
        for x in (pp, qq):                       # saturated beyond SATURATE edge widths (see there)
            np.clip(x, -SATURATE, SATURATE, out=x)
        parts.append((cs, sn, b_, rr, kap, pp, qq, ndtr(pp), ndtr(qq)))
    (*_u1, P1, Q1), (*_u2, P2, Q2) = parts
    B = P1 * Q2 + Q1 * P2
    return rx, ry, parts, B, p[:, 10:11], sig, ox, oy


def linear_values(p, terms):
    """Model values (n, M) from the geometric terms of edge_terms and the linear parameters (m, g, a) of p."""
    B, ox, oy = terms[3], terms[6], terms[7]
    return p[:, 7:8] + p[:, 8:9] * ox + p[:, 9:10] * oy + p[:, 10:11] * B


def jacobian(terms, w=None):
    """(n, P, M) Jacobian of the model from the terms of model_values (one contiguous row of pixels per
    parameter), each pixel's column multiplied by its weight w (n, M) where given (the fit's 0/1
    window mask: the rows are then those of the weighted problem)."""
    rx, ry, parts, B, amp, sig, ox, oy = terms
    (cs1, sn1, b1, rr1, k1, p1, q1, P1, Q1), (cs2, sn2, b2, rr2, k2, p2, q2, P2, Q2) = parts
    # Gaussian densities, with amp / sigma and the weight folded in once: every geometric row has them
    # (written in place, into the rows of J where they end: the arithmetic of the plain expressions)
    scale = (amp / sig) * _INV_SQRT2PI
    if w is not None:
        scale = scale * w
    dens = []
    for x in (p1, q1, p2, q2):
        g = x * x
        g *= -0.5
        np.exp(g, out=g)
        g *= scale
        dens.append(g)
    g1p, g1q, g2p, g2q = dens
    n, m = B.shape
    J = np.empty((n, P, m))
    t1, t2, t3, t4 = g1p * Q2, P1 * g2q, g1q * P2, Q1 * g2p
    w1 = t1 - t3                                 # dI/dd_1 (x weight)
    w2 = t4 - t2                                 # dI/dd_2
    for row, r, c1, c2 in ((0, rx, cs1, cs2), (1, ry, sn1, sn2)):   # dd/dc = -(n + kappa r)
        u, v = k1 * r, k2 * r
        u += c1
        u *= w1
        v += c2
        v *= w2
        np.add(u, v, out=J[:, row])
        np.negative(J[:, row], out=J[:, row])
    np.multiply(w1, b1, out=J[:, 2])             # dd/dphi = t . r (|r| does not turn)
    np.multiply(w1, 0.5 * rr1, out=J[:, 3])
    np.multiply(w2, b2, out=J[:, 4])
    np.multiply(w2, 0.5 * rr2, out=J[:, 5])
    u = g1p * p1
    u *= Q2
    u += t2 * q2
    v = g1q * q1
    v *= P2
    u += v
    u += t4 * p2
    np.negative(u, out=J[:, 6])                  # -(g1p p1 Q2 + P1 g2q q2 + g1q q1 P2 + Q1 g2p p2)
    t1 += t2
    t1 += t3
    t1 += t4
    np.negative(t1, out=J[:, 11])                # -(g1p Q2 + P1 g2q + g1q P2 + Q1 g2p)
    if w is None:
        J[:, 7] = 1.0
        J[:, 8], J[:, 9], J[:, 10] = ox, oy, B
    else:
        J[:, 7] = w
        np.multiply(ox, w, out=J[:, 8])
        np.multiply(oy, w, out=J[:, 9])
        np.multiply(B, w, out=J[:, 10])
    return J


def model(p, ox, oy, x0, with_jac, w=None):
    """Model values (n, M) and, with_jac, the Jacobian (n, P, M) of jacobian (weighted by w where given)."""
    f, terms = model_values(p, ox, oy, x0)
    return f, (jacobian(terms, w) if with_jac else None)
