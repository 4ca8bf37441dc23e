"""Hardware-bridge experiment: the loop node drives a real-time target over UDP.

    ros2 launch piezo_bringup bridge.launch.py                 # with the target emulator
    ros2 launch piezo_bringup bridge.launch.py emulator:=false  # with your own target on bridge_port
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from piezo_bringup.launch_actions import managed_loop_node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("piezo_bringup"), "config", "graph.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("emulator", default_value="true"),
        Node(package="piezo_plant_sim", executable="target_emulator", name="target_emulator", parameters=[params],
             condition=IfCondition(LaunchConfiguration("emulator"))),
        *managed_loop_node([params, {"plant": "bridge"}]),
        Node(package="piezo_bringup", executable="monitor_node", name="monitor_node",
             parameters=[params, {"watch_nodes": "target_emulator,loop_node,recorder_node"}]),
        Node(package="piezo_bringup", executable="recorder_node", name="recorder_node", parameters=[params]),
    ])
