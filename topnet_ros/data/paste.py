"""Ground-truth sampling: objects of other frames pasted into a training scan.

The augmentation of SECOND and PointPillars, made consistent with a ray-cast grid: an object
(its label box and the points inside it) is taken from a bank of labelled frames and put into
another scan at the place it was recorded, so that its range, viewing angle and point pattern
stay those a sensor sees there. The scan decides whether it fits:

- it must not touch a labelled box of the scan or another pasted object (a circle test on the
  boxes' half diagonals, conservative);
- the scan must be free where it goes: at most ``max_scene_points`` of the scan's points more
  than ``clearance_m`` above the local ground lie in the box (grown by ``free_margin_m``), so
  nothing is pasted into a wall, a hedge or a car the labels leave out;
- its points are moved in z onto the scan's local ground (the low percentile of the scan's
  points around it), so it stands on a sloping road as on a flat one.

Then the scan's points inside the box are removed, and occlusion is made consistent both ways
in the sensor's view (azimuth x elevation cells about the beam spacing of an HDL-64E): scan
points behind the object are removed (its shadow, which the observation and decay-rate layers
see), and object points behind scan points nearer to the sensor are removed too.

Everything is numpy and driven by a given ``numpy.random.Generator``, so a sample stays a
function of (seed, epoch, index).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from topnet_ros.boxes import Boxes
from topnet_ros.errors import ConfigError, DataError
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

# The angular cells of the occlusion test: about the azimuth step (0.08-0.17 deg) and the beam
# spacing (0.33-0.5 deg) of a Velodyne HDL-64E, a little coarser so that a surface has no holes.
AZIMUTH_CELL_DEG = 0.25
ELEVATION_CELL_DEG = 0.5
_OCCLUSION_SLACK_M = 0.3  # a point this much behind another in its cell is hidden by it
_GROUND_PERCENTILE = 10.0
_GROUND_RADIUS_M = 2.0
_MIN_GROUND_POINTS = 8


@dataclass(frozen=True)
class PasteConfig:
    """How many objects to try per scan, and the tests they must pass.

    Attributes:
        counts: class name -> objects tried per scan (those that do not fit are dropped, so a
            scan gets at most this many).
        max_scene_points: scan points above the ground allowed in the box (free-space test).
        clearance_m: height above the local ground below which scan points count as ground.
        free_margin_m: the box is grown by this for the free-space test, m.
        min_points: an object enters the bank only with at least this many points per class
            (default 5 for every class).
        max_per_class: at most this many objects per class are kept in a bank (drawn evenly
            over its frames).
    """

    counts: Mapping[str, int] = field(default_factory=dict)
    max_scene_points: int = 3
    clearance_m: float = 0.25
    free_margin_m: float = 0.2
    min_points: Mapping[str, int] = field(default_factory=dict)
    max_per_class: int = 4000

    def __post_init__(self) -> None:
        object.__setattr__(self, 'counts', {str(k): int(v) for k, v in self.counts.items()})
        object.__setattr__(
            self, 'min_points', {str(k): int(v) for k, v in self.min_points.items()}
        )
        if any(v < 0 for v in self.counts.values()):
            raise ConfigError(f'paste counts must be >= 0, got {dict(self.counts)}')
        if self.max_scene_points < 0 or self.max_per_class < 1:
            raise ConfigError('paste: max_scene_points must be >= 0 and max_per_class >= 1')
        for name in ('clearance_m', 'free_margin_m'):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f'paste: {name} must be >= 0, got {value}')

    def min_points_of(self, class_name: str) -> int:
        """The fewest points an object of ``class_name`` needs to enter a bank."""
        return int(self.min_points.get(class_name, 5))


@dataclass(frozen=True)
class BankObject:
    """One labelled object as the sensor saw it.

    Attributes:
        box: (7,) float64 [x, y, z, length, width, height, yaw] in its scan's sensor frame.
        points: (K, 4) float32 [x, y, z, intensity] of the scan inside the box, same frame.
        source: the bank's name and frame id, e.g. 'real/000010' (a scan never gets an object
            of its own).
    """

    box: np.ndarray
    points: np.ndarray
    source: str


def points_in_box(points: np.ndarray, box: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """(N,) bool: points whose x, y lie in the rotated footprint of ``box`` grown by
    ``margin_m`` on every side (z is not tested).

    Args:
        points: (N, >=2) x, y first, sensor frame, m.
        box: (7,) [x, y, z, length, width, height, yaw].
        margin_m: growth of the footprint, m.
    """
    # float64 throughout: numpy 1.x would keep float32 points - a float64 scalar in float32,
    # and a point on a box's face would fall on the other side than under numpy 2.
    dx = points[:, 0].astype(np.float64) - float(box[0])
    dy = points[:, 1].astype(np.float64) - float(box[1])
    c, s = math.cos(box[6]), math.sin(box[6])
    along = dx * c + dy * s
    across = -dx * s + dy * c
    return (np.abs(along) <= box[3] / 2 + margin_m) & (np.abs(across) <= box[4] / 2 + margin_m)


def _in_height(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    return np.abs(points[:, 2].astype(np.float64) - float(box[2])) <= float(box[5]) / 2


class ObjectBank:
    """Labelled objects of some frames, per class, to paste into others.

    Args:
        objects: class name -> bank objects.
        name: what the bank is of (for the record of a run).
    """

    def __init__(self, objects: Mapping[str, Sequence[BankObject]], name: str = 'bank') -> None:
        self.objects = {k: list(v) for k, v in objects.items()}
        self.name = name

    def __len__(self) -> int:
        return sum(len(v) for v in self.objects.values())

    def counts(self) -> dict[str, int]:
        """Objects per class."""
        return {k: len(v) for k, v in self.objects.items()}

    @classmethod
    def from_frames(
        cls,
        frames: Sequence[tuple[str, np.ndarray, Boxes]],
        class_names: Sequence[str],
        config: PasteConfig,
        name: str = 'bank',
        seed: int = 0,
    ) -> ObjectBank:
        """A bank of the boxes of ``frames`` with enough points.

        Args:
            frames: (frame id, points (N, 4) float32 in the sensor frame, target boxes whose
                ``label`` indexes ``class_names``) per frame.
            class_names: the model's classes.
            config: min_points and max_per_class.
            name: the bank's name.
            seed: draws which objects stay when a class has more than max_per_class.
        """
        found: dict[str, list[BankObject]] = {c: [] for c in class_names}
        for frame_id, points, boxes in frames:
            for box, label in zip(boxes.data, boxes.label, strict=True):
                if label < 0:
                    continue
                cls_name = class_names[int(label)]
                inside = points_in_box(points, box) & _in_height(points, box)
                if int(inside.sum()) < config.min_points_of(cls_name):
                    continue
                found[cls_name].append(
                    BankObject(box.copy(), points[inside].copy(), f'{name}/{frame_id}')
                )
        rng = np.random.default_rng([int(seed), 0xBA4C])
        for cls_name, items in found.items():
            if len(items) > config.max_per_class:
                keep = np.sort(rng.choice(len(items), config.max_per_class, replace=False))
                found[cls_name] = [items[i] for i in keep]
        return cls(found, name)

    # A bank as one .npz (a bank of thousands of simulated frames takes minutes to gather).
    def save(self, path: str | Path) -> Path:
        """Write the bank (atomic rename)."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {}
        meta: dict[str, list[str]] = {}
        for cls_name, items in self.objects.items():
            if not items:
                meta[cls_name] = []
                continue
            arrays[f'{cls_name}/boxes'] = np.stack([o.box for o in items])
            arrays[f'{cls_name}/sizes'] = np.array([len(o.points) for o in items], np.int64)
            arrays[f'{cls_name}/points'] = np.concatenate([o.points for o in items])
            meta[cls_name] = [o.source for o in items]
        arrays['meta'] = np.frombuffer(
            json.dumps({'name': self.name, 'sources': meta}).encode(), np.uint8
        )
        tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp.npz')
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, **arrays)  # type: ignore[arg-type]
            os.replace(tmp, path)
        except OSError as err:
            raise DataError(f'{path}: cannot write the object bank: {err}') from None
        finally:
            tmp.unlink(missing_ok=True)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ObjectBank:
        """Read a bank written by :meth:`save`."""
        try:
            with np.load(path) as data:
                meta = json.loads(bytes(data['meta']).decode())
                objects: dict[str, list[BankObject]] = {}
                for cls_name, sources in meta['sources'].items():
                    objects[cls_name] = []
                    if not sources:
                        continue
                    boxes = data[f'{cls_name}/boxes']
                    ends = np.cumsum(data[f'{cls_name}/sizes'])
                    points = data[f'{cls_name}/points']
                    starts = ends - data[f'{cls_name}/sizes']
                    for box, a, b, src in zip(boxes, starts, ends, sources, strict=True):
                        objects[cls_name].append(BankObject(box, points[a:b], src))
        except (OSError, KeyError, ValueError) as err:
            raise DataError(f'{path}: not an object bank: {err}') from None
        return cls(objects, str(meta.get('name', 'bank')))


