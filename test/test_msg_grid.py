"""msg_adapters.grid: OccupancyGrid and GridMap conventions on a non-square grid, both families."""

from __future__ import annotations

import math

import numpy as np
import pytest

from msg_adapters import MessageError, RclpyFamily, RosbagsFamily, make_header
from msg_adapters.families import as_array
from msg_adapters.grid import (
    grid_map_to_layers,
    occupancy_grid_to_array,
    to_grid_map,
    to_occupancy_grids,
)
from topnet_ros.config import GridSpec

# 9 rows along x (-1.0 .. 0.8 m), 5 columns along y (-0.6 .. 0.4 m): a transpose cannot hide.
SPEC = GridSpec(x_range=(-1.0, 0.8), y_range=(-0.6, 0.4), cell_size=0.2)
ROWS, COLS = 9, 5


@pytest.fixture(params=['rosbags', pytest.param('rclpy', marks=pytest.mark.ros)])
def family(request: pytest.FixtureRequest) -> RosbagsFamily | RclpyFamily:
    if request.param == 'rclpy':
        pytest.importorskip('rclpy')
        pytest.importorskip('grid_map_msgs')
        return RclpyFamily()
    pytest.importorskip('rosbags')
    from msg_adapters.typestore import jazzy_typestore

    return RosbagsFamily(jazzy_typestore())


def layers_and_observed() -> tuple[dict[str, np.ndarray], np.ndarray]:
    i, j = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing='ij')
    cell_id = (10 * i + j).astype(np.float32)  # distinct per cell: [i, j] -> 10 i + j
    height = np.float32(0.5) * i - np.float32(0.25) * j
    observed = np.ones((ROWS, COLS), bool)
    observed[0, 4] = observed[8, 0] = observed[3, 2] = False
    return {'cell_id': cell_id, 'height': height}, observed


def spec_cell(x: float, y: float) -> tuple[int, int]:
    """The GridSpec cell of a point, as DESIGN.md defines it."""
    return (
        math.floor((x - SPEC.x_range[0]) / SPEC.cell_size),
        math.floor((y - SPEC.y_range[0]) / SPEC.cell_size),
    )


def test_occupancy_grid_geometry_follows_nav_msgs(family) -> None:
    layers, observed = layers_and_observed()
    header = make_header(family, 7_000_000_001, 'velodyne')
    grids = to_occupancy_grids(layers, observed, SPEC, header, family)
    assert list(grids) == ['cell_id', 'height']
    msg = grids['cell_id']
    assert msg.header.frame_id == 'velodyne' and msg.info.map_load_time.nanosec == 1
    assert (msg.info.width, msg.info.height) == (ROWS, COLS)  # width along the map's x
    assert msg.info.resolution == pytest.approx(0.2)
    origin = msg.info.origin
    assert (origin.position.x, origin.position.y, origin.position.z) == (-1.0, -0.6, 0.0)
    assert (
        origin.orientation.x,
        origin.orientation.y,
        origin.orientation.z,
        origin.orientation.w,
    ) == (0.0, 0.0, 0.0, 1.0)
    data = as_array(msg.data, np.int8)
    assert data.size == ROWS * COLS
    lo, hi = 0.0, 84.0  # min and max cell_id over the observed cells
    # nav_msgs: the cell of point (x, y) is data[my * width + mx], m = floor((p - origin) / res).
    for x in np.arange(-0.9, 0.8, 0.2):
        for y in np.arange(-0.5, 0.4, 0.2):
            mx = math.floor((x - origin.position.x) / 0.2)
            my = math.floor((y - origin.position.y) / 0.2)
            i, j = spec_cell(x, y)
            expected = round(100 * (layers['cell_id'][i, j] - lo) / (hi - lo))
            assert data[my * ROWS + mx] == (expected if observed[i, j] else -1), (x, y)


