"""Training augmentation of the paper (section 4.C): flip about x, rotate about the sensor;
and, where a source asks for it, global scaling (SECOND, PointPillars) about the ground point
below the sensor, so that the road stays where the grid's height layers expect it.

Applied to the points and the boxes *before* gridding, so that the grid of an augmented scan
is exactly the grid of a scan taken from the augmented pose (ray casting included). Inputs are
never modified; new arrays are returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from topnet_ros.boxes import Boxes, wrap_angle
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M


@dataclass(frozen=True)
class Augmentation:
    """One draw: mirror y (flip about the x axis), rotate by ``angle_rad`` about z, then
    scale by ``scale`` about (0, 0, ``ground_z_m``), the ground below the sensor."""

    flip: bool = False
    angle_rad: float = 0.0
    scale: float = 1.0
    ground_z_m: float = -KITTI_SENSOR_HEIGHT_M

    @classmethod
    def draw(
        cls,
        rng: np.random.Generator,
        max_angle_deg: float = 15.0,
        scale_range: tuple[float, float] = (1.0, 1.0),
        ground_z_m: float = -KITTI_SENSOR_HEIGHT_M,
    ) -> Augmentation:
        """A random flip (p = 0.5), a rotation uniform in [-max, max] degrees and, when
        ``scale_range`` is not (1, 1), a scale uniform in it (drawn last, so that the draws
        without scaling are those of the paper's augmentation)."""
        flip = bool(rng.random() < 0.5)
        angle = math.radians(float(rng.uniform(-max_angle_deg, max_angle_deg)))
        scale = 1.0
        if tuple(scale_range) != (1.0, 1.0):
            scale = float(rng.uniform(*scale_range))
        return cls(flip=flip, angle_rad=angle, scale=scale, ground_z_m=ground_z_m)

    def _rotation(self) -> np.ndarray:
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        return np.array([[c, -s], [s, c]])

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """(N, >=2) points (x, y first, in the sensor frame) -> a transformed copy, same dtype."""
        out = np.array(points, copy=True)
        xy = out[:, :2].astype(np.float64)
        if self.flip:
            xy[:, 1] = -xy[:, 1]
        out[:, :2] = xy @ self._rotation().T
        if self.scale != 1.0:
            out[:, :2] *= self.scale
            out[:, 2] = (out[:, 2] - self.ground_z_m) * self.scale + self.ground_z_m
        return out

    def apply_boxes(self, boxes: Boxes) -> Boxes:
        """Boxes moved with the points: centres transformed, yaw mirrored then rotated."""
        data = boxes.data.copy()
        if self.flip:
            data[:, 1] = -data[:, 1]
            data[:, 6] = -data[:, 6]
        data[:, :2] = data[:, :2] @ self._rotation().T
        data[:, 6] = wrap_angle(data[:, 6] + self.angle_rad)
        if self.scale != 1.0:
            data[:, :2] *= self.scale
            data[:, 2] = (data[:, 2] - self.ground_z_m) * self.scale + self.ground_z_m
            data[:, 3:6] *= self.scale
        return Boxes(data, boxes.label.copy(), boxes.score.copy())
