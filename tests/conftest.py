"""Shared fixtures.  DDS stays on loopback with a domain of this session's own (the Makefile's
tools/with-env.sh sets both; set here too when pytest is started some other way)."""
import fcntl
import os
import threading
import time

import pytest

os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")
if "ROS_DOMAIN_ID" not in os.environ:
    for _id in range(100, 200):
        _f = open("/tmp/piezo-ros-domain-%d.lock" % _id, "w")
        try:
            fcntl.flock(_f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            _f.close()
            continue
        os.environ["ROS_DOMAIN_ID"] = str(_id)
        _DOMAIN_LOCK = _f   # held for the session
        break


def wait_for(cond, timeout_s=30.0, period_s=0.02):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period_s)
    return bool(cond())


@pytest.fixture(scope="session")
def ros():
    """A test node spun by a background executor: (node, lock-free helpers)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    rclpy.init()
    node = rclpy.create_node("piezo_test_%d" % os.getpid())
    ex = MultiThreadedExecutor(num_threads=4)
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield node
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()


def call_action(client, goal, timeout_s=120.0, feedback=None):
    """Send ``goal``; returns the result message (the node must be spun elsewhere)."""
    assert client.wait_for_server(timeout_sec=30.0), "action server not available"
    ev = threading.Event()
    fut = client.send_goal_async(goal, feedback_callback=feedback)
    fut.add_done_callback(lambda f: ev.set())
    assert ev.wait(timeout_s), "goal not answered"
    handle = fut.result()
    assert handle.accepted, "goal rejected"
    ev2 = threading.Event()
    rf = handle.get_result_async()
    rf.add_done_callback(lambda f: ev2.set())
    assert ev2.wait(timeout_s), "no result in time"
    return rf.result().result


def call_service(client, req, timeout_s=30.0):
    assert client.wait_for_service(timeout_sec=30.0), "service not available"
    ev = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda f: ev.set())
    assert ev.wait(timeout_s), "service not answered"
    return fut.result()
