"""The region proposal network: objectness and box codes per anchor, proposals, its loss."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from topnet_ros.config import GridSpec
from topnet_ros.detector import box_ops
from topnet_ros.detector.anchors import AnchorGenerator
from topnet_ros.detector.box_coder import AxisAlignedCoder
from topnet_ros.detector.matcher import BELOW_NEGATIVE, Matcher
from topnet_ros.detector.sampler import BalancedSampler
from topnet_ros.detector.targets import FrameTargets


@dataclass(frozen=True)
class RPNOutput:
    """What the RPN predicts for a batch, in anchor order (see AnchorGenerator).

    Attributes:
        objectness: (B, N) logits that an anchor holds an object.
        deltas: (B, N, 4) axis-aligned codes of the object box against the anchor.
        anchors: (N, 4) [x1, y1, x2, y2] metres.
    """

    objectness: Tensor
    deltas: Tensor
    anchors: Tensor


@dataclass(frozen=True)
class RPNLosses:
    """Per-term RPN losses, each averaged over the images of the batch."""

    objectness: Tensor
    box: Tensor


def greedy_nms_top(boxes: Tensor, iou_threshold: float, max_kept: int) -> Tensor:
    """Greedy NMS of axis-aligned boxes sorted by decreasing score, stopping at ``max_kept``.

    The same result as ``box_ops.nms`` truncated to ``max_kept`` (a box is dropped when
    its IoU with a kept one exceeds the threshold), without the N x N IoU matrix: the
    RPN keeps 100-300 of 600-2000 candidates, so one IoU row per kept box is far cheaper.

    Args:
        boxes: (N, 4) [x1, y1, x2, y2], best first.
        iou_threshold: suppression threshold.
        max_kept: the most boxes returned.

    Returns:
        (K,) int64 indices into ``boxes``, K <= max_kept, in score order; empty for no boxes
        (every candidate dropped, e.g. by non-finite weights).
    """
    if len(boxes) == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    b = np.ascontiguousarray(boxes.detach().cpu().numpy(), dtype=np.float64)
    keep = np.empty(min(max_kept, len(b)), dtype=np.int64)
    kept = _greedy_nms_top(b, float(iou_threshold), keep)
    return torch.as_tensor(keep[:kept], device=boxes.device)


@numba.njit(cache=True, nogil=True)
def _greedy_nms_top(b, iou_threshold, keep):  # pragma: no cover
    # One pass over the live candidates after each kept box, in float64; a negative overlap
    # counts as 0, an IoU with a zero union is 0. Returns how many indices of keep it filled.
    n = b.shape[0]
    area = np.empty(n)
    for j in range(n):
        w = b[j, 2] - b[j, 0]
        h = b[j, 3] - b[j, 1]
        area[j] = (0.0 if w < 0.0 else w) * (0.0 if h < 0.0 else h)
    alive = np.ones(n, dtype=np.bool_)
    kept = 0
    first = 0
    while kept < keep.shape[0]:
        while first < n and not alive[first]:
            first += 1
        if first == n:
            break
        i = first
        keep[kept] = i
        kept += 1
        alive[i] = False
        for j in range(i + 1, n):
            if not alive[j]:
                continue
            ix = min(b[i, 2], b[j, 2]) - max(b[i, 0], b[j, 0])
            iy = min(b[i, 3], b[j, 3]) - max(b[i, 1], b[j, 1])
            if ix < 0.0:
                ix = 0.0
            if iy < 0.0:
                iy = 0.0
            inter = ix * iy
            union = area[i] + area[j] - inter
            iou = inter / union if union > 0.0 else 0.0
            if not iou <= iou_threshold:
                alive[j] = False
    return kept


class RPNHead(nn.Module):
    """3 x 3 convolution and ReLU, then 1 x 1 objectness and box-code layers."""

    def __init__(self, in_channels: int, mid_channels: int, anchors_per_location: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, mid_channels, 3, 1, 1)
        self.objectness = nn.Conv2d(mid_channels, anchors_per_location, 1)
        self.deltas = nn.Conv2d(mid_channels, 4 * anchors_per_location, 1)
        for layer in (self.conv, self.objectness, self.deltas):
            nn.init.normal_(layer.weight, std=0.01)
            assert layer.bias is not None
            nn.init.zeros_(layer.bias)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(B, C, H, W) -> objectness (B, H * W * A), deltas (B, H * W * A, 4)."""
        y = F.relu(self.conv(features))
        b, _, h, w = y.shape
        # (B, A, H, W) -> (B, H, W, A): the anchor order is row, column, anchor.
        logits = self.objectness(y).permute(0, 2, 3, 1).reshape(b, -1)
        deltas = self.deltas(y).view(b, -1, 4, h, w).permute(0, 3, 4, 1, 2).reshape(b, -1, 4)
        return logits, deltas


