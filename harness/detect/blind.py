"""Blind detection of one image: find the board with no knowledge of the truth.

OpenCV's findChessboardCornersSB first (exhaustive + accuracy), then fallbacks where it fails
(local contrast normalisation, the classic findChessboardCorners, the X-junction finder, 2x
upsampling for small squares, the grow finder: see finders.FINDERS). The grid is then given the board's
ids (orient), checked, and refined to subpixel (refine). A corner the edge model fails on, or
fits with a sigma_px above refine.SIGMA_OUTLIER x its image's median (a square cut by the paper's
edge, glare), is dropped, and the image's report says how many.
"""
from __future__ import annotations

import numpy as np

from scenes.board import Board

from .charuco import detect_charuco, is_charuco
from .finders import FINDERS, search_fresh
from .grid import check_rows, grid_handedness, place_missing
from .images import ImageError, grey_levels, to_uint8
from .orient import HANDEDNESS, orient_grid
from .refine import EDGE_SCORE, SIGMA_OUTLIER, is_x_junction, refine_grid, repair_edge_points, uncertain
from .region import outside_image
from .result import ImageResult, empty_result

ISOLATE = False             # True: search each image in a fresh forked process (finder_server): see find_grid


def find_grid(img8: np.ndarray, board: Board, finders=FINDERS, valid=None):
    """First finder that returns the full nx x ny grid: (grid (ny, nx, 2), name) or (None, tried).
    The grow finder may return the board's whole span with corners missing (NaN); valid: optional
    mask of the valid pixels (the grow finder ignores saddle points at its rim).

    OpenCV's finders are not history-free: the same image can be found or missed depending on
    which images the process searched before (measured: a render missed by findChessboardCornersSB
    after 19 other images, found when searched alone or after fewer; the same with one thread and
    OpenCL off). The state is OpenCV's random generator, so every search starts from its initial
    state (finders.search_fresh): the same image gives the same result whatever came before it, the
    result of a process forked for it from a server that has searched nothing (finder_server,
    ISOLATE, which cost a fork and the image's transfer per image: issue 19)."""
    if ISOLATE and finders is FINDERS:
        from .finder_server import find
        return find(img8, board, valid)
    return search_fresh(img8, board, finders, valid)


def check_span(absent: np.ndarray, board: Board, why: str = "lie past the image's edge or circle") -> None:
    """The visible corners must span the board (every row and every column has some), else their
    ids are not fixed: a finder may return a whole grid of which a row or column lies past the
    image's edge or circle (findChessboardCornersSB extrapolates there) or is no corner at all, and
    the real block can then be the board turned by 90 degrees (measured: a 5 x 6 board cut by the
    rim to a 5 x 5 block, given by findChessboardCornersSB with a sixth row on no corner, which the
    edge model then could not fit, labelled turned: the random suite's seed 8, pose 4). Applied to
    the corners inside the image, and again to those the edge model kept. ImageError if not."""
    seen = ~absent
    rows, cols = int(seen.any(axis=1).sum()), int(seen.any(axis=0).sum())
    nx, ny = board.inner
    if rows < ny or cols < nx:
        raise ImageError(f"the corners found span {cols} x {rows} of the board's {nx} x {ny} (the rest {why}): "
                         "a partial board, rejected: its ids would be ambiguous")


def detect_blind(img: np.ndarray, board: Board, valid=None) -> ImageResult:
    """Find, orient, check and refine the whole board with no prior knowledge of the corners
    (valid: optional (H, W) mask of the pixels that are image, for the finders and the subpixel fit)."""
    if is_charuco(board):                  # corners with their own ids: harness.detect.charuco
        return detect_charuco(img, board, valid)
    nx, ny = board.inner
    levels = grey_levels(img)
    grid, name = find_grid(to_uint8(img, levels), board, valid=valid)
    if grid is None:
        return empty_result(board, f"no board of {nx} x {ny} inner corners found (tried {name})")
    try:
        grid, note = orient_grid(img, place_missing(grid), board, levels)
        absent = outside_image(grid, img.shape, valid)
        check_span(absent, board)
        check_rows(grid)
    except ImageError as exc:
        return empty_result(board, str(exc), name)
    uv, sigma, fitted = refine_grid(img, np.where(absent[..., None], np.nan, grid), valid)
    uv, sigma, fitted = repair_edge_points(img, uv.reshape(grid.shape), sigma, fitted, valid)
    try:                                   # the refined grid must still be a clean board
        refined = np.where(absent[..., None], grid, uv.reshape(grid.shape))
        if not np.all(grid_handedness(refined) == HANDEDNESS):
            raise ImageError("subpixel refinement folded the grid: ambiguous detection")
        check_rows(refined)
        bad = np.nonzero(~is_x_junction(img, refined, EDGE_SCORE).ravel() & ~absent.ravel())[0]
        if len(bad):
            raise ImageError(f"{len(bad)} refined corners lie on a straight edge, not a corner (first: id "
                             f"{bad[0]}): partial or ambiguous detection")
    except ImageError as exc:
        return empty_result(board, str(exc), name)
    notes = [] if note == "parity" else [note]
    if absent.any():
        notes.append(f"{int(absent.sum())} corners outside the image (circle): the board is cut by its edge")
    unfit = ~fitted & ~absent.ravel()
    uv[~fitted], sigma[~fitted] = np.nan, np.nan
    if unfit.any():                        # not a clean X junction (cut square, glare): no position to trust
        notes.append(f"{int(unfit.sum())} corners dropped: the edge model did not fit them")
    wild = uncertain(sigma)
    if wild.any():
        uv[wild], sigma[wild] = np.nan, np.nan
        notes.append(f"{int(wild.sum())} corners dropped: uncertainty above {SIGMA_OUTLIER:g}x the image's median")
    if not fitted.any():
        return empty_result(board, "no corner could be fitted by the edge model", name)
    try:                                   # the corners kept must still fix the ids (check_span)
        check_span(~np.isfinite(uv[:, 0]).reshape(grid.shape[:2]), board,
                   "lie past the image's edge or circle, or the edge model found no corner there")
    except ImageError as exc:
        return empty_result(board, str(exc), name)
    return ImageResult(uv, sigma, f"{name}+subpix", "", "; ".join(notes))
