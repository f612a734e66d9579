"""ROS messages <-> numpy, for rclpy's message classes and rosbags' typestore classes alike."""

from msg_adapters.errors import MessageError

__all__ = ['MessageError']
