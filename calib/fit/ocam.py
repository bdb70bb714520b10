"""ocam: Scaramuzza 2006 / OCamCalib. Linear extrinsics and polynomial with a centre search,
then poses-only and joint Levenberg-Marquardt refinement (e = 0 gauge, a1 = 0: the model's
fixed_mask)."""
from __future__ import annotations

import numpy as np

from lens_models import OcamModel

from ..problem import BundleProblem
from .stages import WORK_ZENITH, Fit, board_terms, central_init, declared, joint_fit, say

DEFAULT_ORDER = 4


def fit(obs, image_size, order, opts, center=None) -> Fit:
    """center: start the linear init there instead of searching (calib.fit.stages.central_init)."""
    init = central_init(obs, image_size, order, opts, center)
    say(opts, f"ocam linear init: centre ({init.center[0]:.2f}, {init.center[1]:.2f}), "
              f"angular error {np.degrees(init.error_rad):.3g} deg")
    template = OcamModel(image_size, init.center, (1.0, 0.0, 0.0), init.poly, WORK_ZENITH, check=False)
    board = board_terms(opts)
    intr0 = np.concatenate([template.params, np.zeros(len(board))])
    prob = BundleProblem(obs, template.with_params, intr0.size, board_affine=bool(board))
    free = np.concatenate([~template.fixed_mask(), np.ones(len(board), bool)])
    stages = []
    res = joint_fit(prob, intr0, (init.rvecs, init.tvecs), free, opts, stages, "ocam")
    return Fit(prob, res, template.param_names + board, free, declared(template), stages)
