"""Decode time of a 120k-point PointCloud2 (one thread) against a point-by-point decoder.

The slow decoder walks the cloud point by point with struct.unpack_from, as ROS 1's
sensor_msgs.point_cloud2.read_points (and sensor_msgs_py's before it used numpy) did.

    python bench/bench_pointcloud2.py [--points 120000] [--repeats 50]
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse
import math
import statistics
import struct
import time
from typing import Any

import numpy as np

from msg_adapters import MessageError, MessageFamily, RclpyFamily, RosbagsFamily, make_header
from msg_adapters.pointcloud2 import DATATYPES, from_xyzi, to_xyzi
from msg_adapters.typestore import jazzy_typestore

F32, U8, U16, U32 = 7, 2, 4, 6
# name -> (fields (name, offset, datatype), point_step, height, row padding, big-endian,
#          to_xyzi keyword arguments)
LAYOUTS: dict[str, tuple[list[tuple[str, int, int]], int, int, int, bool, dict]] = {
    'xyzi float32, packed 16 B': (
        [('x', 0, F32), ('y', 4, F32), ('z', 8, F32), ('intensity', 12, F32)],
        16,
        1,
        0,
        False,
        {},
    ),
    'velodyne xyzi+ring+time, 22 B unaligned': (
        [
            ('x', 0, F32),
            ('y', 4, F32),
            ('z', 8, F32),
            ('intensity', 12, F32),
            ('ring', 16, U16),
            ('time', 18, F32),
        ],
        22,
        1,
        0,
        False,
        {},
    ),
    'ouster-like, 48 B, float32 intensity at 16': (
        [
            ('x', 0, F32),
            ('y', 4, F32),
            ('z', 8, F32),
            ('intensity', 16, F32),
            ('t', 20, U32),
            ('reflectivity', 24, U16),
            ('ring', 26, U16),
            ('ambient', 28, U16),
            ('range', 32, U32),
        ],
        48,
        1,
        0,
        False,
        {},
    ),
    'livox-like, uint8 reflectivity scaled 1/255, 19 B': (
        [
            ('x', 0, F32),
            ('y', 4, F32),
            ('z', 8, F32),
            ('reflectivity', 12, U8),
            ('tag', 13, U8),
            ('line', 14, U8),
            ('offset_time', 15, U32),
        ],
        19,
        1,
        0,
        False,
        {'intensity_field': 'reflectivity', 'intensity_scale': 1 / 255},
    ),
    'organized 64 rows, big-endian, row padding, 32 B': (
        [('x', 0, F32), ('y', 4, F32), ('z', 8, F32), ('intensity', 16, F32)],
        32,
        64,
        24,
        True,
        {},
    ),
}


def make_cloud(family: MessageFamily, name: str, n: int, rng: np.random.Generator) -> Any:
    """A cloud of about ``n`` points in layout ``name`` with random values, 1% NaN points."""
    fields, point_step, height, row_pad, big, _ = LAYOUTS[name]
    width = n // height
    dt = np.dtype(
        {
            'names': [f[0] for f in fields],
            'formats': [DATATYPES[f[2]].newbyteorder('>' if big else '<') for f in fields],
            'offsets': [f[1] for f in fields],
            'itemsize': point_step,
        }
    )
    points = np.zeros(height * width, dt)
    for fname, _, datatype in fields:
        kind = DATATYPES[datatype]
        if kind.kind == 'f':
            points[fname] = rng.uniform(-60, 60, size=len(points))
        else:
            points[fname] = rng.integers(0, np.iinfo(kind).max, size=len(points), endpoint=True)
    points['x'][rng.choice(len(points), size=len(points) // 100, replace=False)] = np.nan
    row_step = width * point_step + row_pad
    data = np.zeros((height, row_step), np.uint8)
    data[:, : width * point_step] = points.view(np.uint8).reshape(height, -1)
    pfs = [
        family.new('sensor_msgs/msg/PointField', name=f, offset=o, datatype=d, count=1)
        for f, o, d in fields
    ]
    return family.new(
        'sensor_msgs/msg/PointCloud2',
        header=make_header(family, 0, 'lidar'),
        height=height,
        width=width,
        fields=pfs,
        is_bigendian=big,
        point_step=point_step,
        row_step=row_step,
        data=family.sequence(data.reshape(-1), np.uint8),
        is_dense=False,
    )


def read_points_per_point(msg: Any, intensity_field: str, scale: float) -> np.ndarray:
    """The point-by-point decoder: struct.unpack_from per point, skipping non-finite points."""
    fields = {f.name: f for f in msg.fields}
    chars = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
    endian = '>' if msg.is_bigendian else '<'
    # One format over the whole point, with pad bytes between the four fields read.
    wanted = sorted((fields[n].offset, n) for n in ('x', 'y', 'z', intensity_field))
    fmt, pos = endian, 0
    for offset, n in wanted:
        fmt += 'x' * (offset - pos) + chars[fields[n].datatype]
        pos = offset + DATATYPES[fields[n].datatype].itemsize
    order = [n for _, n in wanted]
    unpack = struct.Struct(fmt).unpack_from
    data = bytes(msg.data)
    out = []
    isfinite = math.isfinite
    for row in range(msg.height):
        base = row * msg.row_step
        for col in range(msg.width):
            values = dict(zip(order, unpack(data, base + col * msg.point_step)))
            p = (values['x'], values['y'], values['z'], values[intensity_field] * scale)
            if isfinite(p[0]) and isfinite(p[1]) and isfinite(p[2]) and isfinite(p[3]):
                out.append(p)
    return np.array(out, np.float32).reshape(-1, 4)


def time_ms(fn: Any, repeats: int) -> float:
    """Median wall time of ``fn()`` in ms, after one warm-up call."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--points', type=int, default=120_000)
    parser.add_argument('--repeats', type=int, default=50)
    parser.add_argument('--slow-repeats', type=int, default=2)
    args = parser.parse_args()

    family = RosbagsFamily(jazzy_typestore())
    rng = np.random.default_rng(0)
    print(f'PointCloud2 decode, {args.points} points, one thread, median of {args.repeats}')
    print(f'{"layout":52s} {"to_xyzi ms":>10s} {"per-point ms":>12s} {"speed-up":>8s}  copy')
    for name, (*_, kwargs) in LAYOUTS.items():
        msg = make_cloud(family, name, args.points, rng)
        fast_ms = time_ms(lambda msg=msg, kwargs=kwargs: to_xyzi(msg, **kwargs), args.repeats)
        points, stats = to_xyzi(msg, **kwargs)
        intensity = kwargs.get('intensity_field', 'intensity')
        scale = kwargs.get('intensity_scale', 1.0)
        reference = read_points_per_point(msg, intensity, scale)
        if not np.allclose(points, reference, rtol=1e-6, atol=0) or len(points) != len(reference):
            raise SystemExit(f'{name}: to_xyzi and the per-point decoder disagree')
        slow_ms = time_ms(
            lambda msg=msg, i=intensity, s=scale: read_points_per_point(msg, i, s),
            args.slow_repeats,
        )
        copy = 'zero-copy' if stats.zero_copy else 'copied'
        print(
            f'{name:52s} {fast_ms:10.3f} {slow_ms:12.1f} {slow_ms / fast_ms:7.0f}x  {copy}, '
            f'{stats.n_dropped_nonfinite} NaN points dropped'
        )

    try:
        rclpy_family = RclpyFamily()
        name = 'velodyne xyzi+ring+time, 22 B unaligned'
        msg = make_cloud(rclpy_family, name, args.points, rng)  # data is an array.array
        ms = time_ms(lambda: to_xyzi(msg), args.repeats)
        print(f'{"same, rclpy message (array.array data)":52s} {ms:10.3f}')
    except MessageError as err:  # no rclpy message classes here: they are optional
        print(f'(rclpy message not timed: {err})')

    # The packed cloud once more, as from_xyzi writes it and with every point finite.
    packed = from_xyzi(
        rng.uniform(-60, 60, (args.points, 4)).astype(np.float32),
        make_header(family, 0, 'lidar'),
        family,
    )
    ms = time_ms(lambda: to_xyzi(packed), args.repeats)
    print(f'{"from_xyzi output (all finite), packed 16 B":52s} {ms:10.3f}')
    decoded = to_xyzi(packed)[0]
    encode_ms = time_ms(lambda: from_xyzi(decoded, packed.header, family), 20)
    print(f'{"from_xyzi encode (rosbags family)":52s} {encode_ms:10.3f}')


if __name__ == '__main__':
    main()
