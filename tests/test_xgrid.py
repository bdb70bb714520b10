"""The X-junction front end (issue 16): junctions of random scale and shear against their drawn
truth, grid recovery on random sheared and curved boards, a rendered board that the finders before
it missed found with the truth's ids, and a partial board rejected with its reason.

Images are drawn here from the geometry (supersampled point sampling of the square colours), not
with the code under test; the rendered case uses the numpy reference renderer on a lens of the
random-lens family (ame, off-centre, affine).
"""
from __future__ import annotations

import numpy as np
import pytest

from harness.detect import xcorners as X
from harness.detect.xgrid import find_board

SS = 4                                      # supersamples per pixel side


def _supersample(value_of_px, shape):
    """(H, W) image: value_of_px(u, v) averaged over SS x SS point samples per pixel (centres at integers)."""
    off = (np.arange(SS) + 0.5) / SS - 0.5
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    return sum(value_of_px(u + ox, v + oy) for oy in off for ox in off) / SS ** 2


def _squares(x, y):
    """Square colours at board coordinates (in squares): 0.1 where floor(x) + floor(y) is even, else 0.9."""
    return np.where((np.floor(x) + np.floor(y)) % 2 == 0, 0.1, 0.9)


def _draw(board_of_px, shape):
    """An endless chessboard seen through board_of_px(u, v) -> (x, y) board coordinates."""
    return _supersample(lambda u, v: _squares(*board_of_px(u, v)), shape)


def _affine_case(rng, shape=(200, 200)):
    """A random affine chessboard: side lengths 5-80 px (ratio <= 3), lines 35-90 degrees apart,
    the smaller cell height >= 4 px, any rotation. (A (2, 2) board -> px, offset t)."""
    while True:
        l1 = np.exp(rng.uniform(np.log(5), np.log(80)))
        l2 = l1 * np.exp(rng.uniform(-np.log(3), np.log(3)))
        ang = np.radians(rng.uniform(35, 90))
        if 5 <= l2 <= 80 and min(l1, l2) * np.sin(ang) >= 4:
            break
    rot = rng.uniform(0, np.pi)
    a = l1 * np.array([np.cos(rot), np.sin(rot)])
    b = l2 * np.array([np.cos(rot + ang), np.sin(rot + ang)])
    A = np.stack([a, b], 1)
    t = np.array(shape[::-1]) / 2 + rng.uniform(-0.5, 0.5, 2)
    return A, t


def _truth_points(A, t, shape, margin):
    """Lattice points A @ (i, j) + t (and the cell centres, edge midpoints) at least `margin` px inside."""
    n = 60
    ij = np.mgrid[-n:n, -n:n].reshape(2, -1).T.astype(float)
    def inside(p):
        return p[(p[:, 0] > margin) & (p[:, 1] > margin) & (p[:, 0] < shape[1] - 1 - margin)
                 & (p[:, 1] < shape[0] - 1 - margin)]
    return (inside(ij @ A.T + t), inside((ij + 0.5) @ A.T + t),
            inside((ij + [0.5, 0]) @ A.T + t), inside((ij + [0, 0.5]) @ A.T + t))


@pytest.mark.parametrize("seed", range(6))
def test_junctions_of_random_scale_and_shear(seed):
    """Every drawn junction at least a cell from the image's edge is found within 0.15 px, its two
    lines within 4 degrees of the drawn ones; nothing else is found there (no square centre, no
    edge point); and the ring test itself refuses the cells' centres and the edges' midpoints."""
    rng = np.random.default_rng([16, seed])
    shape = (200, 200)
    A, t = _affine_case(rng, shape)
    img = _draw(lambda u, v: tuple(np.linalg.solve(A, np.stack([u.ravel() - t[0], v.ravel() - t[1]])).reshape(2, *u.shape)),
                shape)
    img += rng.normal(0, 0.01, shape)
    margin = float(np.linalg.norm(A, axis=0).max()) + 3
    corners, centres, mid_a, mid_b = _truth_points(A, t, shape, margin)
    assert len(corners) >= 1
    J = X.junctions(img)
    d = np.linalg.norm(J.pts[:, None] - corners[None], axis=-1)
    assert (d.min(0) < 0.15).all(), (A, d.min(0).max())
    interior = (J.pts > margin).all(1) & (J.pts[:, 0] < shape[1] - 1 - margin) & (J.pts[:, 1] < shape[0] - 1 - margin)
    assert (d[interior].min(1) < 0.15).all(), J.pts[interior][d[interior].min(1) >= 0.15]
    # the two lines: the columns of A, as undirected angles
    k = d.argmin(0)
    truth = np.mod(np.arctan2(A[1], A[0]), np.pi)
    got = np.mod(np.arctan2(J.dirs[k, :, 1], J.dirs[k, :, 0]), np.pi)
    def diff(a, b):
        return np.abs(np.mod(a - b + np.pi / 2, np.pi) - np.pi / 2)
    err = np.minimum(np.maximum(diff(got[:, 0], truth[0]), diff(got[:, 1], truth[1])),
                     np.maximum(diff(got[:, 0], truth[1]), diff(got[:, 1], truth[0])))
    assert np.degrees(err).max() < 4.0, np.degrees(err).max()
    for name, pts in (("cell centres", centres), ("edge midpoints", np.concatenate([mid_a, mid_b]))):
        assert not X.classify(img, pts)[0].any(), name


