"""The detector's tables: the corners table (SPEC 6, with detector and sigma_px) and the per-image
report (found or not, how many corners, which finder, why not or a note)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from common.tables import CORNER_COLUMNS

REPORT_COLUMNS = ["pose", "path", "ok", "n_corners", "detector", "reason"]   # reason: why not, or a note


def result_tables(board, results, paths):
    """(corners, report) of ImageResults in image order; pose = index of the image."""
    X = board.corners_board()
    frames, rows = [], []
    for pose, (res, path) in enumerate(zip(results, paths)):
        rows.append(dict(pose=pose, path=str(path), ok=res.ok, n_corners=res.n_corners if res.ok else 0,
                         detector=res.detector, reason=res.reason or res.note))
        if not res.ok:
            continue
        k = np.nonzero(np.isfinite(res.uv[:, 0]))[0]
        frames.append(pd.DataFrame({"pose": pose, "corner": k, "X": X[k, 0], "Y": X[k, 1], "Z": X[k, 2],
                                    "u": res.uv[k, 0], "v": res.uv[k, 1], "detector": res.detector,
                                    "sigma_px": res.sigma[k]}))
    cols = CORNER_COLUMNS + ["detector", "sigma_px"]
    corners = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=cols)
    return corners[cols], pd.DataFrame(rows, columns=REPORT_COLUMNS)
