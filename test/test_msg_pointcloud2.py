"""msg_adapters.pointcloud2 against a plain per-point struct.unpack decoder, for both families."""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field

import numpy as np
import pytest

from msg_adapters import MessageError, RclpyFamily, RosbagsFamily, make_header
from msg_adapters import pointcloud2 as pc2
from msg_adapters.pointcloud2 import from_xyzi, to_xyzi

FMT = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
RANGES = {
    1: (-128, 127),
    2: (0, 255),
    3: (-32768, 32767),
    4: (0, 65535),
    5: (-(2**31), 2**31 - 1),
    6: (0, 2**32 - 1),
}
F32, F64, U8, U16, I16 = pc2.FLOAT32, pc2.FLOAT64, pc2.UINT8, pc2.UINT16, pc2.INT16


@pytest.fixture(params=['rosbags', pytest.param('rclpy', marks=pytest.mark.ros)])
def family(request: pytest.FixtureRequest) -> RosbagsFamily | RclpyFamily:
    if request.param == 'rclpy':
        pytest.importorskip('rclpy')
        return RclpyFamily()
    pytest.importorskip('rosbags')
    from msg_adapters.typestore import jazzy_typestore

    return RosbagsFamily(jazzy_typestore())


@dataclass
class Layout:
    """A cloud layout: fields (name, offset, datatype, count), point_step and geometry."""

    fields: list[tuple[str, int, int, int]]
    point_step: int
    height: int = 1
    width: int = 7
    row_pad: int = 0
    big: bool = False
    values: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def row_step(self) -> int:
        return self.width * self.point_step + self.row_pad


def random_values(layout: Layout, seed: int = 0) -> dict[str, list[list[float]]]:
    """Per field, per point, ``count`` values that the field's datatype holds exactly."""
    rng = np.random.default_rng(seed)
    n = layout.height * layout.width
    out = {}
    for name, _, datatype, count in layout.fields:
        if datatype in RANGES:
            lo, hi = RANGES[datatype]
            vals = rng.integers(lo, hi, size=(n, count), endpoint=True).tolist()
        elif datatype == F32:
            vals = np.float32(rng.uniform(-80, 80, size=(n, count))).astype(float).tolist()
        else:
            vals = rng.uniform(-80, 80, size=(n, count)).tolist()
        out[name] = vals
    return out


def make_cloud(family, layout: Layout, values: dict[str, list[list[float]]] | None = None):
    """Pack a cloud point by point with struct (padding bytes are 0xA5, not zero)."""
    values = random_values(layout) if values is None else values
    endian = '>' if layout.big else '<'
    data = bytearray(b'\xa5' * (layout.row_step * layout.height))
    for r in range(layout.height):
        for c in range(layout.width):
            base = r * layout.row_step + c * layout.point_step
            for name, offset, datatype, count in layout.fields:
                fmt = endian + FMT[datatype] * count
                struct.pack_into(fmt, data, base + offset, *values[name][r * layout.width + c])
    fields = [
        family.new('sensor_msgs/msg/PointField', name=n, offset=o, datatype=d, count=k)
        for n, o, d, k in layout.fields
    ]
    return family.new(
        'sensor_msgs/msg/PointCloud2',
        header=make_header(family, 1_700_000_000_123_456_789, 'lidar'),
        height=layout.height,
        width=layout.width,
        fields=fields,
        is_bigendian=layout.big,
        point_step=layout.point_step,
        row_step=layout.row_step,
        data=family.sequence(np.frombuffer(bytes(data), np.uint8), np.uint8),
        is_dense=False,
    )


def reference_decode(msg, intensity_name: str | None, scale: float = 1.0):
    """The slow, plain decoder: struct.unpack_from per point and field."""
    data = bytes(msg.data)
    endian = '>' if msg.is_bigendian else '<'
    fields = {f.name: f for f in msg.fields}
    points, dropped = [], 0
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            row = []
            for name in ('x', 'y', 'z', intensity_name):
                if name is None:
                    row.append(0.0)
                    continue
                f = fields[name]
                value = struct.unpack_from(endian + FMT[f.datatype], data, base + f.offset)[0]
                with np.errstate(over='ignore'):  # a float64 beyond float32 becomes inf
                    row.append(float(np.float32(value)))
            if scale != 1.0:
                row[3] = float(np.float32(row[3]) * np.float32(scale))
            if all(math.isfinite(v) for v in row):
                points.append(row)
            else:
                dropped += 1
    return np.array(points, np.float32).reshape(-1, 4), dropped


def xyzi(offsets: tuple[int, int, int, int], datatype: int, point_step: int, **kw) -> Layout:
    names = ('x', 'y', 'z', 'intensity')
    return Layout([(n, o, datatype, 1) for n, o in zip(names, offsets)], point_step, **kw)


