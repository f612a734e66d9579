"""Every adapter message through CDR: rosbags round trips, and rclpy and rosbags agreeing byte
for byte and reading each other's bytes (two independent implementations of the wire format)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from msg_adapters import RclpyFamily, RosbagsFamily, make_header
from msg_adapters.detections import (
    from_detection3d_array,
    to_detection3d_array,
    to_label_info,
    to_marker_array,
)
from msg_adapters.families import MessageFamily, to_plain, typename_of
from msg_adapters.grid import (
    grid_map_to_layers,
    occupancy_grid_to_array,
    to_grid_map,
    to_occupancy_grids,
)
from msg_adapters.pointcloud2 import from_xyzi, to_xyzi
from topnet_ros.boxes import Boxes
from topnet_ros.config import GridSpec

rosbags = pytest.importorskip('rosbags')

CLASSES = ('Car', 'Pedestrian', 'Cyclist')
SPEC = GridSpec(x_range=(0.0, 1.2), y_range=(-0.4, 0.4), cell_size=0.2)  # 6 x 4
STAMP_NS = 1_700_000_123_000_000_456


def cloud_points() -> np.ndarray:
    rng = np.random.default_rng(7)
    points = rng.uniform(-40, 40, size=(50, 4)).astype(np.float32)
    points[:, 3] = rng.uniform(0, 1, size=50)
    return points


def grid_inputs() -> tuple[dict[str, np.ndarray], np.ndarray]:
    i, j = np.meshgrid(np.arange(6), np.arange(4), indexing='ij')
    layers = {'density': (i + 0.1 * j).astype(np.float32), 'max_z': (0.3 * j - i).astype('f4')}
    observed = (i + j) % 3 != 0
    return layers, observed


def boxes() -> Boxes:
    data = np.array(
        [[8.0, 1.0, -1.0, 4.2, 1.8, 1.5, 0.4], [15.0, -4.0, -0.7, 0.9, 0.7, 1.8, -2.0]]
    )
    return Boxes(data, np.array([0, 1]), np.array([0.8, 0.45], np.float32))


def header(family: MessageFamily) -> Any:
    return make_header(family, STAMP_NS, 'velodyne')


# One builder per message type the adapters produce: same inputs, either family.
BUILDERS: dict[str, Callable[[MessageFamily], Any]] = {
    'sensor_msgs/msg/PointCloud2': lambda f: from_xyzi(cloud_points(), header(f), f),
    'nav_msgs/msg/OccupancyGrid': lambda f: to_occupancy_grids(
        *grid_inputs(), SPEC, header(f), f, scaling={'max_z': (-5.0, 1.0)}
    )['max_z'],
    'grid_map_msgs/msg/GridMap': lambda f: to_grid_map(*grid_inputs(), SPEC, header(f), f),
    'vision_msgs/msg/Detection3DArray': lambda f: to_detection3d_array(
        boxes(), CLASSES, header(f), f
    ),
    'visualization_msgs/msg/MarkerArray': lambda f: to_marker_array(
        boxes(), CLASSES, header(f), f, lifetime_s=0.5
    ),
    'vision_msgs/msg/LabelInfo': lambda f: to_label_info(CLASSES, header(f), f, threshold=0.3),
}
TYPES = list(BUILDERS)


def assert_close(a: Any, b: Any, path: str = 'msg') -> None:
    """Plain messages equal, floats up to float32 rounding (a float32 field set from a float64
    value holds the float64 until it is serialised)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for key in a:
            assert_close(a[key], b[key], f'{path}.{key}')
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            assert_close(x, y, f'{path}[{k}]')
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_allclose(a, b, rtol=1e-7, equal_nan=True, err_msg=path)
    elif isinstance(a, float):
        assert isinstance(b, float) and (
            math.isclose(a, b, rel_tol=1e-7) or (math.isnan(a) and math.isnan(b))
        ), path
    else:
        assert a == b and type(a) is type(b), path


@pytest.fixture(scope='module')
def typestore() -> Any:
    from msg_adapters.typestore import jazzy_typestore

    return jazzy_typestore()


def check_decodes(typename: str, msg: Any) -> None:
    """The adapters' readers get the inputs back from a (deserialised) message."""
    if typename == 'sensor_msgs/msg/PointCloud2':
        np.testing.assert_array_equal(to_xyzi(msg)[0], cloud_points())
    elif typename == 'nav_msgs/msg/OccupancyGrid':
        layers, observed = grid_inputs()
        expected = np.rint((layers['max_z'] + 5.0) * (100 / 6.0))
        np.testing.assert_array_equal(
            occupancy_grid_to_array(msg), np.where(observed, expected, -1)
        )
    elif typename == 'grid_map_msgs/msg/GridMap':
        layers, observed = grid_inputs()
        back = grid_map_to_layers(msg)
        for name, layer in layers.items():
            np.testing.assert_array_equal(back[name], np.where(observed, layer, np.nan))
    elif typename == 'vision_msgs/msg/Detection3DArray':
        back_boxes = from_detection3d_array(msg, CLASSES)
        np.testing.assert_allclose(back_boxes.data, boxes().data, atol=1e-12)
        np.testing.assert_array_equal(back_boxes.label, boxes().label)
    elif typename == 'visualization_msgs/msg/MarkerArray':
        assert [m.text for m in msg.markers] == ['', '', 'Car 0.80', '', 'Pedestrian 0.45']
    elif typename == 'vision_msgs/msg/LabelInfo':
        assert [c.class_name for c in msg.class_map] == list(CLASSES)
        assert msg.threshold == pytest.approx(0.3)


