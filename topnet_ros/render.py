"""``topnet render``: a PNG of a scan's grid map layers, like the paper's Figure 2.

Six panels of the top view (x forward up, y left to the left, metres): intensity, height
difference (z_max - z_min), detections, observations, decay rate, and the label boxes over
the occupied cells. Low values are blue, high values red; cells without data (no point for
the point layers, no ray for the ray layers) stay white, so "empty" never reads as "low".

Sources:

- a KITTI-format frame: a data set root or split folder with ``--frame`` (the first frame
  by default); the crop is the camera view from the frame's calibration and the label
  boxes are drawn;
- a velodyne ``.bin`` scan: calib and labels are used when ``../calib/ID.txt`` and
  ``../label_2/ID.txt`` exist beside its folder, else the angle crop;
- a rosbag2 bag (a folder with metadata.yaml, or an .mcap / .db3 file): the ``--index``-th
  PointCloud2 message of ``--topic`` (or of the bag's only cloud topic), angle crop.

matplotlib is imported only when a picture is drawn.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from topnet_ros.config import FEATURE_SETS, GridSpec, feature_set
from topnet_ros.errors import ConfigError, DataError
from topnet_ros.grid import AngleFov, FovCrop, GridMap, ImageFov, build_grid

# KITTI label classes drawn, with their colours; other classes are drawn grey.
CLASS_NAMES = ('Car', 'Van', 'Truck', 'Pedestrian', 'Person_sitting', 'Cyclist', 'Tram', 'Misc')
CLASS_COLOURS = {
    'Car': '#1f77b4', 'Van': '#17becf', 'Truck': '#9467bd', 'Pedestrian': '#d62728',
    'Person_sitting': '#e377c2', 'Cyclist': '#2ca02c', 'Tram': '#8c564b', 'Misc': '#7f7f7f',
}  # fmt: skip
HEIGHT_DIFF_MAX_M = 2.5  # colour scale of the height-difference panel (m)


@dataclass
class Scan:
    """A scan to draw: points, how to crop them, and optional label boxes."""

    name: str
    points: np.ndarray  # (N, 4) float32 [x y z intensity], sensor frame
    fov: FovCrop | None
    boxes: Any = None  # topnet_ros.boxes.Boxes in the sensor frame, or None
    class_names: tuple[str, ...] = CLASS_NAMES


def box_corners_xy(data: np.ndarray) -> np.ndarray:
    """Corners of rotated BEV boxes.

    Args:
        data: (N, 7) [x y z length width height yaw] in the sensor frame (m, rad).

    Returns:
        (N, 4, 2) x y of the corners, counter-clockwise from front-left.
    """
    data = np.asarray(data, dtype=np.float64).reshape(-1, 7)
    half_l, half_w = data[:, 3:4] / 2, data[:, 4:5] / 2
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2)
    local = signs[None] * np.hstack([half_l, half_w])[:, None, :]  # (N, 4, 2)
    c, s = np.cos(data[:, 6])[:, None], np.sin(data[:, 6])[:, None]
    x = data[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    y = data[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1)


def render_grid(
    grid: GridMap,
    path: str | Path,
    *,
    boxes: Any = None,
    class_names: tuple[str, ...] = CLASS_NAMES,
    title: str | None = None,
    dpi: int = 150,
) -> Path:
    """Draw the layers of ``grid`` (and ``boxes``) into a PNG at ``path``.

    Args:
        grid: the grid map.
        path: output PNG; its folder is created.
        boxes: optional Boxes (sensor frame) for the last panel; ``label`` indexes
            ``class_names`` (-1: drawn grey, unnamed).
        class_names: names of the box labels.
        title: figure title.
        dpi: resolution; the default gives a panel at least as many pixels as a 0.10 m grid.

    Returns:
        The path written.
    """
    import matplotlib.pyplot as plt

    fig = grid_figure(grid, boxes=boxes, class_names=class_names, title=title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as err:
        raise DataError(f'{path}: cannot write the picture: {err}') from None
    finally:
        plt.close(fig)
    return path


def grid_figure(
    grid: GridMap,
    *,
    boxes: Any = None,
    class_names: tuple[str, ...] = CLASS_NAMES,
    title: str | None = None,
) -> Any:
    """The matplotlib Figure of :func:`render_grid` (2 x 3 panels; the caller closes it).

    Each panel's horizontal axis is y (m, +y on the left) and its vertical axis x (m, forward
    up), so a cell's image pixel and a box's line share data coordinates (y, x).
    """
    import matplotlib

    if matplotlib.get_backend().lower() not in (
        'agg',
        'module://matplotlib_inline.backend_inline',
    ):
        matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    spec = grid.spec
    layers = grid.layers
    occupied = layers['detections'] > 0
    observed = grid.observed
    hit_probability = 1.0 - np.exp(-layers['decay_rate'].astype(np.float64) * spec.cell_size)
    det_max = max(float(layers['detections'].max()), 2.0)
    obs_max = max(float(layers['observations'].max()), 2.0)
    panels = [
        ('intensity (mean reflectance)', layers['intensity'], occupied, Normalize(0.0, 1.0)),
        ('height difference z_max - z_min (m)', layers['z_max'] - layers['z_min'], occupied,
         Normalize(0.0, HEIGHT_DIFF_MAX_M)),
        ('detections (points per cell)', layers['detections'], occupied, LogNorm(1.0, det_max)),
        ('observations (rays per cell)', layers['observations'], observed,
         LogNorm(1.0, obs_max)),
        ('decay rate as 1 - exp(-lambda cell)', hit_probability, observed, Normalize(0.0, 1.0)),
    ]  # fmt: skip
    extent = (spec.y_range[1], spec.y_range[0], spec.x_range[0], spec.x_range[1])
    cmap = plt.get_cmap('coolwarm').with_extremes(bad='white')
    fig, axes = plt.subplots(2, 3, figsize=(16.5, 11.5), constrained_layout=True)
    for ax, (name, values, valid, norm) in zip(axes.flat, panels):
        shown = np.ma.masked_array(values, mask=~valid)[:, ::-1]  # column 0 = +y (left)
        image = ax.imshow(shown, origin='lower', extent=extent, cmap=cmap, norm=norm,
                          interpolation='nearest')  # fmt: skip
        fig.colorbar(image, ax=ax, shrink=0.8)
        ax.set_title(name)
    ax = axes.flat[5]
    grey = np.ma.masked_array(np.ones(spec.shape), mask=~occupied)[:, ::-1]
    ax.imshow(grey, origin='lower', extent=extent, cmap='Greys', vmin=0.0, vmax=2.0,
              interpolation='nearest')  # fmt: skip
    drawn = _draw_boxes(ax, boxes, class_names)
    ax.set_title(f'label boxes ({drawn}) over occupied cells')
    for ax in axes.flat:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect('equal')
        ax.set_xlabel('y (m, left +)')
        ax.set_ylabel('x (m, forward)')
    plane = '' if grid.ground_plane is None else ', ground removed'
    fig.suptitle(title or f'{grid.features.name} grid, {spec.cell_size:g} m cells, '
                 f'{grid.points_in_fov} points in view{plane}')  # fmt: skip
    return fig


def _draw_boxes(ax: Any, boxes: Any, class_names: tuple[str, ...]) -> int:
    if boxes is None or len(boxes) == 0:
        return 0
    corners = box_corners_xy(boxes.data)
    seen: set[str] = set()
    for box_corners, label in zip(corners, boxes.label):
        name = class_names[label] if 0 <= label < len(class_names) else 'other'
        colour = CLASS_COLOURS.get(name, '#555555')
        ring = np.vstack([box_corners, box_corners[:1]])
        ax.plot(ring[:, 1], ring[:, 0], color=colour, linewidth=1.4,
                label=None if name in seen else name)  # fmt: skip
        # The front edge marks the heading; the dashed rectangle is the axis-aligned box.
        ax.plot(box_corners[[0, 3], 1], box_corners[[0, 3], 0], color=colour, linewidth=2.8)
        lo, hi = box_corners.min(axis=0), box_corners.max(axis=0)
        ax.plot([lo[1], hi[1], hi[1], lo[1], lo[1]], [lo[0], lo[0], hi[0], hi[0], lo[0]],
                color=colour, linewidth=0.7, linestyle='--')  # fmt: skip
        seen.add(name)
    if seen:
        ax.legend(loc='upper right', fontsize='small')
    return len(corners)


# ---------------------------------------------------------------------------------------------
# Sources


def is_bag(path: Path) -> bool:
    """A rosbag2 bag: a folder with metadata.yaml, or a lone .mcap / .db3 file."""
    return (path.is_dir() and (path / 'metadata.yaml').is_file()) or path.suffix in (
        '.mcap', '.db3'
    )  # fmt: skip


def load_kitti_frame(split_dir: Path, frame: str, fov: str) -> Scan:
    """A KITTI-format frame: its scan, camera crop (or ``fov``) and label boxes."""
    from topnet_ros.data.kitti import read_velodyne

    return _kitti_scan(read_velodyne(split_dir / 'velodyne' / f'{frame}.bin'),
                       split_dir, frame, fov, f'{split_dir.name} {frame}')  # fmt: skip


def _kitti_scan(points: np.ndarray, split_dir: Path, frame: str, fov: str, name: str) -> Scan:
    from topnet_ros.data.kitti import objects_to_boxes, read_calib, read_label

    calib_path = split_dir / 'calib' / f'{frame}.txt'
    label_path = split_dir / 'label_2' / f'{frame}.txt'
    calib = read_calib(calib_path) if calib_path.is_file() else None
    if fov == 'camera' and calib is None:
        raise DataError(f'{calib_path}: no calibration for the camera crop (use --fov angle)')
    boxes = None
    if calib is not None and label_path.is_file():
        objects = [o for o in read_label(label_path) if o.type != 'DontCare']
        boxes = objects_to_boxes(objects, calib, CLASS_NAMES)
    crop = _fov(fov, calib)
    return Scan(name, points, crop, boxes)


def load_velodyne_file(path: Path, fov: str) -> Scan:
    """A lone velodyne .bin; calib and labels from the KITTI folders beside it, if any."""
    from topnet_ros.data.kitti import read_velodyne

    points = read_velodyne(path)
    split_dir = path.parent.parent
    has_calib = (split_dir / 'calib' / f'{path.stem}.txt').is_file()
    if fov == 'auto':
        fov = 'camera' if has_calib else 'angle'
    return _kitti_scan(points, split_dir, path.stem, fov, path.name)


def load_bag_message(path: Path, topic: str | None, index: int, fov: str) -> Scan:
    """The ``index``-th PointCloud2 of ``topic`` in a rosbag2 bag (the bag tools read it)."""
    from msg_adapters.pointcloud2 import to_xyzi
    from topnet_ros.replay import POINTCLOUD2, cloud_topic, open_reader

    if index < 0:
        raise ConfigError(f'--index must be >= 0, got {index}')
    with open_reader(path) as reader:
        topic = cloud_topic(reader.connections, topic)
        conns = [c for c in reader.connections if c.topic == topic]
        for k, (_conn, log_ns, raw) in enumerate(reader.messages(connections=conns)):
            if k == index:
                points, _ = to_xyzi(reader.deserialize(raw, POINTCLOUD2))
                crop = _fov('angle' if fov in ('auto', 'camera') else fov, None)
                return Scan(f'{path.name} {topic} #{index} ({log_ns} ns)',
                            np.ascontiguousarray(points), crop)  # fmt: skip
    raise DataError(f'{path}: topic {topic} has fewer than {index + 1} messages')


def _fov(name: str, calib: Any) -> FovCrop | None:
    if name in ('camera', 'auto'):
        return ImageFov.from_calibration(calib) if calib is not None else AngleFov()
    if name == 'angle':
        return AngleFov()
    return None


def load_scan(args: argparse.Namespace) -> Scan:
    """The scan ``args.source`` names (see the module docs)."""
    from topnet_ros.data.kitti import list_frames, resolve_split_dir

    source = Path(args.source)
    if not source.exists():
        raise DataError(f'{source}: not found')
    if is_bag(source):
        return load_bag_message(source, args.topic, args.index, args.fov)
    if source.is_file():
        if source.suffix != '.bin':
            raise DataError(f'{source}: not a velodyne .bin scan nor a rosbag2 bag')
        return load_velodyne_file(source, args.fov)
    split_dir = resolve_split_dir(source, args.split)
    frame = args.frame
    if frame is None:
        frames = list_frames(split_dir)
        if not frames:
            raise DataError(f'{split_dir}: holds no frames')
        frame = frames[0]
    return load_kitti_frame(split_dir, frame, 'camera' if args.fov == 'auto' else args.fov)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``topnet render``."""
    parser.add_argument('source', help='KITTI root or split folder, a velodyne .bin, or a '
                        'rosbag2 bag (folder, .mcap or .db3)')  # fmt: skip
    parser.add_argument('--frame', help='KITTI frame id, e.g. 000001 (default: the first)')
    parser.add_argument('--split', default='training', help='KITTI split under the root')
    parser.add_argument('--topic', help='bag: the PointCloud2 topic (default: the only one)')
    parser.add_argument('--index', type=int, default=0, help='bag: which message (from 0)')
    parser.add_argument('--features', default='F1', help=f'feature set: {sorted(FEATURE_SETS)}'
                        ' or F1star (F1* draws the grid with the ground removed)')  # fmt: skip
    parser.add_argument('--cell-size', type=float, default=0.15, help='cell size in m')
    parser.add_argument('--fov', choices=('auto', 'camera', 'angle', 'off'), default='auto',
                        help='crop: camera (KITTI calib; the default for KITTI), angle '
                        '(-40..41 degrees; the default for bags), off')  # fmt: skip
    parser.add_argument('--sensor-height', type=float, default=1.73, help='m above ground')
    parser.add_argument('--no-boxes', action='store_true', help='do not draw label boxes')
    parser.add_argument('-o', '--output', help='PNG to write (default: render_<scan>.png)')


def run(args: argparse.Namespace) -> int:
    """``topnet render``: build the grid of one scan and draw it."""
    features = feature_set(args.features)
    if not (math.isfinite(args.cell_size) and args.cell_size > 0):
        raise ConfigError(f'--cell-size must be > 0 m, got {args.cell_size}')
    spec = GridSpec(cell_size=args.cell_size)
    scan = load_scan(args)
    grid = build_grid(scan.points, spec, features, fov=scan.fov,
                      sensor_height=args.sensor_height)  # fmt: skip
    stem = ''.join(ch if ch.isalnum() else '_' for ch in scan.name).strip('_')
    output = Path(args.output) if args.output else Path(f'render_{stem}.png')
    render_grid(grid, output, boxes=None if args.no_boxes else scan.boxes,
                class_names=scan.class_names,
                title=f'{scan.name}: {features.name}, {spec.cell_size:g} m cells, '
                      f'{grid.points_in_fov} of {len(scan.points)} points in view')  # fmt: skip
    print(f'wrote {output}')
    return 0
