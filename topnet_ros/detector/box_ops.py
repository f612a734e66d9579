"""Rotated bird's-eye-view box geometry on torch tensors: IoU, NMS and the B1 / B2 / B3 codes.

For batches in the detector and the evaluation; the numpy :class:`~topnet_ros.boxes.Boxes`
lives in :mod:`topnet_ros.boxes`, which imports no torch.

BEV box: (N, 5) [x, y, length, width, yaw] (m, m, m, m, rad, CCW from +x), in the sensor frame.
Axis-aligned box: (N, 4) [x1, y1, x2, y2] with x1 <= x2, y1 <= y2 (m).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numba
import numpy as np
import torch

from topnet_ros.boxes import UNIT_CORNERS
from topnet_ros.errors import DataError

# Points closer than this (m) to a polygon's edge count as on it: touching and aligned edges
# must give exactly the shared vertices, whatever the rounding of the corner coordinates.
_EDGE_EPS = 1e-9
_UNIT = np.asarray(UNIT_CORNERS, dtype=np.float64)  # (4, 2), for the numba kernels
# Pairs computed per chunk in the polygon intersection (24 candidate points each).
_PAIR_CHUNK = 1 << 16

# Scale factors applied to B1 codes in the lab's Faster R-CNN configuration (method facts).
B1_LAB_WEIGHTS = (10.0, 10.0, 5.0, 5.0, 5.0, 5.0)


def _check(t: torch.Tensor, cols: int, name: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise DataError(f'{name}: expected a torch.Tensor, got {type(t).__name__}')
    if t.dim() != 2 or t.shape[1] != cols:
        raise DataError(f'{name}: expected shape (N, {cols}), got {tuple(t.shape)}')
    return t


def corners(boxes: torch.Tensor) -> torch.Tensor:
    """Corners of BEV boxes (the torch twin of :func:`topnet_ros.boxes.bev_corners`).

    Args:
        boxes: (N, 5) [x, y, length, width, yaw].

    Returns:
        (N, 4, 2) [x, y] counter-clockwise: front-left, rear-left, rear-right, front-right
        (front is +length along yaw, left is +width), in the dtype of ``boxes``.
    """
    _check(boxes, 5, 'corners')
    unit = torch.tensor(UNIT_CORNERS, dtype=boxes.dtype, device=boxes.device)  # (4, 2)
    local = unit[None] * boxes[:, None, 2:4]  # (N, 4, 2) along / across the heading
    c, s = torch.cos(boxes[:, 4:5]), torch.sin(boxes[:, 4:5])  # (N, 1)
    x = boxes[:, 0:1] + c * local[..., 0] - s * local[..., 1]
    y = boxes[:, 1:2] + s * local[..., 0] + c * local[..., 1]
    return torch.stack([x, y], dim=-1)


def axis_aligned_hull(boxes: torch.Tensor) -> torch.Tensor:
    """The smallest axis-aligned boxes holding BEV boxes: (N, 5) -> (N, 4) [x1, y1, x2, y2]."""
    _check(boxes, 5, 'axis_aligned_hull')
    c, s = torch.cos(boxes[:, 4]).abs(), torch.sin(boxes[:, 4]).abs()
    half_x = (c * boxes[:, 2] + s * boxes[:, 3]) / 2
    half_y = (s * boxes[:, 2] + c * boxes[:, 3]) / 2
    return torch.stack(
        [boxes[:, 0] - half_x, boxes[:, 1] - half_y, boxes[:, 0] + half_x, boxes[:, 1] + half_y],
        dim=1,
    )


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """Areas of axis-aligned boxes (N, 4) -> (N,), m^2 (0 for inverted boxes)."""
    _check(boxes, 4, 'box_area')
    return (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU of axis-aligned boxes: (N, 4), (M, 4) -> (N, M), in their dtype.

    Boxes that only touch have IoU 0; a pair of empty boxes has IoU 0.
    """
    _check(a, 4, 'box_iou a')
    _check(b, 4, 'box_iou b')
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])  # (N, M, 2)
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (hi - lo).clamp(min=0).prod(dim=-1)  # (N, M)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), 0)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _convex_intersection_area(pa: torch.Tensor, pb: torch.Tensor) -> torch.Tensor:
    """Areas of the intersections of convex CCW quadrilaterals, pair by pair.

    The intersection polygon of two convex polygons has as vertices the corners of each that
    lie inside the other and the crossings of their edges: collect those 24 candidates, order
    the valid ones by angle about their mean (an interior point) and take the shoelace area.

    Args:
        pa, pb: (P, 4, 2) float64 corners, counter-clockwise.

    Returns:
        (P,) float64 intersection areas.
    """
    # Edges: start points and vectors, (P, 4, 2).
    ea, eb = pa.roll(-1, dims=1) - pa, pb.roll(-1, dims=1) - pb
    len_a, len_b = ea.norm(dim=-1), eb.norm(dim=-1)  # (P, 4)

    def inside(
        points: torch.Tensor, poly: torch.Tensor, edges: torch.Tensor, lengths: torch.Tensor
    ) -> torch.Tensor:
        # Signed distance of each point (P, 4) to each edge line (P, 4): >= 0 on the inner side.
        rel = points[:, :, None, :] - poly[:, None, :, :]  # (P, points, edges, 2)
        dist = _cross(edges[:, None, :, :], rel) / lengths[:, None, :].clamp(min=1e-300)
        return (dist >= -_EDGE_EPS).all(dim=-1)  # (P, points)

    a_in_b = inside(pa, pb, eb, len_b)
    b_in_a = inside(pb, pa, ea, len_a)

    # Edge i of a against edge j of b: a_i + t ea_i = b_j + u eb_j.
    r = ea[:, :, None, :]  # (P, 4, 1, 2)
    s = eb[:, None, :, :]  # (P, 1, 4, 2)
    q = pb[:, None, :, :] - pa[:, :, None, :]  # (P, 4, 4, 2)
    denom = _cross(r, s)  # (P, 4, 4)
    parallel = denom.abs() <= 1e-12 * (len_a[:, :, None] * len_b[:, None, :]).clamp(min=1e-300)
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = _cross(q, s) / safe
    u = _cross(q, r) / safe
    # Tolerances as distances along each edge (the same _EDGE_EPS metres).
    tol_t = _EDGE_EPS / len_a[:, :, None].clamp(min=1e-300)
    tol_u = _EDGE_EPS / len_b[:, None, :].clamp(min=1e-300)
    crossing = ~parallel & (t >= -tol_t) & (t <= 1 + tol_t) & (u >= -tol_u) & (u <= 1 + tol_u)
    cross_pts = pa[:, :, None, :] + t[..., None] * r  # (P, 4, 4, 2)

    pts = torch.cat([pa, pb, cross_pts.reshape(-1, 16, 2)], dim=1)  # (P, 24, 2)
    valid = torch.cat([a_in_b, b_in_a, crossing.reshape(-1, 16)], dim=1)  # (P, 24)
    count = valid.sum(dim=1)  # (P,)
    w = valid.to(pts.dtype)
    centre = (pts * w[..., None]).sum(dim=1) / count.clamp(min=1)[:, None].to(pts.dtype)
    rel = pts - centre[:, None, :]
    angle = torch.atan2(rel[..., 1], rel[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid ones last
    order = angle.argsort(dim=1)
    # The area is taken relative to a corner of a (an exact input value, unlike the mean):
    # small numbers for precision, and exact results where the corners are exact.
    rel = (pts - pa[:, :1, :]).gather(1, order[..., None].expand(-1, -1, 2))
    valid = valid.gather(1, order)
    # Invalid slots repeat the first point, so the closing edge runs back to it.
    rel = torch.where(valid[..., None], rel, rel[:, :1, :])
    area = _cross(rel, rel.roll(-1, dims=1)).sum(dim=1) / 2
    return torch.where(count >= 3, area.clamp(min=0), torch.zeros_like(area))


@numba.njit(cache=True, nogil=True)
def box_hull_nb(box, out):  # pragma: no cover
    """``axis_aligned_hull`` of one BEV box (5,) float64 into ``out`` (4,), for numba callers."""
    c, s = abs(math.cos(box[4])), abs(math.sin(box[4]))
    half_x = (c * box[2] + s * box[3]) / 2
    half_y = (s * box[2] + c * box[3]) / 2
    out[0] = box[0] - half_x
    out[1] = box[1] - half_y
    out[2] = box[0] + half_x
    out[3] = box[1] + half_y


@numba.njit(cache=True, nogil=True)
def box_corners_nb(box, out):  # pragma: no cover
    """``corners`` of one BEV box (5,) float64 into ``out`` (4, 2), for numba callers."""
    c, s = math.cos(box[4]), math.sin(box[4])
    for k in range(4):
        lx = _UNIT[k, 0] * box[2]
        ly = _UNIT[k, 1] * box[3]
        out[k, 0] = box[0] + c * lx - s * ly
        out[k, 1] = box[1] + s * lx + c * ly


@numba.njit(cache=True, nogil=True)
def convex_intersection_area_nb(pa, pb):  # pragma: no cover
    """``_convex_intersection_area`` of one pair of (4, 2) CCW quadrilaterals, in numba.

    The same candidates, tolerances, ordering and shoelace sum, one pair at a time (for the
    few pairs an NMS has to compute, where torch's per-call overhead is most of the cost).
    """
    ea = np.empty((4, 2))
    eb = np.empty((4, 2))
    len_a = np.empty(4)
    len_b = np.empty(4)
    for k in range(4):
        n = (k + 1) % 4
        ea[k, 0] = pa[n, 0] - pa[k, 0]
        ea[k, 1] = pa[n, 1] - pa[k, 1]
        eb[k, 0] = pb[n, 0] - pb[k, 0]
        eb[k, 1] = pb[n, 1] - pb[k, 1]
        len_a[k] = math.sqrt(ea[k, 0] * ea[k, 0] + ea[k, 1] * ea[k, 1])
        len_b[k] = math.sqrt(eb[k, 0] * eb[k, 0] + eb[k, 1] * eb[k, 1])
    pts = np.empty((24, 2))
    valid = np.zeros(24, np.bool_)
    for k in range(4):
        pts[k] = pa[k]
        pts[4 + k] = pb[k]
        a_in, b_in = True, True
        for e in range(4):
            da = (eb[e, 0] * (pa[k, 1] - pb[e, 1]) - eb[e, 1] * (pa[k, 0] - pb[e, 0])) / max(
                len_b[e], 1e-300
            )
            db = (ea[e, 0] * (pb[k, 1] - pa[e, 1]) - ea[e, 1] * (pb[k, 0] - pa[e, 0])) / max(
                len_a[e], 1e-300
            )
            a_in = a_in and da >= -_EDGE_EPS
            b_in = b_in and db >= -_EDGE_EPS
        valid[k] = a_in
        valid[4 + k] = b_in
    for i in range(4):
        for j in range(4):
            slot = 8 + 4 * i + j
            rx, ry = ea[i, 0], ea[i, 1]
            sx, sy = eb[j, 0], eb[j, 1]
            qx, qy = pb[j, 0] - pa[i, 0], pb[j, 1] - pa[i, 1]
            denom = rx * sy - ry * sx
            parallel = abs(denom) <= 1e-12 * max(len_a[i] * len_b[j], 1e-300)
            safe = 1.0 if parallel else denom
            t = (qx * sy - qy * sx) / safe
            u = (qx * ry - qy * rx) / safe
            tol_t = _EDGE_EPS / max(len_a[i], 1e-300)
            tol_u = _EDGE_EPS / max(len_b[j], 1e-300)
            pts[slot, 0] = pa[i, 0] + t * rx
            pts[slot, 1] = pa[i, 1] + t * ry
            valid[slot] = (
                not parallel and t >= -tol_t and t <= 1 + tol_t and u >= -tol_u and u <= 1 + tol_u
            )
    count = 0
    cx, cy = 0.0, 0.0
    for k in range(24):
        if valid[k]:
            count += 1
            cx += pts[k, 0]
            cy += pts[k, 1]
    if count < 3:
        return 0.0
    cx /= count
    cy /= count
    angle = np.empty(24)
    for k in range(24):
        angle[k] = math.atan2(pts[k, 1] - cy, pts[k, 0] - cx) if valid[k] else 10.0
    order = np.argsort(angle, kind='mergesort')
    # Relative to a corner of a, invalid slots (sorted last) repeating the first point.
    x0, y0 = pts[order[0], 0] - pa[0, 0], pts[order[0], 1] - pa[0, 1]
    area = 0.0
    px, py = x0, y0
    for k in range(1, 25):
        if k < 24 and valid[order[k]]:
            nx, ny = pts[order[k], 0] - pa[0, 0], pts[order[k], 1] - pa[0, 1]
        else:
            nx, ny = x0, y0
        area += px * ny - py * nx
        px, py = nx, ny
    return max(area / 2, 0.0)


def rotated_intersection_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact intersection areas of BEV boxes pair by pair: (P, 5), (P, 5) -> (P,) float64 m^2."""
    _check(a, 5, 'rotated_intersection_pairs a')
    _check(b, 5, 'rotated_intersection_pairs b')
    if a.shape[0] != b.shape[0]:
        raise DataError(f'rotated_intersection_pairs: {a.shape[0]} boxes against {b.shape[0]}')
    a, b = a.to(torch.float64), b.to(torch.float64)
    out = torch.zeros(a.shape[0], dtype=torch.float64, device=a.device)
    if a.shape[0] == 0:
        return out
    # Only pairs whose hulls overlap can intersect; the others stay 0.
    ha, hb = axis_aligned_hull(a), axis_aligned_hull(b)
    overlap = (
        (torch.minimum(ha[:, 2:], hb[:, 2:]) - torch.maximum(ha[:, :2], hb[:, :2])) > 0
    ).all(dim=1)
    idx = overlap.nonzero().squeeze(1)
    for start in range(0, idx.numel(), _PAIR_CHUNK):
        part = idx[start : start + _PAIR_CHUNK]
        out[part] = _convex_intersection_area(corners(a[part]), corners(b[part]))
    return out


def rotated_iou_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of BEV boxes pair by pair: (P, 5), (P, 5) -> (P,) float64."""
    inter = rotated_intersection_pairs(a, b)
    a, b = a.to(torch.float64), b.to(torch.float64)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-300), torch.zeros_like(inter))


