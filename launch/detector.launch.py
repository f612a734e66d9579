"""Launch the topnet_ros detector: `ros2 launch topnet_ros detector.launch.py`."""

from __future__ import annotations

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = str(
        Path(get_package_share_directory('topnet_ros')) / 'config' / 'detector.yaml'
    )
    args = [
        DeclareLaunchArgument(
            'params_file',
            default_value=default_params,
            description='YAML file with the node parameters',
        ),
        DeclareLaunchArgument(
            'points', default_value='points', description='PointCloud2 topic to subscribe to'
        ),
        DeclareLaunchArgument(
            'namespace', default_value='', description='namespace of the node and its topics'
        ),
        DeclareLaunchArgument(
            'use_sim_time',
            default_value='false',
            description='use /clock (set true with `ros2 bag play --clock`)',
        ),
        DeclareLaunchArgument(
            'qos_reliability',
            default_value='best_effort',
            description='reliability of the points subscription: reliable '
            'for large clouds from a reliable publisher (ros2 '
            'bag play, most drivers); wins over params_file',
        ),
    ]
    node = Node(
        package='topnet_ros',
        executable='detector',
        name='topnet_detector',
        namespace=LaunchConfiguration('namespace'),
        output='screen',
        parameters=[
            LaunchConfiguration('params_file'),
            {
                'use_sim_time': LaunchConfiguration('use_sim_time'),
                'qos_reliability': LaunchConfiguration('qos_reliability'),
            },
        ],
        remappings=[('points', LaunchConfiguration('points'))],
    )
    return LaunchDescription([*args, node])