def test_occupancy_scaling_per_layer(family) -> None:
    layers, observed = layers_and_observed()
    layers['height'][5, 1] = np.nan  # observed but no value: unknown too
    layers['flat'] = np.full((ROWS, COLS), 3.0, np.float32)
    header = make_header(family, 0, 'lidar')
    grids = to_occupancy_grids(
        layers, observed, SPEC, header, family, scaling={'height': (0.0, 2.0)}
    )
    height = occupancy_grid_to_array(grids['height'])
    assert height.shape == (ROWS, COLS)
    for i in range(ROWS):
        for j in range(COLS):
            value = 0.5 * i - 0.25 * j
            if not observed[i, j] or (i, j) == (5, 1):
                assert height[i, j] == -1
            else:
                assert height[i, j] == min(100, max(0, round(50 * value))), (i, j)
    assert height[8, 1] == 100 and height[0, 3] == 0  # clipped above and below
    flat = occupancy_grid_to_array(grids['flat'])
    assert set(flat[observed].tolist()) == {0} and (flat[~observed] == -1).all()
    with pytest.raises(MessageError, match=r"not in the map: \['intensity'\]"):
        to_occupancy_grids(layers, observed, SPEC, header, family, scaling={'intensity': (0, 1)})


def test_grid_map_follows_grid_map_conventions(family) -> None:
    layers, observed = layers_and_observed()
    msg = to_grid_map(layers, observed, SPEC, make_header(family, 5, 'velodyne'), family)
    info = msg.info
    assert info.resolution == pytest.approx(0.2)
    assert (info.length_x, info.length_y) == (pytest.approx(1.8), pytest.approx(1.0))
    centre = info.pose.position
    assert (centre.x, centre.y, centre.z) == (pytest.approx(-0.1), pytest.approx(-0.1), 0.0)
    assert info.pose.orientation.w == 1.0
    assert list(msg.layers) == ['cell_id', 'height'] and list(msg.basic_layers) == []
    assert (msg.outer_start_index, msg.inner_start_index) == (0, 0)
    for name, array_msg in zip(msg.layers, msg.data):
        d0, d1 = array_msg.layout.dim
        assert (d0.label, d0.size, d0.stride) == ('column_index', COLS, ROWS * COLS)
        assert (d1.label, d1.size, d1.stride) == ('row_index', ROWS, ROWS)
        assert array_msg.layout.data_offset == 0
        data = as_array(array_msg.data, np.float32)
        # grid_map: index (r, c) lies at centre + length / 2 - (index + 0.5) * resolution, and
        # is stored column-major at c * rows + r.
        for r in range(ROWS):
            for c in range(COLS):
                x = centre.x + info.length_x / 2 - (r + 0.5) * info.resolution
                y = centre.y + info.length_y / 2 - (c + 0.5) * info.resolution
                i, j = spec_cell(x, y)
                value = data[c * ROWS + r]
                if observed[i, j]:
                    assert value == layers[name][i, j], (name, r, c)
                else:
                    assert math.isnan(value)
    # Cell (0, 0) is the corner at maximum x and maximum y.
    assert as_array(msg.data[0].data, np.float32)[0] == layers['cell_id'][ROWS - 1, COLS - 1]


def test_grid_map_reads_back(family) -> None:
    layers, observed = layers_and_observed()
    back = grid_map_to_layers(
        to_grid_map(layers, observed, SPEC, make_header(family, 0, 'l'), family)
    )
    assert list(back) == ['cell_id', 'height']
    for name, layer in layers.items():
        np.testing.assert_array_equal(back[name], np.where(observed, layer, np.nan))


def test_occupancy_grid_reads_back(family) -> None:
    layers, observed = layers_and_observed()
    grids = to_occupancy_grids(
        layers,
        observed,
        SPEC,
        make_header(family, 0, 'l'),
        family,
        scaling={'cell_id': (0.0, 100.0)},
    )
    back = occupancy_grid_to_array(grids['cell_id'])
    np.testing.assert_array_equal(back, np.where(observed, layers['cell_id'], -1))


def test_bad_layers_raise(family) -> None:
    layers, observed = layers_and_observed()
    header = make_header(family, 0, 'lidar')
    with pytest.raises(MessageError, match=r"layer 'cell_id' has shape \(5, 9\)"):
        to_occupancy_grids({'cell_id': layers['cell_id'].T}, observed, SPEC, header, family)
    with pytest.raises(MessageError, match='observed must be'):
        to_grid_map(layers, observed.astype(np.uint8), SPEC, header, family)
    with pytest.raises(MessageError, match='observed must be'):
        to_grid_map(layers, observed.T, SPEC, header, family)
    with pytest.raises(MessageError, match='not numeric'):
        to_grid_map({'s': np.full((ROWS, COLS), 'a')}, observed, SPEC, header, family)