def f32(n: str, o: int) -> tuple[str, int, int, int]:
    return (n, o, F32, 1)


LAYOUTS = {
    'packed_xyzi_f32': xyzi((0, 4, 8, 12), F32, 16),
    **{f'all_{FMT[d]}_{d}': xyzi((0, 8, 16, 24), d, 32) for d in range(1, 9)},
    'shuffled_offsets': Layout(
        [('intensity', 0, U16, 1), ('ring', 2, U16, 1), f32('z', 4), f32('x', 8), f32('y', 12)],
        16,
    ),
    'point_step_padding': xyzi((0, 4, 8, 16), F32, 48),
    'velodyne_unaligned_22': Layout(
        [
            f32('x', 0),
            f32('y', 4),
            f32('z', 8),
            f32('intensity', 12),
            ('ring', 16, U16, 1),
            f32('time', 18),
        ],
        22,
    ),
    'row_step_padding': xyzi((0, 4, 8, 12), F32, 16, height=3, width=5, row_pad=7),
    'organized_4x5': xyzi((0, 4, 8, 16), F32, 32, height=4, width=5),
    'big_endian_f32': xyzi((0, 4, 8, 16), F32, 32, big=True, height=2, width=4),
    'big_endian_i16': xyzi((0, 2, 4, 6), I16, 8, big=True),
    'big_endian_f64_u8': Layout(
        [('x', 0, F64, 1), ('y', 8, F64, 1), ('z', 16, F64, 1), ('intensity', 24, U8, 1)],
        25,
        big=True,
        row_pad=3,
    ),
    'count_gt_1': Layout(
        [
            ('rgb', 0, U8, 3),
            f32('x', 4),
            ('normal', 8, F32, 3),
            f32('y', 20),
            f32('z', 24),
            ('intensity', 28, U16, 2),
        ],
        32,
    ),
    'mixed_int_xyz_f32_i': Layout(
        [
            ('x', 0, pc2.INT32, 1),
            ('y', 4, pc2.UINT32, 1),
            ('z', 8, pc2.INT8, 1),
            f32('intensity', 9),
        ],
        13,
    ),
}


@pytest.mark.parametrize('name', list(LAYOUTS))
def test_decodes_like_the_per_point_reference(family, name: str) -> None:
    layout = LAYOUTS[name]
    msg = make_cloud(family, layout)
    before = bytes(msg.data)
    points, stats = to_xyzi(msg)
    expected, dropped = reference_decode(msg, 'intensity')
    assert points.dtype == np.float32 and points.shape == (layout.height * layout.width, 4)
    np.testing.assert_array_equal(points, expected)
    assert (stats.n_points_in, stats.n_dropped_nonfinite) == (layout.height * layout.width, 0)
    assert dropped == 0 and stats.intensity_source == 'intensity'
    assert bytes(msg.data) == before  # the message buffer is never modified (big-endian too)


def test_values_survive_exactly_for_a_hand_written_cloud(family) -> None:
    # Two points, big-endian int16 coordinates and a uint8 intensity, 2 bytes of padding.
    layout = Layout(
        [('x', 0, I16, 1), ('y', 2, I16, 1), ('z', 4, I16, 1), ('intensity', 6, U8, 1)],
        9,
        width=2,
        big=True,
    )
    values: dict[str, list[list[float]]] = {
        'x': [[1], [-300]],
        'y': [[2], [400]],
        'z': [[-3], [5]],
        'intensity': [[255], [7]],
    }
    points, _ = to_xyzi(make_cloud(family, layout, values))
    np.testing.assert_array_equal(points, [[1, 2, -3, 255], [-300, 400, 5, 7]])


def test_packed_layout_is_a_read_only_view_of_the_buffer(family) -> None:
    msg = make_cloud(family, LAYOUTS['packed_xyzi_f32'])
    points, stats = to_xyzi(msg)
    assert stats.zero_copy
    assert not points.flags.writeable
    assert np.shares_memory(points, np.frombuffer(msg.data, np.uint8))
    padded, padded_stats = to_xyzi(make_cloud(family, LAYOUTS['point_step_padding']))
    assert not padded_stats.zero_copy and padded.flags.writeable


@pytest.mark.parametrize('name', ['packed_xyzi_f32', 'organized_4x5', 'big_endian_f64_u8'])
def test_nonfinite_points_are_dropped_and_counted(family, name: str) -> None:
    layout = LAYOUTS[name]
    values = random_values(layout)
    n = layout.height * layout.width
    values['x'][1] = [math.nan]
    values['y'][n - 1] = [math.inf]
    if layout.fields[0][2] == F64:
        values['z'][2] = [1e300]  # finite as float64, inf as float32
    msg = make_cloud(family, layout, values)
    points, stats = to_xyzi(msg)
    expected, dropped = reference_decode(msg, 'intensity')
    np.testing.assert_array_equal(points, expected)
    assert stats.n_dropped_nonfinite == dropped == (3 if layout.fields[0][2] == F64 else 2)
    assert len(points) == n - dropped and not stats.zero_copy