def rotated_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU of BEV boxes by exact polygon intersection, in float64.

    Float64 because the KITTI metric matches on IoU strictly above 0.7 / 0.5, and float32
    rounding flips matches right at those thresholds.

    Args:
        a: (N, 5) [x, y, length, width, yaw].
        b: (M, 5) [x, y, length, width, yaw].

    Returns:
        (N, M) float64 IoU in [0, 1].
    """
    _check(a, 5, 'rotated_iou a')
    _check(b, 5, 'rotated_iou b')
    n, m = a.shape[0], b.shape[0]
    out = torch.zeros((n, m), dtype=torch.float64, device=a.device)
    if n == 0 or m == 0:
        return out
    a, b = a.to(torch.float64), b.to(torch.float64)
    # Pairs with overlapping hulls only: in a scene most pairs are far apart.
    hull_iou = box_iou(axis_aligned_hull(a), axis_aligned_hull(b))
    ia, ib = (hull_iou > 0).nonzero(as_tuple=True)
    if ia.numel():
        out[ia, ib] = rotated_iou_pairs(a[ia], b[ib])
    return out


def _greedy_nms(iou: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy suppression on a precomputed (N, N) IoU: kept indices by decreasing score."""
    order = torch.argsort(scores, descending=True, stable=True).cpu().numpy()
    above = (iou > iou_threshold).cpu().numpy()[np.ix_(order, order)]  # in score order
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    # The loop runs over kept candidates (at most a few hundred boxes), not points or cells.
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= above[i]
    return torch.as_tensor(np.array(keep, dtype=np.int64), device=scores.device)


