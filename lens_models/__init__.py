"""hhcal lens models: the lens equations, once, vectorised over numpy arrays (SPEC 2, 3, 9).

    import lens_models
    m = lens_models.load("lens.toml")        # or an OCamCalib calib_results.txt
    q, valid = m.project(p)                  # (..., 3) mm -> (..., 2) px
    rays = m.unproject(q)                    # origin, unit direction, valid
    q, valid, dq_dp, dq_dparams = m.project(p, jac=True)
"""
from . import ame, kb, ocam, pinhole, raytable  # noqa: F401  (registers the models)
from . import traced  # noqa: F401  (registers the traced truth lens)
from .ame import AmeModel
from .base import LensModel, Rays, model_class, point_zenith_deg, registered_models
from .errors import HhcalError, LensFileError
from .kb import KbModel
from .lensfile import builtin, builtin_names, dumps, from_dict, load, loads, resolve, save, scale, to_dict
from .ocam import OcamModel
from .pinhole import PinholeModel
from .raytable import RayTableModel
from .traced import TracedModel

__all__ = [
    "AmeModel", "KbModel", "OcamModel", "PinholeModel", "RayTableModel", "TracedModel", "LensModel", "Rays",
    "HhcalError", "LensFileError", "load", "loads", "save", "dumps", "builtin", "builtin_names", "resolve",
    "scale", "from_dict", "to_dict", "model_class", "registered_models", "point_zenith_deg",
]
