"""A synthetic HDL-64E-like scan of a street, in numpy alone (no simulator kernels to compile).

The node warms up on it: a scan of the size and structure of a real one (about 100k points in
64 rings, a ground plane, walls, parked cars and pedestrians) takes every path a real cloud
takes, where an empty scan skips the boxes and most of the gridding.

Frame: the sensor's (x forward, y left, z up, metres), the sensor at KITTI's height above
the ground (kitti_constants); intensity in [0, 1].
"""

from __future__ import annotations

import numpy as np

from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

# The HDL-64E: 64 beams from +2 to -24.9 degrees, about 2000 firings a turn at 10 Hz.
ELEVATIONS_DEG = np.linspace(2.0, -24.9, 64)
AZIMUTH_STEPS = 2000
MAX_RANGE_M = 120.0
SENSOR_HEIGHT_M = KITTI_SENSOR_HEIGHT_M

# Boxes standing on the ground: (x, y, length, width, height, yaw_rad) in metres.
_OBJECTS = (
    (8.0, -3.5, 4.2, 1.8, 1.5, 0.05),
    (15.0, 3.2, 4.5, 1.9, 1.6, -0.02),
    (23.0, -3.8, 3.9, 1.7, 1.45, 0.1),
    (32.0, 6.0, 4.3, 1.8, 1.5, 1.55),
    (12.0, 6.5, 0.6, 0.6, 1.75, 0.0),
    (18.0, -7.0, 0.6, 0.6, 1.7, 0.0),
    (27.0, 1.0, 1.8, 0.6, 1.7, 0.3),
)
_WALL_Y_M = (-11.0, 13.0)  # house fronts on both sides


def _box_hits(dirs: np.ndarray, azimuth: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    """Ray lengths from the sensor to one upright box (inf where a ray misses it).

    Only the rays within the box's azimuth span are tested (slab test in the box frame).
    """
    x, y, length, width, height, yaw = box
    t = np.full(len(dirs), np.inf)
    reach = np.arctan2(np.hypot(length, width) / 2, np.hypot(x, y))
    off = (azimuth - np.arctan2(y, x) + np.pi) % (2 * np.pi) - np.pi
    near_az = np.abs(off) <= reach
    d = dirs[near_az]
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # sensor -> box frame
    o = rot @ -np.array([x, y, -SENSOR_HEIGHT_M + height / 2])
    d = d @ rot.T
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    half = np.array([length, width, height]) / 2
    t1, t2 = (-half - o) / d, (half - o) / d
    near = np.minimum(t1, t2).max(axis=1)
    far = np.maximum(t1, t2).min(axis=1)
    t[near_az] = np.where((far >= near) & (near > 0), near, np.inf)
    return t


def street_scan(seed: int = 0) -> np.ndarray:
    """One synthetic 360-degree scan of a street with cars, pedestrians and house fronts.

    Args:
        seed: seeds the range noise and the intensities.

    Returns:
        (N, 4) float32 [x, y, z, intensity] in the sensor frame, N about 100k.
    """
    rng = np.random.default_rng(seed)
    elevation = np.deg2rad(ELEVATIONS_DEG)[:, None]
    azimuth = np.linspace(-np.pi, np.pi, AZIMUTH_STEPS, endpoint=False)[None, :]
    elevation, azimuth = np.broadcast_arrays(elevation, azimuth)
    elevation, azimuth = elevation.reshape(-1), azimuth.reshape(-1)  # (R,) one per ray
    dirs = np.c_[
        np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)
    ]
    hits = {}
    with np.errstate(divide='ignore'):
        hits['ground'] = np.where(dirs[:, 2] < 0, -SENSOR_HEIGHT_M / dirs[:, 2], np.inf)
        walls = [np.where(dirs[:, 1] * w > 0, w / dirs[:, 1], np.inf) for w in _WALL_Y_M]
    hits['wall'] = np.minimum(*walls)
    hits['object'] = np.min([_box_hits(dirs, azimuth, box) for box in _OBJECTS], axis=0)
    kinds = list(hits)
    ranges = np.stack([hits[k] for k in kinds])  # (K, R)
    nearest = np.argmin(ranges, axis=0)
    t = ranges[nearest, np.arange(len(dirs))]
    keep = np.isfinite(t) & (t < MAX_RANGE_M)
    t = t[keep] + rng.normal(0.0, 0.02, keep.sum())
    xyz = dirs[keep] * t[:, None]
    # Asphalt is dark, house fronts brighter, cars (paint, plates) the brightest.
    mean = np.array([0.15, 0.35, 0.55])[nearest[keep]]
    intensity = np.clip(mean + rng.normal(0.0, 0.08, keep.sum()), 0.0, 1.0)
    return np.c_[xyz, intensity].astype(np.float32)