def _nms_args(
    boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None, cols: int, name: str
) -> None:
    _check(boxes, cols, name)
    if scores.dim() != 1 or scores.shape[0] != boxes.shape[0]:
        raise DataError(f'{name}: scores must be ({boxes.shape[0]},), got {tuple(scores.shape)}')
    if labels is not None and (labels.dim() != 1 or labels.shape[0] != boxes.shape[0]):
        raise DataError(f'{name}: labels must be ({boxes.shape[0]},), got {tuple(labels.shape)}')


def _same_label(iou: torch.Tensor, labels: torch.Tensor | None) -> torch.Tensor:
    if labels is None:
        return iou
    return torch.where(labels[:, None] == labels[None, :], iou, torch.zeros_like(iou))


def _nms(
    pairwise_iou: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    labels: torch.Tensor | None,
) -> torch.Tensor:
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    iou = _same_label(pairwise_iou(boxes, boxes), labels)
    return _greedy_nms(iou, scores, iou_threshold)


def nms(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    labels: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy NMS of axis-aligned boxes: a box is dropped if its IoU with a kept,
    higher-scoring box exceeds ``iou_threshold``.

    Args:
        boxes: (N, 4) [x1, y1, x2, y2].
        scores: (N,).
        iou_threshold: IoU above which the lower-scoring box is suppressed.
        labels: (N,) optional class index; boxes of different classes never suppress each other.

    Returns:
        (K,) int64 indices of kept boxes, by decreasing score.
    """
    _nms_args(boxes, scores, labels, 4, 'nms')
    return _nms(box_iou, boxes, scores, iou_threshold, labels)


def nms_rotated(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    labels: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy NMS of BEV boxes (N, 5) [x, y, length, width, yaw] on their exact rotated IoU;
    the other arguments and the result as in :func:`nms`."""
    _nms_args(boxes, scores, labels, 5, 'nms_rotated')
    return _nms(rotated_iou, boxes, scores, iou_threshold, labels)


# ---------------------------------------------------------------------------------------------
# Box encodings relative to an axis-aligned proposal (xp, yp, wp, hp; dp = its diagonal).


def _proposal_frame(proposals: torch.Tensor, name: str) -> tuple[torch.Tensor, ...]:
    _check(proposals, 4, name)
    xp = (proposals[:, 0] + proposals[:, 2]) / 2
    yp = (proposals[:, 1] + proposals[:, 3]) / 2
    dp = torch.hypot(proposals[:, 2] - proposals[:, 0], proposals[:, 3] - proposals[:, 1])
    return xp, yp, dp


def _weights(weights: Sequence[float] | None, like: torch.Tensor, cols: int) -> torch.Tensor:
    if weights is None:
        return torch.ones(cols, dtype=like.dtype, device=like.device)
    if len(weights) != cols:
        raise DataError(f'box code weights: expected {cols} values, got {len(weights)}')
    return torch.tensor(list(weights), dtype=like.dtype, device=like.device)


def _pair_check(boxes: torch.Tensor, proposals: torch.Tensor, cols: int, name: str) -> None:
    _check(boxes, cols, name)
    if boxes.shape[0] != proposals.shape[0]:
        raise DataError(f'{name}: {boxes.shape[0]} rows against {proposals.shape[0]} proposals')


def fold_yaw(yaw: torch.Tensor) -> torch.Tensor:
    """Yaw modulo pi into [-pi/2, pi/2): the heading a 2-yaw encoding can recover."""
    return torch.remainder(yaw + math.pi / 2, math.pi) - math.pi / 2


def wrap_yaw(yaw: torch.Tensor) -> torch.Tensor:
    """Yaw modulo 2 pi into [-pi, pi)."""
    return torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi


def encode_b1(
    boxes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """B1 codes: [(x - xp) / dp, (y - yp) / dp, log(l / dp), log(w / dp), sin 2yaw, cos 2yaw].

    Args:
        boxes: (N, 5) [x, y, length, width, yaw].
        proposals: (N, 4) [x1, y1, x2, y2], axis-aligned.
        weights: optional (6,) factors multiplied into the codes (e.g. B1_LAB_WEIGHTS).

    Returns:
        (N, 6) in the dtype of ``boxes``.
    """
    _pair_check(boxes, proposals, 5, 'encode_b1')
    xp, yp, dp = _proposal_frame(proposals, 'encode_b1 proposals')
    yaw2 = 2 * boxes[:, 4]
    codes = torch.stack(
        [
            (boxes[:, 0] - xp) / dp,
            (boxes[:, 1] - yp) / dp,
            torch.log(boxes[:, 2] / dp),
            torch.log(boxes[:, 3] / dp),
            torch.sin(yaw2),
            torch.cos(yaw2),
        ],
        dim=1,
    )
    return codes * _weights(weights, codes, 6)


def decode_b1(
    codes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """Inverse of :func:`encode_b1`: (N, 6) -> (N, 5) boxes, yaw folded to [-pi/2, pi/2).

    The two angle terms need not be unit length (a network's output): their direction is used.
    """
    _pair_check(codes, proposals, 6, 'decode_b1')
    codes = codes / _weights(weights, codes, 6)
    xp, yp, dp = _proposal_frame(proposals, 'decode_b1 proposals')
    yaw = fold_yaw(torch.atan2(codes[:, 4], codes[:, 5]) / 2)
    return torch.stack(
        [
            xp + codes[:, 0] * dp,
            yp + codes[:, 1] * dp,
            torch.exp(codes[:, 2]) * dp,
            torch.exp(codes[:, 3]) * dp,
            yaw,
        ],
        dim=1,
    )


def encode_b2(
    boxes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """B2 codes: [(x - xp) / dp, (y - yp) / dp, log(l / dp), log(w / dp), yaw].

    Args:
        boxes: (N, 5) [x, y, length, width, yaw]; yaw is wrapped to [-pi, pi).
        proposals: (N, 4) [x1, y1, x2, y2], axis-aligned.
        weights: optional (5,) factors multiplied into the codes.

    Returns:
        (N, 5) in the dtype of ``boxes``.
    """
    _pair_check(boxes, proposals, 5, 'encode_b2')
    xp, yp, dp = _proposal_frame(proposals, 'encode_b2 proposals')
    codes = torch.stack(
        [
            (boxes[:, 0] - xp) / dp,
            (boxes[:, 1] - yp) / dp,
            torch.log(boxes[:, 2] / dp),
            torch.log(boxes[:, 3] / dp),
            wrap_yaw(boxes[:, 4]),
        ],
        dim=1,
    )
    return codes * _weights(weights, codes, 5)


def decode_b2(
    codes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """Inverse of :func:`encode_b2`: (N, 5) codes -> (N, 5) boxes (yaw as coded)."""
    _pair_check(codes, proposals, 5, 'decode_b2')
    codes = codes / _weights(weights, codes, 5)
    xp, yp, dp = _proposal_frame(proposals, 'decode_b2 proposals')
    return torch.stack(
        [
            xp + codes[:, 0] * dp,
            yp + codes[:, 1] * dp,
            torch.exp(codes[:, 2]) * dp,
            torch.exp(codes[:, 3]) * dp,
            codes[:, 4],
        ],
        dim=1,
    )


def encode_b3(
    boxes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """B3 codes (R2CNN style): the end points of one side along the length, plus the width.

    Of the two sides along the length, the one with the box on its left when walked from
    the first end point to the second, the end points ordered by x, then y:
    ``[(x1 - xp) / dp, (y1 - yp) / dp, (x2 - xp) / dp, (y2 - yp) / dp, log(w / dp)]``.

    Args:
        boxes: (N, 5) [x, y, length, width, yaw].
        proposals, weights: as for :func:`encode_b2`.

    Returns:
        (N, 5) in the dtype of ``boxes``.
    """
    _pair_check(boxes, proposals, 5, 'encode_b3')
    xp, yp, dp = _proposal_frame(proposals, 'encode_b3 proposals')
    ux, uy = torch.cos(boxes[:, 4]), torch.sin(boxes[:, 4])
    # Direction along the length pointing to +x (to +y when exactly vertical).
    sign = torch.where((ux > 0) | ((ux == 0) & (uy > 0)), 1.0, -1.0).to(boxes.dtype)
    dx, dy = sign * ux, sign * uy
    half_l, half_w = boxes[:, 2] / 2, boxes[:, 3] / 2
    # The side's middle lies half a width to the right of the centre.
    mx, my = boxes[:, 0] + half_w * dy, boxes[:, 1] - half_w * dx
    codes = torch.stack(
        [
            (mx - half_l * dx - xp) / dp,
            (my - half_l * dy - yp) / dp,
            (mx + half_l * dx - xp) / dp,
            (my + half_l * dy - yp) / dp,
            torch.log(boxes[:, 3] / dp),
        ],
        dim=1,
    )
    return codes * _weights(weights, codes, 5)


def decode_b3(
    codes: torch.Tensor, proposals: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """Inverse of :func:`encode_b3`: (N, 5) -> (N, 5) boxes, yaw folded to [-pi/2, pi/2).

    The box lies to the left of the side walked from the first to the second end point.
    """
    _pair_check(codes, proposals, 5, 'decode_b3')
    codes = codes / _weights(weights, codes, 5)
    xp, yp, dp = _proposal_frame(proposals, 'decode_b3 proposals')
    x1, y1 = xp + codes[:, 0] * dp, yp + codes[:, 1] * dp
    x2, y2 = xp + codes[:, 2] * dp, yp + codes[:, 3] * dp
    width = torch.exp(codes[:, 4]) * dp
    length = torch.hypot(x2 - x1, y2 - y1)
    safe = length.clamp(min=torch.finfo(length.dtype).tiny)
    nx, ny = -(y2 - y1) / safe, (x2 - x1) / safe  # left normal
    cx = (x1 + x2) / 2 + width / 2 * nx
    cy = (y1 + y2) / 2 + width / 2 * ny
    yaw = fold_yaw(torch.atan2(y2 - y1, x2 - x1))
    return torch.stack([cx, cy, length, width, yaw], dim=1)
