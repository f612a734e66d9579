"""NodeCore, driven through bags written with rosbags: what the node and replay run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from node_fixtures import random_model_file, street_cloud

from msg_adapters.detections import from_detection3d_array
from msg_adapters.families import RosbagsFamily, make_header, stamp_to_ns
from msg_adapters.grid import occupancy_grid_to_array
from msg_adapters.pointcloud2 import from_xyzi
from topnet_ros.errors import ConfigError
from topnet_ros.node_core import InputMonitor, NodeConfig, NodeCore, load_pipeline

rosbags = pytest.importorskip('rosbags')


@pytest.fixture(scope='module')
def typestore():
    from msg_adapters.typestore import jazzy_typestore

    return jazzy_typestore()


@pytest.fixture(scope='module')
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_model_file(tmp_path_factory.mktemp('model') / 'random.pt')


def zero_threshold_config(model_file: Path, **changes: object) -> NodeConfig:
    thresholds = {f'score_threshold.{c}': 0.0 for c in ('car', 'pedestrian', 'cyclist')}
    return NodeConfig.from_parameters({'model_path': str(model_file), **thresholds, **changes})


def write_cloud_bag(path: Path, typestore, clouds: list[np.ndarray]) -> list[int]:
    from rosbags.rosbag2 import Writer

    family = RosbagsFamily(typestore)
    stamps = [1_600_000_000_000_000_000 + k * 100_000_000 for k in range(len(clouds))]
    with Writer(path, version=9) as writer:
        conn = writer.add_connection(
            '/kitti/velo/pointcloud', 'sensor_msgs/msg/PointCloud2', typestore=typestore
        )
        for stamp, cloud in zip(stamps, clouds):
            msg = from_xyzi(cloud, make_header(family, stamp, 'velo_link'), family)
            writer.write(conn, stamp, typestore.serialize_cdr(msg, conn.msgtype))
    return stamps


def read_clouds(path: Path, typestore) -> list:
    from rosbags.rosbag2 import Reader

    with Reader(path) as reader:
        return [
            typestore.deserialize_cdr(raw, conn.msgtype)
            for conn, _, raw in reader.messages()
        ]  # fmt: skip


def test_bag_clouds_through_nodecore_equal_the_pipeline(tmp_path: Path, typestore, model_file):
    clouds = [street_cloud(seed) for seed in range(3)]
    stamps = write_cloud_bag(tmp_path / 'in', typestore, clouds)
    config = zero_threshold_config(model_file)
    pipeline = load_pipeline(config)
    core = NodeCore(pipeline, config, RosbagsFamily(typestore))
    for msg, cloud, stamp in zip(read_clouds(tmp_path / 'in', typestore), clouds, stamps):
        out = core.process(msg)
        assert out.error is None and out.stamp_ns == stamp
        assert stamp_to_ns(out.detections.header) == stamp
        assert out.detections.header.frame_id == 'velo_link'
        direct = pipeline(cloud, fov=core.fov)
        got = from_detection3d_array(out.detections, pipeline.class_names)
        assert len(got) == len(direct.detections) > 0
        np.testing.assert_allclose(got.data, direct.detections.data, atol=1e-6)
        np.testing.assert_array_equal(got.label, direct.detections.label)
        np.testing.assert_allclose(got.score, direct.detections.score, atol=1e-6)
        # The grid layer topics carry the same grid (as 0-100 values, -1 unobserved).
        occ = occupancy_grid_to_array(out.grids['observations'])
        assert np.array_equal(occ >= 0, direct.grid.observed)
        assert out.grid_map is not None and len(out.markers.markers) == 1 + 2 * len(got)
    assert core.processed == 3 and core.bad == 0


def test_bad_clouds_are_counted_not_raised(typestore, model_file) -> None:
    family = RosbagsFamily(typestore)
    config = zero_threshold_config(model_file)
    core = NodeCore(load_pipeline(config), config, family)
    good = from_xyzi(street_cloud(1), make_header(family, 10**9, 'velo'), family)
    short = typestore.types['sensor_msgs/msg/PointCloud2'](
        header=good.header, height=1, width=good.width, fields=good.fields,
        is_bigendian=False, point_step=16, row_step=good.row_step,
        data=good.data[:100], is_dense=True,
    )  # fmt: skip
    no_xyz = typestore.types['sensor_msgs/msg/PointCloud2'](
        header=good.header, height=1, width=good.width, fields=good.fields[3:],
        is_bigendian=False, point_step=16, row_step=good.row_step,
        data=good.data, is_dense=True,
    )  # fmt: skip
    for bad in (short, no_xyz):
        out = core.process(bad)
        assert out.error is not None and out.detections is None
    assert 'row_step' in core.last_error or 'x' in core.last_error
    assert core.process(good).error is None
    assert (core.bad, core.processed, core.received) == (2, 1, 3)
    status = core.status()
    assert status['bad_clouds'] == '2' and status['clouds_processed'] == '1'


def test_unwanted_outputs_are_not_built(typestore, model_file) -> None:
    from topnet_ros.node_core import Wanted

    family = RosbagsFamily(typestore)
    config = zero_threshold_config(model_file)
    core = NodeCore(load_pipeline(config), config, family)
    msg = from_xyzi(street_cloud(2), make_header(family, 5, 'velo'), family)
    out = core.process(msg, Wanted(detections=True, markers=False, layers=(), grid_map=False))
    assert out.detections is not None
    assert out.markers is None and out.grids == {} and out.grid_map is None


def test_input_monitor_counts_gaps_in_stamps() -> None:
    monitor = InputMonitor()
    stamps = [k * 100_000_000 for k in (0, 1, 2, 3, 6, 7, 8, 10)]  # 4, 5 and 9 missing
    missing = [monitor.observe(s, s / 1e9) for s in stamps]
    assert missing == [0, 0, 0, 0, 2, 0, 0, 1]
    assert monitor.missing == 3
    assert monitor.rate_hz() == pytest.approx(7 / 1.0)


@pytest.mark.parametrize(
    ('name', 'value'),
    [('device', 'tpu'), ('fov', 'wide'), ('qos_reliability', 'sometimes'), ('qos_depth', 0),
     ('score_threshold.car', 1.5), ('publish_layers', ['intensity', 'colour']),
     ('intensity_scale', 0.0), ('nms_iou', 2.0), ('fov_min_deg', 50.0)],
)  # fmt: skip
def test_invalid_parameters_name_the_parameter(name: str, value: object) -> None:
    with pytest.raises(ConfigError, match=name.replace('.', r'\.')):
        NodeConfig.from_parameters({name: value})


def test_parameter_types_are_checked() -> None:
    with pytest.raises(ConfigError, match='qos_depth'):
        NodeConfig.from_parameters({'qos_depth': 2.5})
    with pytest.raises(ConfigError, match='publish_markers'):
        NodeConfig.from_parameters({'publish_markers': 'yes'})
    with pytest.raises(ConfigError, match='unknown parameters'):
        NodeConfig.from_parameters({'score_threshold.bus': 0.5})
    config = NodeConfig.from_parameters({'score_threshold.car': 0.7, 'qos_depth': 3})
    assert config.score_thresholds() == {'Car': 0.7} and config.qos_depth == 3
    # Negative (the default): the model file's tuned threshold; NaN is refused.
    assert NodeConfig().score_thresholds() == {}
    with pytest.raises(ConfigError, match=r'score_threshold\.cyclist'):
        NodeConfig.from_parameters({'score_threshold.cyclist': float('nan')})
    assert NodeConfig.from_parameters(config.parameters()) == config
