"""The board's grid recovered from its X junctions (issue 16; in the spirit of Geiger et al. 2012):
each junction knows its two board lines (xcorners), so its grid neighbours are found along them,
and the grid is labelled by walking from junction to junction, carrying at each which of its two
lines is the board's i axis and which its j axis.

1. Links: junction p's neighbour along each of its four half-lines is the nearest junction q that
   lies along that half-line and has a line of its own along p -> q (the edge between two
   neighbouring corners is a board line through both); the link is kept when q chose p back and
   the segment runs along a board edge (grow.on_edge: dark on one side, light on the other; a
   diagonal of a thin cell runs through one square).
2. Labels: a walk from a well-linked junction gives each junction integer grid coordinates; the
   line a link leaves along gives the grid axis, the handedness of the two lines (the lens does not
   mirror) the sign of the other axis. A walk whose labels disagree with any link is not used;
   several starts are tried and the largest consistent piece wins.
3. Growth: the piece is extended corner by corner along its rows and columns: a corner predicted
   from its two neighbours is taken where a junction lies within a fifth of the spacing, or where
   the image is an X junction there (xcorners.classify at the stationary point near the
   prediction), never past the board's size.
4. The labelled piece is the board only if it spans the whole board (grow.board_grid): a partial
   board, whose visible part does not fix the ids, is rejected with its reason.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .grid import predict_any
from .grow import board_grid, on_edge
from .region import near_rim
from .xcorners import Junctions, classify, junctions, newton_saddle

K_NEAREST = 12              # neighbours considered per junction
LINE_TOL = np.cos(np.radians(20.0))   # a neighbour lies along a half-line, and along its own line, to this
SEEDS = 6                   # starts of the labelling walk tried
GROW_MATCH = 0.2            # a junction within this x the local spacing of a predicted corner is that corner


def find_board(img8: np.ndarray, size, valid=None):
    """X junctions -> grid -> board of `size` inner corners: (corners in OpenCV's order with NaN where
    missing, "") or (None, why not), as grow.grow_grid."""
    img = img8.astype(np.float32) / 255.0
    J = junctions(img)
    if valid is not None and len(J.pts):        # the image circle's rim makes junctions with the board
        keep = ~near_rim(J.pts, valid)
        J = Junctions(J.pts[keep], J.dirs[keep], J.scale[keep])
    if len(J.pts) < 4:
        return None, f"x-junctions: {len(J.pts)} junctions found, no board"
    nbr = links(img, J)
    ij = best_labels(J, nbr)
    if ij is None:
        return None, "x-junctions: no consistent grid of linked junctions"
    have = np.isfinite(ij[:, 0])
    pts, lab = grow(img, J, J.pts[have], ij[have].astype(int), max(size))
    corners, reason = board_grid(pts, lab, size)
    return corners, (f"x-junctions: {reason}" if reason else "")


def links(img: np.ndarray, J: Junctions) -> np.ndarray:
    """(n, 4) neighbour of each junction along its half-lines (+line0, -line0, +line1, -line1), -1: none."""
    n = len(J.pts)
    k = min(K_NEAREST, n - 1)
    dist, idx = cKDTree(J.pts).query(J.pts, k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]                                  # (n, k)
    d = J.pts[idx] - J.pts[:, None]                                      # (n, k, 2)
    u = d / np.maximum(dist, 1e-9)[..., None]
    half = np.concatenate([J.dirs[:, :1], -J.dirs[:, :1], J.dirs[:, 1:], -J.dirs[:, 1:]], 1)   # (n, 4, 2)
    along = np.einsum("nsc,nkc->nsk", half, u) > LINE_TOL                # q along p's half-line s
    own = np.abs(np.einsum("nklc,nkc->nkl", J.dirs[idx], u)).max(-1) > LINE_TOL   # q has a line along p->q
    ok = along & own[:, None, :]
    score = np.where(ok, dist[:, None, :], np.inf)
    best = np.argmin(score, axis=-1)                                     # (n, 4)
    nb = np.where(np.isfinite(np.min(score, -1)), np.take_along_axis(idx, best, 1), -1)
    # mutual: q's choice along the half-line pointing back at p is p
    p_idx, s_idx = np.nonzero(nb >= 0)
    q_idx = nb[p_idx, s_idx]
    back = np.einsum("msc,mc->ms", half[q_idx], J.pts[p_idx] - J.pts[q_idx])
    s_back = np.argmax(back, axis=1)
    mutual = nb[q_idx, s_back] == p_idx
    edge = on_edge(img, J.pts[p_idx], J.pts[q_idx])
    out = np.full((n, 4), -1)
    keep = mutual & edge
    out[p_idx[keep], s_idx[keep]] = q_idx[keep]
    return out


def label_walk(J: Junctions, nbr: np.ndarray, seed: int):
    """Grid coordinates (n, 2) (NaN: not reached) from a walk starting at `seed`, and the number of
    links that disagree with them."""
    n = len(J.pts)
    ij = np.full((n, 2), np.nan)
    frame = {}                  # node -> (line that is grid i, sign of it, sign of the other line: grid j)
    a, b = J.dirs[seed]
    frame[seed] = (0, 1, 1 if _cross(a, b) > 0 else -1)
    ij[seed] = 0, 0
    taken = {(0, 0): seed}
    queue, bad = [seed], 0
    while queue:
        p = queue.pop(0)
        li, si, sj = frame[p]
        for slot in range(4):
            q = nbr[p, slot]
            if q < 0:
                continue
            line, sgn = slot // 2, (1 if slot % 2 == 0 else -1)
            axis = 0 if line == li else 1
            step = sgn * (si if axis == 0 else sj)
            target = ij[p].copy()
            target[axis] += step
            key = (int(target[0]), int(target[1]))
            if np.isfinite(ij[q, 0]):
                bad += int(not np.array_equal(ij[q], target))
                continue
            if key in taken:
                bad += 1
                continue
            d = J.pts[q] - J.pts[p]
            dq = J.dirs[q]
            lq = int(np.argmax(np.abs(dq @ d)))                 # q's line along the link: the same grid axis
            s_along = step * (1 if dq[lq] @ d > 0 else -1)      # sign of q's line lq along +axis
            other = 1 - lq
            s_i, s_j = (s_along, None) if axis == 0 else (None, s_along)
            vi = dq[lq] * s_along if axis == 0 else dq[other]
            vj = dq[other] if axis == 0 else dq[lq] * s_along
            s_other = 1 if _cross(vi, vj) > 0 else -1          # the other line's sign keeps the handedness
            if axis == 0:
                frame[q] = (lq, s_i, s_other)
            else:
                frame[q] = (other, s_other, s_j)
            ij[q] = target
            taken[key] = q
            queue.append(q)
    return ij, bad


def _cross(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def best_labels(J: Junctions, nbr: np.ndarray):
    """The largest consistent labelling over walks from the SEEDS best-linked junctions (None if none)."""
    deg = (nbr >= 0).sum(1)
    best, best_n = None, 0
    for seed in np.argsort(-deg, kind="stable")[:SEEDS]:
        if deg[seed] < 2:
            break
        ij, bad = label_walk(J, nbr, int(seed))
        got = int(np.isfinite(ij[:, 0]).sum())
        if bad == 0 and got > best_n:
            best, best_n = ij, got
    return best


def grow(img: np.ndarray, J: Junctions, pts: np.ndarray, ij: np.ndarray, limit: int):
    """Extend a labelled piece (pts, integer ij) along its rows and columns: see the module docstring."""
    tree = cKDTree(J.pts)
    lab = {tuple(k): p for k, p in zip(ij.tolist(), pts)}
    for _ in range(2 * limit):
        lo = np.min(list(lab), axis=0) - 1
        hi = np.max(list(lab), axis=0) + 1
        g = np.full((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1, 2), np.nan)       # rows j, columns i
        for (i, j), p in lab.items():
            g[j - lo[1], i - lo[0]] = p
        pred = predict_any(g)
        cand = ~np.isfinite(g).all(-1) & np.isfinite(pred).all(-1)
        jj, ii = np.nonzero(cand)
        if not len(jj):
            break
        new_keys = [(int(i + lo[0]), int(j + lo[1])) for i, j in zip(ii, jj)]
        span_ok = [_within(lab, key, limit) for key in new_keys]
        P = pred[jj, ii]
        spacing = _spacing(g, jj, ii)
        d, k = tree.query(P)
        found = np.where((d < GROW_MATCH * spacing)[:, None], J.pts[np.minimum(k, len(J.pts) - 1)], np.nan)
        need = ~np.isfinite(found[:, 0])
        if need.any():                            # no junction detected there: is the image one?
            q = newton_saddle(img, P[need])
            okq = np.isfinite(q).all(1)
            is_x = np.zeros(need.sum(), bool)
            if okq.any():
                is_x[okq] = classify(img, q[okq])[0]
            near = np.linalg.norm(np.where(okq[:, None], q, np.inf) - P[need], axis=-1) < GROW_MATCH * spacing[need]
            found[need] = np.where((is_x & near)[:, None], q, np.nan)
        added = 0
        for key, f, ok in zip(new_keys, found, span_ok):
            if ok and np.isfinite(f).all() and not _duplicate(lab, f):
                lab[key] = f
                added += 1
        if not added:
            break
    keys = np.array(list(lab), int)
    return np.array([lab[tuple(k)] for k in keys.tolist()]), keys


def _within(lab, key, limit) -> bool:
    """Adding `key` keeps the piece's span within limit x limit."""
    ks = np.array(list(lab) + [key])
    return bool(np.all(ks.max(0) - ks.min(0) + 1 <= limit))


def _duplicate(lab, p, tol: float = 1.0) -> bool:
    pts = np.array(list(lab.values()))
    return bool((np.linalg.norm(pts - p, axis=-1) < tol).any())


def _spacing(g, jj, ii):
    """Distance from each predicted corner's grid neighbours to theirs: the local spacing."""
    out = np.full(len(jj), np.nan)
    for n, (j, i) in enumerate(zip(jj, ii)):
        best = np.inf
        for dj, di in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            a = (j + dj, i + di)
            b = (j + 2 * dj, i + 2 * di)
            c = (j - dj, i - di)
            if _has(g, a) and _has(g, b):
                best = min(best, float(np.linalg.norm(g[a] - g[b])))
            if _has(g, a) and _has(g, c):
                best = min(best, 0.5 * float(np.linalg.norm(g[a] - g[c])))
        out[n] = best
    return np.where(np.isfinite(out), out, 0.0)


def _has(g, a) -> bool:
    return 0 <= a[0] < g.shape[0] and 0 <= a[1] < g.shape[1] and bool(np.isfinite(g[a]).all())
