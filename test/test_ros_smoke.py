"""A real rclpy (the venv's ROS 2 Jazzy wheels) passes messages between two nodes."""

from __future__ import annotations

import time

import pytest

rclpy = pytest.importorskip('rclpy')
executors = pytest.importorskip('rclpy.executors')

pytestmark = pytest.mark.ros


def test_two_nodes_exchange_a_message() -> None:
    from std_msgs.msg import String

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        executor = executors.SingleThreadedExecutor(context=context)
        talker = rclpy.create_node('smoke_talker', context=context)
        listener = rclpy.create_node('smoke_listener', context=context)
        got: list[str] = []
        listener.create_subscription(String, 'smoke', lambda m: got.append(m.data), 10)
        pub = talker.create_publisher(String, 'smoke', 10)
        executor.add_node(talker)
        executor.add_node(listener)
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            pub.publish(String(data='hello'))
            executor.spin_once(timeout_sec=0.1)
        assert got and got[0] == 'hello'
        executor.shutdown()
        talker.destroy_node()
        listener.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_generated_interfaces_import() -> None:
    import autoware_perception_msgs.msg
    import grid_map_msgs.msg
    import vision_msgs.msg

    det = vision_msgs.msg.Detection3DArray()
    assert det.detections == []
    assert grid_map_msgs.msg.GridMap().outer_start_index == 0
    # Every package kept as .msg text is built (tools/build_interfaces.py, `make install`).
    assert autoware_perception_msgs.msg.ObjectClassification.PEDESTRIAN == 7
