"""ChArUco detection of one image (issue 16): corners that carry their own ids, so a board cut by
the image circle's rim still gives correctly labelled corners.

cv2.aruco finds the markers (ArucoDetector with DETECTOR_PARAMETERS; the candidates it rejected are
read again along their curved sides, marker_cells.py), then again on the image upsampled UPSAMPLE x
for the ids the first pass missed (measured on scenes/charuco_rim.toml at 1024 px: 13 more markers
of 84, 8 more corners of 131 found, 0 wrong ids), and cv2.aruco.CharucoDetector interpolates
the chessboard corners from them (local homographies, then cornerSubPix). Its ids are the board's
(scenes.board: OpenCV's frame is ours moved by one square). Each marker's geometry here is the
affine map at its vertex nearest the point in question (its two sides there): on an HH image a
homography of a marker's four corners extrapolates badly to the corners beside it. Before a corner
is believed, its id must be certain:

1. a marker whose quadrilateral is not wholly inside the image and the valid region (region.RIM_PX
   inside its rim) is dropped: its cells may be cut, and a cut marker can decode as another id;
   an id found at two places is dropped;
2. a marker is confirmed when a diagonal neighbour on the board (the two share a chessboard
   corner) puts that shared corner where it does, within MARKER_TOL of the shorter marker's
   shortest side; it is dropped when no neighbour confirms it or more contradict it than confirm
   it. A wrong id moves the shared corner by at least sqrt(2) squares (about 1.9 shortest marker
   sides at marker_ratio 0.75, 2.4 at 0.6), so MARKER_TOL separates the cases by a wide margin;
3. a corner is interpolated from its confirmed adjacent markers only (each corner touches two
   white squares; MIN_MARKERS of them must be confirmed); where both are, their predictions of the
   corner must agree, and OpenCV's refined corner must lie within MARKER_TOL of a marker side of
   them; the final fitted corner within half a cell of them (the next corner is a cell away).

Each corner is then refined by the project's edge model (subpix.refine_edge_model), started from
OpenCV's corner (and, where that fit fails, from the strongest saddle point within half a cell:
OpenCV's corner can start several px off at the rim; then from a lattice of starts around it and
the markers' prediction, charuco_starts.search_x_junction, which keeps only fits about which the
image is point-symmetric at the clean cell's scale: an X junction, not a square's side meeting a
marker's border), with the board axes from the markers. The
clean X junction of a ChArUco corner reaches only the white margin between the markers and the
square's sides ((1 - marker_ratio) / 2 of a square), so the edge model is given the axes of that
clean cell: its window (subpix.WINDOW_SQUARES of a cell, kept EDGE_MARGIN edge widths from the
cell's sides) stays off the markers' cells. A corner the edge model cannot fit, fits with a
contrast or edge width unlike the image's other corners (charuco_starts.unlike_others), fits onto
another corner's X junction (_coincident), or fits with an outlying sigma_px (refine.uncertain), is
dropped. The corners that no confirmed marker touches are then grown into from the accepted ones
along the board's lines (charuco_grow: one X junction near the lines' prediction, with the colour
order of its id). Last, every corner is fitted again in the cross along its two board lines, the
markers' pixels left out (charuco_refine: the clean cell gives the edge model too few edge pixels;
random ChArUco sweep, seeds 0-5: RMS 0.051 -> 0.017 px); one whose refit fails or moves by more than
COINCIDENT_PX keeps its first fit. The note counts every dropped corner by its reason, the corners
without a confirmed marker beside them, the grown ones and those that kept their first fit.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenes.board import CharucoBoard

from .images import to_uint8
from .charuco_grow import grow
from .charuco_refine import refit_cross
from .charuco_starts import saddle_near, search_x_junction, unlike_others
from .marker_cells import decode_candidates
from .refine import SIGMA_OUTLIER, corner_axes, uncertain
from .region import RIM_PX, near_rim, outside_image
from .result import ImageResult, empty_result
from .subpix import refine_edge_model

MARKER_TOL = 0.75           # x the shortest marker side in the image: two predictions closer than this agree
COINCIDENT_PX = 1.0         # two corners fitted closer than this are one X junction: see _coincident
UPSAMPLE = 2                # the second marker pass reads the image upsampled this many times
MIN_MARKERS = 1             # confirmed markers a corner needs beside it
# cv2.aruco's marker detector, changed from its defaults: the chessboard's black squares are marker
# candidates too, each a margin away from a marker, and the default minMarkerDistanceRate (0.125)
# drops the marker in favour of the square (copies of one marker are merged here instead:
# _merge_copies); the HH lens shears and shrinks the markers, so each cell is sampled with 8 px
# instead of 4 and a wider margin of each cell is ignored (measured on a rim scene of 8 boards,
# 104 markers wholly visible: 5 decoded with the defaults, 50 with these; error correction stays
# at its default, since more of it decoded more markers with wrong ids); the marker corners are
# refined to subpixel (they predict the chessboard corners beside them: 103 instead of 101 of 131
# corners found to 125 degrees on scenes/charuco_rim.toml at 1024 px)
DETECTOR_PARAMETERS = {"minMarkerDistanceRate": 0.0, "perspectiveRemovePixelPerCell": 8,
                       "perspectiveRemoveIgnoredMarginPerCell": 0.25,
                       "cornerRefinementMethod": cv2.aruco.CORNER_REFINE_SUBPIX}


def is_charuco(board) -> bool:
    return isinstance(board, CharucoBoard)


def find_markers(img8: np.ndarray, board: CharucoBoard):
    """cv2.aruco's marker detector with DETECTOR_PARAMETERS: (corners (m, 4, 2), ids (m,), the
    rejected candidates (r, 4, 2))."""
    dp = cv2.aruco.DetectorParameters()
    for k, v in DETECTOR_PARAMETERS.items():
        setattr(dp, k, v)
    mc, mi, rej = cv2.aruco.ArucoDetector(board.aruco_dictionary(), dp).detectMarkers(img8)
    quads = lambda q: np.array([np.asarray(c, np.float64).reshape(4, 2) for c in q]).reshape(-1, 4, 2)  # noqa: E731
    return quads(mc if mi is not None else ()), (np.zeros(0, int) if mi is None else mi.ravel().astype(int)), quads(rej)


def charuco_corners(img8: np.ndarray, board: CharucoBoard, marker_corners, marker_ids):
    """cv2.aruco.CharucoDetector.detectBoard from the given markers: (corners (n, 2), ids (n,))."""
    if not len(marker_ids):
        return np.zeros((0, 2)), np.zeros(0, int)
    cp = cv2.aruco.CharucoParameters()
    cp.minMarkers = 1                       # the id rules above decide, not the count alone
    cp.checkMarkers = False                 # its check of the markers against one board homography refuses
                                            # every board of an HH image (measured); the rules above check ids
    det = cv2.aruco.CharucoDetector(board.cv_board(), cp)
    mc_in = tuple(np.asarray(c, np.float32).reshape(1, 4, 2) for c in marker_corners)
    cc, ci, _, _ = det.detectBoard(img8, markerCorners=mc_in, markerIds=np.asarray(marker_ids, np.int32).reshape(-1, 1))
    if ci is None:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.asarray(cc, np.float64).reshape(-1, 2), np.asarray(ci).ravel().astype(int)


def _markers_at(img: np.ndarray, img8: np.ndarray, board: CharucoBoard):
    """The markers cv2.aruco decodes in img (its 8-bit copy img8), and those read from the candidates
    it rejected: (corners (m, 4, 2), ids (m,), how many came from the rejected)."""
    mc, mi, rejected = find_markers(img8, board)
    xc, xi = decode_candidates(img, rejected, board)
    xnew = ~np.isin(xi, mi)
    return np.concatenate([mc, xc[xnew]]), np.concatenate([mi, xi[xnew]]), len(np.unique(xi[xnew]))


def all_markers(img: np.ndarray, board: CharucoBoard):
    """Markers of the image, then of the image upsampled UPSAMPLE x (the rim's markers are a few px
    a cell: OpenCV's thresholds and cell sampling read more of them there), the second pass adding
    the ids the first did not find: (corners (m, 4, 2) in the image's pixels, ids (m,), notes)."""
    img8 = to_uint8(img)
    mc, mi, rej = _markers_at(img, img8, board)
    notes = [f"{rej} markers read from candidates OpenCV rejected (curved sides)"] if rej else []
    up = cv2.resize(np.asarray(img, np.float32), None, fx=UPSAMPLE, fy=UPSAMPLE, interpolation=cv2.INTER_CUBIC)
    uc, ui, _ = _markers_at(up, cv2.resize(img8, None, fx=UPSAMPLE, fy=UPSAMPLE, interpolation=cv2.INTER_CUBIC), board)
    unew = ~np.isin(ui, mi)
    if unew.any():                          # pixel centres: x = (x_up + 0.5) / UPSAMPLE - 0.5
        notes.append(f"{len(np.unique(ui[unew]))} markers read only at {UPSAMPLE}x")
        mc = np.concatenate([mc, (uc[unew] + 0.5) / UPSAMPLE - 0.5])
        mi = np.concatenate([mi, ui[unew]])
    return mc, mi, notes


class _Markers:
    """The decoded markers of one image and the local maps at their corners (OpenCV's board frame, mm)."""

    def __init__(self, board: CharucoBoard, corners: np.ndarray, ids: np.ndarray):
        self.board = board
        obj = np.asarray(board.cv_board().getObjPoints(), np.float64)[:, :, :2]      # (n_markers, 4, 2)
        self.ids = ids
        self.corners = corners
        self.obj = obj[ids] if len(ids) else np.zeros((0, 4, 2))
        self.side = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=-1).min(1) if len(ids) \
            else np.zeros(0)                    # the shortest side of each marker's quad, px

    def local(self, a: int, pts: np.ndarray):
        """Board points (k, 2) (OpenCV frame, mm) near marker a, through the affine map of its nearest
        vertex and the two sides there: (image points (k, 2), Jacobians (k, 2, 2) px per mm). A whole
        homography of the four corners extrapolates badly on an HH image (measured: 1.9 px median
        error at a corner beside a marker from its true corners, 32 px from a thin one)."""
        o, c = self.obj[a], self.corners[a]
        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        j = np.argmin(np.linalg.norm(pts[:, None] - o[None], axis=-1), axis=1)
        u = np.stack([o[(j + 1) % 4] - o[j], o[(j - 1) % 4] - o[j]], -1)          # (k, 2, 2) board sides
        w = np.stack([c[(j + 1) % 4] - c[j], c[(j - 1) % 4] - c[j]], -1)          # their images
        J = w @ np.linalg.inv(u)
        return c[j] + (J @ (pts - o[j])[..., None])[..., 0], J

    def predict(self, a: int, pts: np.ndarray) -> np.ndarray:
        return self.local(a, pts)[0]

    def confirmed(self) -> np.ndarray:
        """(m,) bool: rule 2 of the module docstring."""
        m = len(self.ids)
        agree = np.zeros(m, int)
        disagree = np.zeros(m, int)
        pos = {int(v): a for a, v in enumerate(self.ids)}
        obj = np.asarray(self.board.cv_board().getChessboardCorners(), np.float64)[:, :2]
        for c, (m1, m2) in enumerate(_adjacent_markers(self.board)):
            if int(m1) in pos and int(m2) in pos:
                a, b = pos[int(m1)], pos[int(m2)]
                gap = np.linalg.norm(self.predict(a, obj[c:c + 1]) - self.predict(b, obj[c:c + 1]))
                ok = gap <= MARKER_TOL * min(self.side[a], self.side[b])
                for x in (a, b):
                    agree[x] += ok
                    disagree[x] += not ok
        return (agree >= 1) & (agree >= disagree)


def _merge_copies(mc: np.ndarray, mi: np.ndarray):
    """Without the distance filter the detector returns a marker once per threshold window that
    finds it: copies of one id at one place (corners within MARKER_TOL of its shortest side) are
    averaged; an id found at two places is ambiguous and dropped. (corners, ids, ids dropped)."""
    out_c, out_i, dropped = [], [], 0
    for m in np.unique(mi):
        q = mc[mi == m]
        side = np.linalg.norm(q - np.roll(q, -1, axis=1), axis=-1).min()
        if np.linalg.norm(q - q[0], axis=-1).max() > MARKER_TOL * side:
            dropped += 1
            continue
        out_c.append(q.mean(0))
        out_i.append(m)
    return (np.array(out_c).reshape(-1, 4, 2), np.array(out_i, int), dropped)


def _inside_valid(quads: np.ndarray, shape, valid) -> np.ndarray:
    """(m,) bool: every point of each quad's outline lies inside the image, and not within
    region.RIM_PX of the valid region's rim (rule 1)."""
    t = np.linspace(0, 1, 8, endpoint=False)
    a, b = quads, np.roll(quads, -1, axis=1)
    pts = (a[:, :, None, :] + t[None, None, :, None] * (b - a)[:, :, None, :]).reshape(-1, 2)
    h, w = shape
    ok = (pts[:, 0] >= RIM_PX) & (pts[:, 1] >= RIM_PX) & (pts[:, 0] <= w - 1 - RIM_PX) & (pts[:, 1] <= h - 1 - RIM_PX)
    if valid is not None and len(pts):
        ok &= ~near_rim(np.clip(pts, 0, [w - 1, h - 1]), valid)
    return ok.reshape(len(quads), -1).all(-1)


def _adjacent_markers(board: CharucoBoard) -> np.ndarray:
    """(n_corners, 2) the ids of the two markers touching each corner (squares diagonal to it)."""
    nx, ny = board.inner
    ids = board.marker_ids()
    j, i = np.divmod(np.arange(nx * ny), nx)
    around = np.stack([ids[j, i], ids[j, i + 1], ids[j + 1, i], ids[j + 1, i + 1]], -1)   # squares p in {i, i+1}
    return np.sort(around, axis=1)[:, 2:]                  # the two white squares (the black ones are -1)


def detect_charuco(img: np.ndarray, board: CharucoBoard, valid=None) -> ImageResult:
    """ChArUco corners of one image in the board's ids (module docstring); valid: optional (H, W)
    mask of the pixels that are image (markers and corners outside it, or at its rim, are left out)."""
    n = board.n_corners
    img8 = to_uint8(img)
    mc, mi, notes = all_markers(img, board)
    if len(mi) == 0:
        return empty_result(board, f"no ArUco marker of {board.dictionary} found", "charuco")
    mc, mi, twice = _merge_copies(mc, mi)
    if twice:
        notes.append(f"{twice} markers dropped: the same id found at two places")
    known = (mi >= 0) & (mi < board.n_markers)
    keep = known & _inside_valid(mc, img.shape, valid)
    if (~keep).any():
        notes.append(f"{int((~keep).sum())} markers dropped: foreign id or cut by the image's rim")
    mk = _Markers(board, mc[keep], mi[keep])
    conf = mk.confirmed() if len(mk.ids) else np.zeros(0, bool)
    if (~conf).any():
        notes.append(f"{int((~conf).sum())} markers dropped: no neighbouring marker confirms their id")
    unconfirmed = _Markers(board, mk.corners[~conf], mk.ids[~conf])
    mk = _Markers(board, mk.corners[conf], mk.ids[conf])
    if len(mk.ids) == 0:
        return empty_result(board, f"{len(mi)} markers found, none with a confirmed id: " + "; ".join(notes), "charuco")
    lone = int((~np.isin(_adjacent_markers(board), mk.ids).any(1)).sum())
    if lone:
        notes.append(f"{lone} of the board's corners have no confirmed marker beside them ({len(mk.ids)} of its "
                     f"{board.n_markers} markers confirmed): no marker gives their ids (grid growth may)")
    cc, ci = charuco_corners(img8, board, mk.corners, mk.ids)   # from the confirmed markers only
    uv = np.full((n, 2), np.nan)
    uv[ci] = cc
    uv, dropped = _check_corners(board, mk, uv)
    found = np.isfinite(uv[:, 0])
    absent = found & outside_image(np.where(found[:, None], uv, 0.0).reshape(board.inner[1], board.inner[0], 2),
                                   img.shape, valid).ravel()
    if absent.any():
        dropped["outside the image (circle) or at its rim"] = int(absent.sum())
        uv[absent] = np.nan
    have = np.isfinite(uv[:, 0])
    if not have.any():
        notes += [f"{v} corners dropped: {k}" for k, v in dropped.items() if v]
        return empty_result(board, "no ChArUco corner with a certain id: " + "; ".join(notes), "charuco")
    out, sigma, fitted, strayed, look, axes = _refine(img, board, mk, uv, valid)
    unlike = fitted & unlike_others(look)
    fitted &= ~unlike
    dropped["contrast or edge width unlike the image's other corners (no X junction of the board)"] = int(unlike.sum())
    dropped["the edge model did not fit them"] = int((have & ~fitted & ~strayed & ~unlike).sum())
    dropped["fitted more than half a cell from their markers' prediction"] = int(strayed.sum())
    out[~fitted], sigma[~fitted], look[~fitted] = np.nan, np.nan, np.nan
    support = np.isfinite(_corner_predictions(board, mk)[0][..., 0]).sum(1)
    twin = _coincident(out, support)
    if twin.any():
        out[twin], sigma[twin], look[twin] = np.nan, np.nan, np.nan
        dropped["fitted onto the X junction of another corner"] = int(twin.sum())
    hint = None
    if len(unconfirmed.ids):                # where the markers no neighbour confirmed put each corner
        hp = _corner_predictions(board, unconfirmed)[0]
        cnt = np.isfinite(hp[..., 0]).sum(1)
        hint = np.where(cnt[:, None] > 0, np.where(np.isfinite(hp), hp, 0.0).sum(1) / np.maximum(cnt, 1)[:, None], np.nan)
    out, sigma, look, grown = grow(img, board, out, sigma, look, valid, hint)
    if grown.any():
        notes.append(f"{int(grown.sum())} corners added by grid growth from the corners with certain ids")
        twin = _coincident(out, np.where(grown, -1, support))      # a grown corner yields to any other
        out[twin], sigma[twin] = np.nan, np.nan
        if twin.any():
            dropped["fitted onto the X junction of another corner"] = dropped.get(
                "fitted onto the X junction of another corner", 0) + int(twin.sum())
    out, sigma, crossed = _refit_along_lines(img, board, out, sigma, look, axes, valid, mc[known])
    if (kept := np.isfinite(out[:, 0]) & ~crossed).any():
        notes.append(f"{int(kept.sum())} corners kept their clean-cell fit: the fit along their lines failed")
    wild = uncertain(sigma)
    ok_s = np.isfinite(sigma)
    if ok_s.sum() >= 4:     # the mirror of refine.uncertain: a fit far below the image's noise matched its few
        # pixels exactly (a window cut by the rim; measured: 18 pixels, 5.8 px off its corner, sigma_px 0.000)
        wild |= ok_s & (sigma < np.median(sigma[ok_s]) / SIGMA_OUTLIER)
    if wild.any():
        out[wild], sigma[wild] = np.nan, np.nan
        dropped[f"uncertainty beyond {SIGMA_OUTLIER:g}x (or below 1/{SIGMA_OUTLIER:g}) of the image's median"] = \
            int(wild.sum())
    notes += [f"{v} corners dropped: {k}" for k, v in dropped.items() if v]
    if not np.isfinite(out[:, 0]).any():
        return empty_result(board, "no ChArUco corner could be fitted by the edge model: " + "; ".join(notes), "charuco")
    return ImageResult(out, sigma, "charuco+subpix", "", "; ".join(notes))


def _coincident(uv: np.ndarray, support: np.ndarray) -> np.ndarray:
    """(n,) bool: corners fitted within COINCIDENT_PX of another corner, one X junction for two ids
    (measured: on charuco_rim seed 7 at 2048 px, corner 7 fitted 0.01 px from corner 14, where the
    one marker beside it, thin at 125 degrees, misstated the cell): of each such group the one
    corner with more confirmed markers beside it (support) is kept, none where that is a tie."""
    have = np.nonzero(np.isfinite(uv[:, 0]))[0]
    out = np.zeros(len(uv), bool)
    d = np.linalg.norm(uv[have, None] - uv[None, have], axis=-1)
    np.fill_diagonal(d, np.inf)
    for a in np.nonzero((d < COINCIDENT_PX).any(1))[0]:
        group = np.nonzero(d[a] < COINCIDENT_PX)[0]
        out[have[a]] = not (support[have[a]] > support[have[group]]).all()
    return out


def _corner_predictions(board: CharucoBoard, mk: _Markers):
    """(n_corners, 2, 2) each corner predicted by its two adjacent markers (NaN where that marker
    is not among the confirmed), and the marker indices (n_corners, 2), -1 where absent."""
    pos = {int(m): a for a, m in enumerate(mk.ids)}
    adj = _adjacent_markers(board)
    obj = np.asarray(board.cv_board().getChessboardCorners(), np.float64)[:, :2]
    idx = np.vectorize(lambda m: pos.get(int(m), -1))(adj)
    pred = np.full(adj.shape + (2,), np.nan)
    for a in range(len(mk.ids)):
        for slot in (0, 1):
            sel = np.nonzero(idx[:, slot] == a)[0]
            if len(sel):
                pred[sel, slot] = mk.predict(a, obj[sel])
    return pred, idx, obj


def _check_corners(board: CharucoBoard, mk: _Markers, uv: np.ndarray):
    """Rule 3: (uv with the uncertain corners NaN, {reason: count})."""
    pred, idx, _ = _corner_predictions(board, mk)
    side = np.where(idx >= 0, mk.side[np.clip(idx, 0, None)], np.nan) if len(mk.side) else np.full(idx.shape, np.nan)
    tol = MARKER_TOL * np.nanmin(np.where(np.isfinite(side), side, np.inf), axis=1)
    have = np.isfinite(uv[:, 0])
    both = np.isfinite(pred).all(-1).all(-1)
    disagree = both & (np.linalg.norm(pred[:, 0] - pred[:, 1], axis=-1) > tol)
    cnt = np.isfinite(pred[..., 0]).sum(1)
    mean = np.where(np.isfinite(pred), pred, 0.0).sum(1) / np.maximum(cnt, 1)[:, None]
    ran_off = have & ~disagree & ~(np.linalg.norm(uv - mean, axis=-1) <= tol)
    orphan = have & ~np.isfinite(pred).all(-1).any(-1)          # no confirmed adjacent marker (cannot happen)
    if MIN_MARKERS > 1:
        orphan |= have & ~both
    drop = have & (disagree | ran_off | orphan)
    out = uv.copy()
    out[drop] = np.nan
    return out, {"their two markers disagree on where they are": int((have & disagree).sum()),
                 "far from their markers' prediction": int(ran_off.sum()), "no confirmed adjacent marker":
                 int((orphan & ~disagree & ~ran_off).sum())}


def _refine(img, board: CharucoBoard, mk: _Markers, uv: np.ndarray, valid):
    """Edge-model fit of every corner uv (NaN: none) with the axes of the clean cell (module
    docstring): (uv, sigma, fitted, strayed: fitted but too far from the markers' prediction, look: (n, 2)
    each fit's contrast and edge width, (e_i, e_j): (n, 2) one square along each board axis from the
    markers, NaN where none)."""
    n = board.n_corners
    pred, idx, obj = _corner_predictions(board, mk)
    s = board.square_mm
    e = np.zeros((n, 2, 2))                                 # one square along i and j, mean over the markers
    cnt = np.zeros(n)
    for a in range(len(mk.ids)):
        for slot in (0, 1):
            sel = np.nonzero(idx[:, slot] == a)[0]
            if not len(sel):
                continue
            J = mk.local(a, obj[sel])[1]
            e[sel, 0] += J[:, :, 0] * s
            e[sel, 1] += J[:, :, 1] * s
            cnt[sel] += 1
    e /= np.maximum(cnt, 1)[:, None, None]
    grid = uv.reshape(board.inner[1], board.inner[0], 2)
    _, _, k_i, k_j = corner_axes(grid)                      # curvature of the lines where neighbours exist
    have = np.isfinite(uv[:, 0]) & (cnt > 0)
    out = np.full((n, 2), np.nan)
    sigma = np.full(n, np.nan)
    fitted = np.zeros(n, bool)
    # the id check on the final position: within half a cell of where its markers put the corner (the
    # next corner of the board lies a cell away)
    n_pred = np.isfinite(pred[..., 0]).sum(1)
    mean = np.where(np.isfinite(pred), pred, 0.0).sum(1) / np.maximum(n_pred, 1)[:, None]
    half = 0.5 * np.linalg.norm(e, axis=-1).min(1)
    # starts, in turn for the corners not fitted yet: OpenCV's corner; the strongest saddle point within
    # half a cell of it (OpenCV's corner can start several px off at the rim, where its local
    # homographies from marker corners on curved sides mispredict); the markers' prediction; the
    # strongest saddle point near that
    starts = (lambda sel: uv[sel], lambda sel: saddle_near(img, uv[sel], half[sel]), lambda sel: mean[sel],
              lambda sel: saddle_near(img, mean[sel], half[sel]))
    strayed = np.zeros(n, bool)
    look = np.full((n, 2), np.nan)                          # the fit's contrast and edge width
    for make in starts:
        miss = np.nonzero(have & ~fitted)[0]
        if not len(miss):
            break
        st = make(miss)
        use = np.isfinite(st).all(1)
        idx, st = miss[use], st[use]
        if not len(idx):
            continue
        fit, sig, ok, info = refine_edge_model(img, st, board.margin * e[idx, 0], board.margin * e[idx, 1], k_i[idx],
                                               k_j[idx], valid=valid)
        near = np.linalg.norm(fit - mean[idx], axis=-1) <= half[idx]
        strayed[idx[ok & ~near]] = True
        good = ok & near
        out[idx[good]], sigma[idx[good]], fitted[idx[good]] = fit[good], sig[good], True
        look[idx[good]] = np.stack([info["contrast"], info["edge_sigma"]], -1)[good]
    miss = np.nonzero(have & ~fitted)[0]        # last: a lattice of starts around both (charuco_starts)
    if len(miss):
        fit, sig, ok, lk = search_x_junction(img, np.stack([uv[miss], mean[miss]], 1), board.margin * e[miss, 0],
                                         board.margin * e[miss, 1], k_i[miss], k_j[miss], valid, board.margin)
        near = np.linalg.norm(fit - mean[miss], axis=-1) <= half[miss]
        strayed[miss[ok & ~near]] = True
        good = ok & near
        out[miss[good]], sigma[miss[good]], fitted[miss[good]] = fit[good], sig[good], True
        look[miss[good]] = lk[good]
    strayed &= ~fitted
    e[cnt == 0] = np.nan
    return out, sigma, fitted, strayed, look, (e[:, 0], e[:, 1])


def _refit_along_lines(img, board: CharucoBoard, uv, sigma, look, marker_axes, valid, quads):
    """The last fit of every corner in the cross along its board lines, marker pixels left out
    (charuco_refine; quads: the decoded markers of this board's ids): the board axes from its markers,
    else (grown corners) from its fitted neighbours, the lines' curvature from those. (uv, sigma, ok
    (n,): refitted); a corner whose refit fails keeps its clean-cell fit."""
    g_i, g_j, k_i, k_j = corner_axes(uv.reshape(board.inner[1], board.inner[0], 2))
    m_i, m_j = marker_axes
    use_m = np.isfinite(m_i).all(1) & np.isfinite(m_j).all(1)
    e_i, e_j = np.where(use_m[:, None], m_i, g_i), np.where(use_m[:, None], m_j, g_j)
    k_i, k_j = (k * np.where((e * g).sum(1) < 0, -1.0, 1.0) for k, e, g in ((k_i, e_i, g_i), (k_j, e_j, g_j)))
    fit, sig, ok = refit_cross(img, uv, e_i, e_j, k_i, k_j, board.margin, look[:, 1], valid, COINCIDENT_PX, quads)
    out, s = uv.copy(), sigma.copy()
    out[ok], s[ok] = fit[ok], sig[ok]
    return out, s, ok
