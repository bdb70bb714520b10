"""Board finders: each takes the 8-bit image, the board and the valid-pixel mask (or None) and
returns a Found; `search` tries them in order until one finds the whole grid.

    finder(img8: (H, W) uint8, board: scenes.board.Board, valid: (H, W) bool | None) -> Found

Found.corners are in OpenCV's order (rows of nx corners, row by row), NaN where the finder saw
the board's span but not the corner (the grow finder on a board cut by the image circle); None
when it found no board, with Found.reason saying what it saw instead, if anything worth saying.
A new finder is a function of that signature and an entry (name, preprocessing, finder) in
FINDERS, tried in order: cheap and exact first, last resorts last.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .grid import check_rows, grid_handedness, place_missing
from .grow import grow_grid
from .images import ImageError
from .xgrid import find_board

SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


@dataclass
class Found:
    corners: np.ndarray | None      # (nx * ny, 2), see the module docstring; None: no board
    reason: str = ""                # what the finder found instead, for the image's report


def sb(img8, board, valid=None) -> Found:
    """cv2.findChessboardCornersSB (exhaustive, accuracy): the first choice."""
    ok, c = cv2.findChessboardCornersSB(img8, board.inner, flags=SB_FLAGS)
    return Found(c.reshape(-1, 2).astype(np.float64) if ok else None)


def sb_first(img8, board, valid=None) -> Found:
    """SB, first without CALIB_CB_ACCURACY, then as `sb` where that finds no board (issue 19).

    ACCURACY is 70-80% of SB's time (measured: 0.06-0.08 against 0.25-0.27 s per 1024 px image,
    0.24-0.27 against 1.20-1.29 s at 2048 px), and the sub-pixel corners it buys are replaced
    anyway (cornerSubPix, then the edge model). Where no board is found without it, `sb` runs from
    OpenCV's initial random state (SB draws from that generator), which is the state a fresh search
    starts in (search_fresh: this is the first finder), so such an image is searched exactly as
    before, and every finder after it sees the state it saw before. On 87 images (bench_detect,
    synth-bench, the accuracy scene, the three real sets) the same boards are found, and the
    corners' RMS against truth per zenith bin is unchanged (synth-bench 0.0307 / 0.0310 px, the
    accuracy scene 0.0195 / 0.0194); corners whose fit is poorly constrained can end elsewhere from
    the other start (up to 0.39 px on one synth-bench image, 0.23 px on a Fisheye190deg photo)."""
    ok, c = cv2.findChessboardCornersSB(img8, board.inner, flags=SB_FLAGS & ~cv2.CALIB_CB_ACCURACY)
    if ok:
        return Found(c.reshape(-1, 2).astype(np.float64))
    cv2.setRNGSeed(0)
    return sb(img8, board, valid)


def classic(img8, board, valid=None) -> Found:
    """cv2.findChessboardCorners (adaptive threshold): finds some boards SB does not."""
    ok, c = cv2.findChessboardCorners(img8, board.inner, flags=CLASSIC_FLAGS)
    return Found(c.reshape(-1, 2).astype(np.float64) if ok else None)


def grow_finder(img8, board, valid=None) -> Found:
    """grow.grow_grid: saddle points linked along board edges (strongly curved, sheared HH boards)."""
    corners, reason = grow_grid(img8, board.inner, valid)
    return Found(corners, reason)


def xgrid_finder(img8, board, valid=None) -> Found:
    """xgrid.find_board: X junctions found one by one, linked along their own two lines and grown
    into the board's grid (sheared, anisotropic, small cells; boards cut by the image circle)."""
    corners, reason = find_board(img8, board.inner, valid)
    return Found(corners, reason)


def clahe(img8):
    """Local contrast normalisation (a preprocessing step)."""
    return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(img8)


def upsampled(finder, factor=2):
    """The finder on the image enlarged `factor` times (small squares), corners mapped back."""
    def run(img8, board, valid=None) -> Found:
        big = cv2.resize(img8, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
        found = finder(big, board, None)
        if found.corners is not None:
            found.corners = (found.corners + 0.5) / factor - 0.5  # pixel centres at integers
        return found
    return run


# (name, preprocessing, finder): tried in order until one finds the whole grid. SB at 2x (about 4.5
# SB runs) comes after the cheaper fallbacks (issue 19: it ran before them on every image SB missed);
# the others keep their order, so a board keeps its finder, and its corners, unless SB at 2x found
# it before and now a cheaper finder does first.
FINDERS = (
    ("sb", None, sb_first),
    ("sb-clahe", clahe, sb),
    ("classic", None, classic),
    ("classic-x2", clahe, upsampled(classic)),
    ("xgrid", None, xgrid_finder),      # X junctions one by one, grid from their own lines (xcorners, xgrid)
    ("sb-x2", None, upsampled(sb)),
    ("grow", None, grow_finder),
)
XGRID = ("xgrid", None, xgrid_finder)


def with_xgrid(finders=FINDERS):
    """The finders with the X-junction finder in its place (before SB at 2x, else before the grow
    finder, else last)."""
    names = [f[0] for f in finders]
    if "xgrid" in names:
        return tuple(finders)
    k = next((names.index(n) for n in ("sb-x2", "grow") if n in names), len(finders))
    return tuple(finders[:k]) + (XGRID,) + tuple(finders[k:])


def grid_fault(grid: np.ndarray) -> str:
    """What is wrong with a finder's grid that no orientation can mend ("" if nothing): cells of
    both handedness (it folds) or rows that jump (grid.check_rows). Such a grid is not taken, so the
    next finder is tried (findChessboardCorners sometimes returns a folded grid of a board that a
    later finder finds whole)."""
    hand = grid_handedness(grid)
    hand = hand[np.isfinite(hand)]
    if len(hand) and not (np.all(hand == hand[0]) and hand[0] != 0):
        return "its grid folds over itself (cells of both handedness)"
    try:
        check_rows(grid if np.isfinite(grid).all() else place_missing(grid))
    except ImageError as exc:
        return str(exc)
    return ""


def search(img8: np.ndarray, board, finders=FINDERS, valid=None):
    """First finder that returns the full nx x ny grid: (grid (ny, nx, 2), name), or (None, what was
    tried and what the finders saw). From OpenCV's random state as this process left it: see
    search_fresh, which blind detection uses."""
    nx, ny = board.inner
    reasons = []
    for name, pre, finder in finders:
        found = finder(pre(img8) if pre else img8, board, valid)
        if found.corners is not None and len(found.corners) == nx * ny:
            grid = found.corners.reshape(ny, nx, 2)
            bad = grid_fault(grid)
            if not bad:
                return grid, name
            found.reason = f"{name}: {bad}, not taken"
        if found.reason:
            reasons.append(found.reason)
    return None, "+".join(n for n, _, _ in finders) + "".join(f"; {r}" for r in reasons)


def search_fresh(img8: np.ndarray, board, finders=FINDERS, valid=None):
    """search from OpenCV's initial random state, so that the result does not depend on what this
    process searched before. findChessboardCornersSB draws from cv::theRNG(), the calling thread's
    random generator, which every call shares (measured: a call advances it): after other images a
    board can be missed that a fresh process finds (tests/test_detect.py). setRNGSeed(0)
    gives the calling thread's generator the state a new thread starts with (0xffffffff), so the
    search is that of a fresh process: the same grids as one forked from a server that has searched
    nothing (finder_server, the reference; tests/test_finder_state.py), without the fork."""
    cv2.setRNGSeed(0)
    return search(img8, board, finders, valid)
