"""Rotated bird's-eye-view boxes in the sensor frame.

Frame: the cloud's sensor frame (x forward, y left, z up, metres). A box is centred at
(x, y, z) (z is the centre of its vertical extent), ``length`` runs along the heading ``yaw``
(radians, counter-clockwise from +x), ``width`` across it, ``height`` along z.

Plain numpy: the message adapters and the KITTI files use it without torch. The torch
geometry of batches (rotated IoU, NMS, box encodings) is :mod:`topnet_ros.detector.box_ops`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BOX_FIELDS = ('x', 'y', 'z', 'length', 'width', 'height', 'yaw')
# The unit corners, counter-clockwise: front-left, rear-left, rear-right, front-right.
UNIT_CORNERS = ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5))
# The 8 corners of a box in its own frame, as the signs of (length, width, height) / 2 about
# its centre: the bottom face 0-3 (front-left, front-right, rear-right, rear-left), then the
# top face 4-7 above it. Corners 0, 1, 4, 5 are at the front (along +yaw).
BOX_CORNER_SIGNS = (
    (1, 1, -1),
    (1, -1, -1),
    (-1, -1, -1),
    (-1, 1, -1),
    (1, 1, 1),
    (1, -1, 1),
    (-1, -1, 1),
    (-1, 1, 1),
)
# The 12 edges of a box as pairs of those corners: bottom ring, top ring, verticals.
BOX_EDGES = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
)


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped to [-pi, pi), as float64."""
    return np.mod(np.asarray(angle_rad, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class Boxes:
    """N rotated boxes as parallel arrays; ``label`` and ``score`` are set for detections.

    Attributes:
        data: (N, 7) float64 [x, y, z, length, width, height, yaw] in the sensor frame.
        label: (N,) int64 class index into the class names of the config, -1 where unknown.
        score: (N,) float32 in [0, 1]; 1 for ground truth.
    """

    data: np.ndarray
    label: np.ndarray = field(default=None)  # type: ignore[arg-type]
    score: np.ndarray = field(default=None)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        data = np.asarray(self.data, dtype=np.float64).reshape(-1, 7)
        n = len(data)
        label = np.full(n, -1, np.int64) if self.label is None else np.asarray(self.label)
        score = np.ones(n, np.float32) if self.score is None else np.asarray(self.score)
        label = label.astype(np.int64).reshape(-1)
        score = score.astype(np.float32).reshape(-1)
        if len(label) != n or len(score) != n:
            raise ValueError(f'Boxes: {n} boxes but {len(label)} labels and {len(score)} scores')
        object.__setattr__(self, 'data', data)
        object.__setattr__(self, 'label', label)
        object.__setattr__(self, 'score', score)

    @classmethod
    def empty(cls) -> Boxes:
        """No boxes."""
        return cls(np.zeros((0, 7)))

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, index: np.ndarray | slice | int) -> Boxes:
        """A subset (boolean mask, index array or slice); an int keeps one box."""
        if isinstance(index, int | np.integer):
            index = slice(int(index), int(index) + 1)
        return Boxes(self.data[index], self.label[index], self.score[index])

    @staticmethod
    def concat(parts: list[Boxes]) -> Boxes:
        """All boxes of ``parts``, in order."""
        if not parts:
            return Boxes.empty()
        return Boxes(
            np.concatenate([p.data for p in parts]),
            np.concatenate([p.label for p in parts]),
            np.concatenate([p.score for p in parts]),
        )

    x = property(lambda self: self.data[:, 0], doc='(N,) centre x, m')
    y = property(lambda self: self.data[:, 1], doc='(N,) centre y, m')
    z = property(lambda self: self.data[:, 2], doc='(N,) centre z, m')
    length = property(lambda self: self.data[:, 3], doc='(N,) length along yaw, m')
    width = property(lambda self: self.data[:, 4], doc='(N,) width, m')
    height = property(lambda self: self.data[:, 5], doc='(N,) height, m')
    yaw = property(lambda self: self.data[:, 6], doc='(N,) heading, rad, CCW from +x')

    def bev(self) -> np.ndarray:
        """(N, 5) float64 [x, y, length, width, yaw]: the bird's-eye-view boxes."""
        return self.data[:, [0, 1, 3, 4, 6]]

    def corners_bev(self) -> np.ndarray:
        """(N, 4, 2) float64 x-y corners, counter-clockwise (see :func:`bev_corners`)."""
        return bev_corners(self.bev())


def bev_corners(bev: np.ndarray) -> np.ndarray:
    """Corners of BEV boxes, as :func:`topnet_ros.detector.box_ops.corners` computes them.

    Args:
        bev: (N, 5) [x, y, length, width, yaw] (m, m, m, m, rad, CCW from +x).

    Returns:
        (N, 4, 2) [x, y] counter-clockwise: front-left, rear-left, rear-right, front-right
        (front is +length along yaw, left is +width), in the dtype of ``bev``.
    """
    unit = np.asarray(UNIT_CORNERS, dtype=bev.dtype)  # (4, 2)
    along = unit[None, :, 0] * bev[:, 2:3]  # (N, 4) offsets along the heading
    across = unit[None, :, 1] * bev[:, 3:4]  # (N, 4) and across it
    cos, sin = np.cos(bev[:, 4:5]), np.sin(bev[:, 4:5])  # (N, 1)
    # The torch version's operations in its order, so that both round alike.
    return np.stack(
        [bev[:, 0:1] + cos * along - sin * across, bev[:, 1:2] + sin * along + cos * across],
        axis=-1,
    )
