"""Blocking calls to actions and services, and a node spun in the background.

rclpy's action client is not safe when its node is spun by an executor in another thread:
the goal response can be processed before ``send_goal_async`` has registered its future, and
is then dropped -- the caller waits forever (seen here under load).  :class:`ActionCaller`
therefore owns a private node that nothing else spins, and spins it itself, in the calling
thread, only while a call is in progress.

``wait_for_server`` only says that this client has discovered the server's endpoints, not that the
server has discovered this client's: a result request sent before the server's reader has matched
the client's writer is lost, and the caller then waits for a result that nobody will send (the race
rmw_fastrtps documents for services).  :meth:`ActionCaller.call` therefore first asks the server for
the result of a goal nobody sent, through the client's own endpoints, until it answers; and asks
again for the result of a goal that the status topic says is over but whose result has not come.
(The rare goal left unanswered when the whole graph is stopped by SIGINT is not this: there the
goal's final status is lost too; see the reliability table in docs/reliability.md.)

Feedback has a race of its own: a fresh client's feedback reader can match the server's writer
only after the first feedback was sent, and then receives it repaired, late -- after the result,
and even after a later feedback (seen: 1000 samples done arriving after 4000 of 4000).  rclpy's
action client forgets a goal's feedback callback as soon as its result arrives, so such feedback
was dropped (``bench/feedback_race.py``: 7 and 2 of 80 fresh clients' 0.2 s goals lost one of
their two feedback messages; 6 of 60 goals of 0.01 s got none).  :class:`ActionCaller`'s client
keeps the callback until ``FEEDBACK_AFTER_RESULT_S`` after the result (:class:`_FeedbackAfterResult`,
which overrides the one rclpy method that drops it); feedback can come out of order.  (A first
version read the feedback with a reader of its own, one DDS reader more per client: the full test
suite's runs with it met the Fast DDS teardown deadlock in 3 of 6, without it in 0 of 4.  This one
adds no DDS entity.)

Ctrl-C during a call: Python raises KeyboardInterrupt wherever the main thread happens to be when
the signal is handled, and an exception raised inside a finalizer is printed and dropped ("Exception
ignored in: <function Future.__del__ ...>"): the Ctrl-C was lost and the experiment ran on (seen
once in a CI run).  :class:`DeferredInterrupt` makes SIGINT only set a flag during the wait, and the
call's own loop raises KeyboardInterrupt at its next step (at most ``step_s`` later).
"""
import functools
import itertools
import os
import signal
import threading
import time

__all__ = ["ActionCaller", "call_service", "first_answer", "SpunNode", "DeferredInterrupt"]


