"""Reading the cells of ArUco marker candidates that cv2.aruco rejected (issue 16).

OpenCV reads a candidate's cells through the homography of its four corners. A hyper-hemispherical
lens images a marker with curved sides, so at the rim of the field its inner cells land a good part
of a cell away from where the homography puts them and the candidate is rejected (measured on a
2048 px render at 100-130 degrees: markers plainly readable, read by the homography with 2-3 wrong
bits). Here a candidate's four sides are located as curves: the midpoint of each side is found on
the image as the edge between the marker's black border and the white margin, searched along the
normal of the chord; the corners and the four mid-side points define an 8-node (serendipity)
quadrilateral, whose map follows sides of constant curvature. Each cell is read as the mean of a
3 x 3 grid of samples in its central half.

A candidate is accepted only as a marker of this board, with every border cell dark and every bit
exactly as the board's marker in one of the four corner orders (no error correction); the corners
are returned in OpenCV's order for that marker (corner 0 at the marker image's top-left). Its id then
goes through the same checks as the markers OpenCV decoded (harness.detect.charuco).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

EDGE_SEARCH = 0.15          # the side's midpoint is searched this far (x the side's length) along its normal
MIN_CONTRAST = 0.1          # border cells must be darker than the bits' white by this fraction of the range


def _shape(xi, eta):
    """(k, 8) serendipity shape functions: corners c0..c3 at (-1,-1), (1,-1), (1,1), (-1,1), then the
    midpoints of the sides c0c1, c1c2, c2c3, c3c0."""
    xi, eta = np.asarray(xi, float), np.asarray(eta, float)
    out = []
    for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        out.append(0.25 * (1 + a * xi) * (1 + b * eta) * (a * xi + b * eta - 1))
    out += [0.5 * (1 - xi ** 2) * (1 - eta), 0.5 * (1 + xi) * (1 - eta ** 2),
            0.5 * (1 - xi ** 2) * (1 + eta), 0.5 * (1 - xi) * (1 - eta ** 2)]
    return np.stack(out, -1)


def _sample(img, pts):
    return ndimage.map_coordinates(img, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1,
                                   mode="nearest").reshape(pts.shape[:-1])


def side_midpoints(img: np.ndarray, quad: np.ndarray):
    """(4, 2) the edge point nearest each side's chord midpoint along its outward normal, or None
    where a side shows no dark-to-bright edge there."""
    centre = quad.mean(0)
    mids = []
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        m = 0.5 * (a + b)
        L = np.linalg.norm(b - a)
        n = np.array([-(b - a)[1], (b - a)[0]]) / max(L, 1e-9)
        if np.dot(n, m - centre) < 0:
            n = -n
        s = np.linspace(-EDGE_SEARCH * L, EDGE_SEARCH * L, max(int(4 * EDGE_SEARCH * L), 9))
        prof = _sample(img, m + s[:, None] * n)
        lo, hi = prof[: len(s) // 3].mean(), prof[-(len(s) // 3):].mean()
        if hi - lo < 1e-6:
            return None
        above = prof > 0.5 * (lo + hi)
        cross = np.nonzero(~above[:-1] & above[1:])[0]
        if not len(cross):
            return None
        i = cross[np.argmin(np.abs(s[cross]))]
        f = (0.5 * (lo + hi) - prof[i]) / (prof[i + 1] - prof[i])
        mids.append(m + (s[i] + f * (s[i + 1] - s[i])) * n)
    return np.array(mids)


def read_cells(img: np.ndarray, quad: np.ndarray, cells: int):
    """(cells, cells) mean value of each cell of the candidate, row 0 along the side quad[0]-quad[1],
    or None where a side cannot be located."""
    mids = side_midpoints(img, quad)
    if mids is None:
        return None
    nodes = np.concatenate([quad, mids])                      # (8, 2)
    sub = (np.arange(3) - 1) * 0.25                            # 3 x 3 samples in the central half of a cell
    c = (2 * np.arange(cells) + 1) / cells - 1
    eta, xi = np.meshgrid(c, c, indexing="ij")
    dy, dx = np.meshgrid(sub, sub, indexing="ij")
    XI = xi[..., None, None] + dx * 2 / cells
    ETA = eta[..., None, None] + dy * 2 / cells
    pts = _shape(XI, ETA) @ nodes                              # (cells, cells, 3, 3, 2)
    return _sample(img, pts).mean((-1, -2))


def decode_candidates(img: np.ndarray, candidates, board):
    """(corners (m, 4, 2), ids (m,)) of the candidates read as markers of `board` (module docstring)."""
    codes = board.marker_cells()                               # (n_markers, cells, cells) white = True
    c = board.cells
    inner = codes[:, 1:-1, 1:-1].reshape(len(codes), -1)
    found_c, found_i = [], []
    for quad in candidates:
        quad = np.asarray(quad, float).reshape(4, 2)
        for roll in range(4):
            q = np.roll(quad, -roll, axis=0)
            v = read_cells(img, q, c)
            if v is None:
                break
            border = np.concatenate([v[0], v[-1], v[1:-1, 0], v[1:-1, -1]])
            bits = v[1:-1, 1:-1]
            hi, lo = bits.max(), border.mean()
            if hi - lo < MIN_CONTRAST * max(abs(hi), 1e-6):
                break
            thr = 0.5 * (hi + lo)
            if (border >= thr).any():
                break
            match = np.nonzero((inner == (bits > thr).ravel()).all(1))[0]
            if len(match) == 1:
                found_c.append(q)
                found_i.append(int(match[0]))
                break
    return np.array(found_c).reshape(-1, 4, 2), np.array(found_i, int)
