"""Starts for ChArUco corners where the first fits fail (harness.detect.charuco_starts, issue 16),
on random warped ChArUco boards drawn with known truth (tests/test_charuco.py's drawing: random
rotation, shear, aspect, squares of 16-34 px so that the clean cell is 2-7 px, a radial warp that
curves the lines, a jittered 4 x 4 sampler). Seeds nothing was developed on."""
from __future__ import annotations

import numpy as np
import pytest

from test_charuco import _warped_charuco

SEEDS = (61, 62, 63, 64)


@pytest.fixture(scope="module")
def boards():
    from harness.detect.refine import corner_axes

    out = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        board, img, truth = _warped_charuco(rng)[:3]
        out.append((rng, board, img, truth, corner_axes(truth.reshape(board.inner[1], board.inner[0], 2))))
    return out


def test_marker_free_fit_converges_where_the_clean_cell_cannot(boards):
    """From starts 1.5 px off the true corner (random directions), the marker-free fit (two fits, the
    mask placed at the start, then at the first fit) ends within 0.15 px of the truth for at least 70%
    of the corners, never farther when it says ok, and for at least twice as many corners as the edge
    model in the clean cell from the same starts (measured on five other sets of 4 seeds: 72-95%
    against 14-33%, the farthest ok fit 0.093 px)."""
    from harness.detect.charuco_starts import fit_marker_free
    from harness.detect.subpix import refine_edge_model

    n = good_free = good_clean = 0
    for rng, board, img, truth, (e_i, e_j, k_i, k_j) in boards:
        a = rng.uniform(0, 2 * np.pi, len(truth))
        start = truth + 1.5 * np.stack([np.cos(a), np.sin(a)], -1)
        f, s, ok, look = fit_marker_free(img, start, e_i, e_j, k_i, k_j, board.margin)
        err = np.hypot(*(f - truth).T)
        assert (err[ok] < 0.15).all(), err[ok].max()
        assert np.isfinite(s[ok]).all() and np.isfinite(look[ok]).all()
        m = board.margin
        fc, _, okc, _ = refine_edge_model(img, start, m * e_i, m * e_j, k_i, k_j)
        n += len(truth)
        good_free += int((ok & (err < 0.15)).sum())
        good_clean += int((okc & (np.hypot(*(fc - truth).T) < 0.15)).sum())
    assert good_free >= 0.7 * n, (good_free, good_clean, n)
    assert good_free >= 2 * good_clean, (good_free, good_clean, n)


def test_cross_score_marks_board_corners_only(boards):
    """cross_score at the true corners (true axes) is beyond CROSS_MIN for at least 95% of them, its
    sign the corner's colour order (the +i+j quadrant black where i + j is even: the pattern's
    quadrants (+,+) and (-,-) dark, a negative correlation); at points a third of a square off the
    corner along a line (on the line, beside a marker) or inside a marker it stays below CROSS_MIN
    for at least 95% of them (measured on five other sets of 4 seeds: 100% of the corners, none of the
    points off them)."""
    from harness.detect.charuco_starts import CROSS_MIN, cross_score

    hits = n = false = n_off = 0
    for _, board, img, truth, (e_i, e_j, _, _) in boards:
        sc = cross_score(img, truth, e_i, e_j, board.margin)
        j, i = np.divmod(np.arange(len(truth)), board.inner[0])
        sign = np.where((i + j) % 2 == 0, -1.0, 1.0)
        hits += int(((np.abs(sc) >= CROSS_MIN) & (np.sign(sc) == sign)).sum())
        n += len(truth)
        for off in (e_i / 3, -e_j / 3, 0.5 * (e_i + e_j), 0.5 * (e_i - e_j)):
            s_off = cross_score(img, truth + off, e_i, e_j, board.margin)
            false += int((np.abs(s_off) >= CROSS_MIN).sum())
            n_off += len(truth)
    assert hits >= 0.95 * n, (hits, n)
    assert false <= 0.05 * n_off, (false, n_off)


def test_cross_search_finds_the_corner_from_a_far_start():
    """On a board of large squares (60-80 px, beyond what the 3 px lattice of starts reaches), a start
    a fifth of a square off along both axes: cross_search's point lies within 2 lattice steps of the
    truth for at least 90% of the corners, and the marker-free fit from it ends on the corner (within
    0.1 px) for at least 70% of those (measured on seeds 66-71: 100% of the points near, 75-100% of
    the fits, the farthest 0.017 px off)."""
    from harness.detect.charuco_starts import COARSE_STEP, cross_search, fit_marker_free
    from harness.detect.refine import corner_axes
    from scenes.board import CharucoBoard
    from test_charuco import _affine_charuco_image

    rng = np.random.default_rng(65)
    board = CharucoBoard((5, 4), 100.0, dictionary="DICT_4X4_50", marker_ratio=0.7)
    th = rng.uniform(0, np.pi)
    A = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) @ np.diag(rng.uniform(0.6, 0.8, 2))
    x0, x1, y0, y1 = board.extent
    box = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) @ A.T
    t = -box.min(0) + 8
    w, h = (box.max(0) - box.min(0) + 16).astype(int)
    img = _affine_charuco_image(board, A, t, shape=(h, w), seed=65)
    truth = board.corners_board()[:, :2] @ A.T + t
    e_i, e_j, k_i, k_j = corner_axes(truth.reshape(board.inner[1], board.inner[0], 2))
    start = truth + 0.2 * (e_i * rng.choice([-1, 1], (len(truth), 1)) + e_j * rng.choice([-1, 1], (len(truth), 1)))
    pt = cross_search(img, start, e_i, e_j, board.margin)
    step = COARSE_STEP * board.margin * np.minimum(np.linalg.norm(e_i, axis=1), np.linalg.norm(e_j, axis=1))
    near = np.hypot(*(pt - truth).T) <= 2 * np.maximum(step, 1.0) * np.sqrt(2)
    assert near.mean() >= 0.9, np.hypot(*(pt - truth).T)
    f, _, ok, _ = fit_marker_free(img, pt, e_i, e_j, k_i, k_j, board.margin)
    assert ok[near].mean() >= 0.7 and (np.hypot(*(f - truth).T)[ok] < 0.1).all()
