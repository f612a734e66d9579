"""Regression codes of boxes against reference boxes (anchors or proposals).

``AxisAlignedCoder`` is Faster R-CNN's encoding (the paper's v and the RPN's): centre offsets
over the reference's extents and log extent ratios, times scale factors (the TF Object
Detection API's [10, 10, 5, 5]). ``RotatedCoder`` wraps the rotated encodings B1, B2 and B3 of
``box_ops`` (the paper's u) with their scale factors. Both clamp the log terms of a network's
output before exponentiating, so a wild prediction gives a large box, not inf.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from topnet_ros.detector import box_ops
from topnet_ros.errors import ConfigError

# exp() of more than this (a box 62.5 times its reference) is a diverging prediction.
LOG_SCALE_CLAMP = math.log(1000.0 / 16)

_Codec = Callable[..., Tensor]
# encoding -> (encode, decode, code size, indices of log-extent terms)
ENCODINGS: dict[str, tuple[_Codec, _Codec, int, tuple[int, ...]]] = {
    'B1': (box_ops.encode_b1, box_ops.decode_b1, 6, (2, 3)),
    'B2': (box_ops.encode_b2, box_ops.decode_b2, 5, (2, 3)),
    'B3': (box_ops.encode_b3, box_ops.decode_b3, 5, (4,)),
}


class AxisAlignedCoder:
    """Faster R-CNN codes ``[tx, ty, tw, th]`` of axis-aligned boxes against references.

    With a reference of centre (xa, ya) and extents (wa, ha) along x and y:
    ``tx = wx (x - xa) / wa``, ``ty = wy (y - ya) / ha``, ``tw = ww log(w / wa)``,
    ``th = wh log(h / ha)``.
    """

    def __init__(self, weights: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)):
        if len(weights) != 4 or any(not (w > 0) for w in weights):
            raise ConfigError(f'axis-aligned code weights must be 4 values > 0, got {weights}')
        self.weights = tuple(float(w) for w in weights)

    def encode(self, boxes: Tensor, reference: Tensor) -> Tensor:
        """(N, 4) [x1, y1, x2, y2] against (N, 4) references -> (N, 4) codes."""
        wx, wy, ww, wh = self.weights
        rw, rh = reference[:, 2] - reference[:, 0], reference[:, 3] - reference[:, 1]
        rx, ry = reference[:, 0] + rw / 2, reference[:, 1] + rh / 2
        bw, bh = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
        bx, by = boxes[:, 0] + bw / 2, boxes[:, 1] + bh / 2
        return torch.stack(
            [
                wx * (bx - rx) / rw,
                wy * (by - ry) / rh,
                ww * torch.log(bw / rw),
                wh * torch.log(bh / rh),
            ],
            dim=1,
        )

    def decode(self, codes: Tensor, reference: Tensor) -> Tensor:
        """(N, 4) codes against (N, 4) references -> (N, 4) [x1, y1, x2, y2]."""
        wx, wy, ww, wh = self.weights
        rw, rh = reference[:, 2] - reference[:, 0], reference[:, 3] - reference[:, 1]
        rx, ry = reference[:, 0] + rw / 2, reference[:, 1] + rh / 2
        cx = rx + codes[:, 0] / wx * rw
        cy = ry + codes[:, 1] / wy * rh
        half_w = torch.exp((codes[:, 2] / ww).clamp(max=LOG_SCALE_CLAMP)) * rw / 2
        half_h = torch.exp((codes[:, 3] / wh).clamp(max=LOG_SCALE_CLAMP)) * rh / 2
        return torch.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], dim=1)


class RotatedCoder:
    """Rotated box codes (B1, B2 or B3) of (N, 5) [x, y, length, width, yaw] boxes against
    (N, 4) axis-aligned proposals, with scale factors."""

    def __init__(self, encoding: str, weights: tuple[float, ...]) -> None:
        if encoding not in ENCODINGS:
            raise ConfigError(f'box encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}')
        self.encoding = encoding
        self._encode, self._decode, self.code_size, self._log_terms = ENCODINGS[encoding]
        if len(weights) != self.code_size or any(not (w > 0) for w in weights):
            raise ConfigError(
                f'{encoding} code weights must be {self.code_size} values > 0, got {weights}'
            )
        self.weights = tuple(float(w) for w in weights)

    @property
    def folds_heading(self) -> bool:
        """True where decoding recovers yaw only modulo pi (B1 and B3)."""
        return self.encoding != 'B2'

    def encode(self, boxes: Tensor, proposals: Tensor) -> Tensor:
        """(N, 5) boxes against (N, 4) proposals -> (N, code_size) weighted codes."""
        return self._encode(boxes, proposals, self.weights)

    def decode(self, codes: Tensor, proposals: Tensor) -> Tensor:
        """(N, code_size) weighted codes against (N, 4) proposals -> (N, 5) boxes."""
        codes = codes.clone()
        for i in self._log_terms:
            codes[:, i] = codes[:, i].clamp(max=self.weights[i] * LOG_SCALE_CLAMP)
        return self._decode(codes, proposals, self.weights)
