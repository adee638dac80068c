# Copyright 2026 imu_bridge developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Two boards side by side: /left on a serial line, /right over MQTT. An example to copy.

    ros2 launch imu_bridge two_imus.launch.py left_port:=/dev/ttyUSB0 right_host:=broker.local

Each node takes the installed YAML file of its transport, then overrides of its own (a dict given
after the file wins). The YAML files key their parameters with ``/**:``, so they apply to any
node name and namespace. Topics: /left/imu_data, /right/imu_data (and temperature beside them);
the node names differ too, so that the two statuses on /diagnostics can be told apart. Each board
comes up on its own: one that fails to configure is reported and stays unconfigured, the other
goes on.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.launch_description_sources import load_python_launch_file_as_module
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """Return the launch arguments and the two bridges, each with its failure report."""
    share = get_package_share_directory('imu_bridge')
    # The failure report of the one-board launch file, the same for every board.
    single = load_python_launch_file_as_module(
        os.path.join(share, 'launch', 'imu_bridge.launch.py'))
    common = {'autostart': ParameterValue(LaunchConfiguration('autostart'), value_type=bool)}
    log_level = ['--log-level', LaunchConfiguration('log_level')]
    left = LifecycleNode(
        package='imu_bridge', executable='lifecycle_node', name='left_imu', namespace='left',
        parameters=[os.path.join(share, 'config', 'serial.yaml'),
                    {**common,
                     'frame_id': 'left_imu_link',
                     'serial.port': LaunchConfiguration('left_port'),
                     'serial.baud_rate': ParameterValue(LaunchConfiguration('left_baud_rate'),
                                                        value_type=int)}],
        ros_arguments=log_level, output='screen')
    right = LifecycleNode(
        package='imu_bridge', executable='lifecycle_node', name='right_imu', namespace='right',
        parameters=[os.path.join(share, 'config', 'mqtt.yaml'),
                    {**common,
                     'frame_id': 'right_imu_link',
                     'mqtt.host': LaunchConfiguration('right_host'),
                     'mqtt.port': ParameterValue(LaunchConfiguration('right_port'),
                                                 value_type=int),
                     'mqtt.topic': LaunchConfiguration('right_topic')}],
        ros_arguments=log_level, output='screen')
    return LaunchDescription([
        DeclareLaunchArgument('left_port', default_value='/dev/ttyUSB0',
                              description='Serial device of the left board'),
        DeclareLaunchArgument('left_baud_rate', default_value='115200',
                              description='Serial speed of the left board'),
        DeclareLaunchArgument('right_host', default_value='localhost',
                              description='MQTT broker of the right board'),
        DeclareLaunchArgument('right_port', default_value='1883',
                              description='MQTT broker port'),
        DeclareLaunchArgument('right_topic', default_value='esp32/imu',
                              description='MQTT topic the right board publishes on'),
        DeclareLaunchArgument('autostart', default_value='true', choices=['true', 'false'],
                              description='Configure and activate both at start-up'),
        DeclareLaunchArgument('log_level', default_value='info',
                              choices=['debug', 'info', 'warn', 'error', 'fatal'],
                              description='Log level of both nodes'),
        single.report_failed_transitions(left),
        single.report_failed_transitions(right),
        left,
        right,
    ])
