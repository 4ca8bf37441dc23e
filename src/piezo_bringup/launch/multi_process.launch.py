"""Reference, feed-forward and loop nodes in processes of their own (blocks over DDS).

    ros2 launch piezo_bringup multi_process.launch.py
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch_ros.actions import Node

from piezo_bringup.launch_actions import managed_loop_node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("piezo_bringup"), "config", "graph.yaml")
    return LaunchDescription([
        *managed_loop_node([params, {"feedforward_source": "topic"}]),
        Node(package="piezo_feedforward", executable="reference_node", name="reference_node", parameters=[params]),
        Node(package="piezo_feedforward", executable="feedforward_node", name="feedforward_node", parameters=[params]),
        Node(package="piezo_bringup", executable="monitor_node", name="monitor_node",
             parameters=[params, {"watch_nodes": "loop_node,reference_node,feedforward_node,recorder_node"}]),
        Node(package="piezo_bringup", executable="recorder_node", name="recorder_node", parameters=[params]),
    ])
