"""sensor_msgs/PointCloud2 <-> (N, 4) float32 [x, y, z, intensity] in the cloud's frame.

Decoding builds a numpy structured dtype from the PointFields and views the message buffer
through it (``np.ndarray`` over the buffer with the cloud's point_step and row_step as
strides), so any offsets, padding, row padding, organized clouds (height > 1) and big-endian
data are read without copying or modifying the message buffer; only the (N, 4) result is
written. A cloud already laid out as x y z intensity little-endian float32 at point_step 16 is
returned as a read-only view of the message buffer when all its points are finite.
"""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from msg_adapters.errors import MessageError
from msg_adapters.families import MessageFamily

_log = logging.getLogger(__name__)

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
POINTFIELD = 'sensor_msgs/msg/PointField'

# sensor_msgs/PointField datatypes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
# Looked for in this order when no intensity field is named (Velodyne/Ouster, Livox/some
# converters, KITTI-derived bags).
INTENSITY_NAMES = ('intensity', 'i', 'reflectance')
XYZ = ('x', 'y', 'z')

_LITTLE_HOST = sys.byteorder == 'little'
_warned_no_intensity = False
# Points per block of the decoding copy loop (about 0.5-1.5 MB of a typical cloud).
_BLOCK_POINTS = 32768


@dataclass(frozen=True)
class CloudStats:
    """What decoding a cloud did, besides the points.

    Attributes:
        n_points_in: width * height of the message (points including the non-finite ones).
        n_dropped_nonfinite: points dropped because x, y, z or intensity was NaN or inf
            (also after conversion to float32, e.g. a float64 beyond float32's range).
        intensity_source: the field the intensity came from, or None when the cloud has
            none and the intensity column is zeros.
        zero_copy: True when ``points`` is a read-only view of the message buffer.
    """

    n_points_in: int
    n_dropped_nonfinite: int
    intensity_source: str | None
    zero_copy: bool


@dataclass(frozen=True)
class _Field:
    name: str
    offset: int
    dtype: np.dtype
    count: int


def _as_int(msg: Any, name: str) -> int:
    value = getattr(msg, name)
    try:
        out = int(value)
    except (TypeError, ValueError):
        raise MessageError(f'PointCloud2.{name} is not an integer: {value!r}') from None
    if out < 0:
        raise MessageError(f'PointCloud2.{name} is negative: {out}')
    return out


def _fields(msg: Any, point_step: int) -> dict[str, _Field]:
    """The PointFields by name, each checked to be a known type inside point_step."""
    fields: dict[str, _Field] = {}
    for pf in msg.fields:
        name = str(pf.name)
        datatype, offset, count = int(pf.datatype), int(pf.offset), int(pf.count)
        dtype = DATATYPES.get(datatype)
        if dtype is None:
            raise MessageError(f'PointCloud2 field {name!r} has unknown datatype {datatype}')
        end = offset + dtype.itemsize * max(count, 1)
        if end > point_step:
            raise MessageError(
                f'PointCloud2 field {name!r} (offset {offset}, {count} x {dtype}) ends at byte '
                f'{end}, past point_step {point_step}'
            )
        if name in fields:
            raise MessageError(f'PointCloud2 has field {name!r} twice')
        fields[name] = _Field(name, offset, dtype, count)
    return fields


def _intensity_field(fields: dict[str, _Field], intensity_field: str | None) -> _Field | None:
    global _warned_no_intensity
    if intensity_field is not None:
        if intensity_field not in fields:
            raise MessageError(
                f'PointCloud2 has no intensity field {intensity_field!r} (fields: {list(fields)})'
            )
        return fields[intensity_field]
    for name in INTENSITY_NAMES:
        if name in fields:
            return fields[name]
    if not _warned_no_intensity:
        # Said once per process: a driver without intensity sends every scan that way.
        _warned_no_intensity = True
        _log.warning(
            'PointCloud2 without an intensity field (looked for %s; fields: %s): '
            'intensity is 0 for all points',
            list(INTENSITY_NAMES),
            list(fields),
        )
    return None


def _buffer(data: Any) -> Any:
    """The message's data as an object exposing the buffer protocol, without copying."""
    if isinstance(data, np.ndarray):
        if data.dtype.itemsize != 1 or not data.flags.c_contiguous:
            return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
        return data.reshape(-1)
    try:
        memoryview(data)
    except TypeError:
        return np.asarray(data, dtype=np.uint8)  # a plain list of ints
    return data


def _nbytes(buf: Any) -> int:
    return buf.nbytes if isinstance(buf, np.ndarray) else memoryview(buf).nbytes


def _check_scale(intensity_scale: float | None) -> float | None:
    if intensity_scale is None:
        return None
    scale = float(intensity_scale)
    if not math.isfinite(scale) or scale <= 0:
        raise MessageError(f'intensity_scale must be a finite number > 0, got {intensity_scale}')
    return None if scale == 1.0 else scale


