"""What detection gives for one image: corners in id order with their uncertainty, or a reason."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ImageResult:
    """Corners of one image in id order: uv (n, 2) and sigma (n,), NaN where not detected."""
    uv: np.ndarray
    sigma: np.ndarray
    detector: str = ""
    reason: str = ""
    note: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason

    @property
    def n_corners(self) -> int:
        return int(np.isfinite(self.uv[:, 0]).sum())


def empty_result(board, reason, detector="") -> ImageResult:
    """No corners, and why."""
    n = board.n_corners
    return ImageResult(np.full((n, 2), np.nan), np.full(n, np.nan), detector, reason)
