"""The final edge-model fit of ChArUco corners along the board's lines, marker pixels left out (issue 16).

The first fits of charuco.py use the clean cell around a corner: the white margin between the
markers and the squares' sides, (1 - marker_ratio) / 2 of a square each way. That cell is 2-10 px
on the random ChArUco sweep, so the edge model sees 20-150 pixels, a few px of each edge, and fits
its 12 parameters to few edge pixels of high leverage: RMS error per coordinate 0.051 px against
truth, twice the chessboard's, and 0.087 px where the cell is 2-4 px, while the sandwich, which
takes each pixel's squared residual for its noise, understates that error there by up to 2.2x (a
residual of a pixel with leverage h has only 1 - h of its noise's variance; on these windows the
squared residuals sit on pixels of leverage 0.3-0.5; measured on the sweep's 1100 corners of seeds
0-5, tests/test_charuco.py draws such junctions).

The corner's edges do not end at the clean cell, though: each of its two board lines runs on,
between a black square and the white margin of the next white square, clean to the next corner
along it, and only the markers' pixels lie off it. So the last fit takes every pixel within
HALF_SQUARE of the corner along both board axes (half the way to the next corner; the neighbour
corner's own cross ends where this one's begins) and leaves out those beside a marker: the pixels
that lie farther than the margin from both lines (the lines curved as in the edge model), less the
edge's reach (EDGE_MARGIN edge widths plus SLACK_PX for the local map's error): the marker of any
of the four squares; and the pixels near the decoded markers themselves (at the rim of an HH image
the local map's prediction of a marker's border, from the corner's axes, is off by a few px where
the scale changes fast along an arm: on scenes/charuco_rim.toml seed 16 at 1024 px, 120-135 deg,
41 corners at RMS error 0.053 px against an RMS sigma_px of 0.037 without this, 42 at 0.032 against
0.033 with it; the random sweep unchanged). What stays is a
cross along the two lines, four arms of half a square, whose edges give the fit 4-5x the edge
pixels of the clean cell. One mask serves all corners of an image: a corner's
arms never reach another corner's left-out pixels (those lie beyond the margin along both of that
corner's axes, within half a square of it). A corner whose refit fails, or moves more than
charuco.COINCIDENT_PX (then it is no longer the same X junction), keeps its first fit.
"""
from __future__ import annotations

import cv2
import numpy as np

from .subpix import EDGE_MARGIN, WINDOW_SQUARES, refine_edge_model

HALF_SQUARE = 0.5           # the cross's arms, in squares along each board axis from the corner
SLACK_PX = 0.5              # px kept off the markers beyond the edge's reach: the local map's error
PIXEL_HALF = 0.5 ** 0.5     # px: a pixel's half-diagonal (a decoded marker's pixels are judged by their centres)


def marker_side_mask(shape, uv: np.ndarray, e_i: np.ndarray, e_j: np.ndarray, margin: float,
                     edge_sigma: np.ndarray, k_i=None, k_j=None) -> np.ndarray:
    """(H, W) bool: the pixels within HALF_SQUARE of a corner uv (n, 2) along its board axes e_i, e_j
    (n, 2; one square each) that lie farther than the white margin from both of its lines, less the
    edge's reach of EDGE_MARGIN edge_sigma (n,) + SLACK_PX px: where a marker's pixels, or the blur of
    its border, can be. Each line's distance is that of the edge model (subpix): the line along e_i a
    circle through the corner with normal perp(e_i) and curvature k_i (n,; 0: straight), so a curved
    line's strip follows it (at 125 deg, squares of 50-70 px, the straight strip let a marker's border
    into the arm's last 4 px). Corners with a NaN are skipped."""
    h, w = shape
    out = np.zeros(shape, bool)
    reach = EDGE_MARGIN * np.where(np.isfinite(edge_sigma), edge_sigma, 0.0) + SLACK_PX
    k_i = np.zeros(len(uv)) if k_i is None else np.nan_to_num(np.asarray(k_i, float))
    k_j = np.zeros(len(uv)) if k_j is None else np.nan_to_num(np.asarray(k_j, float))
    for c, a, b, d, ka, kb in zip(uv, e_i, e_j, reach, k_i, k_j):
        A = np.stack([a, b], -1)
        det = np.linalg.det(A) if np.isfinite(A).all() and np.isfinite(c).all() else 0.0
        if abs(det) < 1e-9:
            continue
        R = int(np.ceil(HALF_SQUARE * (np.abs(a) + np.abs(b)).max())) + 1
        x0, y0 = int(round(c[0])), int(round(c[1]))
        ys, xs = np.mgrid[max(y0 - R, 0):min(y0 + R + 1, h), max(x0 - R, 0):min(x0 + R + 1, w)]
        Ai = np.linalg.inv(A)
        rx, ry = xs - c[0], ys - c[1]
        s = Ai[0, 0] * rx + Ai[0, 1] * ry                   # board coordinates, squares
        t = Ai[1, 0] * rx + Ai[1, 1] * ry
        rr = rx ** 2 + ry ** 2
        d_i = np.abs((-a[1] * rx + a[0] * ry) / np.linalg.norm(a) + 0.5 * ka * rr)    # px from the line along e_i
        d_j = np.abs((-b[1] * rx + b[0] * ry) / np.linalg.norm(b) + 0.5 * kb * rr)
        m_i = margin * abs(det) / np.linalg.norm(a)           # the margin in px along each line's normal
        m_j = margin * abs(det) / np.linalg.norm(b)
        near = np.maximum(np.abs(s), np.abs(t)) <= HALF_SQUARE
        bad = near & (d_i - m_i > -d) & (d_j - m_j > -d)
        out[ys[bad], xs[bad]] = True
    return out