def _curved_case(rng, nx, ny, shape=(260, 320)):
    """A random board seen through a smooth non-linear map: board coordinates of a pixel are an
    affine map (sheared up to 35 degrees off square, cells 9-22 px) plus a random quadratic bend,
    so the rows and columns curve; drawn again until the map is one-to-one over the image (its
    Jacobian keeps its sign, within 3:1). (board_of_px, truth corners (ny, nx, 2) by Newton)."""
    while True:
        f, corners = _curved_draw(rng, nx, ny, shape)
        v, u = np.mgrid[0:shape[0]:4, 0:shape[1]:4].astype(float)
        x, y = f(u, v)
        det = np.gradient(x, axis=1) * np.gradient(y, axis=0) - np.gradient(x, axis=0) * np.gradient(y, axis=1)
        if det.min() * det.max() > 0 and np.abs(det).max() < 3 * np.abs(det).min():
            return f, corners


def _curved_draw(rng, nx, ny, shape):
    l1, l2 = rng.uniform(9, 22, 2)
    ang = np.radians(rng.uniform(55, 125))
    rot = rng.uniform(0, 2 * np.pi)
    A = np.stack([l1 * np.array([np.cos(rot), np.sin(rot)]), l2 * np.array([np.cos(rot + ang), np.sin(rot + ang)])], 1)
    Ai = np.linalg.inv(A)
    c = np.array(shape[::-1]) / 2
    bend = rng.uniform(-1, 1, (2, 3)) * 2e-4                         # squares per px^2
    x0 = np.array([(nx - 1) / 2, (ny - 1) / 2])

    def board_of_px(u, v):
        du, dv = u - c[0], v - c[1]
        x = Ai[0, 0] * du + Ai[0, 1] * dv + bend[0, 0] * du * du + bend[0, 1] * du * dv + bend[0, 2] * dv * dv
        y = Ai[1, 0] * du + Ai[1, 1] * dv + bend[1, 0] * du * du + bend[1, 1] * du * dv + bend[1, 2] * dv * dv
        return x + x0[0], y + x0[1]

    jj, ii = np.mgrid[0:ny, 0:nx].astype(float)
    p = np.stack([ii.ravel(), jj.ravel()], -1) @ np.linalg.inv(Ai).T - x0 @ np.linalg.inv(Ai).T + c
    for _ in range(30):                                              # Newton: board_of_px(p) = (i, j)
        x, y = board_of_px(p[:, 0], p[:, 1])
        r = np.stack([x - ii.ravel(), y - jj.ravel()], -1)
        h = 1e-4
        xu, yu = board_of_px(p[:, 0] + h, p[:, 1])
        xv, yv = board_of_px(p[:, 0], p[:, 1] + h)
        Jm = np.stack([np.stack([(xu - x) / h, (xv - x) / h], -1), np.stack([(yu - y) / h, (yv - y) / h], -1)], 1)
        p = p - np.linalg.solve(Jm, r[..., None])[..., 0]
    return board_of_px, p.reshape(ny, nx, 2)


def _draw_board(board_of_px, nx, ny, shape):
    """The board of nx x ny inner corners (squares -1..nx, -1..ny, corner (i, j) at board (i, j))
    with a one-square white border, on a mid-grey background."""
    def value(u, v):
        x, y = board_of_px(u, v)
        inside = (x >= -1) & (x < nx) & (y >= -1) & (y < ny)
        border = (x >= -2) & (x < nx + 1) & (y >= -2) & (y < ny + 1)
        return np.where(inside, _squares(x, y), np.where(border, 0.9, 0.5))
    return _supersample(value, shape)


