"""Ground-truth sampling: the bank, the fit tests, ground alignment and occlusion."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from topnet_ros.boxes import Boxes
from topnet_ros.data.paste import (
    BankObject,
    ObjectBank,
    PasteConfig,
    paste_objects,
    points_in_box,
)
from topnet_ros.errors import ConfigError, DataError

CLASSES = ('Car', 'Pedestrian')
GROUND_Z = -1.73


def ground(x_max: float = 30.0, spacing: float = 0.25, z: float = GROUND_Z) -> np.ndarray:
    gx, gy = np.meshgrid(np.arange(1.0, x_max, spacing), np.arange(-10.0, 10.0, spacing))
    return np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, z), np.full(gx.size, 0.2)].astype(
        np.float32
    )


def pedestrian_at(x: float, y: float, bottom_z: float = GROUND_Z) -> BankObject:
    """A 0.6 x 0.6 x 1.7 m column of points standing at (x, y)."""
    box = np.array([x, y, bottom_z + 0.85, 0.6, 0.6, 1.7, 0.0])
    gz, gy = np.meshgrid(np.linspace(-0.8, 0.8, 33), np.linspace(-0.25, 0.25, 26))
    pts = np.c_[
        np.full(gz.size, x - 0.25), y + gy.ravel(), box[2] + gz.ravel(), np.full(gz.size, 0.5)
    ]
    return BankObject(box, pts.astype(np.float32), 'bank/000001')


def test_points_in_box_follows_the_heading() -> None:
    box = np.array([10.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2])  # long side along +y
    pts = np.array([[10.0, 1.9, 0.0], [11.9, 0.0, 0.0], [10.9, 0.0, 0.0], [10.0, 2.1, 0.0]])
    assert points_in_box(pts, box).tolist() == [True, False, True, False]
    assert points_in_box(pts, box, margin_m=0.2).tolist() == [True, False, True, True]


def test_bank_takes_boxes_with_enough_points_and_round_trips(tmp_path: Path) -> None:
    points = np.concatenate([ground(), pedestrian_at(10.0, 2.0).points])
    boxes = Boxes(
        np.stack([pedestrian_at(10.0, 2.0).box, pedestrian_at(20.0, -3.0).box]), np.array([1, 1])
    )
    bank = ObjectBank.from_frames([('000007', points, boxes)], CLASSES, PasteConfig(), 'sim')
    # The box at 20 m holds only ground points below its bottom: not an object.
    assert bank.counts() == {'Car': 0, 'Pedestrian': 1}
    obj = bank.objects['Pedestrian'][0]
    assert obj.source == 'sim/000007' and len(obj.points) == 33 * 26
    again = ObjectBank.load(bank.save(tmp_path / 'bank.npz'))
    assert again.counts() == bank.counts() and again.name == 'sim'
    np.testing.assert_array_equal(again.objects['Pedestrian'][0].points, obj.points)
    np.testing.assert_array_equal(again.objects['Pedestrian'][0].box, obj.box)
    (tmp_path / 'bad.npz').write_bytes(b'not a bank')
    with pytest.raises(DataError, match='not an object bank'):
        ObjectBank.load(tmp_path / 'bad.npz')


def test_bank_keeps_at_most_max_per_class_drawn_from_every_frame() -> None:
    frames = []
    for k in range(10):
        obj = pedestrian_at(10.0 + k, 0.0)
        frames.append((f'{k:06d}', obj.points, Boxes(obj.box[None], np.array([1]))))
    bank = ObjectBank.from_frames(frames, CLASSES, PasteConfig(max_per_class=4), 'b', seed=3)
    sources = [o.source for o in bank.objects['Pedestrian']]
    assert len(sources) == 4 and sources == sorted(sources)


def _paste(points: np.ndarray, boxes: Boxes, obj: BankObject, **config: object):
    bank = ObjectBank({'Pedestrian': [obj]}, 'bank')
    cfg = PasteConfig(counts={'Pedestrian': 1}, **config)  # type: ignore[arg-type]
    return paste_objects(
        points, boxes, bank, cfg, CLASSES, np.random.default_rng(0), ground_z_m=GROUND_Z
    )


def test_an_object_stands_on_the_local_ground_and_casts_its_shadow() -> None:
    scene = ground(z=GROUND_Z + 0.3)  # the road is 0.3 m higher than in the bank's scan
    obj = pedestrian_at(10.0, 0.0)
    points, boxes, n = _paste(scene, Boxes.empty(), obj)
    assert n == 1 and len(boxes) == 1 and boxes.label.tolist() == [1]
    # Moved up onto the road: its bottom at the scene's ground.
    assert boxes.z[0] - boxes.height[0] / 2 == pytest.approx(GROUND_Z + 0.3, abs=1e-6)
    pasted = points[len(points) - len(obj.points) :]
    np.testing.assert_allclose(pasted[:, 2], obj.points[:, 2] + 0.3, atol=1e-6)

    # Its shadow: road points right behind it, seen through the same angles, are gone;
    # those in front of it and beside it stay.
    def count(x0: float, x1: float, y0: float, y1: float, pts: np.ndarray) -> int:
        return int(
            (
                (pts[:, 0] > x0)
                & (pts[:, 0] < x1)
                & (abs(pts[:, 1]) >= y0)
                & (abs(pts[:, 1]) < y1)
                & (pts[:, 2] < GROUND_Z + 0.35)
            ).sum()
        )

    assert count(11.0, 14.0, 0.0, 0.2, scene) > 0
    assert count(11.0, 14.0, 0.0, 0.2, points) == 0
    assert count(5.0, 9.0, 0.0, 0.2, points) == count(5.0, 9.0, 0.0, 0.2, scene)
    assert count(11.0, 14.0, 3.0, 5.0, points) == count(11.0, 14.0, 3.0, 5.0, scene)
    assert points.dtype == np.float32


def test_an_object_is_not_pasted_into_a_wall_or_onto_a_labelled_box() -> None:
    scene = ground()
    obj = pedestrian_at(10.0, 0.0)
    gz, gy = np.meshgrid(np.linspace(0.0, 2.0, 9), np.linspace(-0.3, 0.3, 5))
    wall = np.c_[np.full(gz.size, 10.1), gy.ravel(), GROUND_Z + gz.ravel(), np.full(gz.size, 0.3)]
    walled = np.concatenate([scene, wall.astype(np.float32)])
    points, boxes, n = _paste(walled, Boxes.empty(), obj)
    assert n == 0 and points is walled and len(boxes) == 0
    # A few stray points are allowed (max_scene_points).
    assert _paste(walled, Boxes.empty(), obj, max_scene_points=len(wall))[2] == 1
    taken = Boxes(np.array([[10.5, 0.5, -1.0, 4.0, 1.8, 1.5, 0.3]]), np.array([0]))
    assert _paste(scene, taken, obj)[2] == 0
    # Nor into the scan it came from, nor where the labels cannot see.
    bank = ObjectBank({'Pedestrian': [obj]}, 'bank')
    cfg = PasteConfig(counts={'Pedestrian': 1})
    rng = np.random.default_rng(0)
    assert (
        paste_objects(scene, Boxes.empty(), bank, cfg, CLASSES, rng, frame_source='bank/000001')[2]
        == 0
    )
    blind = paste_objects(
        scene, Boxes.empty(), bank, cfg, CLASSES, rng, visible=lambda p: p[:, 1] > 5.0
    )
    assert blind[2] == 0


def test_an_object_behind_a_wall_keeps_only_what_the_sensor_sees() -> None:
    scene = ground()
    # A low wall at 6 m, 1 m high, in front of the object: its lower part is hidden.
    gz, gy = np.meshgrid(np.linspace(0.0, 1.0, 40), np.linspace(-1.0, 1.0, 80))
    wall = np.c_[np.full(gz.size, 6.0), gy.ravel(), GROUND_Z + gz.ravel(), np.full(gz.size, 0.3)]
    scene = np.concatenate([scene, wall.astype(np.float32)])
    obj = pedestrian_at(12.0, 0.0)
    points, _, n = _paste(scene, Boxes.empty(), obj)
    assert n == 1
    # The object's points (the road at x = 11.75 m is not of it).
    pasted = points[(abs(points[:, 0] - 11.75) < 0.01) & (points[:, 2] > GROUND_Z + 0.01)]
    assert 0 < len(pasted) < len(obj.points)
    # What is left of it is above the wall's top as seen from the sensor (z = 0).
    wall_top_elevation = math.atan2(GROUND_Z + 1.0, 6.0)
    elevation = np.arctan2(pasted[:, 2], pasted[:, 0])
    assert elevation.min() > wall_top_elevation - math.radians(0.5)


def test_paste_config_is_checked() -> None:
    with pytest.raises(ConfigError, match='>= 0'):
        PasteConfig(counts={'Car': -1})
    with pytest.raises(ConfigError, match='clearance_m'):
        PasteConfig(clearance_m=float('nan'))
