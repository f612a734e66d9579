"""NodeCore: one PointCloud2 in, the detector's output messages out, for a message family.

ROS-free (no rclpy, no rosbags): the node (topnet_ros/node.py) and bag replay
(topnet_ros/commands/replay.py) are thin shells around it, so they cannot drift apart. The node
configuration lives here too, as one frozen dataclass: it is the single source of the ROS
parameters, config/detector.yaml and the README's parameter table (a test checks all three).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from msg_adapters import MessageError
from msg_adapters.detections import to_detection3d_array, to_label_info, to_marker_array
from msg_adapters.families import MessageFamily, copy_header, make_header, stamp_to_ns
from msg_adapters.grid import to_grid_map, to_occupancy_grids
from msg_adapters.pointcloud2 import to_xyzi
from topnet_ros.config import GRID_LAYERS, PAPER_CLASSES
from topnet_ros.errors import ConfigError
from topnet_ros.grid.fov import AngleFov
from topnet_ros.kitti_constants import KITTI_SENSOR_HEIGHT_M

if TYPE_CHECKING:
    from topnet_ros.pipeline import PipelineResult

_log = logging.getLogger(__name__)

# Classes with their own score threshold parameter (score_threshold.<lower-case name>).
THRESHOLD_CLASSES = PAPER_CLASSES
DEFAULT_LAYERS = ('intensity', 'z_min', 'z_max', 'detections', 'observations', 'decay_rate')
# Fixed OccupancyGrid scaling per layer, so a colour means the same in every frame.
OCCUPANCY_SCALING: dict[str, tuple[float, float]] = {
    'intensity': (0.0, 1.0),
    'z_min': (-2.5, 1.0),
    'z_max': (-2.5, 1.0),
    'detections': (0.0, 32.0),
    'observations': (0.0, 512.0),
    'path_length': (0.0, 20.0),
    'decay_rate': (0.0, 20.0),
}
# What stands for the layer name in the name of the per-layer grid topics.
GRID_LAYER = '<layer>'


@dataclass(frozen=True)
class OutputTopic:
    """A topic the detector publishes; every output is reliable and keep-last.

    Attributes:
        name: relative to the node's namespace, except ``/diagnostics`` (absolute, where the
            ROS diagnostics tools look); :data:`GRID_LAYER` in it stands for a layer name.
        msgtype: the ROS message type, 'pkg/msg/Name'.
        depth: the QoS history depth.
        transient_local: latched: a subscriber that comes late still gets the last message.
    """

    name: str
    msgtype: str
    depth: int
    transient_local: bool = False

    def topic(self, layer: str = '') -> str:
        """The name the node publishes on, ``layer`` filled in for a per-layer topic."""
        return self.name.replace(GRID_LAYER, layer)

    def bag_topic(self, layer: str = '') -> str:
        """The name in a replayed bag: the node's, in the root namespace."""
        name = self.topic(layer)
        return name if name.startswith('/') else f'/{name}'


class OutputTopics(NamedTuple):
    """The detector's outputs, one :class:`OutputTopic` each."""

    detections: OutputTopic
    markers: OutputTopic
    grid: OutputTopic
    grid_map: OutputTopic
    label_info: OutputTopic
    diagnostics: OutputTopic


# The one table of the outputs: the node's publishers, the topics and QoS of `topnet replay`,
# the topics `topnet eval --bag` reads and the README's topic table (a test compares) agree
# with it.
OUTPUT_TOPICS = OutputTopics(
    detections=OutputTopic('detections', 'vision_msgs/msg/Detection3DArray', 10),
    markers=OutputTopic('detections/markers', 'visualization_msgs/msg/MarkerArray', 10),
    grid=OutputTopic(f'grid/{GRID_LAYER}', 'nav_msgs/msg/OccupancyGrid', 5),
    grid_map=OutputTopic('grid_map', 'grid_map_msgs/msg/GridMap', 5),
    label_info=OutputTopic('label_info', 'vision_msgs/msg/LabelInfo', 1, transient_local=True),
    diagnostics=OutputTopic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 10),
)


