"""Tiny hand-made KITTI-format data sets for the training and dataset tests.

Each frame is a flat ground of points KITTI's sensor height below the sensor and a few boxes
(cars and pedestrians) whose faces are covered with points, written with the real KITTI file
writers and the default calibration, so every reader and the metric see ordinary KITTI frames.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from topnet_ros.boxes import Boxes
from topnet_ros.config import DetectorConfig, GridSpec, ModelConfig, model_preset
from topnet_ros.data import kitti
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M as SENSOR_HEIGHT_M

# (length, width, height) m and reflectance per class.
SIZES = {'Car': (3.9, 1.6, 1.5), 'Pedestrian': (0.8, 0.6, 1.75)}
REFLECTANCE = {'Car': 0.7, 'Pedestrian': 0.35}
# A grid that holds every toy object: 24 m x 24 m at 0.15 m (160 x 160 cells).
TOY_GRID = GridSpec((0.0, 24.0), (-12.0, 12.0), 0.15)


def toy_model_config(name: str = 'toy') -> ModelConfig:
    """The 'default' preset's detector on the toy grid, with two classes."""
    det = model_preset('default').detector
    det = DetectorConfig.from_dict({**det.to_dict(), 'rpn_post_nms_train': 100})
    return ModelConfig(name, TOY_GRID, 'F1', det, ('Car', 'Pedestrian'))


def box_surface_points(box: np.ndarray, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) points on the four sides and the top of a box [x y z l w h yaw] (sensor frame)."""
    x, y, z, length, width, height, yaw = box
    faces = []
    for along, across in ((length, width), (width, length)):
        n_a, n_h = max(int(along / spacing), 2), max(int(height / spacing), 2)
        a, h = np.meshgrid(np.linspace(-0.5, 0.5, n_a), np.linspace(-0.5, 0.5, n_h))
        for side in (-0.5, 0.5):
            local = np.c_[a.ravel() * along, np.full(a.size, side * across), h.ravel() * height]
            if along == width:  # the front and back faces: swap the in-plane axes
                local = local[:, [1, 0, 2]]
            faces.append(local)
    n_l, n_w = max(int(length / spacing), 2), max(int(width / spacing), 2)
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, n_l), np.linspace(-0.5, 0.5, n_w))
    faces.append(np.c_[u.ravel() * length, v.ravel() * width, np.full(u.size, 0.5 * height)])
    local = np.concatenate(faces)
    local += rng.normal(0.0, 0.01, local.shape)
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local[:, :2] @ np.array([[c, s], [-s, c]])
    return np.c_[xy[:, 0] + x, xy[:, 1] + y, local[:, 2] + z]


def toy_frame(rng: np.random.Generator, n_cars: int = 3, n_pedestrians: int = 2) -> tuple:
    """One scene: (points (N, 4) float32, Boxes with labels 0 = Car, 1 = Pedestrian)."""
    boxes: list[list[float]] = []
    labels: list[int] = []
    for cls, count in (('Car', n_cars), ('Pedestrian', n_pedestrians)):
        length, width, height = SIZES[cls]
        for _ in range(count):
            for _attempt in range(100):
                x = rng.uniform(6.0, 20.0)
                y = rng.uniform(-0.45, 0.45) * x
                if all(np.hypot(x - b[0], y - b[1]) > 5.0 for b in boxes):
                    break
            yaw = rng.uniform(-np.pi, np.pi)
            z = -SENSOR_HEIGHT_M + height / 2
            boxes.append([x, y, z, length, width, height, yaw])
            labels.append(0 if cls == 'Car' else 1)
    data = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    gx, gy = np.meshgrid(np.arange(1.0, 24.0, 0.3), np.arange(-12.0, 12.0, 0.3))
    ground = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -SENSOR_HEIGHT_M)]
    ground[:, :2] += rng.uniform(-0.1, 0.1, (len(ground), 2))
    parts = [np.c_[ground, np.full(len(ground), 0.1)]]
    for box, label in zip(data, labels, strict=True):
        surface = box_surface_points(box, 0.12, rng)
        cls = 'Car' if label == 0 else 'Pedestrian'
        parts.append(np.c_[surface, np.full(len(surface), REFLECTANCE[cls])])
    points = np.concatenate(parts).astype(np.float32)
    return points, Boxes(data, np.array(labels), np.ones(len(labels)))


def write_toy_split(
    root: Path, n_frames: int, seed: int = 0, n_val: int = 0, same_val: bool = False
) -> Path:
    """Write ROOT/training/{velodyne,label_2,calib} and ROOT/ImageSets/{train,val}.txt.

    Args:
        root: the KITTI root to create.
        n_frames: training frames ('000000', ...).
        seed: the scenes' seed.
        n_val: further frames listed in val.txt (after the training ones).
        same_val: list the training frames in val.txt too (an overfitting check).

    Returns:
        The split folder ROOT/training.
    """
    rng = np.random.default_rng(seed)
    split = root / 'training'
    calib = kitti.default_calibration()
    names = ['Car', 'Pedestrian']
    ids = [f'{i:06d}' for i in range(n_frames + n_val)]
    for frame_id in ids:
        points, boxes = toy_frame(rng)
        objects = [
            replace(o, truncated=0.0, occluded=0, score=None)
            for o in kitti.boxes_to_objects(boxes, calib, names)
        ]
        kitti.write_velodyne(split / 'velodyne' / f'{frame_id}.bin', points)
        kitti.write_label(split / 'label_2' / f'{frame_id}.txt', objects)
        kitti.write_calib(split / 'calib' / f'{frame_id}.txt', calib)
    sets = root / 'ImageSets'
    sets.mkdir(parents=True, exist_ok=True)
    train = ids[:n_frames]
    val = train if same_val else ids[n_frames:]
    (sets / 'train.txt').write_text(''.join(f'{i}\n' for i in train))
    (sets / 'val.txt').write_text(''.join(f'{i}\n' for i in val))
    return split
