"""Assignment of anchors or proposals to ground-truth boxes by IoU.

Each candidate (column of the IoU matrix) gets the index of its best ground-truth box when
that IoU is at least ``positive_iou``, ``BELOW_NEGATIVE`` (-1) when it is below
``negative_iou``, and ``BETWEEN_THRESHOLDS`` (-2, ignored in the loss) otherwise. With
``force_match`` each ground-truth box also claims its best candidate whatever the IoU, as the
TF Object Detection API's ``force_match_for_each_row`` does for the RPN: on a 2.4 m anchor
grid a 0.8 x 0.6 m pedestrian overlaps its best anchor by IoU of about 0.2 and would otherwise
never have a positive. With ``top_k`` > 1 each box also claims its next ``top_k - 1`` best
candidates when their IoU is at least ``top_k_min_iou`` (a candidate claimed by several boxes
goes to the one it overlaps most; it never takes a positive from a box that matched it by
threshold): on a 1.2 m anchor grid a pedestrian's few anchors of IoU 0.2-0.3 then train as
positives instead of as negatives next to its single forced one.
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
        top_k: with force_match, the number of best candidates each box may claim (1: only
            the best one, the TF Object Detection API's rule).
        top_k_min_iou: the least IoU of the claimed candidates after the best one.
    """

    def __init__(
        self,
        positive_iou: float,
        negative_iou: float,
        force_match: bool,
        top_k: int = 1,
        top_k_min_iou: float = 0.0,
    ) -> None:
        if not 0.0 <= negative_iou <= positive_iou <= 1.0:
            raise ConfigError(
                f'matcher: need 0 <= negative_iou {negative_iou} <= positive_iou '
                f'{positive_iou} <= 1'
            )
        if int(top_k) < 1 or not 0.0 <= top_k_min_iou <= 1.0:
            raise ConfigError(
                f'matcher: need top_k >= 1 and 0 <= top_k_min_iou <= 1, got '
                f'{top_k} and {top_k_min_iou}'
            )
        self.positive_iou = positive_iou
        self.negative_iou = negative_iou
        self.force_match = force_match
        self.top_k = int(top_k)
        self.top_k_min_iou = float(top_k_min_iou)

    def __call__(self, iou: Tensor, negative_iou: Tensor | None = None) -> Tensor:
        """Match candidates to boxes.

        Args:
            iou: (M, N) IoU of M ground-truth boxes against N candidates.
            negative_iou: optional (M,) per-box negative thresholds (each <= positive_iou)
                instead of the matcher's one: a candidate is negative only when its IoU with
                every box ``m`` is below ``negative_iou[m]``, so a low threshold for small
                boxes widens the ignored band around them alone.

        Returns:
            (N,) int64: a box index in [0, M), BELOW_NEGATIVE or BETWEEN_THRESHOLDS.
        """
        n = iou.shape[1]
        if iou.shape[0] == 0:
            return torch.full((n,), BELOW_NEGATIVE, dtype=torch.int64, device=iou.device)
        best_iou, matches = iou.max(dim=0)  # (N,) best box for each candidate
        matches = matches.clone()
        matches[best_iou < self.positive_iou] = BETWEEN_THRESHOLDS
        if negative_iou is None:
            matches[best_iou < self.negative_iou] = BELOW_NEGATIVE
        else:
            if negative_iou.shape != (iou.shape[0],):
                raise ValueError(
                    f'matcher: {tuple(negative_iou.shape)} negative thresholds '
                    f'for {iou.shape[0]} boxes'
                )
            near = (iou >= negative_iou.to(iou.dtype)[:, None]).any(dim=0)  # (N,)
            matches[~near & (best_iou < self.positive_iou)] = BELOW_NEGATIVE
        box_best_iou, box_best = iou.max(dim=1) if n > 0 else (None, None)  # (M,)
        if self.force_match and self.top_k > 1 and n > 1:
            # The runners-up each box claims, applied before the best candidates below so
            # that a box's best candidate is never taken from it by another box's runner-up.
            k = min(self.top_k, n)
            top_iou, top = iou.topk(k, dim=1)  # (M, k)
            # Between equal IoUs max and topk may choose differently: the best is topk's.
            box_best_iou, box_best = top_iou[:, 0], top[:, 0]
            claimed = torch.zeros_like(iou, dtype=torch.bool)
            claimed.scatter_(
                1, top[:, 1:], (top_iou[:, 1:] >= self.top_k_min_iou) & (top_iou[:, 1:] > 0)
            )
            claim_iou = torch.where(claimed, iou, torch.full_like(iou, -1.0))
            best_claim, claimant = claim_iou.max(dim=0)  # (N,)
            take = (best_claim >= 0) & (matches < 0)
            matches[take] = claimant[take]
        if self.force_match and n > 0:
            # Each box's best candidate; a box that overlaps nothing (outside the grid) has
            # no candidate to claim. Where two boxes share a best candidate, one of them gets
            # it (the other may still have positives of its own).
            assert box_best_iou is not None and box_best is not None
            boxes = torch.arange(iou.shape[0], device=iou.device)
            hit = box_best_iou > 0
            matches[box_best[hit]] = boxes[hit]
        return matches
