"""Launch actions shared by the ros2 launch files (need ``launch`` / ``launch_ros``: a full ROS install).

:func:`managed_loop_node` is the loop node as a ``LifecycleNode`` together with the events that
configure it once it is up and activate it once it is inactive -- what the project's launcher
and the Python session do through the same lifecycle services.  :func:`namespace_argument` is the
``namespace`` argument every launch file takes: one graph per axis of a multi-axis stage
(``ros2 launch piezo_bringup sim_composite.launch.py namespace:=x``), as the launcher's and the
session's ``namespace``; it also composes with an including file's ``PushRosNamespace``.
"""

__all__ = ["managed_loop_node", "namespace_argument"]


def namespace_argument():
    """(DeclareLaunchArgument namespace, its LaunchConfiguration): give the second to every node."""
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration
    return (DeclareLaunchArgument("namespace", default_value="",
                                  description="the graph's namespace, e.g. x (one graph per axis; default none)"),
            LaunchConfiguration("namespace"))


def managed_loop_node(parameters, namespace=""):
    """[LifecycleNode loop_node, its activate-on-inactive handler, its configure event]."""
    from launch.actions import EmitEvent, RegisterEventHandler
    from launch.events import matches_action
    from launch_ros.actions import LifecycleNode
    from launch_ros.event_handlers import OnStateTransition
    from launch_ros.events.lifecycle import ChangeState
    from lifecycle_msgs.msg import Transition
    loop = LifecycleNode(package="piezo_feedback", executable="loop_node", name="loop_node", namespace=namespace,
                         parameters=parameters, output="screen")
    configure = EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(loop),
                                            transition_id=Transition.TRANSITION_CONFIGURE))
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=loop, goal_state="inactive",
        entities=[EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(loop),
                                              transition_id=Transition.TRANSITION_ACTIVATE))]))
    return [loop, activate, configure]