def test_a_cloud_of_only_nonfinite_points_decodes_to_nothing(family) -> None:
    layout = LAYOUTS['organized_4x5']
    values = random_values(layout)
    values['y'] = [[math.nan]] * (layout.height * layout.width)
    points, stats = to_xyzi(make_cloud(family, layout, values))
    assert points.shape == (0, 4) and points.dtype == np.float32
    assert stats.n_dropped_nonfinite == stats.n_points_in == 20


@pytest.mark.parametrize('name', ['row_step_padding', 'organized_4x5', 'velodyne_unaligned_22'])
def test_small_blocks_cover_every_point(family, name: str, monkeypatch) -> None:
    # Blocks smaller than a row and not dividing it exercise the block edges.
    monkeypatch.setattr(pc2, '_BLOCK_POINTS', 3)
    layout = LAYOUTS[name]
    values = random_values(layout, seed=3)
    values['z'][layout.width * layout.height - 2] = [math.nan]
    msg = make_cloud(family, layout, values)
    points, stats = to_xyzi(msg)
    expected, dropped = reference_decode(msg, 'intensity')
    np.testing.assert_array_equal(points, expected)
    assert stats.n_dropped_nonfinite == dropped == 1


@pytest.mark.parametrize('intensity_name', ['intensity', 'i', 'reflectance'])
def test_intensity_names(family, intensity_name: str) -> None:
    layout = Layout([f32('x', 0), f32('y', 4), f32('z', 8), f32(intensity_name, 12)], 16)
    msg = make_cloud(family, layout)
    points, stats = to_xyzi(msg)
    np.testing.assert_array_equal(points, reference_decode(msg, intensity_name)[0])
    assert stats.intensity_source == intensity_name


def test_intensity_name_precedence_and_explicit_field(family) -> None:
    layout = Layout(
        [
            f32('x', 0),
            f32('y', 4),
            f32('z', 8),
            f32('i', 12),
            f32('intensity', 16),
            ('signal', 20, U16, 1),
        ],
        24,
    )
    msg = make_cloud(family, layout)
    _, stats = to_xyzi(msg)
    assert stats.intensity_source == 'intensity'
    points, stats = to_xyzi(msg, intensity_field='signal')
    assert stats.intensity_source == 'signal'
    np.testing.assert_array_equal(points, reference_decode(msg, 'signal')[0])
    with pytest.raises(MessageError, match="no intensity field 'ambient'"):
        to_xyzi(msg, intensity_field='ambient')


def test_intensity_scale_maps_uint8_to_unit_range(family) -> None:
    layout = Layout([f32('x', 0), f32('y', 4), f32('z', 8), ('intensity', 12, U8, 1)], 16, width=4)
    values = random_values(layout)
    values['intensity'] = [[0], [51], [128], [255]]
    msg = make_cloud(family, layout, values)
    points, _ = to_xyzi(msg, intensity_scale=1 / 255)
    np.testing.assert_allclose(points[:, 3], [0.0, 0.2, 128 / 255, 1.0], rtol=1e-6)
    np.testing.assert_allclose(points, reference_decode(msg, 'intensity', 1 / 255)[0], rtol=1e-6)
    raw, _ = to_xyzi(make_cloud(family, LAYOUTS['packed_xyzi_f32']), intensity_scale=0.5)
    ref = reference_decode(make_cloud(family, LAYOUTS['packed_xyzi_f32']), 'intensity', 0.5)[0]
    np.testing.assert_array_equal(raw, ref)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(MessageError, match='intensity_scale'):
            to_xyzi(msg, intensity_scale=bad)


def test_cloud_without_intensity_gets_zeros_and_one_warning(family, monkeypatch, caplog) -> None:
    monkeypatch.setattr(pc2, '_warned_no_intensity', False)
    layout = Layout([f32('x', 0), f32('y', 4), f32('z', 8), ('ring', 12, U16, 1)], 16)
    msg = make_cloud(family, layout)
    with caplog.at_level(logging.WARNING, logger='msg_adapters.pointcloud2'):
        points, stats = to_xyzi(msg)
        to_xyzi(msg)
    np.testing.assert_array_equal(points, reference_decode(msg, None)[0])
    assert stats.intensity_source is None and (points[:, 3] == 0).all()
    warnings = [r for r in caplog.records if 'without an intensity field' in r.getMessage()]
    assert len(warnings) == 1


