"""Flip and rotation move points and boxes together, exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topnet_ros.boxes import Boxes, wrap_angle
from topnet_ros.data.augment import Augmentation


def test_flip_mirrors_y_and_yaw() -> None:
    points = np.array([[10.0, 2.0, -1.0, 0.5]], np.float32)
    boxes = Boxes(np.array([[10.0, 2.0, -1.0, 4.0, 1.8, 1.5, 0.3]]), label=np.array([0]))
    aug = Augmentation(flip=True, angle_rad=0.0)
    np.testing.assert_allclose(aug.apply_points(points), [[10.0, -2.0, -1.0, 0.5]])
    out = aug.apply_boxes(boxes)
    np.testing.assert_allclose(out.data, [[10.0, -2.0, -1.0, 4.0, 1.8, 1.5, -0.3]])
    assert out.label.tolist() == [0]


def test_rotation_by_90_degrees_about_the_sensor() -> None:
    aug = Augmentation(flip=False, angle_rad=math.pi / 2)
    points = np.array([[10.0, 0.0, 0.0, 1.0]], np.float32)
    np.testing.assert_allclose(aug.apply_points(points), [[0.0, 10.0, 0.0, 1.0]], atol=1e-5)
    boxes = Boxes(np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]))
    np.testing.assert_allclose(
        aug.apply_boxes(boxes).data, [[0.0, 10.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]], atol=1e-12
    )


def test_points_inside_a_box_stay_inside_after_augmentation() -> None:
    rng = np.random.default_rng(3)
    box = np.array([20.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.7])
    # Points in the box's own frame, then placed into the sensor frame.
    local = rng.uniform(-0.5, 0.5, (200, 2)) * box[3:5]
    c, s = math.cos(box[6]), math.sin(box[6])
    xy = local @ np.array([[c, s], [-s, c]]) + box[:2]
    points = np.c_[xy, np.zeros((200, 2))].astype(np.float32)
    for _ in range(5):
        aug = Augmentation.draw(rng)
        p = aug.apply_points(points).astype(np.float64)
        b = aug.apply_boxes(Boxes(box[None])).data[0]
        c, s = math.cos(b[6]), math.sin(b[6])
        d = p[:, :2] - b[:2]
        along, across = d @ [c, s], d @ [-s, c]
        assert np.all(np.abs(along) <= b[3] / 2 + 1e-4)
        assert np.all(np.abs(across) <= b[4] / 2 + 1e-4)


def test_inputs_are_not_modified_and_draw_is_bounded() -> None:
    rng = np.random.default_rng(0)
    points = np.ones((4, 4), np.float32)
    boxes = Boxes(np.ones((1, 7)))
    angles = []
    for _ in range(200):
        aug = Augmentation.draw(rng, max_angle_deg=15.0)
        aug.apply_points(points)
        aug.apply_boxes(boxes)
        angles.append(aug.angle_rad)
    assert np.all(points == 1) and np.all(boxes.data == 1)
    assert max(np.abs(angles)) <= math.radians(15.0)
    assert max(angles) > math.radians(10) and min(angles) < -math.radians(10)


@pytest.mark.parametrize('angle', [-7.0, -math.pi, 0.0, 3.5, math.pi])
def test_wrap_angle(angle: float) -> None:
    wrapped = float(wrap_angle(angle))
    assert -math.pi <= wrapped < math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-12)
    assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-12)