def to_xyzi(
    msg: Any, intensity_field: str | None = None, intensity_scale: float | None = None
) -> tuple[np.ndarray, CloudStats]:
    """Decode a sensor_msgs/PointCloud2 of either family to x, y, z, intensity.

    Args:
        msg: the cloud. Any PointField datatype, offsets, padding, point_step and row_step
            padding, height > 1, big-endian data and count > 1 fields (element 0 is used for
            x, y, z and intensity; a count of 0 reads as 1). The message is never modified.
        intensity_field: the field to read intensity from; by default the first of
            'intensity', 'i', 'reflectance' present. A cloud with none gets intensity 0
            (logged once per process; ``stats.intensity_source`` is None).
        intensity_scale: factor applied to the intensity, e.g. 1/255 for a uint8 0-255
            intensity to reach [0, 1]; None keeps the raw values.

    Returns:
        ``(points, stats)``: points (N, 4) float32 [x, y, z, intensity], x y z in metres in
        the cloud's frame, in message order (row by row) with non-finite points dropped;
        possibly a read-only view of the message buffer (``stats.zero_copy``), so copy before
        modifying. stats is a :class:`CloudStats`.

    Raises:
        MessageError: data shorter or longer than row_step * height (longer: the header
            does not describe the data, whose points would be read wrong), row_step shorter
            than a row of points, a field past point_step, an unknown datatype, a missing
            x/y/z field, a named intensity field that is absent, or a bad intensity_scale.
    """
    scale = _check_scale(intensity_scale)
    height, width = _as_int(msg, 'height'), _as_int(msg, 'width')
    point_step, row_step = _as_int(msg, 'point_step'), _as_int(msg, 'row_step')
    n = height * width
    if n == 0 and len(msg.fields) == 0:
        return np.zeros((0, 4), np.float32), CloudStats(0, 0, None, False)
    fields = _fields(msg, point_step)
    missing = [name for name in XYZ if name not in fields]
    if missing:
        raise MessageError(f'PointCloud2 has no field {missing} (fields: {list(fields)})')
    intensity = _intensity_field(fields, intensity_field)
    used = [fields[name] for name in XYZ] + ([intensity] if intensity is not None else [])
    source = None if intensity is None else intensity.name
    if row_step < width * point_step:
        raise MessageError(
            f'PointCloud2 row_step {row_step} is shorter than width {width} x point_step '
            f'{point_step}'
        )
    buf = _buffer(msg.data)
    nbytes = _nbytes(buf)
    if nbytes > row_step * height:
        # Not padding a reader may skip: width, height or row_step disagree with the data,
        # so the points read would not be the cloud's. Refused like a short cloud.
        raise MessageError(
            f'PointCloud2 data has {nbytes} bytes, more than row_step {row_step} x height '
            f'{height} = {row_step * height}'
        )
    if n == 0:
        return np.zeros((0, 4), np.float32), CloudStats(0, 0, source, False)
    if nbytes < row_step * height:
        raise MessageError(
            f'PointCloud2 data has {nbytes} bytes, fewer than row_step {row_step} x height '
            f'{height} = {row_step * height}'
        )
    big = bool(msg.is_bigendian)
    order: Literal['<', '>'] = '>' if big else '<'

    host_order = big != _LITTLE_HOST
    if (
        host_order
        and scale is None
        and point_step == 16
        and row_step == 16 * width
        and [(f.offset, f.dtype) for f in used]
        == [(4 * k, np.dtype(np.float32)) for k in range(4)]
    ):
        points = np.frombuffer(buf, np.float32, count=4 * n).reshape(n, 4)
        return _drop_nonfinite(points, n, source, zero_copy=True)

    points = np.empty((n, 4), np.float32)
    finite = _copy_columns(points, buf, used, (height, width, point_step, row_step), order, scale)
    if finite:
        return points, CloudStats(n, 0, source, False)
    return _drop_nonfinite(points, n, source, zero_copy=False)


def _runs(used: list[_Field], order: str, scale: float | None) -> list[tuple[int, int, int]]:
    """Group the output columns into copies: (first column, source offset, columns).

    Columns already in the output's representation (float32 in host order, unscaled) whose
    source bytes are adjacent become one raw byte copy (columns > 0); every other column is
    converted on its own (columns == 0). Each copy is one strided pass over the buffer, and
    the passes, not the arithmetic, are what costs (memory-bound).
    """
    runs: list[tuple[int, int, int]] = []
    host = (order == '<') == _LITTLE_HOST
    for col, field in enumerate(used):
        raw = host and field.dtype == np.float32 and not (col == 3 and scale is not None)
        if not raw:
            runs.append((col, field.offset, 0))
            continue
        if runs and runs[-1][2] > 0:
            first, offset, ncols = runs[-1]
            if first + ncols == col and offset + 4 * ncols == field.offset:
                runs[-1] = (first, offset, ncols + 1)
                continue
        runs.append((col, field.offset, 1))
    return runs


