"""The grow finder: a grid grower for boards OpenCV's finders miss (strongly curved, sheared HH
boards, boards cut by the image circle). Saddle points of the image that are X junctions, linked
where a board edge joins them, labelled with integer grid coordinates by walking the links."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .refine import refine_corners, x_junction_score
from .region import near_rim

MAX_MISSING = 0.5           # at most this fraction of the corners missing from the board's span


def saddle_candidates(img: np.ndarray, sigmas=(1.0, 1.6, 2.5, 4.0), rel: float = 0.08):
    """Saddle points of the image (det Hessian < 0, scale-normalised, best scale), refined and kept
    when they are X junctions: (points (n, 2), scale (n,))."""
    f = img.astype(np.float64)
    best = np.zeros_like(f)
    scale = np.zeros_like(f)
    for s in sigmas:
        gxx = ndimage.gaussian_filter(f, s, order=(0, 2))
        gyy = ndimage.gaussian_filter(f, s, order=(2, 0))
        gxy = ndimage.gaussian_filter(f, s, order=(1, 1))
        r = -(gxx * gyy - gxy ** 2) * s ** 4
        better = r > best
        best, scale = np.where(better, r, best), np.where(better, s, scale)
    if not (best > 0).any():
        return np.zeros((0, 2)), np.zeros(0)
    thr = rel * np.percentile(best[best > 0], 99.9)
    ys, xs = np.nonzero((best == ndimage.maximum_filter(best, size=5)) & (best > thr))
    pts, sc = np.stack([xs, ys], -1).astype(np.float64), scale[ys, xs]
    q, _, _, _ = refine_corners(img, pts, np.maximum(np.round(1.5 * sc), 2).astype(int))
    ok = np.isfinite(q).all(axis=1)
    q, sc = q[ok], sc[ok]
    corr, _ = x_junction_score(img, q, np.maximum(2 * sc, 2.0))
    keep = corr > 0.5
    q, sc = q[keep], sc[keep]
    # merge duplicates (two maxima converging on one corner)
    if len(q) > 1:
        d = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(len(q)) * 1e9
        dup = np.any(np.triu(d < 1.0), axis=0)
        q, sc = q[~dup], sc[~dup]
    return q, sc


def edge_links(img: np.ndarray, pts: np.ndarray, k: int = 8) -> np.ndarray:
    """Pairs (m, 2) of points joined by a board edge: along the segment, the two sides differ
    strongly and consistently in colour (a diagonal pair's segment crosses one square: no edge)."""
    n = len(pts)
    if n < 2:
        return np.zeros((0, 2), int)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    nb = np.argsort(d, axis=1)[:, 1:min(k, n - 1) + 1]
    a = np.repeat(np.arange(n), nb.shape[1])
    b = nb.ravel()
    a, b = np.minimum(a, b), np.maximum(a, b)
    pairs = np.unique(np.stack([a, b], -1), axis=0)
    return pairs[on_edge(img, pts[pairs[:, 0]], pts[pairs[:, 1]])]


def on_edge(img: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(m,) the segments p-q (m, 2) run along a board edge: at 30, 50 and 70% of the way the two
    sides differ strongly (0.35 of the image's p95 - p5) and with the same sign."""
    seg = q - p
    length = np.linalg.norm(seg, axis=-1)
    normal = np.stack([-seg[:, 1], seg[:, 0]], -1) / np.maximum(length, 1e-9)[:, None]
    off = np.clip(0.12 * length, 0.8, 2.5)[:, None]
    t = np.array([0.3, 0.5, 0.7])
    mid = p[:, None] + t[None, :, None] * seg[:, None]                       # (m, 3, 2)
    left = mid + (off * normal)[:, None]
    right = mid - (off * normal)[:, None]
    sample = lambda x: ndimage.map_coordinates(img, [x[..., 1].ravel(), x[..., 0].ravel()], order=1,
                                               mode="nearest").reshape(x.shape[:-1])
    diff = sample(left) - sample(right)
    contrast = float(np.percentile(img, 95) - np.percentile(img, 5)) or 1e-6
    strong = np.abs(diff) > 0.35 * contrast
    same_sign = np.all(np.sign(diff) == np.sign(diff[:, :1]), axis=1)
    return np.all(strong, axis=1) & same_sign & (length > 2.0)


def label_grid(pts: np.ndarray, links: np.ndarray, seed: int | None = None):
    """Integer grid coordinates (n, 2) for the points reachable from `seed` (default: the
    best-connected point), by walking the links and keeping each point's two axis directions
    (NaN: not labelled)."""
    n = len(pts)
    nbrs = [[] for _ in range(n)]
    for a, b in links:
        nbrs[a].append(b)
        nbrs[b].append(a)
    deg = np.array([len(x) for x in nbrs])
    ij = np.full((n, 2), np.nan)
    if n == 0 or deg.max() < 2:
        return ij
    seed = int(np.argmax(deg)) if seed is None else int(seed)
    if deg[seed] < 2:
        return ij
    e = [pts[b] - pts[seed] for b in nbrs[seed]]
    ei = e[0]
    ej = min(e[1:], key=lambda v: abs(np.dot(v, ei)) / (np.linalg.norm(v) * np.linalg.norm(ei)))
    axes = {seed: (ei, ej)}
    ij[seed] = 0, 0
    taken = {(0, 0): seed}
    queue = [seed]
    while queue:
        c = queue.pop(0)
        ei, ej = axes[c]
        for q in nbrs[c]:
            d = pts[q] - pts[c]
            cos = [np.dot(d, ei) / (np.linalg.norm(d) * np.linalg.norm(ei)),
                   np.dot(d, ej) / (np.linalg.norm(d) * np.linalg.norm(ej))]
            ax = int(np.argmax(np.abs(cos)))
            if abs(cos[ax]) < 0.7:
                continue
            sgn = 1 if cos[ax] > 0 else -1
            step = np.array([sgn, 0] if ax == 0 else [0, sgn])
            target = tuple((ij[c] + step).astype(int))
            if np.isfinite(ij[q, 0]):
                continue
            if target in taken:
                continue
            ij[q] = target
            taken[target] = q
            along = sgn * d                                   # q's axis ax, the other from q's links
            other = ej if ax == 0 else ei
            # q's other axis: its link most nearly perpendicular to `along`, unless that one is `along`
            # itself (q has links along one axis only: keep the parent's other axis)
            cand = [pts[r] - pts[q] for r in nbrs[q] if r != c]
            cosine = lambda v: abs(np.dot(v, along)) / (np.linalg.norm(v) * np.linalg.norm(along))  # noqa: E731
            if cand:
                best = min(cand, key=cosine)
                if cosine(best) < 0.9:
                    other = best if np.dot(best, other) > 0 else -best
            axes[q] = (along, other) if ax == 0 else (other, along)
            queue.append(q)
    return ij


def _consistent_labels(pts, links, tries: int = 8):
    """label_grid from the best-connected points in turn, until a labelling agrees with every link
    (each linked pair one grid step apart): a walk that took a wrong turn in a strongly sheared
    part of the board does not, and is not used. None if no seed gives one."""
    deg = np.bincount(links.ravel(), minlength=len(pts)) if len(links) else np.zeros(len(pts), int)
    best = None
    for seed in np.argsort(-deg, kind="stable")[:tries]:
        ij = label_grid(pts, links, seed)
        la, lb = ij[links[:, 0]], ij[links[:, 1]]
        both = np.isfinite(la[:, 0]) & np.isfinite(lb[:, 0])
        if not np.all(np.abs(la[both] - lb[both]).sum(1) == 1):
            continue
        if best is None or np.isfinite(ij[:, 0]).sum() > np.isfinite(best[:, 0]).sum():
            best = ij
        if np.isfinite(ij[:, 0]).sum() == len(pts):
            break
    return best


def grow_grid(img8, size, valid=None):
    """Finder of last resort: saddle points linked along board edges, labelled by walking the grid.
    Returns (corners, reason): corners in OpenCV's order (rows of size[0]) or None, and when None
    what the largest consistent piece was (for the image's report; "" if nothing worth saying).
    The labelled points must span the whole board (every row and column of it); up to MAX_MISSING
    of the corners may be missing (NaN): a board that the image circle's rim cuts, see
    blind.detect_blind."""
    img = img8.astype(np.float32) / 255.0
    pts, _ = saddle_candidates(img)
    if valid is not None and len(pts):          # no corner at the image circle's rim: the board meets the
        pts = pts[~near_rim(pts, valid)]        # dark outside there in junctions that are not the board's
    links = edge_links(img, pts)
    ij = _consistent_labels(pts, links)
    if ij is None:
        return None, ""
    have = np.isfinite(ij[:, 0])
    return board_grid(pts[have], ij[have].astype(int), size)


def board_grid(pts: np.ndarray, ij: np.ndarray, size):
    """Labelled corners (pts (n, 2), integer grid coordinates ij (n, 2)) as the board of `size`
    inner corners: (corners in OpenCV's order, NaN where missing, ""), or (None, why not). The labels
    must span the whole board (every row and column of it), in either orientation; up to
    MAX_MISSING of the corners may be missing (cut off by the image circle)."""
    if not len(ij):
        return None, ""
    ij = ij - ij.min(axis=0)
    span = tuple(int(v) for v in ij.max(axis=0) + 1)
    rejected = (None, piece_reason(len(ij), span, size))
    if len(ij) < (1 - MAX_MISSING) * size[0] * size[1]:
        return rejected
    if span == (size[1], size[0]):
        ij = ij[:, ::-1]
    elif span != tuple(size):
        return rejected
    grid = np.full((size[1], size[0], 2), np.nan)
    grid[ij[:, 1], ij[:, 0]] = pts
    # the board's whole span with some corners missing (cut off by the image circle): the span fixes
    # the ids, detect_blind places the missing ones and keeps only those inside the image
    missing = int(np.isnan(grid[..., 0]).sum())
    return rejected if missing > MAX_MISSING * size[0] * size[1] else (grid.reshape(-1, 2), "")


def piece_reason(corners: int, span, size) -> str:
    """Why a labelled piece of `corners` corners spanning `span` is not the board of `size` inner
    corners ("" for a piece under 6 corners: not worth a word)."""
    if corners < 6:
        return ""
    (a, b), (nx, ny) = span, size
    if (a <= nx and b <= ny) or (a <= ny and b <= nx):
        return (f"the largest consistent piece of a chessboard has {corners} corners spanning "
                f"{a} x {b} of the board's {nx} x {ny}: a partial board (cut by the image's "
                "edge or circle, or partly hidden), rejected: its ids would be ambiguous")
    return (f"the grid walk went astray ({corners} corners spanning {a} x {b}, "
            f"more than the board's {nx} x {ny}): ambiguous")
