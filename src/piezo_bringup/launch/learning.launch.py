"""Simulated graph with iterative learning: the combined executor, monitor, recorder, the
identification node and the learning node.

    ros2 launch piezo_bringup learning.launch.py
then send an Identify goal to /piezo/identify, and a LearnReference goal to /piezo/learn_reference
(see the README).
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
        *managed_loop_node([params], ns),
        Node(package="piezo_bringup", namespace=ns, executable="monitor_node", name="monitor_node",
             parameters=[params, {"watch_nodes": "loop_node,recorder_node,ident_node,learning_node"}]),
        Node(package="piezo_bringup", namespace=ns,
             executable="recorder_node", name="recorder_node", parameters=[params]),
        Node(package="piezo_ident", namespace=ns, executable="ident_node", name="ident_node", parameters=[params]),
        Node(package="piezo_ident", namespace=ns,
             executable="learning_node", name="learning_node", parameters=[params]),
    ])