def _copy_columns(
    points: np.ndarray,
    buf: Any,
    used: list[_Field],
    geometry: tuple[int, int, int, int],
    order: Literal['<', '>'],
    scale: float | None,
) -> bool:
    """Fill ``points`` from the buffer (intensity 0 without a 4th field); True if all finite."""
    height, width, point_step, row_step = geometry
    runs = _runs(used, order, scale)
    formats = [
        f'V{4 * ncols}' if ncols else used[col].dtype.newbyteorder(order) for col, _, ncols in runs
    ]
    struct = np.dtype(
        {
            'names': [f'r{k}' for k in range(len(runs))],
            'formats': formats,
            'offsets': [offset for _, offset, _ in runs],
            'itemsize': point_step,
        }
    )
    # (height, width) view of the buffer: row padding and point padding are just strides.
    view = np.ndarray(
        (height, width), struct, buffer=buf, offset=0, strides=(row_step, point_step)
    )
    grid = points.reshape(height, width, 4)
    pairs = []
    for k, (col, _, ncols) in enumerate(runs):
        if ncols:
            dst_type = np.dtype(
                {
                    'names': ['r'],
                    'formats': [f'V{4 * ncols}'],
                    'offsets': [4 * col],
                    'itemsize': 16,
                }
            )
            dst = points.view(dst_type).reshape(height, width)['r']
        else:
            dst = grid[:, :, col]
        pairs.append((view[f'r{k}'], dst, col == 3 and scale is not None))
    # A float64 beyond float32's range becomes inf (and is dropped), without a warning.
    with np.errstate(over='ignore', invalid='ignore'):
        return _copy_blocks(grid, pairs, scale, no_intensity=len(used) < 4)


def _copy_blocks(
    grid: np.ndarray,
    pairs: list[tuple[np.ndarray, np.ndarray, bool]],
    scale: float | None,
    no_intensity: bool,
) -> bool:
    """Run the copies block by block; True if every output value is finite.

    Blocks hold about _BLOCK_POINTS points, so that the second and later passes over a block
    find its bytes still in cache (the copies are memory-bound).
    """
    height, width = grid.shape[:2]
    rows_per_block = max(1, _BLOCK_POINTS // width)
    cols_per_block = min(width, _BLOCK_POINTS)
    all_finite = True
    for r0 in range(0, height, rows_per_block):
        for c0 in range(0, width, cols_per_block):
            block = (slice(r0, r0 + rows_per_block), slice(c0, c0 + cols_per_block))
            for src, dst, scaled in pairs:
                if scaled:
                    assert scale is not None
                    np.multiply(
                        src[block], scale, out=dst[block], dtype=np.float32, casting='unsafe'
                    )
                else:
                    dst[block] = src[block]
            if no_intensity:
                grid[block + (3,)] = 0.0
            all_finite = all_finite and bool(np.isfinite(grid[block]).all())
    return all_finite


def _drop_nonfinite(
    points: np.ndarray, n: int, source: str | None, zero_copy: bool
) -> tuple[np.ndarray, CloudStats]:
    # One reduction over the whole array first: many clouds are all finite.
    finite = np.isfinite(points)
    if finite.all():
        if zero_copy:
            points = points.view()
            points.flags.writeable = False
        return points, CloudStats(n, 0, source, zero_copy)
    # A row's four flags read as one uint32 are 0x01010101 when all are True (any byte
    # order); rows moved as single 16-byte items. Both avoid numpy's slow per-row paths
    # (an axis-1 reduction over 4 values, boolean indexing of 2-D rows).
    keep = finite.view(np.uint32).reshape(-1) == 0x01010101
    kept = np.ascontiguousarray(points).view('V16').reshape(-1)[keep]
    points = kept.view(np.float32).reshape(-1, 4)
    return points, CloudStats(n, n - len(points), source, False)


def from_xyzi(points: np.ndarray, header: Any, family: MessageFamily) -> Any:
    """Encode (N, 4) [x, y, z, intensity] as an unorganized sensor_msgs/PointCloud2.

    Args:
        points: (N, 4) array, cast to float32; x y z in metres in ``header.frame_id``.
        header: std_msgs/Header of ``family`` (see families.make_header).
        family: the message family to build with.

    Returns:
        PointCloud2 with fields x y z intensity (FLOAT32 at offsets 0 4 8 12, count 1),
        little-endian, height 1, width N, point_step 16, row_step 16 N, and is_dense True
        when every value is finite.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise MessageError(f'from_xyzi: points must be (N, 4), got shape {arr.shape}')
    if arr.dtype.kind not in 'fiu':
        raise MessageError(f'from_xyzi: points must be numeric, got dtype {arr.dtype}')
    pts = np.ascontiguousarray(arr, dtype='<f4')
    n = len(pts)
    fields = [
        family.new(POINTFIELD, name=name, offset=4 * k, datatype=FLOAT32, count=1)
        for k, name in enumerate(('x', 'y', 'z', 'intensity'))
    ]
    return family.new(
        POINTCLOUD2,
        header=header,
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=16,
        row_step=16 * n,
        data=family.sequence(pts.view(np.uint8).reshape(-1), np.uint8),
        is_dense=bool(np.isfinite(pts).all()),
    )
