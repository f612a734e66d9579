"""Field-of-view crops: angles, camera projection, and the KITTI calibration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from topnet_ros.errors import ConfigError
from topnet_ros.grid import AngleFov, GridSpec, ImageFov, build_grid


def cloud_at_angles(degrees: list[float], radius: float = 10.0) -> np.ndarray:
    rad = np.radians(degrees)
    points = np.zeros((len(degrees), 4), dtype=np.float32)
    points[:, 0] = radius * np.cos(rad)
    points[:, 1] = radius * np.sin(rad)
    return points


def test_angle_fov_keeps_the_wedge_about_plus_x() -> None:
    angles = [0.0, -39.9, 40.9, -40.1, 41.1, 90.0, 179.0, -179.0, -90.0]
    mask = AngleFov(-40.0, 41.0).mask(cloud_at_angles(angles))
    assert mask.tolist() == [True, True, True, False, False, False, False, False, False]


def test_angle_fov_wider_than_half_a_turn_and_full_turn() -> None:
    angles = [0.0, 100.0, -100.0, 150.0, -150.0, 179.0]
    wide = AngleFov(-120.0, 120.0).mask(cloud_at_angles(angles))
    assert wide.tolist() == [True, True, True, False, False, False]
    assert AngleFov(-180.0, 180.0).mask(cloud_at_angles(angles)).all()
    # Against atan2 on a random cloud, for an asymmetric wedge that straddles 180 degrees.
    rng = np.random.default_rng(0)
    points = np.zeros((5000, 4), dtype=np.float32)
    points[:, :2] = rng.normal(size=(5000, 2))
    angle = np.degrees(np.arctan2(points[:, 1].astype(np.float64), points[:, 0]))
    fov = AngleFov(100.0, 300.0)
    expected = (angle >= 100.0) | (angle <= 300.0 - 360.0)
    np.testing.assert_array_equal(fov.mask(points), expected)


def test_angle_fov_refuses_an_empty_wedge() -> None:
    with pytest.raises(ConfigError, match='max_deg'):
        AngleFov(10.0, 10.0)


# A pinhole camera 1 m in front of the sensor looking along +x: image u right (-y), v down
# (-z), 100 x 50 px, focal length 50 px, principal point at the centre.
K = np.array([[50.0, 0.0, 50.0], [0.0, 50.0, 25.0], [0.0, 0.0, 1.0]])
R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # velo -> camera axes
T = np.array([0.0, 0.0, -1.0])  # camera at x = +1 m
PINHOLE = K @ np.hstack([R, T[:, None]])


def test_image_fov_keeps_points_that_project_into_the_image() -> None:
    fov = ImageFov(PINHOLE, image_size=(100, 50))
    points = np.array(
        [
            [11.0, 0.0, 0.0, 0],  # straight ahead: centre pixel
            [11.0, 9.9, 0.0, 0],  # u = 50 - 50 * 9.9 / 10 = 0.5: inside
            [11.0, 10.1, 0.0, 0],  # u < 0: left of the image
            [11.0, -9.9, 0.0, 0],  # u = 99.5
            [11.0, 0.0, 4.9, 0],  # v = 0.5
            [11.0, 0.0, -5.1, 0],  # v > 50: below the image
            [0.5, 0.0, 0.0, 0],  # behind the camera (depth -0.5)
            [-20.0, 0.0, 0.0, 0],  # behind the sensor
        ],
        dtype=np.float32,
    )
    assert fov.mask(points).tolist() == [True, True, False, True, True, False, False, False]


def test_image_fov_validates_its_matrix() -> None:
    with pytest.raises(ConfigError, match=r'\(3, 4\)'):
        ImageFov(np.eye(3))
    with pytest.raises(ConfigError, match='image_size'):
        ImageFov(PINHOLE, image_size=(0, 10))


def test_kitti_frames_crop_to_the_camera_view(kitti_samples: Path) -> None:
    from topnet_ros.data.kitti import read_calib, read_velodyne

    root = kitti_samples / 'training'
    for frame in ('000001', '000003', '000004'):
        points = read_velodyne(root / 'velodyne' / f'{frame}.bin')
        calib = read_calib(root / 'calib' / f'{frame}.txt')
        fov = ImageFov.from_calibration(calib)
        mask = fov.mask(points)
        # A plain numpy projection gives the same crop.
        hom = np.hstack([points[:, :3].astype(np.float64), np.ones((len(points), 1))])
        uvw = hom @ calib.velo_to_image_matrix().T
        with np.errstate(divide='ignore', invalid='ignore'):
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        expected = (uvw[:, 2] > 0) & (u >= 0) & (u < 1242) & (v >= 0) & (v < 375)
        np.testing.assert_array_equal(mask, expected)
        # About a sixth of a scan is in the camera view; the angle crop is a little wider.
        assert 0.10 < mask.mean() < 0.25
        angle = AngleFov().mask(points)
        assert mask.sum() <= angle.sum() < 1.5 * mask.sum()
        grid = build_grid(points, GridSpec(), 'F1', fov=fov)
        assert grid.points_in_fov == int(mask.sum())
        behind = points[:, 0] < 0
        assert not (mask & behind).any()
        x, y = points[:, 0], points[:, 1]
        in_grid = mask & (x >= 0) & (x < 60) & (y >= -30) & (y < 30)
        assert grid.layers['detections'].sum() == np.count_nonzero(in_grid)