class DeferredInterrupt:
    """A context in which SIGINT sets a flag instead of raising KeyboardInterrupt at once:
    :meth:`check`, called from a wait loop, raises it there -- never inside a finalizer, which
    would swallow it.  A second SIGINT before the check raises at once; one that no check saw is
    raised when the context ends (nothing else is on its way out).  Only in the main thread
    and only over Python's default handler (another handler, or another thread: nothing changes,
    and :meth:`check` never raises)."""

    def __init__(self):
        self.pending = False
        self._previous = None

    def _on_sigint(self, signum, frame):
        if self.pending:
            raise KeyboardInterrupt
        self.pending = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        if self.pending and exc_type is None:     # came after the last check: not lost either
            self.pending = False
            raise KeyboardInterrupt
        return False

    def check(self):
        """Raise KeyboardInterrupt if SIGINT came since the last check."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt


_ids = itertools.count()
# rosidl's generated classes import their C type support lazily, the action's own before its
# services' and messages' (``Metaclass.__import_type_support__``): a second thread that creates a
# client of the same action meanwhile finds the action's set, goes on, and meets a request class
# whose converters are still None ("Object of type 'NoneType' is not an instance of 'capsule'",
# seen with two sessions, one per axis, calling from two threads).  Clients are made under this lock.
_TYPE_SUPPORT_LOCK = threading.Lock()
PROBE_EVERY_S = 0.3          # a result probe not answered by then is sent again
RESULT_AGAIN_S = 1.0         # a goal over for this long without its result: the result is asked again
FEEDBACK_AFTER_RESULT_S = 0.2   # feedback is still delivered this long after the result (see above)


@functools.cache
def _feedback_after_result_client():
    """rclpy's ActionClient, but a goal's feedback callback is not dropped when its result arrives:
    :meth:`ActionCaller.call` drops it ``FEEDBACK_AFTER_RESULT_S`` later (see the module docstring).
    rclpy drops it in ``_remove_pending_result_request``, the done-callback of the result's future;
    this class keeps the callbacks across it.  Nothing else differs, no DDS entity is added.
    Both names are rclpy's private ones (Jazzy): should a later rclpy lack the callbacks' dict,
    the override steps aside and the result is handled as rclpy does (late feedback is dropped
    again, which ``test_feedback_that_arrives_after_the_result_...`` then reports)."""
    from rclpy.action import ActionClient

    class _FeedbackAfterResult(ActionClient):
        def _remove_pending_result_request(self, future):
            callbacks = getattr(self, "_feedback_callbacks", None)
            kept = dict(callbacks) if isinstance(callbacks, dict) else None
            super()._remove_pending_result_request(future)
            if kept is not None:
                callbacks.update(kept)

    return _FeedbackAfterResult


class ActionCaller:
    """A private node with one action client, spun by the caller during :meth:`call`."""

    def __init__(self, action_type, action_name, node_name="piezo_action_caller", namespace=None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from .common import normalize_namespace
        if not rclpy.ok():
            rclpy.init()
        # a relative ``action_name`` resolves in ``namespace`` (the graph's, one per axis)
        self.node = rclpy.create_node("%s_%d_%d" % (node_name, os.getpid(), next(_ids)),
                                      namespace=normalize_namespace(namespace))
        self.action_type = action_type
        with _TYPE_SUPPORT_LOCK:          # the type support imported whole before another thread uses it
            self.client = _feedback_after_result_client()(self.node, action_type, action_name)
        self.feedback_topic = action_name.rstrip("/") + "/_action/feedback"
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.handle = None             # the goal in progress
        self.asked_again = {"probe": 0, "result": 0}    # requests sent again because no answer came
        self._check = None             # the call's interrupt check (see call)

    def _spin_until(self, future, timeout_s, what, gone_after_s=2.0, on_wait=None, step_s=0.25):
        """Spin until ``future`` is done; a server that disappears (its node died) is an error
        after ``gone_after_s``, not a wait for the whole timeout.  ``on_wait()`` runs between spins."""
        end = time.monotonic() + timeout_s
        gone = None
        while not future.done():
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError("%s: no answer within %.0f s" % (what, timeout_s))
            self.executor.spin_until_future_complete(future, timeout_sec=min(left, step_s))
            if self._check is not None:
                self._check()
            if future.done():
                break
            if on_wait is not None:
                on_wait()
            if self.client.server_is_ready():
                gone = None
            else:
                gone = gone or time.monotonic()
                if time.monotonic() - gone > gone_after_s:
                    raise RuntimeError("%s: the action server is gone (its node died?)" % what)
        return future.result()

    def _first_of(self, send, again, kind):
        """:func:`first_answer` of ``send``, asked again (and counted under ``kind``) each time
        ``again()`` is true."""
        done, ask = first_answer(send)

        def ask_again():
            if again():
                self.asked_again[kind] += 1
                ask()
        return done, ask_again

    def _confirm_result_service(self, timeout_s=10.0):
        """Ask the server for the result of a goal nobody sent (it answers "unknown") through this
        client's own result endpoints, again every ``PROBE_EVERY_S`` until it answers: then the server
        has matched them, and the real goal's result request cannot be lost to discovery."""
        from rclpy.action.client import ClientGoalHandle
        from unique_identifier_msgs.msg import UUID
        response = self.action_type.Impl.SendGoalService.Response()
        last = [time.monotonic()]

        def probe():
            last[0] = time.monotonic()
            return ClientGoalHandle(self.client, UUID(uuid=list(os.urandom(16))), response).get_result_async()

        def due():
            return time.monotonic() - last[0] > PROBE_EVERY_S
        done, on_wait = self._first_of(probe, due, "probe")
        self._spin_until(done, timeout_s, "result service", on_wait=on_wait, step_s=0.05)

    def _result(self, handle, timeout_s, what="result"):
        """The goal's result; asked again if the status topic says the goal is over and the answer has
        not come within ``RESULT_AGAIN_S`` (the server keeps a finished goal's result)."""
        from action_msgs.msg import GoalStatus
        over = {GoalStatus.STATUS_SUCCEEDED: "succeeded", GoalStatus.STATUS_CANCELED: "canceled",
                GoalStatus.STATUS_ABORTED: "aborted"}
        since = [None]

        def due():
            if handle.status not in over:
                return False
            since[0] = since[0] or time.monotonic()
            if time.monotonic() - since[0] < RESULT_AGAIN_S:
                return False
            since[0] = time.monotonic()
            return True
        done, on_wait = self._first_of(handle.get_result_async, due, "result")
        try:
            return self._spin_until(done, timeout_s, what, on_wait=on_wait)
        except RuntimeError as exc:
            if handle.status in over:     # say what is known: the goal ended, its answer was lost
                raise RuntimeError("%s (the goal had ended, %s, but its result never arrived)"
                                   % (exc, over[handle.status])) from None
            raise

    def call(self, goal, timeout_s=120.0, feedback=None, check=None):
        """Send ``goal``; the result message.  ``feedback(msg)`` (the action's FeedbackMessage: goal
        id and feedback) runs in this thread, for every feedback of this goal, in the order they
        arrive, until ``FEEDBACK_AFTER_RESULT_S`` after the result.  ``check()`` runs at every step
        of the waits (e.g. :meth:`DeferredInterrupt.check`); what it raises ends the call, the goal
        left to :meth:`cancel`."""
        with self.lock:
            self._check = check
            try:
                return self._call(goal, timeout_s, feedback)
            finally:
                self._check = None

    def _call(self, goal, timeout_s, feedback):
        if not self.client.wait_for_server(timeout_sec=30.0):
            raise TimeoutError("action server not available")
        if feedback is not None:
            # the server's services can be matched before its feedback publisher is: a short goal
            # would then be over before any feedback could reach us (seen with a busy core)
            end = time.monotonic() + 10.0
            while self.node.count_publishers(self.feedback_topic) < 1 and time.monotonic() < end:
                self.executor.spin_once(timeout_sec=0.02)
        self._confirm_result_service()
        from unique_identifier_msgs.msg import UUID
        goal_id = UUID(uuid=list(os.urandom(16)))
        try:
            handle = self._spin_until(self.client.send_goal_async(goal, feedback_callback=feedback,
                                                                  goal_uuid=goal_id), timeout_s, "goal")
            if not handle.accepted:
                raise RuntimeError("goal rejected")
            self.handle = handle              # kept if the wait is interrupted: cancel() needs it
            res = self._result(handle, timeout_s).result
            self.handle = None
            if feedback is not None:          # feedback repaired late comes after the result
                end = time.monotonic() + FEEDBACK_AFTER_RESULT_S
                while time.monotonic() < end:
                    self.executor.spin_once(timeout_sec=0.02)
            return res
        finally:                              # the callback kept past the result goes now
            self.client._feedback_callbacks.pop(bytes(goal_id.uuid), None)

    def cancel(self, timeout_s=5.0):
        """Cancel the goal in progress (after an interrupted :meth:`call`); waits for its answer."""
        handle, self.handle = self.handle, None
        if handle is None:
            return
        try:
            self._spin_until(handle.cancel_goal_async(), timeout_s, "cancel")
            self._result(handle, timeout_s, "result after cancel")
        except (TimeoutError, RuntimeError):
            pass

    def close(self):
        self.executor.shutdown()
        self.client.destroy()
        self.node.destroy_node()


