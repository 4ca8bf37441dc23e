"""A separate process for the interface round-trip test: echoes every piezo_msgs type back.

Messages on /rt/in/<Type> are republished on /rt/out/<Type>; services /rt/srv/<Type> answer
with the request's fields copied into the response where names match; actions /rt/act/<Type>
send one feedback and return a result built from the goal.
"""
import sys

import rclpy
from rclpy.action import ActionServer
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

import piezo_msgs.action as A
import piezo_msgs.msg as M
import piezo_msgs.srv as S
from piezo_ros.common import BLOCK_QOS

MSGS = sorted(n for n in dir(M) if not n.startswith("_") and hasattr(getattr(M, n), "get_fields_and_field_types"))
SRVS = ["SetServo", "ResetLoop"]
ACTIONS = ["RunExperiment", "Identify", "LearnReference", "CheckModel"]


def copy_fields(src, dst):
    for name in dst.get_fields_and_field_types():
        if name in src.get_fields_and_field_types():
            setattr(dst, name, getattr(src, name))
    return dst


def echo_service(req, res):
    """Response bools = the request's bool; response strings = repr(request) (no shared field names)."""
    flag = next(getattr(req, f) for f, ty in req.get_fields_and_field_types().items() if ty == "boolean")
    for f, ty in res.get_fields_and_field_types().items():
        if ty == "boolean":
            setattr(res, f, flag)
        elif ty == "string":
            setattr(res, f, repr(req))
    return res


class Echo(Node):
    def __init__(self):
        super().__init__("ros_echo")
        self.pubs = {}
        for t in MSGS:
            cls = getattr(M, t)
            self.pubs[t] = self.create_publisher(cls, "/rt/out/" + t, BLOCK_QOS)
            self.create_subscription(cls, "/rt/in/" + t, lambda m, t=t: self.pubs[t].publish(m), BLOCK_QOS)
        for t in SRVS:
            cls = getattr(S, t)
            self.create_service(cls, "/rt/srv/" + t, echo_service)
        for t in ACTIONS:
            cls = getattr(A, t)
            ActionServer(self, cls, "/rt/act/" + t, execute_callback=lambda gh, cls=cls: self.execute(gh, cls))

    def execute(self, gh, cls):
        gh.publish_feedback(copy_fields(gh.request, cls.Feedback()))
        gh.succeed()
        return copy_fields(gh.request, cls.Result())


def main():
    rclpy.init()
    n = Echo()
    print("ros_echo ready", flush=True)
    ex = MultiThreadedExecutor()
    ex.add_node(n)
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    n.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
