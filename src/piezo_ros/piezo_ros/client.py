"""Blocking calls to actions and services, and a node spun in the background.

rclpy's action client is not safe when its node is spun by an executor in another thread:
the goal response can be processed before ``send_goal_async`` has registered its future, and
is then dropped -- the caller waits forever (seen here under load).  :class:`ActionCaller`
therefore owns a private node that nothing else spins, and spins it itself, in the calling
thread, only while a call is in progress.
"""
import itertools
import os
import threading
import time

__all__ = ["ActionCaller", "call_service", "SpunNode"]

_ids = itertools.count()


class ActionCaller:
    """A private node with one action client, spun by the caller during :meth:`call`."""

    def __init__(self, action_type, action_name, node_name="piezo_action_caller"):
        import rclpy
        from rclpy.action import ActionClient
        from rclpy.executors import SingleThreadedExecutor
        if not rclpy.ok():
            rclpy.init()
        self.node = rclpy.create_node("%s_%d_%d" % (node_name, os.getpid(), next(_ids)))
        self.client = ActionClient(self.node, action_type, action_name)
        self.feedback_topic = action_name.rstrip("/") + "/_action/feedback"
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.handle = None             # the goal in progress

    def _spin_until(self, future, timeout_s, what, gone_after_s=2.0):
        """Spin until ``future`` is done; a server that disappears (its node died) is an error
        after ``gone_after_s``, not a wait for the whole timeout."""
        end = time.monotonic() + timeout_s
        gone = None
        while not future.done():
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError("%s: no answer within %.0f s" % (what, timeout_s))
            self.executor.spin_until_future_complete(future, timeout_sec=min(left, 0.25))
            if future.done():
                break
            if self.client.server_is_ready():
                gone = None
            else:
                gone = gone or time.monotonic()
                if time.monotonic() - gone > gone_after_s:
                    raise RuntimeError("%s: the action server is gone (its node died?)" % what)
        return future.result()

    def call(self, goal, timeout_s=120.0, feedback=None):
        """Send ``goal``; the result message.  Feedback callbacks run in this thread."""
        with self.lock:
            if not self.client.wait_for_server(timeout_sec=30.0):
                raise TimeoutError("action server not available")
            if feedback is not None:
                # the server's services can be matched before its feedback publisher is: a short goal
                # would then be over before any feedback could reach us (seen with a busy core)
                end = time.monotonic() + 10.0
                while self.node.count_publishers(self.feedback_topic) < 1 and time.monotonic() < end:
                    self.executor.spin_once(timeout_sec=0.02)
            handle = self._spin_until(self.client.send_goal_async(goal, feedback_callback=feedback), timeout_s,
                                      "goal")
            if not handle.accepted:
                raise RuntimeError("goal rejected")
            self.handle = handle              # kept if the wait is interrupted: cancel() needs it
            res = self._spin_until(handle.get_result_async(), timeout_s, "result").result
            self.handle = None
            if feedback is not None:          # feedback sent just before the result may come just after it
                end = time.monotonic() + 0.2
                while time.monotonic() < end:
                    self.executor.spin_once(timeout_sec=0.02)
            return res

    def cancel(self, timeout_s=5.0):
        """Cancel the goal in progress (after an interrupted :meth:`call`); waits for its answer."""
        handle, self.handle = self.handle, None
        if handle is None:
            return
        try:
            self._spin_until(handle.cancel_goal_async(), timeout_s, "cancel")
            self._spin_until(handle.get_result_async(), timeout_s, "result after cancel")
        except (TimeoutError, RuntimeError):
            pass

    def close(self):
        self.executor.shutdown()
        self.client.destroy()
        self.node.destroy_node()


def call_service(client, req, timeout_s=30.0):
    """Call a service of a node spun elsewhere (rclpy's service client registers its future
    under a lock, so unlike actions this is safe)."""
    if not client.wait_for_service(timeout_sec=30.0):
        raise TimeoutError("service not available")
    ev = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda f: ev.set())
    if not ev.wait(timeout_s):
        raise TimeoutError("service not answered within %.0f s" % timeout_s)
    return fut.result()


class SpunNode:
    """rclpy initialised, one node, a background multi-threaded executor; a context manager.
    rclpy is shut down at :meth:`close` only if this object initialised it."""

    def __init__(self, name="piezo_client"):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor
        self.owns_rclpy = not rclpy.ok()
        if self.owns_rclpy:
            rclpy.init()
        self.node = rclpy.create_node("%s_%d" % (name, os.getpid()))
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.thread.join(5.0)          # the spinning thread is done before the node and the context go
        self.node.destroy_node()
        if self.owns_rclpy:
            rclpy.try_shutdown()

    def __enter__(self):
        return self.node

    def __exit__(self, *exc):
        self.close()
