"""Blocking calls to actions and services from a node that an executor spins in another thread."""
import os
import threading

__all__ = ["call_action", "call_service", "SpunNode"]


def call_action(client, goal, timeout_s=120.0, feedback=None):
    """Send ``goal`` and wait for the result message; raises TimeoutError / RuntimeError."""
    if not client.wait_for_server(timeout_sec=30.0):
        raise TimeoutError("action server not available")
    ev = threading.Event()
    fut = client.send_goal_async(goal, feedback_callback=feedback)
    fut.add_done_callback(lambda f: ev.set())
    if not ev.wait(timeout_s):
        raise TimeoutError("goal not answered within %.0f s" % timeout_s)
    handle = fut.result()
    if not handle.accepted:
        raise RuntimeError("goal rejected")
    ev2 = threading.Event()
    rf = handle.get_result_async()
    rf.add_done_callback(lambda f: ev2.set())
    if not ev2.wait(timeout_s):
        raise TimeoutError("no result within %.0f s" % timeout_s)
    return rf.result().result


def call_service(client, req, timeout_s=30.0):
    if not client.wait_for_service(timeout_sec=30.0):
        raise TimeoutError("service not available")
    ev = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda f: ev.set())
    if not ev.wait(timeout_s):
        raise TimeoutError("service not answered within %.0f s" % timeout_s)
    return fut.result()


class SpunNode:
    """rclpy initialised, one node, a background multi-threaded executor; a context manager."""

    def __init__(self, name="piezo_client"):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor
        if not rclpy.ok():
            rclpy.init()
        self.node = rclpy.create_node("%s_%d" % (name, os.getpid()))
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown()

    def __enter__(self):
        return self.node

    def __exit__(self, *exc):
        self.close()
