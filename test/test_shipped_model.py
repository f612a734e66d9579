"""The model the package ships: it loads as data only and finds the near cars of real scans.

The README's table of the real KITTI frames says what the shipped weights find at their own
score thresholds (what the node publishes); these tests hold the weights to the part of it
that matters most, so that a retrained file that loses it does not ship unnoticed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from topnet_ros.data import kitti
from topnet_ros.detector.box_ops import rotated_iou
from topnet_ros.detector.checkpoint import read_checkpoint
from topnet_ros.pipeline import Pipeline, default_model_path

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


def _frame(samples: Path, frame_id: str) -> tuple[np.ndarray, kitti.Calibration, list]:
    split = samples / 'training'
    points = kitti.read_velodyne(split / 'velodyne' / f'{frame_id}.bin')
    calib = kitti.read_calib(split / 'calib' / f'{frame_id}.txt')
    return points, calib, kitti.read_label(split / 'label_2' / f'{frame_id}.txt')


@pytest.mark.parametrize(('frame_id', 'car_range_m'), [('000003', 13.5), ('000004', 41.6)])
def test_finds_the_labelled_car_of_a_real_scan(
    kitti_samples: Path, shipped: Pipeline, frame_id: str, car_range_m: float
) -> None:
    points, calib, objects = _frame(kitti_samples, frame_id)
    labelled = kitti.objects_to_boxes(objects, calib, CLASSES)
    ranges = np.hypot(labelled.data[:, 0], labelled.data[:, 1])
    (index,) = np.flatnonzero((labelled.label == 0) & (np.abs(ranges - car_range_m) < 0.5))
    found = shipped(points).detections
    cars = found.bev()[found.label == 0]
    assert len(cars) > 0, f'no car detected in {frame_id}'
    iou = rotated_iou(torch.from_numpy(labelled.bev()[[index]]), torch.from_numpy(cars))
    assert iou.max().item() >= 0.5, f'{frame_id}: best IoU {iou.max().item():.2f}'
