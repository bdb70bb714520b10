"""The parameter side of a truth lens (raytable, traced): what it answers of the model API's
parameter questions (base.py's module docstring), written once. It has no fitted vector:
what defines it (samples, a prescription) is configuration of the lens file."""
from __future__ import annotations

import numpy as np


class NoParams:
    """Named before the model's base class: not calibratable, no parameter names, an empty
    params, no parameter groups; the model's with_params calls refuse_params."""

    calibratable = False
    param_names: tuple = ()

    @property
    def params(self) -> np.ndarray:
        return np.zeros(0)

    def param_groups(self) -> dict:
        return {}

    @staticmethod
    def refuse_params(params, message: str) -> None:
        """ValueError(message) for a non-empty parameter vector."""
        if np.asarray(params).size:
            raise ValueError(message)


__all__ = ["NoParams"]
