"""The model the package ships: it loads as data only and finds the near cars of real scans.

The README's table of the real KITTI frames says what the shipped weights find at their own
score thresholds (what the node publishes); these tests hold the weights to the part of it
that matters most, so that a retrained file that loses it does not ship unnoticed.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from topnet_ros.data import kitti
from topnet_ros.detector.box_ops import rotated_iou
from topnet_ros.detector.checkpoint import read_checkpoint
from topnet_ros.pipeline import Pipeline, default_int8_model_path, default_model_path

CLASSES = ('Car', 'Pedestrian', 'Cyclist')


def test_the_file_is_small_weights_and_config_with_tuned_thresholds() -> None:
    path = default_model_path()
    assert path.stat().st_size < 50e6
    content = read_checkpoint(path)  # torch.load(weights_only=True)
    assert set(content) == {
        'format',
        'version',
        'model_config',
        'feature_set',
        'state_dict',
        'metadata',
    }
    assert tuple(content['model_config']['class_names']) == CLASSES
    thresholds = content['metadata']['score_thresholds']
    assert set(thresholds) == set(CLASSES)
    assert all(0.0 < t < 1.0 for t in thresholds.values())


@pytest.fixture(scope='module')
def shipped() -> Pipeline:
    torch.set_num_threads(1)
    return Pipeline.from_checkpoint(default_model_path(), tuned_thresholds=True)


@pytest.fixture(scope='module')
def shipped_int8() -> Pipeline:
    pytest.importorskip('onnxruntime')
    return Pipeline.from_checkpoint(default_int8_model_path(), tuned_thresholds=True)


def test_the_int8_copy_is_of_the_shipped_weights() -> None:
    pytest.importorskip('onnx')
    from topnet_ros.detector.checkpoint import load_model
    from topnet_ros.detector.onnx_model import boundary_layers, read_onnx

    path = default_int8_model_path()
    assert path.stat().st_size < 5e6
    file = read_onnx(path)
    assert file.quantization == 'int8_static'
    # Made from today's default.pt: a retrained default.pt needs a new copy (README).
    digest = hashlib.sha256(default_model_path().read_bytes()).hexdigest()
    assert file.metadata['int8_of'] == {'file': 'default.pt', 'sha256': digest}
    torch_file = load_model(default_model_path())
    assert file.config == torch_file.config
    assert file.metadata['score_thresholds'] == torch_file.metadata['score_thresholds']
    # The first and last layers are float32 (int8_static's recipe), the rest int8.
    kept = set(boundary_layers(file.proto))
    producer = {o: n.op_type for n in file.proto.graph.node for o in n.output}
    for node in file.proto.graph.node:
        if node.op_type in ('Conv', 'Gemm'):
            assert (producer.get(node.input[1]) == 'DequantizeLinear') == (node.name not in kept)


def _frame(samples: Path, frame_id: str) -> tuple[np.ndarray, kitti.Calibration, list]:
    split = samples / 'training'
    points = kitti.read_velodyne(split / 'velodyne' / f'{frame_id}.bin')
    calib = kitti.read_calib(split / 'calib' / f'{frame_id}.txt')
    return points, calib, kitti.read_label(split / 'label_2' / f'{frame_id}.txt')


@pytest.mark.parametrize('int8', [False, True], ids=['fp32', 'int8'])
@pytest.mark.parametrize(('frame_id', 'car_range_m'), [('000003', 13.5), ('000004', 41.6)])
def test_finds_the_labelled_car_of_a_real_scan(
    kitti_samples: Path,
    request: pytest.FixtureRequest,
    frame_id: str,
    car_range_m: float,
    int8: bool,
) -> None:
    shipped = request.getfixturevalue('shipped_int8' if int8 else 'shipped')
    points, calib, objects = _frame(kitti_samples, frame_id)
    labelled = kitti.objects_to_boxes(objects, calib, CLASSES)
    ranges = np.hypot(labelled.data[:, 0], labelled.data[:, 1])
    (index,) = np.flatnonzero((labelled.label == 0) & (np.abs(ranges - car_range_m) < 0.5))
    found = shipped(points).detections
    cars = found.bev()[found.label == 0]
    assert len(cars) > 0, f'no car detected in {frame_id}'
    iou = rotated_iou(torch.from_numpy(labelled.bev()[[index]]), torch.from_numpy(cars))
    assert iou.max().item() >= 0.5, f'{frame_id}: best IoU {iou.max().item():.2f}'


def test_the_commands_take_the_shipped_models_by_name(
    kitti_samples: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip('onnxruntime')
    from topnet_ros.commands import cli
    from topnet_ros.pipeline import model_path_of

    assert model_path_of('default') == default_model_path()
    assert model_path_of('default-int8') == default_int8_model_path()
    assert model_path_of('runs/x/model.pt') == Path('runs/x/model.pt')
    args = ['eval', '--data', str(kitti_samples), '--workers', '0', '--model']
    assert cli.main([*args, 'default-int8']) == 0
    out = capsys.readouterr().out
    assert 'default-int8.onnx' in out and 'Car' in out
