"""pinhole: Zhang's closed form, then joint LM."""
from __future__ import annotations

import numpy as np

from lens_models import LensFileError, PinholeModel

from ..checks import CalibError
from ..init_poses import zhang_init
from ..problem import BundleProblem
from .stages import Fit, board_terms, declared, joint_fit

DEFAULT_ORDER = None
PINHOLE_WORK_ZENITH = 89.0


def fit(obs, image_size, order, opts) -> Fit:
    z = zhang_init(obs.view, obs.Xb, obs.uv, obs.n_views)
    if z is None:
        raise CalibError("Zhang initialisation failed: the homographies admit no camera (degenerate views?)")
    fx, fy, cx, cy, rv, tv = z
    try:
        template = PinholeModel(image_size, (cx, cy), fx, fy, np.zeros(5), PINHOLE_WORK_ZENITH, check=False)
    except LensFileError as exc:
        raise CalibError(f"Zhang initialisation failed: {exc}") from None
    board = board_terms(opts)
    intr0 = np.concatenate([template.params, np.zeros(len(board))])
    prob = BundleProblem(obs, template.with_params, intr0.size, board_affine=bool(board))
    free = np.concatenate([~template.fixed_mask(), np.ones(len(board), bool)])
    stages = []
    res = joint_fit(prob, intr0, (rv, tv), free, opts, stages, "pinhole")
    return Fit(prob, res, template.param_names + board, free, declared(template), stages)
