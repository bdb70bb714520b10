"""hhcal lens models: the lens equations, once, vectorised over numpy arrays (SPEC 2, 3, 9).

    import lens_models
    m = lens_models.load("lens.toml")        # or an OCamCalib calib_results.txt
    q, valid = m.project(p)                  # (..., 3) mm -> (..., 2) px
    rays = m.unproject(q)                    # origin, unit direction, valid
    q, valid, dq_dp, dq_dparams = m.project(p, jac=True)

Adding a lens model (tests/test_toy_model.py does all of this in one file, and the model then
loads, saves, projects, calibrates, compares and reports with no edit anywhere else):

 1. Subclass base.LensModel and decorate it with @base.register("name"); import its module here
    (the registry is every model list: lens files, calib.calibration_models(), the generic
    tests in tests/test_lens_models.py, which also need an example in examples.example_lens).
 2. __init__(image_size, ..., max_zenith_deg, name="", fit=None, check=True): call
    super().__init__ first; set self.problem to a one-line reason when the model is not usable
    up to max_zenith_deg (raise LensFileError instead when check is true).
 3. The equations: project(p, jac=False) -> (q, valid), with jac=True also dq/dp (..., 2, 3)
    and dq/dparams (..., 2, P), analytic (the calibrator's Jacobian); unproject_components(u,
    v, ops=NUMPY) -> (ox, oy, oz, dx, dy, dz, valid), written with ops.* only so the Mitsuba
    sensor can trace it in Dr.Jit (harness.sensor). Invalid points: valid False, q NaN.
 4. The parameters: param_names, params, with_params(p, check=False, max_zenith_deg=None,
    **config); param_groups() covering params without overlap ("center" at least, "affine",
    "radial", "focal", "pupil", ... where the model has them); fixed_mask() for gauge slots;
    config()/field_split_deg() for configuration values and a two-region field;
    `central` (class attribute); scaled(s) for lens specs "name@s"; monotonic_zenith_deg()
    when the monotonic range ends before max_zenith_deg.
 5. The lens file (SPEC 3): file_keys() -> (top-level keys, own table or None, its keys),
    to_file_dict(), from_file_dict(d, table, image_size, common, source) (base.need,
    base.file_floats, base.table_float read values with one-line errors).
 6. Calibration: calibratable = True (the default) and init_from_points(image_size, center, P,
    uv, max_zenith_deg), a first model from camera-frame points and pixels: calib.fit.points
    then runs poses-only and joint Levenberg-Marquardt. A family that needs its own sequence
    gets a module in calib/fit/ instead. calibratable = False for truth-only models.
"""
from . import ocam, ame, kb, pinhole, raytable  # noqa: F401  (registers the models, in this order)
from . import traced  # noqa: F401  (registers the traced truth lens)
from . import axial  # noqa: F401  (registers the axial non-central model, issue 15 part 7)
from .ame import AmeModel
from .axial import AxialModel
from .base import LensModel, Rays, model_class, point_zenith_deg, registered_models
from .errors import HhcalError, LensFileError
from .kb import KbModel
from .lensfile import builtin, builtin_names, dumps, from_dict, load, loads, resolve, save, scale, to_dict
from .ocam import OcamModel
from .pinhole import PinholeModel
from .raytable import RayTableModel
from .traced import TracedModel

__all__ = [
    "AmeModel", "AxialModel", "KbModel", "OcamModel", "PinholeModel", "RayTableModel", "TracedModel", "LensModel", "Rays",
    "HhcalError", "LensFileError", "load", "loads", "save", "dumps", "builtin", "builtin_names", "resolve",
    "scale", "from_dict", "to_dict", "model_class", "registered_models", "point_zenith_deg",
]
