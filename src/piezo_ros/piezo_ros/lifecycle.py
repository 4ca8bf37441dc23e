"""Lifecycle helpers for managed nodes (rclpy.lifecycle)."""
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

__all__ = ["guard_change_state"]


def guard_change_state(node):
    """Make ``node``'s change_state service refuse a transition its present state does not have
    (e.g. configure when finalized) with success=false, as rclcpp does: rclpy's raises instead, and
    the exception in the service callback ends the process."""
    for srv in node.services:
        if srv.srv_name.endswith("/change_state"):
            original = srv.callback

            def guarded(req, resp, original=original):
                try:
                    return original(req, resp)
                except _rclpy.RCLError as exc:
                    node.get_logger().error("lifecycle transition %d refused in state %s: %s"
                                            % (req.transition.id, node._state_machine.current_state[1], exc))
                    resp.success = False
                    return resp
            srv.callback = guarded
