"""Grid growth from the ChArUco corners whose ids are certain (issue 16): the corners next to them
that no decoded marker touches.

At the rim of an HH image many markers are too thin to read (a cell under a px across), while the
board's corners between them are still clean X junctions. A missing corner next to accepted ones is
predicted from them along the board's lines (the mean of the midpoints between two accepted
neighbours on a line, else of the quadratic extrapolations from three in a row, else of the
parallelograms of three around it, else of the linear extrapolations from two), and taken when:

1. the edge model (charuco_starts.search_x_junction: in the marker-free window from the prediction
   and from the best X of the board's lines near it, then in the clean cell from a lattice around
   it) finds one X junction, point-symmetric at the clean cell's scale, there;
2. it lies within GATE squares of the prediction along each board axis (the local axes from the
   accepted neighbours): the next corner of the same line is a square away, and it has the other
   colour order. Where a decoded marker whose id no neighbouring marker confirmed (charuco rule 2)
   puts this corner too, its prediction (1-2 px off at the rim, where the lines' extrapolation is
   off by up to 0.4 square) centres the search, and the fit may lie GATE_HINTED squares from the
   lines' prediction: the marker's id and the grid's agree, and a wrong id of either would need the
   other off by about a square as well (the nearest corner of the same colour order lies sqrt 2
   squares away);
3. its colour order is this corner's: the quadrant towards +i +j is black where i + j is even
   (scenes.board), measured on the image at PARITY_AT of the clean cell along the diagonals, the
   difference of the two diagonals' means at least half the fits' median contrast;
4. its contrast and edge width are like the image's other corners' (charuco_starts.unlike_others).

Rounds repeat while corners are added; each added corner is a fitted junction, so no prediction
error accumulates, and its id is fixed by rules 2 and 3 from an accepted neighbour.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .charuco_starts import search_x_junction, unlike_others
from .region import outside_image
from .subpix import grid_axes

GATE = 0.3                  # squares along each board axis between the prediction and the fit
PARITY_AT = 0.5             # x the clean cell along each diagonal: where the quadrants' colours are read
GATE_HINTED = 0.5           # ... (as a distance) where a decoded marker put the corner there too (rule 1')
MAX_ROUNDS = 12
RETRY_PX = 0.5              # a corner is searched again only where its prediction moved this far


def _predictions(g: np.ndarray) -> np.ndarray:
    """(ny, nx, 2) each corner predicted from the accepted ones around it (module docstring), NaN
    where none predicts it."""
    ny, nx = g.shape[:2]
    pad = np.full((ny + 6, nx + 6, 2), np.nan)
    pad[3:-3, 3:-3] = g

    def at(dj, di):
        return pad[3 + dj:3 + dj + ny, 3 + di:3 + di + nx]

    classes = [[], [], [], []]
    for dj, di in ((0, 1), (1, 0)):
        classes[0].append(0.5 * (at(-dj, -di) + at(dj, di)))
    for dj, di in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        a, b, c = at(dj, di), at(2 * dj, 2 * di), at(3 * dj, 3 * di)
        classes[1].append(3 * a - 3 * b + c)
        classes[3].append(2 * a - b)
    for sj, si in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        classes[2].append(at(0, si) + at(sj, 0) - at(sj, si))
    out = np.full(g.shape, np.nan)
    for preds in classes:
        p = np.stack(preds)
        cnt = np.isfinite(p[..., 0]).sum(0)
        mean = np.where(np.isfinite(p), p, 0.0).sum(0) / np.maximum(cnt, 1)[..., None]
        take = np.isnan(out[..., 0]) & (cnt > 0)
        out[take] = mean[take]
    return out


def _parity_ok(img, pts, e_i, e_j, ids, nx, contrast) -> np.ndarray:
    """(n,) bool: rule 3 of the module docstring."""
    v = []
    for si, sj in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
        q = pts + PARITY_AT * (si * e_i + sj * e_j)
        v.append(ndimage.map_coordinates(np.asarray(img, float), [q[:, 1], q[:, 0]], order=1, mode="nearest"))
    same, other = 0.5 * (v[0] + v[1]), 0.5 * (v[2] + v[3])     # the +i+j diagonal, and the other
    j, i = np.divmod(ids, nx)
    sign = np.where((i + j) % 2 == 0, 1.0, -1.0)                # +i+j black: the other diagonal brighter
    return sign * (other - same) >= 0.5 * contrast


def grow(img, board, uv, sigma, look, valid=None, hint=None):
    """Corners added next to the accepted ones (module docstring). uv (n, 2), sigma (n,), look (n, 2)
    (contrast, edge width) of the accepted corners (NaN: none); hint: optional (n, 2) where a decoded
    marker whose id no neighbour confirmed puts each corner (NaN: none). Returns (uv, sigma, look,
    added (n,))."""
    nx, ny = board.inner
    uv, sigma, look = uv.copy(), sigma.copy(), look.copy()
    added = np.zeros(len(uv), bool)
    last = np.full((len(uv), 2), np.nan)            # each corner's prediction when it was last searched
    for _ in range(MAX_ROUNDS):
        g = uv.reshape(ny, nx, 2)
        pred = _predictions(g).reshape(-1, 2)
        cand = ~np.isfinite(uv[:, 0]) & np.isfinite(pred[:, 0])
        cand[cand] = ~outside_image(pred[cand][None], img.shape, valid)[0]
        idx = np.nonzero(cand)[0]
        have = np.isfinite(look).all(1)
        if not len(idx) or have.sum() < 4:
            break
        trial = uv.copy()
        trial[idx] = pred[idx]
        e_i, e_j, k_i, k_j = (a.reshape(len(uv), -1) for a in grid_axes(trial.reshape(ny, nx, 2)))
        e_i, e_j, k_i, k_j = e_i[idx], e_j[idx], k_i[idx, 0], k_j[idx, 0]
        ok_axes = np.isfinite(e_i).all(1) & np.isfinite(e_j).all(1)
        if not ok_axes.any():
            break
        idx, e_i, e_j, k_i, k_j = idx[ok_axes], e_i[ok_axes], e_j[ok_axes], k_i[ok_axes], k_j[ok_axes]
        m = board.margin
        hinted = np.zeros(len(idx), bool) if hint is None else np.isfinite(hint[idx, 0])
        centre = np.where(hinted[:, None], np.nan if hint is None else hint[idx], pred[idx])
        new = ~(np.linalg.norm(pred[idx] - last[idx], axis=1) < RETRY_PX)   # NaN (never searched): new
        if not new.any():
            break
        idx, centre, hinted = idx[new], centre[new], hinted[new]
        pred_i = pred[idx]
        e_i, e_j, k_i, k_j = e_i[new], e_j[new], k_i[new], k_j[new]
        last[idx] = pred_i
        fit, sig, ok, lk = search_x_junction(img, centre[:, None], m * e_i, m * e_j, k_i, k_j, valid, m)
        A = np.stack([e_i, e_j], -1)                           # (k, 2, 2) px per square
        off = np.full((len(idx), 2), np.inf)
        good_A = np.abs(np.linalg.det(A)) > 1e-9
        off[good_A] = np.linalg.solve(A[good_A], (fit - pred_i)[good_A][..., None])[..., 0]
        ok &= np.isfinite(fit).all(1) & np.where(hinted, np.linalg.norm(off, axis=1) <= GATE_HINTED,
                                                 (np.abs(off) <= GATE).all(1))
        con = np.median(look[have, 0])
        ok[ok] = _parity_ok(img, fit[ok], m * e_i[ok], m * e_j[ok], idx[ok], nx, con)
        both = np.concatenate([look[have], lk])
        ok &= ~unlike_others(both)[have.sum():]
        if not ok.any():
            break                               # nothing added: the next round would try the same
        k = idx[ok]
        uv[k], sigma[k], look[k], added[k] = fit[ok], sig[ok], lk[ok], True
    return uv, sigma, look, added
