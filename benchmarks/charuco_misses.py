"""Why ChArUco corners are missed (issue 16): every visible corner to 125 degrees that blind
detection does not return, with the first stage of harness.detect.charuco that lost it.

    python -m benchmarks.charuco_misses DATASET [DATASET ...] [--out DIR]

Each DATASET is a rendered folder (harness.render: images/, scene.toml with a ChArUco board,
truth.csv). Per image the detector's stages are run in its order (all_markers, _merge_copies, the
rim filter, marker confirmation, cv2's interpolation, the id checks, the edge model, growth) and the
official result (detect_charuco) is scored against truth (truth read here only). A missed corner's
reason is the first stage at which it had nothing left:

- no marker: neither of its two adjacent markers was decoded in any pass (split by the size of a
  marker cell at the corner, px, from truth);
- marker dropped: decoded, but every decoded adjacent one went at the rim filter, as a duplicate,
  or for want of a confirming neighbour;
- not interpolated: a confirmed marker beside it, but cv2's CharucoDetector gave no corner;
- id check: dropped by rule 3 (markers disagree, far from the prediction);
- edge model: no start converged; (strayed): converged more than half a cell from the markers'
  prediction; (unlike): contrast or edge width unlike the image's other corners;
- twin / sigma: dropped afterwards as coincident or with an outlying sigma_px;
- growth not reached: no confirmed marker beside it and no found neighbour on its lines;
- growth rejected: no confirmed marker beside it, a found neighbour, but no X junction taken.

Prints a table of reasons (counts, and by zenith bin) and writes DIR/charuco_misses.csv (one row
per missed corner) and DIR/charuco_misses.md. Progress on stderr.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from common.atomic import atomic_write_text
from common.tables import write_table

LIMIT_DEG = 125.0
WRONG_PX = 1.0


def _stages(img, board, valid):
    """Per corner (n,) the stage arrays of harness.detect.charuco on one image."""
    from harness.detect import charuco as C
    from harness.detect.region import outside_image

    n = board.n_corners
    adj = C._adjacent_markers(board)
    mc, mi, _ = C.all_markers(img, board)
    st = {"decoded": np.isin(adj, mi).any(1)}
    mc, mi, _ = C._merge_copies(mc, mi)
    keep = (mi >= 0) & (mi < board.n_markers) & C._inside_valid(mc, img.shape, valid)
    mk = C._Markers(board, mc[keep], mi[keep])
    conf = mk.confirmed() if len(mk.ids) else np.zeros(0, bool)
    mk = C._Markers(board, mk.corners[conf], mk.ids[conf])
    st["confirmed"] = np.isin(adj, mk.ids).any(1)
    if not len(mk.ids):
        z = np.zeros(n, bool)
        return {**st, "interpolated": z, "checked": z, "fitted": z, "strayed": z, "unlike": z}
    cc, ci = C.charuco_corners(C.to_uint8(img), board, mk.corners, mk.ids)
    uv = np.full((n, 2), np.nan)
    uv[ci] = cc
    st["interpolated"] = np.isfinite(uv[:, 0])
    uv, _ = C._check_corners(board, mk, uv)
    f = np.isfinite(uv[:, 0])
    absent = f & outside_image(np.where(f[:, None], uv, 0.0).reshape(board.inner[1], board.inner[0], 2),
                               img.shape, valid).ravel()
    uv[absent] = np.nan
    st["checked"] = np.isfinite(uv[:, 0])
    r = C._refine(img, board, mk, uv, valid)
    fitted, strayed, look = r[2], r[3], r[4]
    st["fitted"] = fitted & ~C.unlike_others(look)
    st["strayed"] = strayed
    st["unlike"] = fitted & C.unlike_others(look)
    return st


def _neighbour_found(found, nx, ny):
    g = found.reshape(ny, nx)
    p = np.pad(g, 1)
    return (p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]).ravel()


def _cell_px(truth_pose, board):
    """(n,) px of one marker cell at each corner: the shortest distance to a neighbouring corner
    (a square) x marker_ratio / cells."""
    nx, ny = board.inner
    uv = truth_pose.sort_values("corner")[["u", "v"]].to_numpy(float).reshape(ny, nx, 2)
    d = np.full((ny, nx), np.inf)
    for ax in (0, 1):
        step = np.linalg.norm(np.diff(uv, axis=ax), axis=-1)
        pad = [(0, 0), (0, 0)]
        pad[ax] = (1, 0)
        a = np.pad(step, pad, constant_values=np.nan)
        pad[ax] = (0, 1)
        b = np.pad(step, pad, constant_values=np.nan)
        d = np.fmin(d, np.fmin(a, b))
    return (d * board.marker_ratio / board.cells).ravel()


def classify(ds_dir: Path) -> pd.DataFrame:
    from harness import detect as D
    from harness.dataset import load_dataset

    ds = load_dataset(ds_dir)
    board = D.scene_board(ds.scene)
    nx, ny = board.inner
    rows = []
    for k, path in enumerate(ds.image_paths):
        pose = int(ds.poses["pose"].iloc[k])
        tp = ds.truth[ds.truth["pose"] == pose].sort_values("corner")
        vis = (tp["visible"].to_numpy() == 1) & (tp["zenith_deg"].to_numpy() <= LIMIT_DEG)
        img = D.read_image(path)
        valid = D.measure_valid(img)
        res = D.detect_blind(img, board, valid)
        tuv = tp[["u", "v"]].to_numpy(float)
        err = np.hypot(*(res.uv - tuv).T)
        found = np.isfinite(res.uv[:, 0]) & (err <= WRONG_PX)
        wrong = np.isfinite(res.uv[:, 0]) & ((err > WRONG_PX) | (tp["visible"].to_numpy() != 1))
        st = _stages(img, board, valid)
        nb = _neighbour_found(found, nx, ny)
        cell = _cell_px(tp, board)
        for c in np.nonzero(vis & ~found)[0]:
            if st["fitted"][c]:
                why = "twin / sigma"
            elif st["checked"][c]:
                why = "edge model" + (" (strayed)" if st["strayed"][c] else " (unlike)" if st["unlike"][c] else "")
            elif st["interpolated"][c]:
                why = "id check"
            elif st["confirmed"][c]:
                why = "not interpolated"
            elif st["decoded"][c]:
                why = "marker dropped" + ("" if nb[c] else " (growth not reached)")
            else:
                why = "no marker" + ("" if nb[c] else " (growth not reached)")
            if not st["confirmed"][c] and nb[c]:
                why = "growth rejected (" + ("marker dropped" if st["decoded"][c] else "no marker") + ")"
            rows.append({"dataset": ds_dir.name, "pose": pose, "corner": int(c), "zenith_deg": float(tp["zenith_deg"].iloc[c]),
                         "cell_px": float(cell[c]), "reason": why})
        print(f"charuco_misses: {ds_dir.name} image {k + 1}/{len(ds.image_paths)}: {int(vis.sum())} visible, "
              f"{int((found & vis).sum())} found, {int(wrong.sum())} wrong", file=sys.stderr, flush=True)
        rows.append({"dataset": ds_dir.name, "pose": pose, "corner": -1, "zenith_deg": np.nan, "cell_px": np.nan,
                     "reason": "", "visible": int(vis.sum()), "found": int((found & vis).sum()), "wrong": int(wrong.sum())})
    return pd.DataFrame(rows)


def summary(df: pd.DataFrame) -> str:
    tot = df[df["corner"] == -1]
    miss = df[df["corner"] >= 0]
    vis, found, wrong = int(tot["visible"].sum()), int(tot["found"].sum()), int(tot["wrong"].sum())
    lines = [f"visible corners to {LIMIT_DEG:g} deg: {vis}, found {found} ({found / max(vis, 1):.1%}), "
             f"wrong ids {wrong}, missed {len(miss)}", "",
             "| reason | missed | median cell px | zenith deg (median) |", "|---|---:|---:|---:|"]
    for why, g in miss.groupby("reason"):
        lines.append(f"| {why} | {len(g)} | {g['cell_px'].median():.2f} | {g['zenith_deg'].median():.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    df = pd.concat([classify(Path(d)) for d in a.datasets], ignore_index=True)
    text = summary(df)
    print(text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        write_table(df, out / "charuco_misses.csv")
        atomic_write_text(out / "charuco_misses.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