class RegionProposalNetwork(nn.Module):
    """Faster R-CNN's first stage on axis-aligned anchors.

    Args:
        head: the RPN head.
        anchor_generator: anchors matching the head's feature map.
        spec: the grid (proposals are clipped to it).
        matcher: anchor-to-box assignment (0.7 / 0.3, forced match).
        sampler: 256 anchors per image, half positives.
        coder: the anchor box coder.
        pre_nms: (train, test) top-scoring anchors kept before NMS.
        post_nms: (train, test) proposals kept after NMS.
        nms_iou: NMS threshold on proposals.
        min_size_m: proposals narrower than this after clipping are dropped.
        small_box: (footprint m^2, negative IoU): boxes of length x width under the
            footprint take this negative threshold instead of the matcher's (0: none).
    """

    def __init__(
        self,
        head: RPNHead,
        anchor_generator: AnchorGenerator,
        spec: GridSpec,
        matcher: Matcher,
        sampler: BalancedSampler,
        coder: AxisAlignedCoder,
        pre_nms: tuple[int, int],
        post_nms: tuple[int, int],
        nms_iou: float,
        min_size_m: float,
        small_box: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        super().__init__()
        self.head = head
        self.anchor_generator = anchor_generator
        self.spec = spec
        self.matcher = matcher
        self.sampler = sampler
        self.coder = coder
        self.pre_nms = pre_nms
        self.post_nms = post_nms
        self.nms_iou = nms_iou
        self.min_size_m = min_size_m
        self.small_box = (float(small_box[0]), float(small_box[1]))

    def forward(self, features: Tensor) -> RPNOutput:
        """(B, C, H, W) stride-s features -> RPNOutput."""
        logits, deltas = self.head(features)
        anchors = self.anchor_generator.anchors(features.device)
        if anchors.shape[0] != logits.shape[1]:
            # Only a feature map of another size than the grid's gets here.
            raise ValueError(
                f'RPN: {logits.shape[1]} predictions for {anchors.shape[0]} anchors;'
                f' the feature map does not fit the grid {self.spec}'
            )
        return RPNOutput(logits, deltas, anchors)

    @torch.no_grad()
    def proposals(self, output: RPNOutput) -> list[Tensor]:
        """Decoded, clipped, NMS-filtered proposals per image: (P_i, 4) float32, best first."""
        pre_nms = self.pre_nms[0] if self.training else self.pre_nms[1]
        post_nms = self.post_nms[0] if self.training else self.post_nms[1]
        (x0, x1), (y0, y1) = self.spec.x_range, self.spec.y_range
        result = []
        for logits, deltas in zip(output.objectness.float(), output.deltas.float()):
            scores, order = logits.topk(min(pre_nms, logits.numel()))
            boxes = self.coder.decode(deltas[order], output.anchors[order])
            boxes = torch.stack(
                [
                    boxes[:, 0].clamp(x0, x1),
                    boxes[:, 1].clamp(y0, y1),
                    boxes[:, 2].clamp(x0, x1),
                    boxes[:, 3].clamp(y0, y1),
                ],
                dim=1,
            )
            size = torch.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
            big = (size >= self.min_size_m) & (size > 0)
            boxes, scores = boxes[big], scores[big]
            keep = greedy_nms_top(boxes, self.nms_iou, post_nms)
            result.append(boxes[keep])
        return result

    def match(self, iou: Tensor, boxes: Tensor) -> Tensor:
        """Anchor assignment.

        Args:
            iou: (M, N) IoU of the boxes' hulls against the anchors.
            boxes: (M, 5) [x, y, length, width, yaw] boxes (FrameTargets.boxes).

        Returns:
            (N,) int64 matches (see Matcher).
        """
        area, negative = self.small_box
        if area <= 0:
            return self.matcher(iou)
        small = (boxes[:, 2] * boxes[:, 3]).to(iou.device) < area
        thresholds = torch.where(small, negative, self.matcher.negative_iou).to(iou.dtype)
        return self.matcher(iou, thresholds)

    def loss(self, output: RPNOutput, targets: list[FrameTargets]) -> RPNLosses:
        """Objectness (binary cross entropy) and box (smooth L1) losses on sampled anchors.

        As in the TF Object Detection API, both sums are divided by the number of sampled
        anchors of the image, then averaged over the batch.
        """
        anchors = output.anchors
        obj_terms, box_terms = [], []
        # float32 losses whatever the autocast dtype of the predictions.
        for logits, deltas, target in zip(
            output.objectness.float(), output.deltas.float(), targets
        ):
            hulls = target.hulls.to(anchors.device)
            matches = self.match(box_ops.box_iou(hulls, anchors), target.boxes)  # (N,)
            negative = matches == BELOW_NEGATIVE
            if target.ignore.shape[0]:
                negative &= ~target.ignored(anchors, self.matcher.negative_iou)
            pos, neg = self.sampler(matches >= 0, negative)
            sampled = torch.cat([pos, neg])
            labels = torch.cat([torch.ones_like(pos), torch.zeros_like(neg)]).float()
            count = max(sampled.numel(), 1)
            obj = F.binary_cross_entropy_with_logits(logits[sampled], labels, reduction='sum')
            codes = self.coder.encode(hulls[matches[pos]], anchors[pos])
            box = F.smooth_l1_loss(deltas[pos], codes, beta=1.0, reduction='sum')
            obj_terms.append(obj / count)
            box_terms.append(box / count)
        return RPNLosses(torch.stack(obj_terms).mean(), torch.stack(box_terms).mean())
