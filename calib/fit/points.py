"""Any model with an init_from_points hook (kb, and a new model that declares one): poses from
the central linear init, the model's own first fit to those camera-frame points, joint LM.

Kannala-Brandt takes this path: a linear fit of theta_d (KbModel.init_from_points). The
central init runs at CENTRAL_INIT_ORDER: these models take no polynomial order.
"""
from __future__ import annotations

import numpy as np

from ..checks import CalibError
from ..problem import BundleProblem
from .stages import CENTRAL_INIT_ORDER, WORK_ZENITH, Fit, board_terms, central_init, declared, joint_fit

DEFAULT_ORDER = None


def fit_model(cls, obs, image_size, opts, work_zenith=WORK_ZENITH) -> Fit:
    init = central_init(obs, image_size, CENTRAL_INIT_ORDER, opts)
    P = BundleProblem(obs, None, 0).points(np.hstack([init.rvecs, init.tvecs]).ravel())
    try:
        template = cls.init_from_points(image_size, init.center, P, obs.uv, work_zenith)
    except NotImplementedError as exc:
        raise CalibError(f"no calibration pipeline for model {cls.model_name!r}: {exc}") from None
    if template is None:
        raise CalibError(f"{cls.model_name} initialisation failed: no {cls.model_name} model fits the central "
                         "linear init's rays")
    board = board_terms(opts)
    intr0 = np.concatenate([template.params, np.zeros(len(board))])
    prob = BundleProblem(obs, template.with_params, intr0.size, board_affine=bool(board))
    free = np.concatenate([~template.fixed_mask(), np.ones(len(board), bool)])
    stages = []
    res = joint_fit(prob, intr0, (init.rvecs, init.tvecs), free, opts, stages, cls.model_name)
    return Fit(prob, res, tuple(template.param_names) + board, free, declared(template), stages)
