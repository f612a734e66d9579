"""Assignment of anchors or proposals to ground-truth boxes by IoU.

Each candidate (column of the IoU matrix) gets the index of its best ground-truth box when
that IoU is at least ``positive_iou``, ``BELOW_NEGATIVE`` (-1) when it is below
``negative_iou``, and ``BETWEEN_THRESHOLDS`` (-2, ignored in the loss) otherwise. With
``force_match`` each ground-truth box also claims its best candidate whatever the IoU, as the
TF Object Detection API's ``force_match_for_each_row`` does for the RPN: on a 2.4 m anchor
grid a 0.8 x 0.6 m pedestrian overlaps its best anchor by IoU of about 0.2 and would otherwise
never have a positive.
"""

from __future__ import annotations

import torch
from torch import Tensor

from topnet_ros.errors import ConfigError

BELOW_NEGATIVE = -1
BETWEEN_THRESHOLDS = -2


class Matcher:
    """IoU matcher with named sentinels.

    Args:
        positive_iou: candidates with IoU >= this to their best box are positives.
        negative_iou: candidates with IoU < this to every box are negatives.
        force_match: every box also gets its best candidate (if they overlap at all).
    """

    def __init__(self, positive_iou: float, negative_iou: float, force_match: bool) -> None:
        if not 0.0 <= negative_iou <= positive_iou <= 1.0:
            raise ConfigError(f'matcher: need 0 <= negative_iou {negative_iou} <= positive_iou '
                              f'{positive_iou} <= 1')  # fmt: skip
        self.positive_iou = positive_iou
        self.negative_iou = negative_iou
        self.force_match = force_match

    def __call__(self, iou: Tensor) -> Tensor:
        """Match candidates to boxes.

        Args:
            iou: (M, N) IoU of M ground-truth boxes against N candidates.

        Returns:
            (N,) int64: a box index in [0, M), BELOW_NEGATIVE or BETWEEN_THRESHOLDS.
        """
        n = iou.shape[1]
        if iou.shape[0] == 0:
            return torch.full((n,), BELOW_NEGATIVE, dtype=torch.int64, device=iou.device)
        best_iou, matches = iou.max(dim=0)  # (N,) best box for each candidate
        matches = matches.clone()
        matches[best_iou < self.positive_iou] = BETWEEN_THRESHOLDS
        matches[best_iou < self.negative_iou] = BELOW_NEGATIVE
        if self.force_match and n > 0:
            # Each box's best candidate; a box that overlaps nothing (outside the grid) has
            # no candidate to claim. Where two boxes share a best candidate, one of them gets
            # it (the other may still have positives of its own).
            box_best_iou, box_best = iou.max(dim=1)  # (M,)
            boxes = torch.arange(iou.shape[0], device=iou.device)
            hit = box_best_iou > 0
            matches[box_best[hit]] = boxes[hit]
        return matches
