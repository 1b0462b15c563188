"""Start place_node with the package's default parameters (for real ROS 2 Jazzy installs).

    ros2 launch i2p_rec_ros place_node.launch.py map_dir:=/path/to/map [mode:=stereo] [camera:=/kitti/camera]

launch / launch_ros are not on PyPI, so this file is not exercised by the project's tests; the
same start-up (installed executable + the YAML below) is, by test/test_colcon.py.
"""

# ruff: noqa: I001  (the repo's launch/ folder makes ruff take the launch package for first-party)
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description():
    params = Path(get_package_share_directory('i2p_rec_ros')) / 'config' / 'place_node.yaml'
    camera = LaunchConfiguration('camera')
    return LaunchDescription([
        DeclareLaunchArgument('map_dir', description='map directory from `i2p-rec build-map`'),
        DeclareLaunchArgument('mode', default_value='stereo', description='stereo | mono'),
        DeclareLaunchArgument('camera', default_value='/kitti', description='namespace of the camera topics'),
        Node(
            package='i2p_rec_ros',
            executable='place_node',
            name='place_node',
            output='screen',
            parameters=[str(params), {'map_dir': LaunchConfiguration('map_dir'),
                                      'mode': LaunchConfiguration('mode')}],
            remappings=[
                ('left/image_rect', PathJoinSubstitution([camera, 'camera_left', 'image_rect'])),
                ('left/camera_info', PathJoinSubstitution([camera, 'camera_left', 'camera_info'])),
                ('right/image_rect', PathJoinSubstitution([camera, 'camera_right', 'image_rect'])),
                ('right/camera_info', PathJoinSubstitution([camera, 'camera_right', 'camera_info'])),
                ('image', PathJoinSubstitution([camera, 'camera_left', 'image_rect'])),
                ('camera_info', PathJoinSubstitution([camera, 'camera_left', 'camera_info'])),
            ],
        ),
    ])
