"""The lens models' own error; the project-wide base lives in common.errors."""
from common.errors import HhcalError, read_text  # noqa: F401  (re-exported: SPEC 9 names lens_models.HhcalError)


class LensFileError(HhcalError):
    """A lens file (or OCamCalib result file) that cannot be used, with a one-line reason."""
