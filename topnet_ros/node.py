"""The ROS 2 node: ``ros2 run topnet_ros detector`` (the only module that imports rclpy).

Subscribes to ``points`` (sensor_msgs/PointCloud2) and publishes, with the cloud's stamp:
``detections`` (vision_msgs/Detection3DArray), ``detections/markers``
(visualization_msgs/MarkerArray), ``grid/<layer>`` (nav_msgs/OccupancyGrid), ``grid_map``
(grid_map_msgs/GridMap, where that package is importable), ``label_info``
(vision_msgs/LabelInfo, transient local) and ``/diagnostics``: names, types and QoS as in
node_core.OUTPUT_TOPICS. The work itself is NodeCore's; this shell handles parameters, QoS,
threading (only the newest cloud waits while one is processed) and tf2.
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.time import Time
from sensor_msgs.msg import PointCloud2

from msg_adapters.families import RclpyFamily, stamp_to_ns
from topnet_ros.errors import ConfigError, ModelError
from topnet_ros.node_core import (
    OUTPUT_TOPICS,
    NodeConfig,
    NodeCore,
    OutputTopic,
    Wanted,
    load_pipeline,
    parameter_descriptions,
)

NODE_NAME = 'topnet_detector'


def _grid_map_available() -> bool:
    try:
        importlib.import_module('grid_map_msgs.msg')
    except ImportError:
        return False
    return True


class DetectorNode(Node):
    """topnet_detector: PointCloud2 in, detections and grid layers out."""

    def __init__(
        self,
        *,
        parameter_overrides: list[Parameter] | None = None,
        pipeline: Any = None,
        context: Any = None,
    ) -> None:
        super().__init__(NODE_NAME, parameter_overrides=parameter_overrides, context=context)
        self.config = self._read_parameters()
        self.pipeline = pipeline if pipeline is not None else load_pipeline(self.config)
        self.pipeline.warm_up()  # compile kernels now, not on the first cloud
        self.family = RclpyFamily()
        self.core = NodeCore(self.pipeline, self.config, self.family)
        self._report_model()
        self._make_publishers()
        self._tf_buffer = None
        if self.config.target_frame:
            self._start_tf()
        self.tf_failures = 0
        self.qos_incompatible = 0
        self._slot: Any = None
        self._cv = threading.Condition()
        self._stop = False
        self._worker = threading.Thread(target=self._work, name='topnet_worker', daemon=True)
        self._worker.start()
        self._make_subscription()
        self._diag_timer = self.create_timer(self.config.diagnostics_period_s, self._diagnose)
        self._publish_label_info()

    # --- set-up -------------------------------------------------------------------------
    def _read_parameters(self) -> NodeConfig:
        defaults = NodeConfig().parameters()
        descriptions = parameter_descriptions()
        values = {}
        for name, default in defaults.items():
            descriptor = ParameterDescriptor(description=descriptions[name], read_only=True)
            if isinstance(default, list):
                # Typed explicitly: an empty list would not tell rclpy its element type.
                descriptor.type = Parameter.Type.STRING_ARRAY.value
            values[name] = self.declare_parameter(name, default, descriptor).value
        return NodeConfig.from_parameters(values)

    def _report_model(self) -> None:
        spec = self.pipeline.grid_spec
        self.get_logger().info(
            f'model: {getattr(self.pipeline, "source", "?")}; grid x {spec.x_range} '
            f'y {spec.y_range} m at {spec.cell_size} m ({spec.rows} x {spec.cols}); features '
            f'{self.pipeline.feature_set.name}; classes {list(self.pipeline.class_names)}; '
            'score thresholds '
            + ', '.join(
                f'{c} {t:.3f}'
                for c, t in zip(self.pipeline.class_names, self.pipeline.score_thresholds)
            )
        )

    def _publisher(self, output: OutputTopic, layer: str = '') -> Any:
        qos = QoSProfile(
            depth=output.depth,
            durability=DurabilityPolicy.TRANSIENT_LOCAL
            if output.transient_local
            else DurabilityPolicy.VOLATILE,
            reliability=ReliabilityPolicy.RELIABLE,
        )
        msg_class = self.family.message_class(output.msgtype)
        return self.create_publisher(msg_class, output.topic(layer), qos)

    def _make_publishers(self) -> None:
        out = OUTPUT_TOPICS
        self.pub_detections = self._publisher(out.detections)
        self.pub_markers = None
        if self.config.publish_markers:
            self.pub_markers = self._publisher(out.markers)
        self.pub_layers = {
            name: self._publisher(out.grid, name) for name in self.config.publish_layers
        }
        self.pub_grid_map = None
        if self.config.publish_grid_map and _grid_map_available():
            self.pub_grid_map = self._publisher(out.grid_map)
        self.pub_label_info = self._publisher(out.label_info)
        self.pub_diagnostics = self._publisher(out.diagnostics)

    def _make_subscription(self) -> None:
        reliability = (
            ReliabilityPolicy.RELIABLE
            if self.config.qos_reliability == 'reliable'
            else ReliabilityPolicy.BEST_EFFORT
        )
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.config.qos_depth,
            reliability=reliability,
            durability=qos_profile_sensor_data.durability,
        )
        events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos)
        self.sub_points = self.create_subscription(
            PointCloud2, 'points', self._on_cloud, qos, event_callbacks=events
        )

    def _start_tf(self) -> None:
        try:
            import tf2_ros
        except ImportError as err:
            raise ConfigError(
                f'parameter target_frame: {self.config.target_frame!r} needs tf2_ros, which is '
                f'not importable here ({err}); leave target_frame empty to work in the cloud frame'
            ) from None
        self._tf_buffer = tf2_ros.Buffer()
        self._tf_listener = tf2_ros.TransformListener(self._tf_buffer, self)

    # --- callbacks ----------------------------------------------------------------------
    def _on_incompatible_qos(self, event: Any) -> None:
        self.qos_incompatible += 1
        self.get_logger().warning(
            'a points publisher offers QoS this subscription cannot match (policy '
            f'{event.last_policy_kind}); a best_effort subscription matches every publisher, '
            "so check qos_reliability and the publisher's durability",
            throttle_duration_sec=10.0,
        )

    def _on_cloud(self, msg: Any) -> None:
        with self._cv:
            if self._slot is not None:
                self.core.dropped += 1
            self._slot = (msg, time.monotonic())
            self._cv.notify()

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._slot is None and not self._stop:
                    self._cv.wait(timeout=0.5)
                if self._stop:
                    return
                msg, arrival = self._slot
                self._slot = None
            try:
                self._process(msg, arrival)
            except Exception as err:  # the node never dies on one message
                self.core.bad += 1
                self.core.last_error = f'internal error: {err!r}'
                self.get_logger().error(
                    f'processing a cloud failed: {err!r}', throttle_duration_sec=5.0
                )

    def _wanted(self) -> Wanted:
        def listened(pub: Any) -> bool:
            return pub is not None and pub.get_subscription_count() > 0

        return Wanted(
            detections=listened(self.pub_detections),
            markers=listened(self.pub_markers),
            layers=tuple(n for n, p in self.pub_layers.items() if listened(p)),
            grid_map=listened(self.pub_grid_map),
        )

    def _process(self, msg: Any, arrival: float) -> None:
        want = self._wanted()
        if not (want.detections or want.markers or want.layers or want.grid_map):
            self.core.monitor.observe(stamp_to_ns(msg.header), arrival)
            return
        transform, frame_id = None, None
        if self._tf_buffer is not None:
            transform = self._lookup(msg)
            if transform is None:
                return
            frame_id = self.config.target_frame
        out = self.core.process(
            msg, want, transform=transform, frame_id=frame_id, arrival_s=arrival
        )
        if out.error is not None:
            self.get_logger().warning(out.error, throttle_duration_sec=5.0)
            return
        if want.detections:
            self.pub_detections.publish(out.detections)
        if want.markers and out.markers is not None:
            self.pub_markers.publish(out.markers)
        for name, grid in out.grids.items():
            self.pub_layers[name].publish(grid)
        if want.grid_map and out.grid_map is not None:
            self.pub_grid_map.publish(out.grid_map)

    def _lookup(self, msg: Any) -> np.ndarray | None:
        try:
            tf = self._tf_buffer.lookup_transform(
                self.config.target_frame,
                msg.header.frame_id,
                Time.from_msg(msg.header.stamp),
                timeout=Duration(seconds=self.config.tf_timeout_s),
            )
        except Exception as err:  # tf2 raises several unrelated exception types
            self.tf_failures += 1
            self.core.last_error = f'no transform {msg.header.frame_id} -> target_frame: {err}'
            self.get_logger().warning(self.core.last_error, throttle_duration_sec=5.0)
            return None
        q = tf.transform.rotation
        t = tf.transform.translation
        x, y, z, w = q.x, q.y, q.z, q.w
        matrix = np.eye(4)
        matrix[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        matrix[:3, 3] = [t.x, t.y, t.z]
        return matrix

    def _diagnose(self) -> None:
        stamp_ns = self.get_clock().now().nanoseconds
        diag = self.core.diagnostics(stamp_ns, name=self.get_fully_qualified_name())
        if self._tf_buffer is not None:
            diag.status[0].values.append(KeyValue(key='tf_failures', value=str(self.tf_failures)))
        self.pub_diagnostics.publish(diag)

    def _publish_label_info(self) -> None:
        stamp_ns = self.get_clock().now().nanoseconds
        self.pub_label_info.publish(self.core.label_info(stamp_ns))

    def destroy_node(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._worker.join(timeout=5.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run topnet_ros detector``."""
    rclpy.init(args=args)
    node = None
    try:
        node = DetectorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, ModelError) as err:
        print(f'{NODE_NAME}: {err}', file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