def test_bytes_and_list_data_decode_too() -> None:
    pytest.importorskip('rosbags')
    from dataclasses import replace

    from msg_adapters.typestore import jazzy_typestore

    family = RosbagsFamily(jazzy_typestore())
    msg = make_cloud(family, LAYOUTS['velodyne_unaligned_22'])
    expected = reference_decode(msg, 'intensity')[0]
    for data in (bytes(msg.data), list(bytes(msg.data)), bytearray(bytes(msg.data))):
        points, _ = to_xyzi(replace(msg, data=data))
        np.testing.assert_array_equal(points, expected)


def _broken(family, layout: Layout, **changes):
    msg = make_cloud(family, layout)
    for key, value in changes.items():
        setattr(msg, key, value)
    return msg


@pytest.mark.parametrize(
    ('change', 'match'),
    [
        ('short_data', 'fewer than row_step'),
        ('long_data', r'has 112 bytes, more than row_step 48 x height 2 = 96'),
        ('data_of_no_points', r'has 16 bytes, more than row_step 0 x height 2 = 0'),
        ('field_past_step', "field 'intensity'.*past point_step 16"),
        ('unknown_datatype', "field 'x' has unknown datatype 9"),
        ('missing_z', r"no field \['z'\]"),
        ('short_row_step', 'row_step 15 is shorter'),
        ('duplicate', "field 'y' twice"),
    ],
)
def test_malformed_clouds_raise_message_error(family, change: str, match: str) -> None:
    layout = xyzi((0, 4, 8, 12), F32, 16, height=2, width=3)
    msg = make_cloud(family, layout)
    pf = 'sensor_msgs/msg/PointField'
    if change == 'short_data':
        msg.data = family.sequence(np.frombuffer(bytes(msg.data)[:-1], np.uint8), np.uint8)
    elif change == 'long_data':  # a cloud whose width, height or row_step is too small
        more = bytes(msg.data) + bytes(16)
        msg.data = family.sequence(np.frombuffer(more, np.uint8), np.uint8)
    elif change == 'data_of_no_points':
        msg.width, msg.row_step = 0, 0
        msg.data = family.sequence(np.zeros(16, np.uint8), np.uint8)
    elif change == 'field_past_step':
        msg.fields = msg.fields[:3] + [
            family.new(pf, name='intensity', offset=13, datatype=F32, count=1)
        ]
    elif change == 'unknown_datatype':
        msg.fields = [family.new(pf, name='x', offset=0, datatype=9, count=1)] + msg.fields[1:]
    elif change == 'missing_z':
        msg.fields = [f for f in msg.fields if f.name != 'z']
    elif change == 'short_row_step':
        msg.row_step = 15
    elif change == 'duplicate':
        msg.fields = msg.fields + [family.new(pf, name='y', offset=0, datatype=F32, count=1)]
    with pytest.raises(MessageError, match=match):
        to_xyzi(msg)
    assert issubclass(MessageError, ValueError)


def test_empty_clouds(family) -> None:
    layout = xyzi((0, 4, 8, 12), F32, 16, width=0)
    points, stats = to_xyzi(make_cloud(family, layout))
    assert points.shape == (0, 4) and stats.n_points_in == 0
    bare = family.new(
        'sensor_msgs/msg/PointCloud2',
        header=make_header(family, 0, ''),
        height=0,
        width=0,
        fields=[],
        is_bigendian=False,
        point_step=0,
        row_step=0,
        data=family.sequence(np.zeros(0, np.uint8), np.uint8),
        is_dense=True,
    )
    assert to_xyzi(bare)[0].shape == (0, 4)


def test_from_xyzi_layout_and_round_trip(family) -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-50, 50, size=(9, 4)).astype(np.float32)
    header = make_header(family, 42, 'velodyne')
    msg = from_xyzi(points, header, family)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 9, 16, 144)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, F32, 1),
        ('y', 4, F32, 1),
        ('z', 8, F32, 1),
        ('intensity', 12, F32, 1),
    ]
    assert msg.is_bigendian is False and msg.is_dense is True
    assert msg.header.frame_id == 'velodyne'
    # Little-endian float32 bytes, point after point.
    assert bytes(msg.data) == struct.pack('<36f', *points.reshape(-1).tolist())
    back, stats = to_xyzi(msg)
    np.testing.assert_array_equal(back, points)
    assert stats.zero_copy

    points[2, 1] = np.nan
    assert from_xyzi(points, header, family).is_dense is False
    for bad in (np.zeros((3, 3)), np.zeros(4), np.array([['a'] * 4])):
        with pytest.raises(MessageError, match='from_xyzi'):
            from_xyzi(bad, header, family)
