"""Axis-aligned anchors on the feature grid, in metres in the sensor frame.

Feature cell ``(r, c)`` at a stride of ``s`` grid cells stands for the square
``x in [x_min + r * S, x_min + (r + 1) * S)``, ``y in [y_min + c * S, y_min + (c + 1) * S)`` with
``S = s * cell_size``: rows run along +x and columns along +y, as the grid's (DESIGN.md). Each
anchor is centred on its feature cell; for a size ``a`` (square root of the area, as in the TF
Object Detection API) and an aspect ratio ``q`` (extent along x over extent along y) it spans
``a * sqrt(q)`` along x and ``a / sqrt(q)`` along y.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from topnet_ros.config import GridSpec
from topnet_ros.errors import ConfigError


def feature_shape(spec: GridSpec, stride: int) -> tuple[int, int]:
    """(rows, cols) of the feature map at ``stride`` cells: ceil of the grid's over stride."""
    return (math.ceil(spec.rows / stride), math.ceil(spec.cols / stride))


class AnchorGenerator:
    """Anchors for every feature cell; the order is (row, col, size, ratio), row-major.

    Args:
        sizes_m: square roots of the anchor areas, metres.
        ratios: extent along x over extent along y, > 0.
        stride: grid cells per feature cell.
        spec: the grid the feature map was computed from.
    """

    def __init__(
        self,
        sizes_m: tuple[float, ...],
        ratios: tuple[float, ...],
        stride: int,
        spec: GridSpec,
    ) -> None:
        if not sizes_m or not ratios:
            raise ConfigError('anchors: need at least one size and one ratio')
        if any(not (s > 0) for s in sizes_m) or any(not (q > 0) for q in ratios):
            raise ConfigError(f'anchors: sizes {sizes_m} m and ratios {ratios} must be > 0')
        if stride < 1:
            raise ConfigError(f'anchors: stride must be >= 1 cell, got {stride}')
        self.sizes_m = tuple(float(s) for s in sizes_m)
        self.ratios = tuple(float(q) for q in ratios)
        self.stride = int(stride)
        self.spec = spec
        self.shape = feature_shape(spec, stride)
        self._cache: dict[torch.device, Tensor] = {}

    @property
    def per_location(self) -> int:
        """Anchors per feature cell."""
        return len(self.sizes_m) * len(self.ratios)

    def __len__(self) -> int:
        return self.shape[0] * self.shape[1] * self.per_location

    def base_extents(self) -> Tensor:
        """(A, 2) float32 [extent along x, extent along y] in metres, size-major."""
        ext = [(s * math.sqrt(q), s / math.sqrt(q)) for s in self.sizes_m for q in self.ratios]
        return torch.tensor(ext, dtype=torch.float32)

    def centres(self) -> Tensor:
        """(rows * cols, 2) float32 [x, y] feature cell centres, metres, row-major."""
        step = self.stride * self.spec.cell_size
        rows, cols = self.shape
        x = self.spec.x_range[0] + (torch.arange(rows, dtype=torch.float64) + 0.5) * step
        y = self.spec.y_range[0] + (torch.arange(cols, dtype=torch.float64) + 0.5) * step
        gx, gy = torch.meshgrid(x, y, indexing='ij')
        return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1).float()

    def anchors(self, device: torch.device | str = 'cpu') -> Tensor:
        """(rows * cols * A, 4) float32 [x1, y1, x2, y2] in metres, cached per device."""
        device = torch.device(device)
        if device not in self._cache:
            centres = self.centres()[:, None, :]  # (L, 1, 2)
            half = self.base_extents()[None, :, :] / 2  # (1, A, 2)
            boxes = torch.cat([centres - half, centres + half], dim=2)  # (L, A, 4)
            self._cache[device] = boxes.reshape(-1, 4).to(device)
        return self._cache[device]
