"""The calibration pipelines, one module per model family on shared stages (calib.fit.stages).

ocam     calib.fit.ocam      Scaramuzza / OCamCalib: linear init with centre search, joint LM
ame      calib.fit.ame       Simioni et al. 2024 from the central fit, rho_s search (ame_search)
pinhole  calib.fit.pinhole   Zhang's closed form, joint LM
axial    calib.fit.axial     the central ocam fit, then the axial pupil z1..zK freed; nested test
others   calib.fit.points    the model's own init_from_points on the central init's poses
                             (kb, or any new calibratable model that declares that hook)

pipeline(name) -> (fit(obs, image_size, order, opts) -> Fit, default polynomial order or None).
"""
from __future__ import annotations

import lens_models as lm

from . import ame, axial, ocam, pinhole, points
from .stages import Fit, Options, refit_poses  # noqa: F401  (the names calib.api and tests import from here)

_FAMILIES = {"ocam": ocam, "ame": ame, "pinhole": pinhole, "axial": axial}


def pipeline(name: str):
    """(fit function, default order) of a calibration model."""
    family = _FAMILIES.get(name)
    if family is not None:
        return family.fit, family.DEFAULT_ORDER
    cls = lm.model_class(name)

    def fit(obs, image_size, order, opts):
        return points.fit_model(cls, obs, image_size, opts)

    return fit, points.DEFAULT_ORDER