@pytest.mark.parametrize('typename', TYPES)
def test_rosbags_cdr_round_trip(typestore: Any, typename: str) -> None:
    msg = BUILDERS[typename](RosbagsFamily(typestore))
    assert typename_of(msg) == typename
    raw = bytes(typestore.serialize_cdr(msg, typename))
    back = typestore.deserialize_cdr(raw, typename)
    assert_close(to_plain(back), to_plain(msg))
    assert bytes(typestore.serialize_cdr(back, typename)) == raw
    check_decodes(typename, back)


@pytest.mark.parametrize('typename', TYPES)
@pytest.mark.parametrize('big_endian', [False, True])
def test_rosbags_reads_both_cdr_byte_orders(typestore, typename: str, big_endian: bool) -> None:
    msg = BUILDERS[typename](RosbagsFamily(typestore))
    raw = bytes(typestore.serialize_cdr(msg, typename, little_endian=not big_endian))
    check_decodes(typename, typestore.deserialize_cdr(raw, typename))


def bytes_rosbags_leaves_unwritten(typestore: Any, msg: Any, typename: str) -> np.ndarray:
    """Mask of the CDR bytes rosbags does not write (alignment padding, string terminators).

    rosbags serialises into a zeroed buffer; serialising into a buffer of 0xff instead shows
    which bytes it leaves to the buffer.
    """
    msgdef = typestore.get_msgdef(typename)
    size = 4 + msgdef.getsize_cdr(0, msg, typestore)
    filled = bytearray(b'\xff' * size)
    view = memoryview(filled)
    view[:4] = b'\x00\x01\x00\x00'  # CDR little-endian encapsulation header
    msgdef.serialize_cdr_le(view[4:], 0, msg, typestore)
    zeroed = bytes(typestore.serialize_cdr(msg, typename, little_endian=True))
    return np.frombuffer(bytes(filled), np.uint8) != np.frombuffer(zeroed, np.uint8)


@pytest.mark.ros
@pytest.mark.parametrize('typename', TYPES)
def test_rclpy_and_rosbags_agree_on_the_wire(typestore: Any, typename: str) -> None:
    pytest.importorskip('rclpy')
    pytest.importorskip('vision_msgs')
    pytest.importorskip('grid_map_msgs')
    from rclpy.serialization import deserialize_message, serialize_message

    rclpy_family = RclpyFamily()
    from_rosbags = BUILDERS[typename](RosbagsFamily(typestore))
    from_rclpy = BUILDERS[typename](rclpy_family)
    assert typename_of(from_rclpy) == typename
    assert_close(to_plain(from_rclpy), to_plain(from_rosbags))

    rosbags_bytes = bytes(typestore.serialize_cdr(from_rosbags, typename))
    rclpy_bytes = bytes(serialize_message(from_rclpy))
    assert len(rclpy_bytes) == len(rosbags_bytes)
    # Fast CDR (rclpy) leaves alignment padding unwritten, so those bytes hold whatever the
    # buffer held; every byte either side writes is identical.
    differ = np.frombuffer(rclpy_bytes, np.uint8) != np.frombuffer(rosbags_bytes, np.uint8)
    unwritten = bytes_rosbags_leaves_unwritten(typestore, from_rosbags, typename)
    assert not (differ & ~unwritten).any(), np.flatnonzero(differ & ~unwritten)
    # Unwritten bytes come in runs of at most 8: a string's NUL and up to 7 bytes of padding.
    edges = np.diff(np.concatenate([[0], unwritten.astype(np.int8), [0]]))
    assert (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max(initial=0) <= 8
    assert (np.frombuffer(rosbags_bytes, np.uint8)[unwritten] == 0).all()

    # Each side reads the other's bytes into the same message.
    cls = rclpy_family.message_class(typename)
    rclpy_read = deserialize_message(rosbags_bytes, cls)
    rosbags_read = typestore.deserialize_cdr(rclpy_bytes, typename)
    np.testing.assert_equal(to_plain(rclpy_read), to_plain(rosbags_read))
    np.testing.assert_equal(to_plain(rclpy_read), to_plain(deserialize_message(rclpy_bytes, cls)))
    assert bytes(typestore.serialize_cdr(rosbags_read, typename)) == rosbags_bytes
    check_decodes(typename, rclpy_read)
    check_decodes(typename, rosbags_read)


@pytest.mark.ros
def test_rclpy_reads_a_big_cloud_from_rosbags_bytes(typestore: Any) -> None:
    pytest.importorskip('rclpy')
    from rclpy.serialization import deserialize_message

    points = np.random.default_rng(0).uniform(-60, 60, size=(120_000, 4)).astype(np.float32)
    rb = RosbagsFamily(typestore)
    raw = bytes(typestore.serialize_cdr(from_xyzi(points, header(rb), rb), BUILDERS_CLOUD))
    msg = deserialize_message(raw, RclpyFamily().message_class(BUILDERS_CLOUD))
    decoded, stats = to_xyzi(msg)
    assert stats.zero_copy and stats.n_points_in == 120_000
    np.testing.assert_array_equal(decoded, points)


BUILDERS_CLOUD = 'sensor_msgs/msg/PointCloud2'
