"""Object shapes stay inside their label box and look like their class from outside."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topnet_ros.data.sim import raycast as rc
from topnet_ros.data.sim.primitives import Placement, PrimitiveBuffer, convex_hull_2d
from topnet_ros.data.sim.scene import CLASS_SIZES
from topnet_ros.data.sim.shapes import BUILDERS


def _shoot(arr, rng: np.random.Generator, box: np.ndarray, n: int = 6000):
    """Rays from all around (8-20 m away, from below the horizon to high above) at the box."""
    x, y, zc, l, w, h, _ = box
    el = np.radians(rng.uniform(-5.0, 70.0, n))
    az = rng.uniform(-math.pi, math.pi, n)
    dist = rng.uniform(8.0, 20.0, n)
    origins = np.column_stack(
        [
            x + dist * np.cos(el) * np.cos(az),
            y + dist * np.cos(el) * np.sin(az),
            zc + dist * np.sin(el),
        ]
    )
    aim = np.column_stack([x, y, zc]) + rng.uniform(-0.6, 0.6, (n, 3)) * [l, w, h]
    dirs = aim - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Shift the scene so the rays start near the z axis; bins then only need a small pad.
    ground = np.zeros(rc.N_GROUND)
    ground[rc.G_Z0] = -100.0
    ground[rc.G_CPSI] = 1.0
    everything = (
        np.array([0, len(arr.prim_type)], np.int64),
        np.arange(len(arr.prim_type), dtype=np.int32),
    )
    t, code, _ = rc.cast_rays(
        origins,
        dirs,
        100.0,
        np.arange(n, dtype=np.int64),
        arr.prim_type,
        arr.prim_par,
        arr.prim_obj,
        arr.plane_start,
        arr.plane_count,
        arr.planes,
        everything[0],
        everything[1],
        ground,
        np.zeros(0),
        np.zeros(1),
        np.zeros(1),
        3,
    )
    hit = code >= 0
    return origins[hit] + t[hit, None] * dirs[hit], code[hit]


@pytest.mark.parametrize('cls', sorted(BUILDERS))
def test_every_part_of_an_object_lies_inside_its_label_box(cls: str) -> None:
    rng = np.random.default_rng(sum(map(ord, cls)))
    for _ in range(3):
        h, w, l = CLASS_SIZES[cls].draw(rng, spread=1.5)
        yaw = rng.uniform(-math.pi, math.pi)
        buf = PrimitiveBuffer()
        BUILDERS[cls](Placement(buf, 1.0, -2.0, -1.7, yaw, 0), l, w, h, rng)
        arr = buf.arrays()
        # A shape, not one box (Misc includes plain containers).
        assert len(arr.prim_type) >= (1 if cls == 'Misc' else 4)
        box = np.array([1.0, -2.0, -1.7 + h / 2, l, w, h, yaw])
        pts, _ = _shoot(arr, rng, box)
        assert len(pts) > 500
        c, s = math.cos(yaw), math.sin(yaw)
        d = pts - box[:3]
        lx = c * d[:, 0] + s * d[:, 1]
        ly = -s * d[:, 0] + c * d[:, 1]
        lz = d[:, 2]
        tol = 1e-6
        assert np.abs(lx).max() <= l / 2 + tol
        assert np.abs(ly).max() <= w / 2 + tol
        assert np.abs(lz).max() <= h / 2 + tol
        # The object fills its box: hits reach near every face.
        assert lx.max() > l / 2 - 0.3 and lx.min() < -l / 2 + 0.3
        assert lz.max() > h / 2 - 0.2 and lz.min() < -h / 2 + 0.35


def test_car_is_shaped_not_a_box() -> None:
    rng = np.random.default_rng(2)
    buf = PrimitiveBuffer()
    BUILDERS['Car'](Placement(buf, 0.0, 0.0, 0.0, 0.0, 0), 4.0, 1.7, 1.5, rng)
    arr = buf.arrays()
    box = np.array([0.0, 0.0, 0.75, 4.0, 1.7, 1.5, 0.0])
    pts, _ = _shoot(arr, rng, box, 20000)
    top = pts[:, 2] > 1.35
    # The roof is shorter and narrower than the body: a cabin, not a box.
    assert np.ptp(pts[top, 0]) < 0.7 * 4.0
    assert np.ptp(pts[top, 1]) < 0.95 * 1.7
    low = pts[:, 2] < 0.1
    # Near the ground only the wheels: four tyre patches, not the whole footprint.
    assert low.any() and np.all(np.abs(pts[low, 0]) > 0.6)


def test_convex_hull_drops_inner_points() -> None:
    pts = np.array([[0, 0], [2, 0], [2, 1], [0, 1], [1, 0.5], [1, 0]], np.float64)
    hull = convex_hull_2d(pts)
    assert sorted(map(tuple, hull)) == [(0.0, 0.0), (0.0, 1.0), (2.0, 0.0), (2.0, 1.0)]
