"""Errors a user can cause. The command line turns these into one-line messages."""


class HhcalError(ValueError):
    """Base of every user-facing error in hhcal (bad file, bad argument, no convergence)."""


class LensFileError(HhcalError):
    """A lens file (or OCamCalib result file) that cannot be used, with a one-line reason."""
