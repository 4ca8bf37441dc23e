"""Reference, feed-forward and loop nodes in processes of their own (blocks over DDS).

    ros2 launch piezo_bringup multi_process.launch.py
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch_ros.actions import Node

from piezo_bringup.launch_actions import managed_loop_node, namespace_argument


def generate_launch_description():
    params = os.path.join(get_package_share_directory("piezo_bringup"), "config", "graph.yaml")
    namespace_arg, ns = namespace_argument()
    return LaunchDescription([
        namespace_arg,
        *managed_loop_node([params, {"feedforward_source": "topic"}], ns),
        Node(package="piezo_feedforward", namespace=ns,
             executable="reference_node", name="reference_node", parameters=[params]),
        Node(package="piezo_feedforward", namespace=ns,
             executable="feedforward_node", name="feedforward_node", parameters=[params]),
        Node(package="piezo_bringup", namespace=ns, executable="monitor_node", name="monitor_node",
             parameters=[params, {"watch_nodes": "loop_node,reference_node,feedforward_node,recorder_node"}]),
        Node(package="piezo_bringup", namespace=ns,
             executable="recorder_node", name="recorder_node", parameters=[params]),
    ])
