"""ChArUco detection of one image (issue 16): corners that carry their own ids, so a board cut by
the image circle's rim still gives correctly labelled corners.

cv2.aruco.CharucoDetector finds the markers and interpolates the chessboard corners from them
(local homographies, then cornerSubPix). Its ids are the board's (scenes.board: OpenCV's frame is
ours moved by one square). Before a corner is believed, its id must be certain:

1. a marker whose quadrilateral is not wholly inside the valid region (RIM_GUARD_PX inside its
   rim) is dropped: its cells may be cut, and a cut marker can decode as another id;
2. a marker is confirmed when the homography of its own four corners puts the four corners of
   another decoded marker within NEIGHBOUR_SQUARES squares of it on the board where that marker
   was found (within MARKER_TOL of its side), and it is dropped when no neighbour confirms it or
   more neighbours contradict it than confirm it. A wrong id puts its neighbours at least sqrt(2)
   squares (about 1.9 marker sides at marker_ratio 0.75) from where they are, so MARKER_TOL
   separates the two cases by a wide margin;
3. a corner is interpolated from its confirmed adjacent markers only (each corner touches two
   white squares); where both are confirmed, their two predictions of the corner must agree, and
   OpenCV's refined corner must lie near them (within MARKER_TOL of a marker side).

Each confirmed corner is then refined by the project's edge model (subpix.refine_edge_model),
started from OpenCV's corner, with the board axes from the markers' homographies. The clean X
junction of a ChArUco corner reaches only the white margin between the markers and the square's
sides ((1 - marker_ratio) / 2 of a square), so the edge model is given the axes of that clean
cell: its window (subpix.WINDOW_SQUARES of a cell, kept EDGE_MARGIN edge widths from the cell's
sides) stays off the markers' cells. A corner the edge model cannot fit, or fits with an outlying
sigma_px (refine.uncertain), is dropped, and the note counts every dropped corner by its reason.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenes.board import CharucoBoard

from .images import to_uint8
from .refine import corner_axes, uncertain
from .region import outside_image
from .result import ImageResult, empty_result
from .subpix import refine_edge_model

MARKER_TOL = 0.75           # x the shortest marker side in the image: two predictions closer than this agree
RIM_GUARD_PX = 2.0          # a marker must lie this far inside the valid region's rim
# cv2.aruco's marker detector, changed from its defaults: the chessboard's black squares are marker
# candidates too, each a margin away from a marker, and the default minMarkerDistanceRate (0.125)
# drops the marker in favour of the square (copies of one marker are merged here instead:
# _merge_copies); the HH lens shears and shrinks the markers, so each cell is sampled with 8 px
# instead of 4 and a wider margin of each cell is ignored (measured on a rim scene of 8 boards,
# 104 markers wholly visible: 5 decoded with the defaults, 50 with these; error correction stays
# at its default, since more of it decoded more markers with wrong ids)
DETECTOR_PARAMETERS = {"minMarkerDistanceRate": 0.0, "perspectiveRemovePixelPerCell": 8,
                       "perspectiveRemoveIgnoredMarginPerCell": 0.25}


def is_charuco(board) -> bool:
    return isinstance(board, CharucoBoard)


def _detector(board: CharucoBoard):
    cp = cv2.aruco.CharucoParameters()
    cp.minMarkers = 1                       # the id rules below decide, not the count alone
    cp.checkMarkers = False                 # its check of the markers against one board homography refuses
                                            # every board of an HH image (measured); the rules above check ids
    dp = cv2.aruco.DetectorParameters()
    for k, v in DETECTOR_PARAMETERS.items():
        setattr(dp, k, v)
    return cv2.aruco.CharucoDetector(board.cv_board(), cp, dp)


def detect_markers_and_corners(img8: np.ndarray, board: CharucoBoard, markers=None):
    """cv2.aruco.CharucoDetector.detectBoard: (corners (n, 2), corner ids (n,), marker corners
    (m, 4, 2), marker ids (m,)); markers: (corners, ids) already found, to interpolate from only."""
    det = _detector(board)
    if markers is None:
        cc, ci, mc, mi = det.detectBoard(img8)
    else:
        mc_in = tuple(np.asarray(c, np.float32).reshape(1, 4, 2) for c in markers[0])
        mi_in = np.asarray(markers[1], np.int32).reshape(-1, 1)
        cc, ci, mc, mi = det.detectBoard(img8, markerCorners=mc_in, markerIds=mi_in)
    cc = np.zeros((0, 2)) if cc is None else np.asarray(cc, np.float64).reshape(-1, 2)
    ci = np.zeros(0, int) if ci is None else np.asarray(ci).ravel().astype(int)
    mc = np.zeros((0, 4, 2)) if mi is None or len(mc) == 0 else np.concatenate(
        [np.asarray(c, np.float64).reshape(-1, 4, 2) for c in mc])
    mi = np.zeros(0, int) if mi is None else np.asarray(mi).ravel().astype(int)
    return cc, ci, mc, mi


class _Markers:
    """The decoded markers of one image with their homographies (OpenCV's board frame, mm)."""

    def __init__(self, board: CharucoBoard, corners: np.ndarray, ids: np.ndarray):
        self.board = board
        obj = np.asarray(board.cv_board().getObjPoints(), np.float64)[:, :, :2]      # (n_markers, 4, 2)
        self.ids = ids
        self.corners = corners
        self.obj = obj[ids] if len(ids) else np.zeros((0, 4, 2))
        self.H = [cv2.getPerspectiveTransform(o.astype(np.float32), c.astype(np.float32))
                  for o, c in zip(self.obj, corners)]
        self.side = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=-1).min(1) if len(ids) \
            else np.zeros(0)                    # the shortest side of each marker's quad, px

    def predict(self, a: int, pts: np.ndarray) -> np.ndarray:
        """Board points (k, 2) (OpenCV frame, mm) through marker a's homography."""
        return cv2.perspectiveTransform(np.asarray(pts, np.float64).reshape(-1, 1, 2), self.H[a]).reshape(-1, 2)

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
    """(m,) bool: every point of each quad's outline lies RIM_GUARD_PX inside the image and the
    valid region (rule 1)."""
    t = np.linspace(0, 1, 8, endpoint=False)
    a, b = quads, np.roll(quads, -1, axis=1)
    pts = a[:, :, None, :] + t[None, None, :, None] * (b - a)[:, :, None, :]      # (m, 4, 8, 2)
    pts = pts.reshape(len(quads), -1, 2)
    h, w = shape
    x, y = pts[..., 0], pts[..., 1]
    ok = (x >= RIM_GUARD_PX) & (y >= RIM_GUARD_PX) & (x <= w - 1 - RIM_GUARD_PX) & (y <= h - 1 - RIM_GUARD_PX)
    if valid is not None:
        from scipy import ndimage

        r = int(np.ceil(RIM_GUARD_PX))
        inner = ndimage.binary_erosion(valid, np.ones((2 * r + 1, 2 * r + 1), bool), border_value=0)
        xi = np.clip(np.round(x), 0, w - 1).astype(int)
        yi = np.clip(np.round(y), 0, h - 1).astype(int)
        ok &= inner[yi, xi]
    return ok.all(-1)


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
    cc, ci, mc, mi = detect_markers_and_corners(img8, board)
    if len(mi) == 0:
        return empty_result(board, f"no ArUco marker of {board.dictionary} found", "charuco")
    notes = []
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
    mk = _Markers(board, mk.corners[conf], mk.ids[conf])
    if len(mk.ids) == 0:
        return empty_result(board, f"{len(mi)} markers found, none with a confirmed id: " + "; ".join(notes), "charuco")
    cc, ci, _, _ = detect_markers_and_corners(img8, board, (mk.corners, mk.ids))   # from the confirmed only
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
    out, sigma, fitted = _refine(img, board, mk, uv, valid)
    dropped["the edge model did not fit them"] = int((have & ~fitted).sum())
    out[~fitted], sigma[~fitted] = np.nan, np.nan
    wild = uncertain(sigma)
    if wild.any():
        out[wild], sigma[wild] = np.nan, np.nan
        dropped["uncertainty above the image's outlier limit"] = int(wild.sum())
    notes += [f"{v} corners dropped: {k}" for k, v in dropped.items() if v]
    if not np.isfinite(out[:, 0]).any():
        return empty_result(board, "no ChArUco corner could be fitted by the edge model: " + "; ".join(notes), "charuco")
    return ImageResult(out, sigma, "charuco+subpix", "", "; ".join(notes))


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
    drop = have & (disagree | ran_off | orphan)
    out = uv.copy()
    out[drop] = np.nan
    return out, {"their two markers disagree on where they are": int((have & disagree).sum()),
                 "far from their markers' prediction": int(ran_off.sum()), "no confirmed adjacent marker":
                 int((orphan & ~disagree & ~ran_off).sum())}


def _refine(img, board: CharucoBoard, mk: _Markers, uv: np.ndarray, valid):
    """Edge-model fit of every corner uv (NaN: none) with the axes of the clean cell (module
    docstring): (uv, sigma, fitted)."""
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
            for ax, d in enumerate(((s / 2, 0.0), (0.0, s / 2))):
                e[sel, ax] += mk.predict(a, obj[sel] + d) - mk.predict(a, obj[sel] - d)
            cnt[sel] += 1
    e /= np.maximum(cnt, 1)[:, None, None]
    grid = uv.reshape(board.inner[1], board.inner[0], 2)
    _, _, k_i, k_j = corner_axes(grid)                      # curvature of the lines where neighbours exist
    have = np.isfinite(uv[:, 0]) & (cnt > 0)
    out = np.full((n, 2), np.nan)
    sigma = np.full(n, np.nan)
    fitted = np.zeros(n, bool)
    if have.any():
        m = board.margin
        fit, sig, ok, _ = refine_edge_model(img, uv[have], m * e[have, 0], m * e[have, 1], k_i[have], k_j[have],
                                            valid=valid)
        out[have], sigma[have], fitted[have] = fit, np.where(ok, sig, np.nan), ok
    return out, sigma, fitted
