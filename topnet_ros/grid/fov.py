"""Field-of-view crops: which points of a scan the grid map is built from.

The paper keeps only the points inside the camera's view, because only there are objects
labelled (section 3). Two crops exist, both in the sensor frame of the cloud:

- ``ImageFov``: project each point into image_2 with the frame's calibration (3 x 4 matrix
  velodyne -> pixels) and keep it when it lies in front of the camera (depth > 0) and inside
  the image, ``0 <= u < width`` and ``0 <= v < height``. For KITTI-format frames: exactly
  what the labels cover.
- ``AngleFov``: keep points whose horizontal angle ``atan2(y, x)`` about +x lies in
  ``[min_deg, max_deg]``. The default (-40, +41 degrees) is the KITTI camera's horizontal
  view seen from the velodyne, for live clouds that come without a calibration.

``None`` in place of a crop means "off": every point is used (a 360-degree grid).

Points cropped away cast no ray either: the field of view decides which rays exist. Points
inside the view but outside the grid still cast rays (see raycast.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from topnet_ros.errors import ConfigError
from topnet_ros.kitti_constants import KITTI_IMAGE_SIZE


class FovCrop:
    """Base of the field-of-view crops: ``mask(points)`` says which points to keep."""

    def mask(self, points: np.ndarray) -> np.ndarray:
        """Keep-mask of a cloud.

        Args:
            points: (N, >=3) float32, x y z in the sensor frame (m); validated by the caller.

        Returns:
            (N,) bool, True for points inside the field of view.
        """
        raise NotImplementedError


@dataclass(frozen=True)
class AngleFov(FovCrop):
    """Horizontal angle crop: ``min_deg <= atan2(y, x) <= max_deg`` (degrees, about +x).

    The span may exceed 180 degrees (then it is the complement of a narrow wedge); a span of
    360 degrees or more keeps every point. The test uses cross products, not atan2, so that a
    120k-point scan costs well under a millisecond.
    """

    min_deg: float = -40.0
    max_deg: float = 41.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'min_deg', float(self.min_deg))
        object.__setattr__(self, 'max_deg', float(self.max_deg))
        if not (math.isfinite(self.min_deg) and math.isfinite(self.max_deg)):
            raise ConfigError('AngleFov: min_deg and max_deg must be finite')
        if self.max_deg <= self.min_deg:
            raise ConfigError(
                f'AngleFov: max_deg must be > min_deg, got ({self.min_deg}, {self.max_deg})'
            )

    def mask(self, points: np.ndarray) -> np.ndarray:
        """See FovCrop.mask."""
        out = np.empty(points.shape[0], dtype=np.bool_)
        span = self.max_deg - self.min_deg
        if span >= 360.0:
            out.fill(True)
            return out
        lo, hi = math.radians(self.min_deg), math.radians(self.max_deg)
        _angle_mask(
            points, math.cos(lo), math.sin(lo), math.cos(hi), math.sin(hi), span > 180.0, out
        )
        return out


@dataclass(frozen=True, eq=False)
class ImageFov(FovCrop):
    """Camera crop: points that project into the image (KITTI: image_2 via P2 R0 Tr).

    Attributes:
        velo_to_image: (3, 4) float64, homogeneous sensor-frame point -> homogeneous pixel;
            for KITTI ``Calibration.velo_to_image_matrix()``.
        image_size: (width, height) in px.
    """

    velo_to_image: np.ndarray = field(repr=False)
    image_size: tuple[int, int] = KITTI_IMAGE_SIZE

    def __post_init__(self) -> None:
        try:
            matrix = np.array(self.velo_to_image, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ConfigError(f'ImageFov: velo_to_image is not a numeric matrix: {err}') from None
        if matrix.shape != (3, 4) or not np.isfinite(matrix).all():
            raise ConfigError(
                f'ImageFov: velo_to_image must be a finite (3, 4) matrix, got {matrix.shape}'
            )
        matrix.setflags(write=False)
        object.__setattr__(self, 'velo_to_image', matrix)
        size = tuple(int(v) for v in self.image_size)
        if len(size) != 2 or min(size) <= 0:
            raise ConfigError(f'ImageFov: image_size must be (width, height) > 0, got {size}')
        object.__setattr__(self, 'image_size', size)

    @classmethod
    def from_calibration(
        cls, calib: object, image_size: tuple[int, int] = KITTI_IMAGE_SIZE
    ) -> ImageFov:
        """The crop of a KITTI frame, from anything with ``velo_to_image_matrix()``."""
        return cls(calib.velo_to_image_matrix(), image_size)  # type: ignore[attr-defined]

    def mask(self, points: np.ndarray) -> np.ndarray:
        """See FovCrop.mask."""
        out = np.empty(points.shape[0], dtype=np.bool_)
        width, height = self.image_size
        _image_mask(points, self.velo_to_image, float(width), float(height), out)
        return out


def fov_mask(points: np.ndarray, fov: FovCrop | None) -> np.ndarray | None:
    """Keep-mask of ``points`` for ``fov``; None when the crop is off (keep everything)."""
    if fov is None:
        return None
    if not isinstance(fov, FovCrop):
        raise ConfigError(f'fov must be an AngleFov, an ImageFov or None, got {fov!r}')
    return fov.mask(points)


@numba.njit(cache=True, nogil=True)
def _angle_mask(points, cos_lo, sin_lo, cos_hi, sin_hi, wide, out):  # pragma: no cover
    # Inside the wedge from direction lo counter-clockwise to hi: left of lo and right of hi.
    # A wedge wider than 180 degrees is the union of the two half planes instead.
    for k in range(points.shape[0]):
        x = np.float64(points[k, 0])
        y = np.float64(points[k, 1])
        left_of_lo = cos_lo * y - sin_lo * x >= 0.0
        right_of_hi = x * sin_hi - y * cos_hi >= 0.0
        if wide:
            out[k] = left_of_lo or right_of_hi
        else:
            out[k] = left_of_lo and right_of_hi


@numba.njit(cache=True, nogil=True)
def _image_mask(points, m, width, height, out):  # pragma: no cover
    for k in range(points.shape[0]):
        x = np.float64(points[k, 0])
        y = np.float64(points[k, 1])
        z = np.float64(points[k, 2])
        w = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
        if w <= 0.0:
            out[k] = False
            continue
        u = (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]) / w
        v = (m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]) / w
        out[k] = 0.0 <= u < width and 0.0 <= v < height
