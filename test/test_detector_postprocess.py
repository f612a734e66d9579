"""Postprocess: thresholds, NMS (against box_ops' plain NMS), heights from the grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from topnet_ros.boxes import Boxes
from topnet_ros.config import GridSpec
from topnet_ros.detector import box_ops
from topnet_ros.detector.box_coder import AxisAlignedCoder, RotatedCoder
from topnet_ros.detector.postprocess import (
    Postprocessor,
    gate_heights,
    measure_heights,
    rotated_nms,
)
from topnet_ros.detector.roi_heads import RoIBatch, RoIHeadOutput

SPEC = GridSpec((0.0, 24.0), (-12.0, 12.0), 0.15)


def random_boxes(seed: int, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(n, 2, generator=g) * 8.0
    sizes = torch.rand(n, 2, generator=g) * 3.0 + 0.4
    yaw = (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi
    scores = torch.rand(n, generator=g)
    labels = torch.randint(0, 3, (n,), generator=g)
    return torch.cat([centres, sizes, yaw], dim=1).double(), scores, labels


@pytest.mark.parametrize('seed', range(6))
@pytest.mark.parametrize('threshold', [0.1, 0.3, 0.7])
def test_rotated_nms_equals_the_plain_one(seed: int, threshold: float) -> None:
    boxes, scores, labels = random_boxes(seed, 120)
    for lab in (None, labels):
        want = box_ops.nms_rotated(boxes, scores, threshold, labels=lab)
        got = rotated_nms(boxes, scores, threshold, labels=lab)
        assert got.tolist() == want.tolist()


def test_rotated_nms_keeps_crossed_boxes_that_axis_aligned_nms_drops() -> None:
    # Two thin diagonal boxes crossing at right angles: rotated IoU small, hull IoU 1.
    boxes = torch.tensor([[5.0, 0.0, 6.0, 0.5, math.pi / 4], [5.0, 0.0, 6.0, 0.5, -math.pi / 4]])
    scores = torch.tensor([0.9, 0.8])
    assert rotated_nms(boxes, scores, 0.3).tolist() == [0, 1]
    assert box_ops.nms(box_ops.axis_aligned_hull(boxes), scores, 0.3).tolist() == [0]


def output_for(probs: list[list[float]], codes: torch.Tensor) -> RoIHeadOutput:
    logits = torch.log(torch.tensor(probs))
    r = logits.shape[0]
    return RoIHeadOutput(logits, torch.zeros(r, 3, 4), codes, torch.zeros(r, 3, 2))


def post(
    thresholds: tuple[float, ...] = (0.5, 0.5, 0.5),
    nms: str = 'rotated',
    max_detections: int = 100,
) -> Postprocessor:
    return Postprocessor(
        AxisAlignedCoder(),
        RotatedCoder('B1', (10, 10, 5, 5, 5, 5)),
        thresholds,
        nms,
        0.3,
        max_detections,
        (1.5, 1.8, 1.7),
    )


def two_rois() -> RoIBatch:
    return RoIBatch(torch.tensor([[2.0, -1.0, 6.0, 1.0], [10.0, 3.0, 11.0, 4.0]]), (2,))


def test_per_class_thresholds_and_prior_heights() -> None:
    # RoI 0: Car 0.7; RoI 1: Pedestrian 0.45, Cyclist 0.35 (background takes the rest).
    probs = [[0.1, 0.7, 0.1, 0.1], [0.1, 0.1, 0.45, 0.35]]
    codes = torch.zeros(2, 3, 6)
    codes[..., 5] = 5.0  # cos 2 yaw = 1: yaw 0; box = the RoI's centre, diagonal-sized
    dets = post((0.5, 0.4, 0.3))(output_for(probs, codes), two_rois(), ground_z_m=-1.73)[0]
    assert dets.label.tolist() == [0, 1, 2]
    np.testing.assert_allclose(dets.score, [0.7, 0.45, 0.35], rtol=1e-6)
    # Prior heights standing on the ground at z = -1.73.
    np.testing.assert_allclose(dets.height, [1.5, 1.8, 1.7])
    np.testing.assert_allclose(dets.z, [-1.73 + 0.75, -1.73 + 0.9, -1.73 + 0.85])
    # Centre of the RoI, length and width its diagonal (log terms 0).
    diagonal = math.sqrt(20.0)
    np.testing.assert_allclose(
        dets.data[0, [0, 1, 3, 4]], [4.0, 0.0, diagonal, diagonal], rtol=1e-6
    )
    assert len(post((0.8, 0.8, 0.8))(output_for(probs, codes), two_rois())[0]) == 0


def test_nms_is_per_class_and_max_detections_caps() -> None:
    rois = RoIBatch(torch.tensor([[2.0, -1.0, 6.0, 1.0]] * 3), (3,))
    probs = [[0.05, 0.9, 0.03, 0.02], [0.05, 0.8, 0.1, 0.05], [0.3, 0.03, 0.65, 0.02]]
    codes = torch.zeros(3, 3, 6)
    codes[..., 5] = 5.0
    out = output_for(probs, codes)
    # RoIs 0 and 1 decode to the same Car: one survives; RoI 2, a Pedestrian at the same
    # place, is kept (classes do not suppress each other).
    dets = post()(out, rois)[0]
    assert dets.label.tolist() == [0, 1]
    dets = post(nms='axis_aligned')(out, rois)[0]
    assert dets.label.tolist() == [0, 1]
    assert len(post(max_detections=1)(out, rois)[0]) == 1


def car_grid() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z_min = np.full(SPEC.shape, np.nan, np.float32)
    z_max = np.full(SPEC.shape, np.nan, np.float32)
    occupied = np.zeros(SPEC.shape, bool)
    # Cells of x in [8.1, 11.1), y in [-0.9, 0.9): a car from z = -1.6 to z = -0.2.
    rows, cols = slice(54, 74), slice(74, 86)
    z_min[rows, cols], z_max[rows, cols], occupied[rows, cols] = -1.6, -0.2, True
    z_max[60, 80] = 0.1  # its highest point
    # A tree beside it, outside the box.
    z_min[54:60, 90:95], z_max[54:60, 90:95], occupied[54:60, 90:95] = -1.7, 3.0, True
    return z_min, z_max, occupied


def test_heights_from_the_z_layers_inside_the_box() -> None:
    z_min, z_max, occupied = car_grid()
    dets = Boxes(np.array([[9.6, 0.0, 0.0, 3.2, 2.0, 1.0, 0.0]]), np.array([0]), np.array([0.9]))
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56,), None, -1.73)[0]
    # Without a ground plane the lowest point (-1.6) is the bottom; top: 0.1.
    assert out.height[0] == pytest.approx(0.1 + 1.6)
    assert out.z[0] == pytest.approx(-1.6 + (0.1 + 1.6) / 2)
    np.testing.assert_array_equal(out.data[:, [0, 1, 3, 4, 6]], dets.data[:, [0, 1, 3, 4, 6]])


def test_heights_stand_on_the_fitted_plane() -> None:
    z_min, z_max, occupied = car_grid()
    dets = Boxes(np.array([[9.6, 0.0, 0.0, 3.2, 2.0, 1.0, 0.0]]), np.array([0]), np.array([0.9]))
    # Ground removed: plane z = -1.9 + 0.01 x is at -1.804 at x = 9.6, below the lowest
    # point left (-1.6), so the box reaches down to it.
    plane = (0.01, 0.0, -1.0, -1.9)
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56,), plane, -1.73)[0]
    assert out.height[0] == pytest.approx(0.1 + 1.804)
    assert out.z[0] == pytest.approx(-1.804 + (0.1 + 1.804) / 2)
    # A plane above the lowest point does not lift the bottom.
    plane = (0.01, 0.0, -1.0, -1.5)
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56,), plane, -1.73)[0]
    assert out.height[0] == pytest.approx(0.1 + 1.6)
    # A box without points stands on the plane: at x = 20 it is at -1.3.
    empty = Boxes(np.array([[20.0, -8.0, 0.0, 0.8, 0.6, 1.0, 0.3]]), np.array([0]))
    out = measure_heights(empty, SPEC, z_min, z_max, occupied, (1.56,), plane, -1.73)[0]
    assert out.z[0] == pytest.approx(-1.3 + 0.78)


def test_rotated_box_takes_only_the_cells_inside_it() -> None:
    z_min, z_max, occupied = car_grid()
    # Rotated by 90 degrees, 3.3 m long, the box covers y in [-1.65, 1.65], x in [8.6, 10.6]:
    # the tree cells with centres y = 1.575, x >= 8.625 are inside. 3.0 m long, it stops at
    # y = 1.5 and the tree is out.
    yaw = math.pi / 2
    dets = Boxes(np.array([[9.6, 0.0, 0.0, 3.3, 2.0, 1.0, yaw]]), np.array([0]), np.array([0.9]))
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56,), None, -1.73)[0]
    assert out.height[0] == pytest.approx(3.0 + 1.7)
    narrow = Boxes(np.array([[9.6, 0.0, 0.0, 3.0, 2.0, 1.0, yaw]]), np.array([0]), np.array([0.9]))
    out = measure_heights(narrow, SPEC, z_min, z_max, occupied, (1.56,), None, -1.73)[0]
    assert out.height[0] == pytest.approx(0.1 + 1.6)


def test_box_without_points_keeps_its_prior() -> None:
    z_min, z_max, occupied = car_grid()
    dets = Boxes(
        np.array([[20.0, -8.0, 0.0, 0.8, 0.6, 1.0, 0.3], [9.6, 0.0, 0.0, 3.2, 2.0, 1.0, 0.0]]),
        np.array([1, 0]),
        np.array([0.5, 0.9]),
    )
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56, 1.76), None, -1.73)[0]
    assert out.height[0] == pytest.approx(1.76) and out.z[0] == pytest.approx(-1.73 + 0.88)
    assert out.height[1] == pytest.approx(1.7)
    assert len(measure_heights(Boxes.empty(), SPEC, z_min, z_max, occupied, (1.56,))[0]) == 0


def test_a_beam_or_two_is_not_an_extent() -> None:
    z_min, z_max, occupied = car_grid()
    # A far pedestrian hit by one beam: points at z -0.6 .. -0.3, 0.3 m < half its 1.76 m prior.
    z_min[150, 40], z_max[150, 40], occupied[150, 40] = -0.6, -0.3, True
    centre_x, centre_y = 150.5 * 0.15, -12 + 40.5 * 0.15
    dets = Boxes(np.array([[centre_x, centre_y, 0.0, 0.8, 0.6, 1.0, 0.0]]), np.array([1]))
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56, 1.76), None, -1.73)[0]
    assert out.height[0] == pytest.approx(1.76) and out.z[0] == pytest.approx(-1.73 + 0.88)
    # Hit from -1.2 to -0.3 m (more than half the prior): its own extent.
    z_min[150, 40] = -1.2
    out = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56, 1.76), None, -1.73)[0]
    assert out.height[0] == pytest.approx(0.9) and out.z[0] == pytest.approx(-0.75)


def test_implausible_heights_are_dropped_cars_have_no_limits() -> None:
    # Classes Car, Pedestrian, Cyclist: no limits, then 0.9 m .. 2.2 m for the two others.
    spans, limits = (0.0, 0.9, 0.9), (0.0, 2.2, 2.2)
    z_min = np.full(SPEC.shape, np.nan, np.float32)
    z_max = np.full(SPEC.shape, np.nan, np.float32)
    occupied = np.zeros(SPEC.shape, bool)
    cells = {  # (row, col): (z_min, z_max), ground at -1.73
        (67, 80): (-1.73, -0.03),  # a person: 1.7 m (x 10.05, y 0.075)
        (100, 40): (-1.73, 1.17),  # a sign post: 2.9 m (x 15.075, y -5.925)
        (40, 120): (-1.73, 0.57),  # 2.3 m, just above the limit (x 6.075, y 6.075)
        (20, 20): (-1.75, -1.68),  # road: 7 cm (x 3.075, y -8.925)
    }
    for (r, c), (lo, hi) in cells.items():
        z_min[r, c], z_max[r, c], occupied[r, c] = lo, hi, True
    bev = [
        [10.05, 0.075],
        [15.075, -5.925],
        [15.075, -5.925],
        [6.075, 6.075],
        [20.0, 8.0],
        [3.075, -8.925],
        [3.075, -8.925],
    ]
    data = np.array([[x, y, 0.0, 0.8, 0.6, 1.0, 0.0] for x, y in bev])
    # Pedestrian on the person, pedestrian and car on the post, cyclist, pedestrian on no
    # point, pedestrian and car on the road.
    labels = np.array([1, 1, 0, 2, 1, 1, 0])
    dets = Boxes(data, labels, np.linspace(0.9, 0.3, 7))
    heights, span = measure_heights(dets, SPEC, z_min, z_max, occupied, (1.56, 1.76, 1.74))
    np.testing.assert_allclose(span, [1.7, 2.9, 2.9, 2.3, np.nan, 0.07, 0.07], atol=1e-5)
    # The empty box and the 7 cm ones keep their class prior as height (too few points).
    np.testing.assert_allclose(heights.height, [1.7, 2.9, 2.9, 2.3, 1.76, 1.76, 1.56], atol=1e-5)
    kept = gate_heights(heights, span, spans, limits)
    # Left: the person, the car on the post, the car on the road (cars have no limits).
    np.testing.assert_array_equal(kept.label, [1, 0, 0])
    np.testing.assert_array_equal(kept.data, heights.data[[0, 2, 6]])
    np.testing.assert_allclose(kept.score, dets.score[[0, 2, 6]])
    # Only the maximum, only the minimum, no limits, no boxes.
    assert len(gate_heights(heights, span, (0.0,) * 3, limits)) == 5
    assert len(gate_heights(heights, span, spans, (0.0,) * 3)) == 5
    assert gate_heights(heights, span, (0.0,) * 3, (0.0,) * 3) is heights
    assert len(gate_heights(Boxes.empty(), np.zeros(0), spans, limits)) == 0
    # An unknown label (-1) has no limits.
    unknown = Boxes(heights.data[[1, 4]], np.array([-1, -1]), np.array([0.9, 0.8]))
    assert len(gate_heights(unknown, span[[1, 4]], spans, limits)) == 2


@pytest.mark.parametrize('counts', [False, True])
def test_point_spans_equal_a_plain_search_over_every_cell(counts: bool) -> None:
    # Random heights in random cells and random boxes (some across the border): each box's
    # span is the highest z_max minus the lowest z_min of the occupied cells whose centre
    # lies inside it, found here by testing every cell of the grid.
    rng = np.random.default_rng(5)
    rows, cols = SPEC.shape
    occupied = rng.random(SPEC.shape) < 0.2
    z_min = rng.uniform(-2.0, 0.0, SPEC.shape).astype(np.float32)
    z_max = (z_min + rng.uniform(0.0, 2.5, SPEC.shape)).astype(np.float32)
    n = 60
    data = np.column_stack(
        [
            rng.uniform(-1.0, 25.0, n),
            rng.uniform(-13.0, 13.0, n),
            np.zeros(n),
            rng.uniform(0.4, 5.0, n),
            rng.uniform(0.4, 2.5, n),
            np.ones(n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )
    dets = Boxes(data, np.zeros(n, dtype=np.int64), rng.random(n))
    layer = rng.integers(1, 5, SPEC.shape) * occupied if counts else occupied
    span = measure_heights(dets, SPEC, z_min, z_max, layer, (1.56,), None, -1.73)[1]
    ii, jj = np.nonzero(occupied)
    cx = SPEC.x_range[0] + (ii + 0.5) * SPEC.cell_size
    cy = SPEC.y_range[0] + (jj + 0.5) * SPEC.cell_size
    seen = 0
    for k in range(n):
        x, y, _, length, width, _, yaw = data[k]
        along = np.cos(yaw) * (cx - x) + np.sin(yaw) * (cy - y)
        across = -np.sin(yaw) * (cx - x) + np.cos(yaw) * (cy - y)
        inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
        if not inside.any():
            assert np.isnan(span[k])
            continue
        seen += 1
        want = float(z_max[ii[inside], jj[inside]].max()) - float(
            z_min[ii[inside], jj[inside]].min()
        )
        assert span[k] == pytest.approx(want, abs=1e-12)
    assert seen > n // 2
