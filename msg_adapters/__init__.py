"""ROS messages <-> numpy, for rclpy's message classes and rosbags' typestore classes alike."""

from msg_adapters.errors import MessageError
from msg_adapters.families import (
    MessageFamily,
    RclpyFamily,
    RosbagsFamily,
    make_header,
    stamp_to_ns,
)

__all__ = [
    'MessageError',
    'MessageFamily',
    'RclpyFamily',
    'RosbagsFamily',
    'make_header',
    'stamp_to_ns',
]
