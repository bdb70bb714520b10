"""The frame shared by the focal-length models (kb, pinhole): fx, fy, a centre and a fixed-length
distortion vector, in that parameter order, with the lens-file table [<model>] holding fx, fy and
the distortion under the model's own key. The equations stay in each model."""
from __future__ import annotations

import numpy as np

from .base import LensModel, file_floats, need, table_float, table_floats
from .errors import LensFileError


class FocalModel(LensModel):
    """params = (fx, fy, cx, cy, *dist); subclasses set dist_key (the lens-file key of dist) and
    call _set_focal from their constructor, whose signature is
    (image_size, center, fx, fy, dist, max_zenith_deg, name="", fit=None, check=True)."""

    dist_key = "?"

    def _set_focal(self, center, fx, fy, dist):
        self.center = np.array(center, dtype=np.float64).reshape(2)
        self.fx, self.fy = float(fx), float(fy)
        if not (self.fx > 0 and self.fy > 0):
            raise LensFileError(f"{self.model_name}.fx and {self.model_name}.fy must be positive, got {fx}, {fy}")
        self.dist = np.array(dist, dtype=np.float64).reshape(len(self.param_names) - 4)
        self.dist_list = [float(x) for x in self.dist]

    def _monotonic_end(self, grid, slope, where, check):
        """The end of the monotonic range on grid (samples from the axis out to max_zenith_deg) where
        the zenith map's slope is sampled: grid's end, or its last sample before the first
        non-positive slope, with self.problem saying where (where(k): the text for sample k); a
        LensFileError there with check."""
        bad = np.nonzero(~(slope > 0))[0]
        self.problem = None
        if not bad.size:
            return float(grid[-1])
        k0 = bad[0]
        self.problem = f"zenith map not monotonic: {where(k0)}, before max_zenith_deg = {self.max_zenith_deg:g}"
        if check:
            raise LensFileError(self.problem)
        return float(grid[max(k0 - 1, 0)])

    @property
    def params(self):
        return np.concatenate([[self.fx, self.fy], self.center, self.dist])

    def with_params(self, params, check=False, max_zenith_deg=None):
        p = np.asarray(params, dtype=np.float64)
        zen = self.max_zenith_deg if max_zenith_deg is None else max_zenith_deg
        return type(self)(self.image_size, p[2:4], p[0], p[1], p[4:4 + self.dist.size], zen, self.name, None, check)

    def param_groups(self):
        return {"focal": slice(0, 2), "center": slice(2, 4), "radial": slice(4, 4 + self.dist.size)}

    def scaled(self, s):
        s = float(s)
        size, center, name = self._scaled_frame(s)
        return type(self)(size, center, self.fx * s, self.fy * s, self.dist, self.max_zenith_deg, name)

    def _frame_jacobian(self, n, s_x, s_y):
        """d(u, v)/d params for n points with the focal and centre columns filled (u = fx s_x + cx,
        v = fy s_y + cy); the distortion columns 0 for the model to fill."""
        J_t = np.zeros((n, 2, len(self.param_names)))
        J_t[:, 0, 0] = s_x
        J_t[:, 1, 1] = s_y
        J_t[:, 0, 2] = 1.0
        J_t[:, 1, 3] = 1.0
        return J_t

    @classmethod
    def file_keys(cls):
        return {"center"}, cls.model_name, {"fx", "fy", cls.dist_key}

    def to_file_dict(self):
        return {"center": self.center.tolist(),
                self.model_name: {"fx": self.fx, "fy": self.fy, self.dist_key: self.dist.tolist()}}

    @classmethod
    def from_file_dict(cls, d, table, image_size, common, source="lens"):
        center = file_floats(need(d, "center"), "center", 2)
        t = cls.model_name
        return cls(image_size, center, table_float(table, t, "fx"), table_float(table, t, "fy"),
                   table_floats(table, t, cls.dist_key, len(cls.param_names) - 4), **common)