def _param(default: Any, description: str, ros_name: str | None = None) -> Any:
    metadata = {'description': description}
    if ros_name is not None:
        metadata['ros_name'] = ros_name
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class NodeConfig:
    """The detector node's parameters, with their defaults (one field per ROS parameter)."""

    model_path: str = _param(
        '', 'model file: .pt (torch) or .onnx (ONNX Runtime); empty: the built-in model'
    )
    device: str = _param('auto', 'where the network runs: auto (cuda if present), cpu or cuda')
    num_threads: int = _param(
        1, "CPU threads of the network (torch or ONNX Runtime); 0: torch's default (all cores)"
    )
    intensity_field: str = _param(
        '', 'PointCloud2 field read as intensity; empty: the first of intensity, i, reflectance'
    )
    intensity_scale: float = _param(
        1.0, 'factor taking the intensity to [0, 1] (1/255 for a 0-255 driver)'
    )
    fov: str = _param('angle', 'field-of-view crop: angle (fov_min_deg..fov_max_deg) or off')
    fov_min_deg: float = _param(-40.0, 'right edge of the crop, degrees about +x (KITTI camera)')
    fov_max_deg: float = _param(41.0, 'left edge of the crop, degrees about +x (KITTI camera)')
    sensor_origin_x: float = _param(0.0, 'ray origin x in the cloud frame, m')
    sensor_origin_y: float = _param(0.0, 'ray origin y in the cloud frame, m')
    sensor_height: float = _param(
        KITTI_SENSOR_HEIGHT_M,
        f'sensor height above the ground, m (KITTI: {KITTI_SENSOR_HEIGHT_M:g})',
    )
    score_threshold_car: float = _param(
        -1.0,
        "minimum score of a Car; negative: the model file's tuned one, else 0.3",
        'score_threshold.car',
    )
    score_threshold_pedestrian: float = _param(
        -1.0,
        "minimum score of a Pedestrian; negative: the model file's tuned one, else 0.3",
        'score_threshold.pedestrian',
    )
    score_threshold_cyclist: float = _param(
        -1.0,
        "minimum score of a Cyclist; negative: the model file's tuned one, else 0.3",
        'score_threshold.cyclist',
    )
    score_threshold_truck: float = _param(
        -1.0,
        "minimum score of a Truck; negative: the model file's tuned one, else 0.3",
        'score_threshold.truck',
    )
    score_threshold_misc: float = _param(
        -1.0,
        "minimum score of a Misc; negative: the model file's tuned one, else 0.3",
        'score_threshold.misc',
    )
    score_threshold_tram: float = _param(
        -1.0,
        "minimum score of a Tram; negative: the model file's tuned one, else 0.3",
        'score_threshold.tram',
    )
    nms_iou: float = _param(
        -1.0, "NMS IoU above which the lower-scored box is dropped; negative: the model's own"
    )
    height_gate: bool = _param(
        True,
        'drop pedestrians and cyclists over 2.2 m tall or spanning under 0.9 m, cars '
        'spanning under 0.3 m',
    )
    publish_layers: tuple[str, ...] = _param(
        DEFAULT_LAYERS, 'grid layers published as nav_msgs/OccupancyGrid on grid/<layer>'
    )
    publish_markers: bool = _param(True, 'publish RViz markers on detections/markers')
    publish_grid_map: bool = _param(True, 'publish grid_map_msgs/GridMap on grid_map')
    qos_reliability: str = _param(
        'best_effort', 'reliability of the points subscription: best_effort or reliable'
    )
    qos_depth: int = _param(5, 'queue depth of the points subscription')
    target_frame: str = _param('', 'frame to work and publish in (tf2); empty: the cloud frame')
    tf_timeout_s: float = _param(0.05, 'how long to wait for the target_frame transform, s')
    diagnostics_period_s: float = _param(1.0, 'period of /diagnostics, s')

    def __post_init__(self) -> None:
        object.__setattr__(self, 'publish_layers', tuple(self.publish_layers))
        checks: list[tuple[str, bool, str]] = [
            ('device', self.device in ('auto', 'cpu', 'cuda'), 'auto, cpu or cuda'),
            ('intensity_scale', math.isfinite(self.intensity_scale) and self.intensity_scale > 0,
             'a finite number > 0'),
            ('fov', self.fov in ('angle', 'off'), 'angle or off'),
            ('fov_min_deg', -180.0 <= self.fov_min_deg < self.fov_max_deg <= 180.0,
             'in [-180, fov_max_deg)'),
            ('sensor_height', math.isfinite(self.sensor_height), 'finite'),
            ('nms_iou', self.nms_iou < 0 or 0.0 < self.nms_iou <= 1.0, 'in (0, 1] or < 0'),
            ('qos_reliability', self.qos_reliability in ('best_effort', 'reliable'),
             'best_effort or reliable'),
            ('qos_depth', isinstance(self.qos_depth, int) and self.qos_depth >= 1, 'an int >= 1'),
            ('num_threads', isinstance(self.num_threads, int) and self.num_threads >= 0,
             'an int >= 0'),
            ('tf_timeout_s', self.tf_timeout_s >= 0, '>= 0'),
            ('diagnostics_period_s', self.diagnostics_period_s > 0, '> 0'),
        ]  # fmt: skip
        for name in ('sensor_origin_x', 'sensor_origin_y'):
            checks.append((name, math.isfinite(getattr(self, name)), 'finite'))
        for cls in THRESHOLD_CLASSES:
            value = getattr(self, f'score_threshold_{cls.lower()}')
            checks.append(
                (
                    f'score_threshold.{cls.lower()}',
                    value <= 1.0 and not math.isnan(value),
                    "in [0, 1], or negative for the model's",
                )
            )
        unknown = [v for v in self.publish_layers if v not in GRID_LAYERS]
        checks.append(('publish_layers', not unknown, f'layers of {list(GRID_LAYERS)}'))
        for name, ok, want in checks:
            if not ok:
                raise ConfigError(f'parameter {name}: must be {want}, got {self._value(name)!r}')

    def _value(self, ros_name: str) -> Any:
        for f in fields(self):
            if ros_parameter_name(f) == ros_name:
                return getattr(self, f.name)
        return None

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> NodeConfig:
        """From ROS parameter names (``score_threshold.car``, ...); unknown names fail."""
        by_ros = {ros_parameter_name(f): f for f in fields(cls)}
        unknown = sorted(set(values) - set(by_ros))
        if unknown:
            raise ConfigError(f'unknown parameters {unknown}; known: {sorted(by_ros)}')
        kwargs: dict[str, Any] = {}
        for ros_name, value in values.items():
            f = by_ros[ros_name]
            default = f.default
            try:
                if isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise TypeError
                elif isinstance(default, int):
                    if isinstance(value, bool) or int(value) != value:
                        raise TypeError
                    value = int(value)
                elif isinstance(default, float):
                    if isinstance(value, bool):
                        raise TypeError
                    value = float(value)
                elif isinstance(default, tuple):
                    if isinstance(value, str):
                        raise TypeError
                    value = tuple(str(v) for v in value)
                elif not isinstance(value, str):
                    raise TypeError
            except (TypeError, ValueError):
                raise ConfigError(
                    f'parameter {ros_name}: expected {type(default).__name__}, got {value!r}'
                ) from None
            kwargs[f.name] = value
        return cls(**kwargs)

    def parameters(self) -> dict[str, Any]:
        """ROS parameter name -> value (lists for string arrays)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[ros_parameter_name(f)] = list(value) if isinstance(value, tuple) else value
        return out

    def score_thresholds(self) -> dict[str, float]:
        """Class name -> minimum score, for the classes whose parameter sets one (the
        others take the model's)."""
        values = {c: getattr(self, f'score_threshold_{c.lower()}') for c in THRESHOLD_CLASSES}
        return {c: v for c, v in values.items() if v >= 0}


def load_pipeline(config: NodeConfig) -> Any:
    """The Pipeline of ``config.model_path`` (the built-in model when empty), as the node runs it.

    The node and bag replay both build their pipeline here, so they cannot differ.
    """
    import torch

    from topnet_ros.pipeline import Pipeline, default_model_path

    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    path = config.model_path or str(default_model_path())
    return Pipeline.from_checkpoint(
        path,
        device=config.device,
        score_thresholds=config.score_thresholds(),
        tuned_thresholds=True,
        nms_iou=None if config.nms_iou < 0 else config.nms_iou,
        sensor_height=config.sensor_height,
        height_gate=config.height_gate,
    )


def ros_parameter_name(f: Any) -> str:
    """The ROS parameter name of a NodeConfig field."""
    return f.metadata.get('ros_name', f.name)


def parameter_descriptions() -> dict[str, str]:
    """ROS parameter name -> description, in declaration order."""
    return {ros_parameter_name(f): f.metadata['description'] for f in fields(NodeConfig)}


@dataclass(frozen=True)
class Wanted:
    """Which outputs somebody listens to (work nobody subscribes to is skipped)."""

    detections: bool = True
    markers: bool = True
    layers: tuple[str, ...] = DEFAULT_LAYERS
    grid_map: bool = True


@dataclass(frozen=True)
class NodeOutput:
    """What one cloud produced. ``error`` is set (and the messages None) for a bad cloud."""

    stamp_ns: int
    detections: Any = None
    markers: Any = None
    grids: dict[str, Any] = field(default_factory=dict)
    grid_map: Any = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    n_detections: int = 0
    error: str | None = None


class InputMonitor:
    """Input rate and gaps in the stamps of a sensor stream (lost clouds show up as gaps)."""

    def __init__(self, window: int = 50) -> None:
        self.stamps: deque[int] = deque(maxlen=window)
        self.arrivals: deque[float] = deque(maxlen=window)
        self.missing = 0
        self.out_of_order = 0

    def observe(self, stamp_ns: int, arrival_s: float) -> int:
        """Record one cloud; returns how many clouds seem missing right before it."""
        missing = 0
        if self.stamps:
            dt = stamp_ns - self.stamps[-1]
            if dt <= 0:
                self.out_of_order += 1
            else:
                period = self.period_ns()
                if period is not None and dt > 1.5 * period:
                    missing = round(dt / period) - 1
        self.missing += missing
        self.stamps.append(stamp_ns)
        self.arrivals.append(arrival_s)
        return missing

    def period_ns(self) -> float | None:
        """Median stamp step of the recent clouds, or None with fewer than three."""
        if len(self.stamps) < 3:
            return None
        steps = np.diff(np.asarray(self.stamps, dtype=np.int64))
        steps = steps[steps > 0]
        return float(np.median(steps)) if len(steps) else None

    def rate_hz(self) -> float:
        """Arrival rate over the recent clouds (0 with fewer than two)."""
        if len(self.arrivals) < 2 or self.arrivals[-1] <= self.arrivals[0]:
            return 0.0
        return (len(self.arrivals) - 1) / (self.arrivals[-1] - self.arrivals[0])


class _RejectedCloud(Exception):
    """A cloud NodeCore does not process: counted and reported, never raised to the caller."""

    def __init__(self, stamp_ns: int, reason: str) -> None:
        super().__init__(reason)
        self.stamp_ns = stamp_ns
        self.reason = reason


class _Messages(NamedTuple):
    """The output messages of one cloud (None, or no grids, where not wanted)."""

    detections: Any
    markers: Any
    grids: dict[str, Any]
    grid_map: Any


class NodeCore:
    """A Pipeline plus msg_adapters: PointCloud2 in, output messages out.

    Args:
        pipeline: a topnet_ros.pipeline.Pipeline (or anything with the same call and
            ``class_names``, ``grid_spec``, ``score_thresholds``).
        config: the node's parameters.
        family: the message family (RclpyFamily in the node, RosbagsFamily in replay).
    """

    def __init__(self, pipeline: Any, config: NodeConfig, family: MessageFamily) -> None:
        self.pipeline = pipeline
        self.config = config
        self.family = family
        self.class_names: tuple[str, ...] = tuple(pipeline.class_names)
        self.fov = (
            AngleFov(config.fov_min_deg, config.fov_max_deg) if config.fov == 'angle' else None
        )
        self.monitor = InputMonitor()
        self.received = 0
        self.processed = 0
        self.bad = 0
        self.dropped = 0
        self.last_error: str | None = None
        self.latency_ms: dict[str, deque[float]] = {}

    def wanted(self) -> Wanted:
        """Every output the configuration enables."""
        return Wanted(
            detections=True,
            markers=self.config.publish_markers,
            layers=self.config.publish_layers,
            grid_map=self.config.publish_grid_map,
        )

    def process(
        self,
        msg: Any,
        want: Wanted | None = None,
        *,
        transform: np.ndarray | None = None,
        frame_id: str | None = None,
        arrival_s: float | None = None,
    ) -> NodeOutput:
        """Run one cloud through the pipeline; never raises for a bad cloud.

        Three steps: :meth:`_decode` (the cloud to points), :meth:`_detect` (the pipeline)
        and :meth:`_to_messages` (the outputs), each timed.

        Args:
            msg: a sensor_msgs/PointCloud2 of this core's family.
            want: which outputs to build (default: all enabled ones).
            transform: optional (4, 4) transform from the cloud frame into ``frame_id``.
            frame_id: the frame the outputs are in when ``transform`` is given.
            arrival_s: when the cloud arrived (monotonic s), for the input rate.
        """
        want = want or self.wanted()
        start = time.perf_counter()
        self.received += 1
        try:
            stamp_ns, points = self._decode(msg, arrival_s)
            decode_ms = (time.perf_counter() - start) * 1e3
            result = self._detect(stamp_ns, points, transform)
        except _RejectedCloud as rejected:
            return self._bad(rejected.stamp_ns, rejected.reason)
        header = copy_header(self.family, msg.header)
        if frame_id is not None:
            header = make_header(self.family, stamp_ns, frame_id)
        t0 = time.perf_counter()
        messages = self._to_messages(result, header, want)
        timings = {'decode': decode_ms, **result.timings_ms}
        timings['messages'] = (time.perf_counter() - t0) * 1e3
        timings['total'] = (time.perf_counter() - start) * 1e3
        for stage, ms in timings.items():
            self.latency_ms.setdefault(stage, deque(maxlen=100)).append(ms)
        self.processed += 1
        return NodeOutput(
            stamp_ns=stamp_ns,
            detections=messages.detections,
            markers=messages.markers,
            grids=messages.grids,
            grid_map=messages.grid_map,
            timings_ms=timings,
            n_points=len(points),
            n_detections=len(result.detections),
        )

    def _decode(self, msg: Any, arrival_s: float | None) -> tuple[int, np.ndarray]:
        """The cloud's stamp (ns) and its (N, 4) float32 [x y z intensity] points, in its frame.

        Also feeds the input monitor, which warns once when clouds go missing.

        Raises:
            _RejectedCloud: the header or the cloud cannot be read.
        """
        try:
            stamp_ns = stamp_to_ns(msg.header)
        except (AttributeError, TypeError, ValueError) as err:
            raise _RejectedCloud(0, f'cloud header unreadable: {err}') from None
        missing = self.monitor.observe(
            stamp_ns, time.monotonic() if arrival_s is None else arrival_s
        )
        if missing and self.monitor.missing == missing:
            _log.warning(
                'input clouds are going missing (%d before stamp %d); with a best-effort '
                'subscription large clouds are often lost: set qos_reliability:=reliable',
                missing,
                stamp_ns,
            )
        try:
            points, _stats = to_xyzi(
                msg,
                intensity_field=self.config.intensity_field or None,
                intensity_scale=None if self.config.intensity_scale == 1.0 else
                self.config.intensity_scale,
            )  # fmt: skip
        except MessageError as err:
            raise _RejectedCloud(stamp_ns, f'bad cloud: {err}') from None
        return stamp_ns, points

    def _detect(
        self, stamp_ns: int, points: np.ndarray, transform: np.ndarray | None
    ) -> PipelineResult:
        """The pipeline's grid and boxes for ``points``, moved by ``transform`` first if given.

        Raises:
            _RejectedCloud: the pipeline refused the cloud (e.g. a degenerate scan).
        """
        if transform is not None:
            points = np.array(points, copy=True)
            xyz = points[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
            points[:, :3] = xyz
        try:
            return self.pipeline(
                points,
                fov=self.fov,
                origin_xy=(self.config.sensor_origin_x, self.config.sensor_origin_y),
            )
        except ValueError as err:  # data errors of the cloud (e.g. a degenerate scan)
            raise _RejectedCloud(stamp_ns, f'cloud rejected by the pipeline: {err}') from None

    def _to_messages(self, result: PipelineResult, header: Any, want: Wanted) -> _Messages:
        """The wanted output messages of one pipeline result, all with ``header``."""
        boxes = result.detections
        detections = to_detection3d_array(boxes, self.class_names, header, self.family)
        markers = None
        if want.markers:
            markers = to_marker_array(boxes, self.class_names, header, self.family)
        grid = result.grid
        grids: dict[str, Any] = {}
        if want.layers:
            layers = {name: grid.layers[name] for name in want.layers}
            scaling = {k: OCCUPANCY_SCALING[k] for k in layers if k in OCCUPANCY_SCALING}
            grids = to_occupancy_grids(
                layers, grid.observed, grid.spec, header, self.family, scaling
            )
        grid_map = None
        if want.grid_map:
            grid_map = to_grid_map(grid.layers, grid.observed, grid.spec, header, self.family)
        return _Messages(detections, markers, grids, grid_map)

    def _bad(self, stamp_ns: int, error: str) -> NodeOutput:
        self.bad += 1
        self.last_error = error
        return NodeOutput(stamp_ns=stamp_ns, error=error)

    def label_info(self, stamp_ns: int, frame_id: str = '') -> Any:
        """The class map (vision_msgs/LabelInfo) with the lowest score threshold in use."""
        used = list(self.pipeline.score_thresholds) or [0.0]
        header = make_header(self.family, stamp_ns, frame_id)
        return to_label_info(self.class_names, header, self.family, min(used))

    def status(self) -> dict[str, str]:
        """Figures for /diagnostics: rates, counts, latency per stage (mean and p95, ms)."""
        values = {
            'input_rate_hz': f'{self.monitor.rate_hz():.2f}',
            'clouds_received': str(self.received),
            'clouds_processed': str(self.processed),
            'clouds_dropped': str(self.dropped),
            'clouds_missing_in_input': str(self.monitor.missing),
            'bad_clouds': str(self.bad),
            'last_error': self.last_error or '',
            'classes': ','.join(self.class_names),
        }
        for stage, samples in self.latency_ms.items():
            arr = np.asarray(samples)
            values[f'latency_{stage}_ms_mean'] = f'{arr.mean():.2f}'
            values[f'latency_{stage}_ms_p95'] = f'{np.percentile(arr, 95):.2f}'
        return values

    def diagnostics(self, stamp_ns: int, name: str = 'topnet_detector') -> Any:
        """A diagnostic_msgs/DiagnosticArray with this core's status."""
        values = self.status()
        ok, warn = 0, 1
        level, message = ok, 'running'
        if self.bad or self.monitor.missing or self.dropped:
            level = warn
            message = (
                f'{self.bad} bad clouds, {self.dropped} dropped, '
                f'{self.monitor.missing} missing in input'
            )
        status = self.family.new(
            'diagnostic_msgs/msg/DiagnosticStatus',
            level=level,
            name=name,
            message=message,
            hardware_id='',
            values=[
                self.family.new('diagnostic_msgs/msg/KeyValue', key=k, value=v)
                for k, v in values.items()
            ],
        )
        return self.family.new(
            'diagnostic_msgs/msg/DiagnosticArray',
            header=make_header(self.family, stamp_ns, ''),
            status=[status],
        )