def _same_grid_up_to_flips(got, truth, tol):
    """got (ny, nx, 2) equals truth within tol px after some flip of its rows and/or columns."""
    return any(np.nanmax(np.linalg.norm(got[::a, ::b] - truth, axis=-1)) < tol for a in (1, -1) for b in (1, -1))


@pytest.mark.parametrize("seed", range(5))
def test_grid_recovered_on_random_sheared_curved_boards(seed):
    """Every corner of the board found and labelled with its own grid place: the recovered grid
    equals the drawn truth within 0.2 px up to the flips that orient.py resolves afterwards."""
    rng = np.random.default_rng([161, seed])
    nx, ny = int(rng.integers(5, 10)), int(rng.integers(4, 8))
    shape = (260, 320)
    f, truth = _curved_case(rng, nx, ny, shape)
    img = _draw_board(f, nx, ny, shape) + rng.normal(0, 0.01, shape)
    corners, reason = find_board(np.clip(img * 255, 0, 255).astype(np.uint8), (nx, ny))
    assert corners is not None, reason
    got = corners.reshape(ny, nx, 2)
    assert np.isfinite(got).all()
    assert _same_grid_up_to_flips(got, truth, 0.2), np.abs(got - truth).max()


@pytest.mark.parametrize("seed", range(2))
def test_partial_board_is_rejected_with_its_reason(seed):
    """The same kind of board with its last two columns hidden (a flat grey patch over them): the
    visible part does not fix the ids, so no board is returned, and the reason says it is partial."""
    rng = np.random.default_rng([162, seed])
    nx, ny = 7, 5
    shape = (260, 320)
    f, truth = _curved_case(rng, nx, ny, shape)
    img = _draw_board(f, nx, ny, shape)
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    x, _ = f(u, v)
    img = np.where(x > nx - 2.5, 0.5, img) + rng.normal(0, 0.01, shape)
    corners, reason = find_board(np.clip(img * 255, 0, 255).astype(np.uint8), (nx, ny))
    assert corners is None
    assert "partial board" in reason, reason


def test_rendered_board_the_earlier_finders_missed_gets_the_truths_ids(monkeypatch):
    """A board at 94-122 degrees through an off-centre, affine AME lens (lens_models.examples' ame
    at 640 px; cells sheared and 4-11 px across), rendered by the numpy reference renderer: blind
    detection with the X-junction finder alone (the valid region measured from the image) returns
    it, and every corner it returns lies within 0.6 px of its own truth (a wrong id would be a
    cell away) and at least 90% of them are there. Measured when this test was written: every
    finder of FINDERS (sb, sb-clahe, sb-x2, classic, classic-x2, grow) misses this board."""
    from benchmarks.xgrid_random import draw_pose, render_case
    from harness.detect import blind as B
    from harness.detect.finders import search, xgrid_finder
    from harness.detect.region import measure_valid
    from lens_models.examples import example_lens

    lens = example_lens("ame").scaled(0.625)
    rng = np.random.default_rng([1616, 7])
    board, R, t, P, q, vis = draw_pose(lens, rng, (95.0, 125.0))
    assert vis.all()
    img = render_case(lens, board, R, t, rng)
    monkeypatch.setattr(B, "find_grid", lambda im, bd, finders=None, valid=None:
                        search(im, bd, (("xgrid", None, xgrid_finder),), valid))
    res = B.detect_blind(img, board, measure_valid(img))
    assert res.ok and res.detector.startswith("xgrid"), res.reason
    got = np.isfinite(res.uv[:, 0])
    assert got.sum() >= 0.9 * len(q), res.note
    err = np.linalg.norm(res.uv[got] - q[got], axis=1)
    assert err.max() < 0.6, err.max()


def test_no_board_has_a_reason():
    """An image of noise and one of a lone edge: no board, and the reason says what was seen."""
    rng = np.random.default_rng(163)
    noise = rng.normal(128, 20, (120, 160)).clip(0, 255).astype(np.uint8)
    edge = np.where(np.arange(160)[None, :] < 80, 30, 220).repeat(120, 0).astype(np.uint8)
    for img in (noise, edge):
        corners, reason = find_board(img, (7, 5))
        assert corners is None and reason.startswith("x-junctions:"), reason
