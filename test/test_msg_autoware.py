"""msg_adapters.autoware: Boxes -> autoware_perception_msgs/DetectedObjects, both families."""

from __future__ import annotations

import math

import numpy as np
import pytest

from msg_adapters import MessageError, RclpyFamily, RosbagsFamily, make_header, stamp_to_ns
from msg_adapters.autoware import (
    BICYCLE,
    BOUNDING_BOX,
    CAR,
    DETECTED_OBJECTS,
    PEDESTRIAN,
    SIGN_UNKNOWN,
    UNAVAILABLE,
    UNKNOWN,
    to_detected_objects,
)
from msg_adapters.detections import quaternion_to_yaw
from msg_adapters.families import as_array
from topnet_ros.boxes import Boxes

CLASSES = ('Car', 'Pedestrian', 'Cyclist', 'Tram')


@pytest.fixture(params=['rosbags', pytest.param('rclpy', marks=pytest.mark.ros)])
def family(request: pytest.FixtureRequest) -> RosbagsFamily | RclpyFamily:
    if request.param == 'rclpy':
        pytest.importorskip('rclpy')
        pytest.importorskip('autoware_perception_msgs.msg')
        return RclpyFamily()
    pytest.importorskip('rosbags')
    from msg_adapters.typestore import jazzy_typestore

    return RosbagsFamily(jazzy_typestore())


def four_boxes() -> Boxes:
    data = np.array(
        [
            [10.0, 2.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2],
            [5.5, -3.25, -0.8, 0.8, 0.6, 1.8, -2.5],
            [20.0, 0.5, -0.9, 1.8, 0.6, 1.7, 0.3],
            [30.0, 4.0, -0.2, 15.0, 2.6, 3.2, 0.0],
        ]
    )
    return Boxes(data, np.array([0, 1, 2, 3]), np.array([0.9, 0.625, 0.5, 0.4], np.float32))


def test_detected_objects_as_lidar_centerpoint_lays_them_out(family) -> None:
    boxes = four_boxes()
    header = make_header(family, 1_600_000_000_500_000_000, 'velo_link')
    msg = to_detected_objects(boxes, CLASSES, header, family)
    assert type(msg).__name__.endswith('DetectedObjects')
    assert msg.header.frame_id == 'velo_link'
    assert stamp_to_ns(msg.header) == 1_600_000_000_500_000_000
    assert len(msg.objects) == 4
    labels = [CAR, PEDESTRIAN, BICYCLE, UNKNOWN]
    for obj, box, score, label in zip(msg.objects, boxes.data, boxes.score, labels):
        assert obj.existence_probability == pytest.approx(float(score))
        assert [c.label for c in obj.classification] == [label]
        assert obj.classification[0].probability == pytest.approx(float(score))
        pose = obj.kinematics.pose_with_covariance.pose
        assert (pose.position.x, pose.position.y, pose.position.z) == tuple(box[:3])
        q = pose.orientation
        assert quaternion_to_yaw(q.x, q.y, q.z, q.w) == pytest.approx(box[6])
        want = SIGN_UNKNOWN if label == CAR else UNAVAILABLE
        assert obj.kinematics.orientation_availability == want
        assert not obj.kinematics.has_twist and not obj.kinematics.has_position_covariance
        assert np.all(as_array(obj.kinematics.pose_with_covariance.covariance, np.float64) == 0)
        assert obj.shape.type == BOUNDING_BOX
        d = obj.shape.dimensions
        assert (d.x, d.y, d.z) == tuple(box[3:6])


def test_no_boxes_is_an_empty_message(family) -> None:
    empty = Boxes(np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.float32))
    msg = to_detected_objects(empty, CLASSES, make_header(family, 5, 'velo'), family)
    assert len(msg.objects) == 0 and msg.header.frame_id == 'velo'


def test_a_label_outside_the_classes_raises(family) -> None:
    boxes = four_boxes()
    with pytest.raises(MessageError):
        to_detected_objects(boxes, CLASSES[:2], make_header(family, 5, 'velo'), family)


def test_rosbags_serialises_what_rclpy_reads() -> None:
    pytest.importorskip('rosbags')
    aw = pytest.importorskip('autoware_perception_msgs.msg')
    from rclpy.serialization import deserialize_message

    from msg_adapters.typestore import jazzy_typestore

    store = jazzy_typestore()
    family = RosbagsFamily(store)
    msg = to_detected_objects(four_boxes(), CLASSES, make_header(family, 7, 'velo'), family)
    raw = store.serialize_cdr(msg, DETECTED_OBJECTS)
    back = deserialize_message(bytes(raw), aw.DetectedObjects)
    assert [o.classification[0].label for o in back.objects] == [CAR, PEDESTRIAN, BICYCLE, 0]
    assert back.objects[0].shape.dimensions.x == 4.0
