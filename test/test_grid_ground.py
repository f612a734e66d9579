"""Robust ground plane: recovery under outliers, the Cauchy optimum, fallbacks, KITTI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from topnet_ros.grid.ground import (
    above_plane_mask,
    fit_ground_plane,
    height_above_plane,
    nominal_plane,
)


def tilted_scene(seed: int = 0, outliers: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A road tilted 2 degrees about y, 0.25 m below nominal, plus walls and cars."""
    rng = np.random.default_rng(seed)
    slope = math.tan(math.radians(2.0))
    xy = rng.uniform((2.0, -15.0), (40.0, 15.0), size=(6000, 2))
    z = -1.98 + slope * xy[:, 0] + rng.normal(0.0, 0.02, 6000)
    road = np.column_stack([xy, z])
    clutter = np.column_stack(
        [
            rng.uniform(2.0, 40.0, outliers),
            rng.uniform(-15.0, 15.0, outliers),
            rng.uniform(-1.8, 0.5, outliers),
        ]
    )
    normal = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)
    truth = np.append(normal, 1.98 * normal[2])
    return np.concatenate([road, clutter]).astype(np.float32), truth


def cauchy_cost(xyz: np.ndarray, plane: np.ndarray, scale: float = 0.05) -> float:
    e = xyz.astype(np.float64) @ plane[:3] + plane[3]
    return float(np.sum(scale**2 * np.log1p((e / scale) ** 2)))


def test_fit_recovers_a_tilted_offset_road_among_clutter() -> None:
    xyz, truth = tilted_scene()
    fit = fit_ground_plane(xyz, sensor_height=1.73)
    assert fit.fitted, fit.reason
    plane = np.array(fit.plane)
    assert np.linalg.norm(plane[:3]) == pytest.approx(1.0)
    assert math.degrees(math.acos(plane[:3] @ truth[:3])) < 0.1
    assert abs(plane[3] - truth[3]) < 0.005
    # At most 3000 evenly strided candidates; two thirds of the band is road.
    assert fit.candidates <= 3000 and fit.inliers > 0.6 * fit.candidates


def test_fit_is_a_minimum_of_the_cauchy_objective() -> None:
    xyz, _ = tilted_scene(seed=1)
    fit = fit_ground_plane(xyz, max_points=100000)  # every point in the band takes part
    used = xyz[np.abs(xyz[:, 2] + 1.73) < 1.0]
    plane = np.array(fit.plane)
    best = cauchy_cost(used, plane)

    def moved(tilt_x: float, tilt_y: float, offset: float) -> float:
        normal = plane[:3] + np.array([tilt_x, tilt_y, 0.0])
        normal /= np.linalg.norm(normal)
        return cauchy_cost(used, np.append(normal, plane[3] + offset))

    for delta in np.eye(3) * 1e-4:
        up, down = moved(*delta), moved(*-delta)
        assert up > best and down > best  # a minimum along each parameter
        assert abs(up - down) < 0.05 * (up + down - 2 * best)  # gradient ~ 0 (central diff.)


def test_fit_falls_back_to_the_nominal_plane() -> None:
    few = np.zeros((10, 3), dtype=np.float32) - np.array([0, 0, 1.73], dtype=np.float32)
    fit = fit_ground_plane(few, sensor_height=1.73)
    assert not fit.fitted and fit.plane == nominal_plane(1.73) and '10 points' in fit.reason
    # A wall in the band (a steep plane) is not ground.
    rng = np.random.default_rng(0)
    wall = np.column_stack(
        [
            np.full(500, 5.0) + rng.normal(0, 0.01, 500),
            rng.uniform(-5, 5, 500),
            rng.uniform(-2.6, -0.8, 500),
        ]
    )
    fit = fit_ground_plane(wall.astype(np.float32), sensor_height=1.73)
    assert not fit.fitted and 'tilted' in fit.reason and fit.plane == nominal_plane(1.73)
    assert fit_ground_plane(np.zeros((0, 3), np.float32)).fitted is False


def test_ground_split_uses_the_signed_height() -> None:
    plane = nominal_plane(1.73)
    points = np.array(
        [[0, 0, -1.73, 0], [0, 0, -1.54, 0], [0, 0, -1.52, 0], [0, 0, -3.0, 0]], dtype=np.float32
    )
    np.testing.assert_allclose(
        height_above_plane(points, plane), [0, 0.19, 0.21, -1.27], atol=1e-6
    )
    assert above_plane_mask(points, plane, 0.2).tolist() == [False, False, True, False]
    within = np.array([True, True, False, True])
    assert above_plane_mask(points, plane, 0.2, within).tolist() == [False] * 4


def test_kitti_ground_is_near_the_mounting_height(kitti_samples: Path) -> None:
    from topnet_ros.data.kitti import read_velodyne

    for frame in ('000001', '000003', '000004'):
        points = read_velodyne(kitti_samples / 'training' / 'velodyne' / f'{frame}.bin')
        fit = fit_ground_plane(points[points[:, 0] > 0, :3], sensor_height=1.73)
        assert fit.fitted, fit.reason
        # 000003's road falls away to one side: a 3 degree plane, 0.13 m above nominal.
        assert abs(fit.height_at_origin_m + 1.73) < 0.2 and fit.tilt_deg < 5.0
        ground = ~above_plane_mask(points, fit.plane, 0.2)
        assert 0.3 < ground.mean() < 0.8
