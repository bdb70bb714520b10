"""hhcal calibrators: corners in, a fitted lens with poses, residuals and uncertainties out.

    import calib
    result = calib.calibrate(corners, "ame", (W, H), order=4)     # CalibResult
    result.lens.fit                                               # the [fit] table (SPEC 8)
    poses, residuals = calib.fit_poses(lens, corners)             # intrinsics fixed
    calib.write_result(result, "R.toml"); lens, poses, resid = calib.read_result("R.toml")

Models: calibration_models(), every calibratable lens model registered in lens_models: ocam
(Scaramuzza / OCamCalib), ame (Simioni et al. 2024), kb, pinhole, ..., each through its
family's pipeline (calib.fit) on one sparse Levenberg-Marquardt core (calib.solver).
"""
from .api import calibrate, fit_poses
from .checks import MODELS, CalibError, calibration_models
from .fit import Options
from .result import CalibResult, read_result, write_result

__all__ = ["calibrate", "fit_poses", "write_result", "read_result", "CalibResult", "CalibError", "Options", "MODELS",
           "calibration_models"]