def bank_key(what: Mapping[str, object]) -> str:
    """A short digest of what a bank was gathered from (its cache file name)."""
    return hashlib.sha1(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _local_ground(points: np.ndarray, x: float, y: float, default_z: float) -> float:
    near = (points[:, 0] - x) ** 2 + (points[:, 1] - y) ** 2 <= _GROUND_RADIUS_M**2
    if int(near.sum()) < _MIN_GROUND_POINTS:
        return default_z
    return float(np.percentile(points[near, 2], _GROUND_PERCENTILE))


def _view_cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int64 cell index in an azimuth x elevation raster, and (N,) range, m."""
    x, y, z = (points[:, k].astype(np.float64) for k in range(3))
    horizontal = np.hypot(x, y)
    azimuth = np.degrees(np.arctan2(y, x))
    elevation = np.degrees(np.arctan2(z, horizontal))
    a = np.floor((azimuth + 180.0) / AZIMUTH_CELL_DEG).astype(np.int64)
    e = np.floor((elevation + 90.0) / ELEVATION_CELL_DEG).astype(np.int64)
    n_az = int(math.ceil(360.0 / AZIMUTH_CELL_DEG)) + 1
    return e * n_az + a, np.sqrt(horizontal**2 + z**2)


def _nearest_per_cell(cells: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The occupied cells, sorted, and the range of the nearest point in each."""
    order = np.lexsort((ranges, cells))
    first = np.ones(len(order), bool)
    first[1:] = cells[order][1:] != cells[order][:-1]
    return cells[order][first], ranges[order][first]


def _hidden_by(
    cells: np.ndarray, ranges: np.ndarray, nearest: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """(N,) bool: points farther than the nearest point of another set in their cell."""
    front_cells, front_ranges = nearest
    if len(front_cells) == 0 or len(cells) == 0:
        return np.zeros(len(cells), bool)
    at = np.minimum(np.searchsorted(front_cells, cells), len(front_cells) - 1)
    shared = front_cells[at] == cells
    return shared & (ranges > front_ranges[at] + _OCCLUSION_SLACK_M)


def _overlaps(box: np.ndarray, others: Sequence[np.ndarray]) -> bool:
    radius = 0.5 * math.hypot(box[3], box[4])
    for other in others:
        if math.hypot(box[0] - other[0], box[1] - other[1]) < radius + 0.5 * math.hypot(
            other[3], other[4]
        ):
            return True
    return False


def paste_objects(
    points: np.ndarray,
    boxes: Boxes,
    bank: ObjectBank,
    config: PasteConfig,
    class_names: Sequence[str],
    rng: np.random.Generator,
    *,
    frame_source: str = '',
    ground_z_m: float = -KITTI_SENSOR_HEIGHT_M,
    obstacles: np.ndarray | None = None,
    visible: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, Boxes, int]:
    """Paste objects of ``bank`` into one scan (in its recorded pose).

    Args:
        points: (N, 4) float32 [x, y, z, intensity], sensor frame.
        boxes: the scan's target boxes (``label`` indexes ``class_names``).
        bank: where the objects come from.
        config: how many per class, and the tests.
        class_names: the model's classes.
        rng: the sample's generator.
        frame_source: this scan's 'bank/frame' name: its own objects are never pasted back.
        ground_z_m: the ground's z where the scan has too few points to tell, m.
        obstacles: (M, 7) more boxes the overlap test respects besides ``boxes`` (labelled
            objects of classes the model does not detect, such as trucks and trams).
        visible: (K, >=3) points -> (K,) bool, where this scan's labels are made (e.g. the
            camera's field of view): an object goes only where its centre is visible, as
            elsewhere it would be an object the labels do not show.

    Returns:
        (points, boxes with the pasted ones appended, number pasted). Inputs are not
        modified.
    """
    occupied = list(boxes.data) + ([] if obstacles is None else list(obstacles))
    scene = points
    added_boxes: list[np.ndarray] = []
    added_labels: list[int] = []
    for cls_name, count in config.counts.items():
        if cls_name not in class_names or count <= 0:
            continue
        pool = bank.objects.get(cls_name) or []
        if not pool:
            continue
        for index in rng.choice(len(pool), size=min(count, len(pool)), replace=False):
            obj = pool[int(index)]
            if obj.source == frame_source or _overlaps(obj.box, occupied):
                continue
            if visible is not None and not bool(visible(obj.box[None, :3].astype(np.float32))[0]):
                continue
            box = obj.box.copy()
            bottom = box[2] - box[5] / 2
            ground = _local_ground(scene, box[0], box[1], ground_z_m)
            shift = ground - bottom
            box[2] += shift
            footprint = points_in_box(scene, box, config.free_margin_m)
            standing = footprint & (scene[:, 2] > ground + config.clearance_m)
            if int(standing.sum()) > config.max_scene_points:
                continue
            moved = obj.points.copy()
            moved[:, 2] += np.float32(shift)
            # Make room: the scan's points in the footprint above the ground go; then what
            # hides the object goes from it, and what the object hides from the scan.
            room = scene[~(points_in_box(scene, box) & (scene[:, 2] > ground + 0.1))]
            room_cells, room_ranges = _view_cells(room)
            obj_cells, obj_ranges = _view_cells(moved)
            seen = ~_hidden_by(obj_cells, obj_ranges, _nearest_per_cell(room_cells, room_ranges))
            if int(seen.sum()) < config.min_points_of(cls_name):
                continue
            moved = moved[seen]
            front = _nearest_per_cell(obj_cells[seen], obj_ranges[seen])
            room = room[~_hidden_by(room_cells, room_ranges, front)]
            scene = np.concatenate([room, moved.astype(points.dtype)])
            occupied.append(box)
            added_boxes.append(box)
            added_labels.append(list(class_names).index(cls_name))
    if not added_boxes:
        return points, boxes, 0
    pasted = Boxes(np.stack(added_boxes), np.array(added_labels), np.ones(len(added_boxes)))
    return scene, Boxes.concat([boxes, pasted]), len(added_boxes)
