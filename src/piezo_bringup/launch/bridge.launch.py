"""Hardware-bridge experiment: the loop node drives a real-time target over UDP.

    python3 -m piezo_core.bridge_key new ~/.config/piezo/bridge.key      # once: a key, mode 600
    ros2 launch piezo_bringup bridge.launch.py key_file:=$HOME/.config/piezo/bridge.key          # emulator
    ros2 launch piezo_bringup bridge.launch.py key_file:=... emulator:=false \
        bridge_host:=192.168.1.20 bridge_port:=47800                          # your target

Against your own target (``emulator:=false``) the loop closes only on a model measured against the
stage -- its identification or model check through the graph -- as the project's ``hardware``
graph does (``require_model_check``; ``require_model_check:=false`` to run unmeasured models).

The bridge speaks protocol version 2 (HMAC-SHA256 with the pre-shared key in ``key_file``); the
target must hold the same key (docs/bridge_protocol.md).  The identification and learning nodes
run their experiments through the loop node, so the stage behind the target is identified
(/piezo/identify), checked (/piezo/check_model) and learned on (/piezo/learn_reference) in real
time, as a simulated one is.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from piezo_bringup.launch_actions import managed_loop_node, namespace_argument


def generate_launch_description():
    params = os.path.join(get_package_share_directory("piezo_bringup"), "config", "graph.yaml")
    namespace_arg, ns = namespace_argument()
    port = ParameterValue(LaunchConfiguration("bridge_port"), value_type=int)
    return LaunchDescription([
        namespace_arg,
        DeclareLaunchArgument("emulator", default_value="true"),
        DeclareLaunchArgument("key_file", description="the bridge's pre-shared key: hex text, mode 600 "
                                                      "(python3 -m piezo_core.bridge_key new FILE)"),
        DeclareLaunchArgument("bridge_host", default_value="127.0.0.1", description="the target's address"),
        DeclareLaunchArgument("bridge_port", default_value="47800", description="the target's UDP port "
                                                                                "(the emulator's too)"),
        DeclareLaunchArgument("require_model_check",
                              default_value=PythonExpression(["'", LaunchConfiguration("emulator"),
                                                              "'.lower() not in ('true', '1')"]),
                              description="close loops only on a model measured against the stage (default: "
                                          "on for your own target, off for the emulator)"),
        Node(package="piezo_plant_sim", namespace=ns, executable="target_emulator", name="target_emulator",
             parameters=[params, {"key_file": LaunchConfiguration("key_file"), "port": port}],
             condition=IfCondition(LaunchConfiguration("emulator"))),
        *managed_loop_node([params, {"plant": "bridge", "bridge_key_file": LaunchConfiguration("key_file"),
                                     "bridge_host": LaunchConfiguration("bridge_host"), "bridge_port": port,
                                     "require_model_check": ParameterValue(LaunchConfiguration("require_model_check"),
                                                                           value_type=bool)}], ns),
        Node(package="piezo_bringup", namespace=ns, executable="monitor_node", name="monitor_node",
             parameters=[params, {"watch_nodes": "target_emulator,loop_node,recorder_node,ident_node,learning_node"}]),
        Node(package="piezo_bringup", namespace=ns,
             executable="recorder_node", name="recorder_node", parameters=[params]),
        Node(package="piezo_ident", namespace=ns, executable="ident_node", name="ident_node", parameters=[params]),
        Node(package="piezo_ident", namespace=ns,
             executable="learning_node", name="learning_node", parameters=[params]),
    ])