def near_markers(shape, quads: np.ndarray, reach: float) -> np.ndarray:
    """(H, W) bool: the pixels whose centres lie within reach px of a decoded marker's quadrilateral
    (quads (m, 4, 2), its corners as cv2.aruco refined them) or inside it."""
    inside = np.zeros(shape, np.uint8)
    for q in np.asarray(quads, float).reshape(-1, 4, 2):
        if np.isfinite(q).all():
            cv2.fillPoly(inside, [np.round(q * 16).astype(np.int32).reshape(-1, 1, 2)], 1, shift=4)
    if not inside.any():
        return inside.astype(bool)
    return cv2.distanceTransform(1 - inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) <= reach


def refit_cross(img: np.ndarray, uv: np.ndarray, e_i: np.ndarray, e_j: np.ndarray, k_i: np.ndarray,
                k_j: np.ndarray, margin: float, edge_sigma: np.ndarray, valid, max_move: float, marker_quads=None):
    """The edge model refitted at the corners uv (n, 2; NaN: none) in the cross along their lines
    (module docstring); e_i, e_j (n, 2) one square along each board axis, k_i, k_j the lines'
    curvatures, edge_sigma (n,) the first fits' edge widths; marker_quads (m, 4, 2): the decoded
    markers, whose pixels are left out too (near_markers, within a pixel's half-diagonal: with the
    edge's reach too, 2 px, the thin strips of 2-3 px cells lost their edges; random ChArUco sweep seeds
    0-5: 98.3% -> 98.0% of the corners found, RMS / RMS sigma_px up to 1.25 in a bin against 1.09).
    Returns (uv, sigma, ok) of the refit, ok False (and NaN) where it failed or
    moved more than max_move px from uv."""
    n = len(uv)
    have = np.isfinite(uv).all(1) & np.isfinite(e_i).all(1) & np.isfinite(e_j).all(1)
    out, sigma, ok = np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, bool)
    if not have.any():
        return out, sigma, ok
    idx = np.nonzero(have)[0]
    mask = ~marker_side_mask(img.shape, uv[idx], e_i[idx], e_j[idx], margin, edge_sigma[idx], k_i[idx], k_j[idx])
    if valid is not None:
        mask &= np.asarray(valid, bool)
    if marker_quads is not None and len(marker_quads):
        mask &= ~near_markers(img.shape, marker_quads, PIXEL_HALF)
    f = HALF_SQUARE / WINDOW_SQUARES                        # subpix's window spans WINDOW_SQUARES of the vectors
    fit, sig, good, _ = refine_edge_model(img, uv[idx], f * e_i[idx], f * e_j[idx], k_i[idx], k_j[idx], valid=mask)
    good &= np.linalg.norm(fit - uv[idx], axis=1) <= max_move
    out[idx[good]], sigma[idx[good]], ok[idx[good]] = fit[good], sig[good], True
    return out, sigma, ok
