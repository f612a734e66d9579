"""From second-stage predictions to rotated Boxes: scores, decoding, NMS, heights.

``Postprocessor`` turns a RoIHeadOutput into Boxes per image: softmax scores, per-class score
thresholds, the rotated code u decoded against its RoI (heading resolved by the heading
classifier where the model has one), then NMS per class, rotated (exact polygon IoU) or
axis-aligned on the decoded v boxes as in the paper's lab code. z and height come from class
priors on a flat ground; ``measure_heights`` replaces them with what the grid's z layers
hold inside each box, and ``gate_heights`` then removes what is too tall for its class or
whose points span too little.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np
import torch
from torch import Tensor

from topnet_ros.boxes import Boxes
from topnet_ros.config import GridSpec
from topnet_ros.detector import box_ops
from topnet_ros.detector.box_coder import AxisAlignedCoder, RotatedCoder
from topnet_ros.detector.roi_heads import RoIBatch, RoIHeadOutput, heading_choice
from topnet_ros.errors import ConfigError
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

# Candidates (RoI, class) kept by score before NMS: bounds its cost at low thresholds.
MAX_NMS_CANDIDATES = 1000
# A box whose points span less than this share of its class prior height was hit by a beam
# or two (far away, or mostly occluded): its extent says little, the prior says more.
MIN_HEIGHT_SHARE = 0.5


class Postprocessor:
    """Decodes, thresholds and suppresses second-stage predictions.

    Args:
        axis_coder, rotated_coder: the coders the heads were trained with.
        score_thresholds: (K,) per-class minimum score (a detection needs score > it).
        nms: 'rotated' or 'axis_aligned'.
        nms_iou: IoU above which the lower-scoring box of a class is dropped.
        max_detections: boxes kept per image, best first.
        class_heights_m: (K,) prior heights.
    """

    def __init__(
        self,
        axis_coder: AxisAlignedCoder,
        rotated_coder: RotatedCoder,
        score_thresholds: Sequence[float],
        nms: str,
        nms_iou: float,
        max_detections: int,
        class_heights_m: Sequence[float],
    ) -> None:
        if len(score_thresholds) != len(class_heights_m):
            raise ConfigError(
                f'postprocess: {len(score_thresholds)} score thresholds for '
                f'{len(class_heights_m)} classes'
            )
        if nms not in ('rotated', 'axis_aligned'):
            raise ConfigError(f"postprocess: nms must be 'rotated' or 'axis_aligned', got {nms!r}")
        if not 0.0 <= nms_iou <= 1.0 or any(not 0.0 <= t <= 1.0 for t in score_thresholds):
            raise ConfigError('postprocess: nms_iou and score thresholds must be in [0, 1]')
        self.axis_coder = axis_coder
        self.rotated_coder = rotated_coder
        self.score_thresholds = tuple(float(t) for t in score_thresholds)
        self.nms = nms
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)
        self.class_heights_m = tuple(float(h) for h in class_heights_m)

    def __call__(
        self, output: RoIHeadOutput, batch: RoIBatch, ground_z_m: float = -KITTI_SENSOR_HEIGHT_M
    ) -> list[Boxes]:
        """Detections per image, best first, with prior z and height on ground ``ground_z_m``."""
        probs = torch.softmax(output.cls_logits.float(), dim=1)[:, 1:]  # (R, K)
        thresholds = torch.tensor(self.score_thresholds, device=probs.device)
        heights = torch.tensor(self.class_heights_m, dtype=torch.float64)
        result = []
        start = 0
        for count in batch.per_image:
            sl = slice(start, start + count)
            start += count
            result.append(
                self._image(output, batch.rois[sl], probs[sl], sl, thresholds, heights, ground_z_m)
            )
        return result

    def _image(
        self,
        output: RoIHeadOutput,
        rois: Tensor,
        probs: Tensor,
        sl: slice,
        thresholds: Tensor,
        heights: Tensor,
        ground_z_m: float,
    ) -> Boxes:
        roi_idx, cls_idx = (probs > thresholds).nonzero(as_tuple=True)
        scores = probs[roi_idx, cls_idx]
        if scores.numel() > MAX_NMS_CANDIDATES:
            scores, top = scores.topk(MAX_NMS_CANDIDATES)
            roi_idx, cls_idx = roi_idx[top], cls_idx[top]
        if scores.numel() == 0:
            return Boxes.empty()
        ref = rois[roi_idx]
        codes = output.rotated_deltas[sl][roi_idx, cls_idx]
        bev = self.rotated_coder.decode(codes, ref)  # (N, 5)
        if output.heading_logits is not None and self.rotated_coder.folds_heading:
            yaw = heading_choice(bev[:, 4], output.heading_logits[sl][roi_idx, cls_idx])
        else:
            yaw = box_ops.wrap_yaw(bev[:, 4])
        bev = torch.cat([bev[:, :4], yaw[:, None]], dim=1)
        if self.nms == 'rotated':
            keep = rotated_nms(bev, scores, self.nms_iou, labels=cls_idx)
        else:
            axis = self.axis_coder.decode(output.axis_deltas[sl][roi_idx, cls_idx], ref)
            keep = box_ops.nms(axis, scores, self.nms_iou, labels=cls_idx)
        keep = keep[: self.max_detections]
        bev = bev[keep].double().cpu()
        labels = cls_idx[keep].cpu()
        height = heights[labels]
        z = ground_z_m + height / 2
        data = torch.stack(
            [bev[:, 0], bev[:, 1], z, bev[:, 2], bev[:, 3], height, bev[:, 4]], dim=1
        )
        return Boxes(data.numpy(), labels.numpy(), scores[keep].cpu().numpy())


def rotated_nms(
    boxes: Tensor, scores: Tensor, iou_threshold: float, labels: Tensor | None = None
) -> Tensor:
    """Greedy NMS on exact rotated IoU, computing it only for pairs that could exceed it.

    The same result as ``box_ops.nms_rotated``. A rotated intersection is at most
    the intersection of the two axis-aligned hulls, so ``IoU <= h / (A + B - h)`` with ``h``
    the hull intersection and ``A``, ``B`` the box areas: pairs whose bound is at or below
    the threshold cannot suppress each other and skip the exact polygon clipping. The loop
    over pairs runs in numba (``box_ops.convex_intersection_area_nb``, the same polygon code
    as the torch one): some 0.1 ms for the candidates of a KITTI scan, where the torch
    version's small tensor operations took 2 ms.

    Args:
        boxes: (N, 5) [x, y, length, width, yaw].
        scores: (N,).
        iou_threshold: a box is dropped if its IoU with a kept, better box exceeds this.
        labels: (N,) optional classes; boxes of different classes never suppress each other.

    Returns:
        (K,) int64 indices of the kept boxes, by decreasing score.
    """
    n = boxes.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    b = np.ascontiguousarray(boxes[order].detach().cpu().numpy(), dtype=np.float64)
    if labels is None:
        lab = np.zeros(n, dtype=np.int64)
    else:
        lab = np.ascontiguousarray(labels[order].cpu().numpy(), dtype=np.int64)
    alive = _rotated_nms_sorted(b, lab, float(iou_threshold))
    return order[torch.from_numpy(np.flatnonzero(alive)).to(order.device)]


@numba.njit(cache=True, nogil=True)
def _rotated_nms_sorted(boxes, labels, threshold):  # pragma: no cover
    # boxes (N, 5) float64 by decreasing score -> (N,) bool, the boxes NMS keeps.
    n = boxes.shape[0]
    hull = np.empty((n, 4))
    area = np.empty(n)
    quads = np.empty((n, 4, 2))
    for k in range(n):
        box_ops.box_hull_nb(boxes[k], hull[k])
        area[k] = boxes[k, 2] * boxes[k, 3]
        box_ops.box_corners_nb(boxes[k], quads[k])
    alive = np.ones(n, np.bool_)
    for i in range(n):
        if not alive[i]:
            continue
        for j in range(i + 1, n):
            if not alive[j] or labels[j] != labels[i]:
                continue
            wx = min(hull[i, 2], hull[j, 2]) - max(hull[i, 0], hull[j, 0])
            wy = min(hull[i, 3], hull[j, 3]) - max(hull[i, 1], hull[j, 1])
            inter = max(wx, 0.0) * max(wy, 0.0)
            rest = area[i] + area[j] - inter
            bound = inter / max(rest, 1e-300) if rest > 0 else np.inf
            if not bound > threshold:
                continue
            exact = 0.0
            if wx > 0 and wy > 0:
                exact = box_ops.convex_intersection_area_nb(quads[i], quads[j])
            union = area[i] + area[j] - exact
            iou = exact / max(union, 1e-300) if union > 0 else 0.0
            if iou > threshold:
                alive[j] = False
    return alive


def measure_heights(
    detections: Boxes,
    spec: GridSpec,
    z_min: np.ndarray,
    z_max: np.ndarray,
    occupied: np.ndarray,
    class_heights_m: Sequence[float],
    ground_plane: tuple[float, float, float, float] | None = None,
    ground_z_m: float = -KITTI_SENSOR_HEIGHT_M,
) -> tuple[Boxes, np.ndarray]:
    """z and height of each box from the z layers of the cells whose centre lies inside it.

    The top is the highest z_max, the bottom the lowest z_min of the occupied cells in the
    box. With a fitted ground plane (ground removed from the grid, so the lowest 0.2 m of an
    object are gone) the bottom is lowered to the plane at the box centre where that is lower:
    KITTI boxes stand on the ground. Without one the cells keep their ground points and the
    lowest point is the local ground, which a flat nominal ground would misplace on a slope.
    A box without occupied cells, or whose points span less than half its class prior height
    (a beam or two far away), keeps the prior height, standing on the plane or at
    ``ground_z_m``.

    Args:
        detections: boxes in the sensor frame; label indexes ``class_heights_m``.
        spec: the grid of the layers.
        z_min, z_max: (rows, cols) float32 layers, metres in the sensor frame.
        occupied: (rows, cols) bool or counts, cells holding points.
        class_heights_m: (K,) prior heights.
        ground_plane: (a, b, c, d) with a x + b y + c z + d = 0, or None.
        ground_z_m: ground height where no plane is known (minus the sensor height).

    Returns:
        (Boxes with z (centre) and height replaced, everything else unchanged; the (N,)
        span of the points in each box, its highest minus its lowest point (m), NaN where it
        holds none: the evidence ``gate_heights`` checks).
    """
    n = len(detections)
    if n == 0:
        return detections, np.zeros(0)
    data = detections.data.copy()
    x, y = data[:, 0], data[:, 1]
    plane = ground_plane is not None and abs(ground_plane[2]) > 1e-6
    if plane:
        a, b, c, d = ground_plane  # type: ignore[misc]
        ground = -(a * x + b * y + d) / c
    else:
        ground = np.full(n, ground_z_m)
    prior = np.asarray(class_heights_m, dtype=np.float64)[np.clip(detections.label, 0, None)]
    top = np.full(n, -np.inf)
    bottom = np.full(n, np.inf)
    occ = occupied if occupied.dtype == np.bool_ else occupied != 0
    # One small window per box (a few hundred cells), in numba: the numpy version's calls
    # per box cost 1 ms a scan.
    _box_extents(
        np.ascontiguousarray(detections.bev(), dtype=np.float64),
        spec.x_range[0],
        spec.y_range[0],
        spec.cell_size,
        occ,
        z_min,
        z_max,
        top,
        bottom,
    )
    seen = np.isfinite(top)
    span = np.where(seen, top - bottom, np.nan)  # unseen: -inf - inf, replaced
    bottom = np.where(seen, np.minimum(bottom, ground) if plane else bottom, ground)
    height = np.where(seen, top - bottom, prior)
    thin = ~seen | (height < MIN_HEIGHT_SHARE * prior)
    height = np.where(thin, prior, height)
    bottom = np.where(thin, ground, bottom)
    data[:, 2] = bottom + height / 2
    data[:, 5] = height
    return Boxes(data, detections.label, detections.score), span


@numba.njit(cache=True, nogil=True)
def _box_extents(bev, x0, y0, cell, occupied, z_min, z_max, top, bottom):  # pragma: no cover
    # The highest z_max and lowest z_min of the occupied cells whose centre lies in BEV box
    # k, searched in the cells of its axis-aligned hull (clipped to the grid); boxes without
    # such cells keep -inf / inf.
    rows, cols = occupied.shape
    hull = np.empty(4)
    for k in range(bev.shape[0]):
        box_ops.box_hull_nb(bev[k], hull)
        i0 = min(max(math.floor((hull[0] - x0) / cell), 0), rows)
        i1 = min(max(math.ceil((hull[2] - x0) / cell), 0), rows)
        j0 = min(max(math.floor((hull[1] - y0) / cell), 0), cols)
        j1 = min(max(math.ceil((hull[3] - y0) / cell), 0), cols)
        x, y = bev[k, 0], bev[k, 1]
        cos, sin = math.cos(bev[k, 4]), math.sin(bev[k, 4])
        half_l, half_w = bev[k, 2] / 2, bev[k, 3] / 2
        for i in range(i0, i1):
            dx = x0 + (i + 0.5) * cell - x
            for j in range(j0, j1):
                if not occupied[i, j]:
                    continue
                dy = y0 + (j + 0.5) * cell - y
                if abs(cos * dx + sin * dy) <= half_l and abs(-sin * dx + cos * dy) <= half_w:
                    top[k] = max(top[k], np.float64(z_max[i, j]))
                    bottom[k] = min(bottom[k], np.float64(z_min[i, j]))


def gate_heights(
    detections: Boxes,
    span: np.ndarray,
    class_min_spans_m: Sequence[float],
    class_max_heights_m: Sequence[float],
) -> Boxes:
    """The detections whose height is plausible for their class (a limit of 0: none).

    A detection is dropped when its height (from ``measure_heights``) is above its class's
    maximum, or when its points span less than the class's minimum (or it holds no point);
    labels outside the lists have no limits. config.CLASS_MAX_HEIGHTS_M and
    CLASS_MIN_SPANS_M say why and what it does on the simulator's frames.

    Args:
        detections: boxes with heights from the grid.
        span: (N,) the points' span in each box (``measure_heights``).
        class_min_spans_m, class_max_heights_m: (K,) limits per class.
    """
    if len(detections) == 0:
        return detections
    label = detections.label
    keep = np.ones(len(detections), dtype=bool)
    for values, check in ((class_max_heights_m, 'max'), (class_min_spans_m, 'min')):
        limits = np.asarray(values, dtype=np.float64)
        if limits.size == 0 or not np.any(limits > 0):
            continue
        known = (label >= 0) & (label < limits.size)
        limit = np.where(known, limits[np.where(known, label, 0)], 0.0)
        if check == 'max':
            keep &= (limit <= 0) | (detections.height <= limit)
        else:
            with np.errstate(invalid='ignore'):
                keep &= (limit <= 0) | (span >= limit)  # NaN (no points) fails a minimum
    return detections if keep.all() else detections[keep]