def first_answer(send):
    """A future done with the first answer among the requests ``send()`` makes (it returns the
    request's future): one now, and one more at each call of the ``again`` returned with it.  A late
    answer to an earlier request counts as well as the answer to the latest."""
    from rclpy.task import Future
    done = Future()

    def again():
        send().add_done_callback(lambda f: done.done() or done.set_result(f.result()))
    again()
    return done, again


def call_service(client, req, timeout_s=30.0, again_s=None):
    """Call a service of a node spun elsewhere (rclpy's service client registers its future
    under a lock, so unlike actions this is safe).  ``again_s``: send the request again each time
    that long passes without an answer, for a request that may be repeated (a query, setting a value):
    the first exchange of a fresh client can be lost while the server has not yet matched it."""
    if not client.wait_for_service(timeout_sec=30.0):
        raise TimeoutError("service not available")
    ev = threading.Event()
    done, again = first_answer(lambda: client.call_async(req))
    done.add_done_callback(lambda f: ev.set())
    end = time.monotonic() + timeout_s
    while not ev.wait(max(min(end - time.monotonic(), again_s or timeout_s), 0.0)):
        if time.monotonic() >= end:
            raise TimeoutError("service not answered within %.0f s" % timeout_s)
        again()
    return done.result()


class SpunNode:
    """rclpy initialised, one node, a background multi-threaded executor; a context manager.
    rclpy is shut down at :meth:`close` only if this object initialised it.

    The caller may create and destroy publishers, subscriptions and clients on :attr:`node` while it
    spins.  rclpy's executor can then meet an entity whose destruction was requested while it builds
    its wait set, and raises InvalidHandle out of ``spin()``, which ended the spinning thread for good
    (seen once in CI: every later subscription of the test session stayed silent).  The thread here
    spins again instead: the next wait set no longer holds the destroyed entity."""

    def __init__(self, name="piezo_client", namespace=None):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor
        from .common import normalize_namespace
        self.owns_rclpy = not rclpy.ok()
        if self.owns_rclpy:
            rclpy.init()
        self.node = rclpy.create_node("%s_%d" % (name, os.getpid()), namespace=normalize_namespace(namespace))
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        self.entities_gone = 0         # wait sets rebuilt because an entity was destroyed meanwhile
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        from rclpy.exceptions import InvalidHandle
        from rclpy.executors import ExternalShutdownException, ShutdownException
        while not self._stop.is_set() and self.executor.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except InvalidHandle:
                if self._stop.is_set():
                    break
                self.entities_gone += 1
            except (ExternalShutdownException, ShutdownException):
                break

    def close(self):
        import rclpy
        self._stop.set()
        self.executor.shutdown()
        self.thread.join(5.0)          # the spinning thread is done before the node and the context go
        self.node.destroy_node()
        if self.owns_rclpy:
            rclpy.try_shutdown()

    def __enter__(self):
        return self.node

    def __exit__(self, *exc):
        self.close()
