"""piezo_ros.client over real DDS.

ActionCaller against a real loop node process: a result request lost on the way (what discovery
does to a request sent before the server has matched the client's endpoints) does not leave the
caller waiting.  The loss is made on the client's side: the chosen requests are never sent.

SpunNode: an entity destroyed while the executor builds its wait set (rclpy raises InvalidHandle out
of the spin) does not end the spinning thread.
"""
import json
import threading

import pytest

from conftest import ActionCaller, wait_for

pytestmark = pytest.mark.ros

SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.5,
        "ramp_s": 0.1, "fade_s": 0.05}


class LosesResultRequests:
    """Wraps the action client's result request: the calls numbered in ``lose`` (0-based) send
    nothing and return a future that never completes; every call's goal id is kept."""

    def __init__(self, client, lose):
        from rclpy.task import Future
        self.real, self.lose, self.asked, self.Future = client._get_result_async, set(lose), [], Future
        client._get_result_async = self

    def __call__(self, goal_handle):
        self.asked.append(bytes(goal_handle.goal_id.uuid))
        if len(self.asked) - 1 in self.lose:
            return self.Future()
        return self.real(goal_handle)


@pytest.fixture
def loop(tmp_path):
    """One loop node process of this test's own (a second node of the same name would answer too)."""
    from piezo_bringup.launcher import Launcher
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node", {})
        la.wait_ready(60)
        yield la
    finally:
        la.stop(check=False)


def _split(asked):
    """The probes (every id before the goal's first request) and the goal's result requests (the last
    id asked, the goal's own)."""
    goal = asked[-1]
    first = asked.index(goal)
    assert all(a != goal for a in asked[:first]) and all(a == goal for a in asked[first:]), asked
    return asked[:first], asked[first:]


def _goal(exp_id):
    from piezo_msgs.action import RunExperiment
    return RunExperiment.Goal(experiment_id=exp_id, controller="composite", reference_json=json.dumps(SINE),
                              settle_s=0.2)


def test_a_lost_probe_is_sent_again_and_a_lost_result_request_is_asked_again(ros, loop):
    from piezo_msgs.action import RunExperiment
    cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
    try:
        # request 0: the first probe (lost), 1: the second probe, 2: the goal's result (lost), 3: asked again
        # (on a busy machine a probe or a result answered late is asked once more: counted, not lost)
        spy = LosesResultRequests(cli.client, lose={0, 2})
        res = cli.call(_goal("lost-result"), 60)
        assert res.success, res.message
        probes, results = _split(spy.asked)
        assert len(probes) >= 2 and len(set(probes)) == len(probes)    # goal ids nobody sent, a new one each
        assert len(results) >= 2                                       # the real goal's, asked again
        assert cli.asked_again == {"probe": len(probes) - 1, "result": len(results) - 1}
        # nothing lost: (normally) one probe and one result request, on the same client
        before, again = len(spy.asked), dict(cli.asked_again)
        spy.lose = set()
        assert cli.call(_goal("nothing-lost"), 60).success
        probes, results = _split(spy.asked[before:])
        assert len(probes) >= 1 and len(results) >= 1
        assert cli.asked_again == {"probe": again["probe"] + len(probes) - 1,
                                   "result": again["result"] + len(results) - 1}
    finally:
        cli.close()


def test_feedback_that_arrives_after_the_result_is_delivered_and_only_the_goals_own(ros, loop, monkeypatch):
    """A fresh client's feedback reader can match the server's writer after the first feedback was
    sent; that feedback then arrives repaired, after the result (``bench/feedback_race.py``: up to
    7 of 80 fresh clients' 0.2 s goals lost one).  Made certain here: as the result arrives, another
    publisher sends one feedback of the goal and one of another goal; the first is delivered, the
    second is not, and the goal's callback is gone once the call has returned."""
    import os
    import piezo_ros.client as client
    from piezo_msgs.action import RunExperiment
    from unique_identifier_msgs.msg import UUID
    monkeypatch.setattr(client, "FEEDBACK_AFTER_RESULT_S", 5.0)      # DDS on a busy machine: ample
    pub = ros.create_publisher(RunExperiment.Impl.FeedbackMessage, "/piezo/run_experiment/_action/feedback", 10)
    cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
    got = []
    real = cli._result

    def result_then_late_feedback(handle, timeout_s):
        res = real(handle, timeout_s)
        for goal_id, done in ((handle.goal_id, 123456789), (UUID(uuid=list(os.urandom(16))), 987654321)):
            late = RunExperiment.Impl.FeedbackMessage(goal_id=goal_id)
            late.feedback.samples_done = done
            pub.publish(late)
        return res
    cli._result = result_then_late_feedback
    try:
        assert wait_for(lambda: pub.get_subscription_count() >= 1, 30)     # the caller's feedback reader
        res = cli.call(_goal("late-feedback"), 60, feedback=lambda m: got.append(m.feedback.samples_done))
        assert res.success, res.message
        assert not cli.client._feedback_callbacks                # dropped after the call, not kept for ever
    finally:
        cli.close()
        ros.destroy_publisher(pub)
    assert got and got[-1] == 123456789 and 987654321 not in got, got
    assert res.n_samples in got                                    # the server's own final feedback


def test_the_goal_ended_but_its_result_never_came_says_so_when_the_server_is_gone(ros, loop):
    from piezo_msgs.action import RunExperiment
    cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
    try:
        LosesResultRequests(cli.client, lose=set(range(1, 1000)))    # the probe passes; every result is lost
        out = {}

        def go():
            try:
                out["r"] = cli.call(_goal("never-answered"), 60)
            except Exception as exc:          # noqa: BLE001 -- handed to the test
                out["r"] = exc
        th = threading.Thread(target=go, daemon=True)
        th.start()
        assert wait_for(lambda: cli.handle is not None and cli.handle.status == 4, 30)    # SUCCEEDED
        codes = loop.stop()
        th.join(30)
        assert codes == {"loop_node": 0}
        err = out.get("r")
        assert isinstance(err, RuntimeError), err
        assert "the action server is gone" in str(err) and "the goal had ended, succeeded," in str(err), err
    finally:
        cli.close()


def test_spun_node_goes_on_spinning_after_an_entity_destroyed_under_its_wait_set():
    from rclpy.exceptions import InvalidHandle
    from std_msgs.msg import String
    from piezo_ros.client import SpunNode
    spun = SpunNode("piezo_test_spun")
    try:
        real, raised = spun.executor.spin_once, []

        def once_invalid(*a, **kw):         # what rclpy raises when it meets a destroyed entity
            if not raised:
                raised.append(1)
                raise InvalidHandle("cannot use Destroyable because destruction was requested")
            return real(*a, **kw)
        spun.executor.spin_once = once_invalid
        assert wait_for(lambda: spun.entities_gone == 1, 10)
        got = []
        sub = spun.node.create_subscription(String, "/piezo_test/spun_check", got.append, 10)
        pub = spun.node.create_publisher(String, "/piezo_test/spun_check", 10)
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        assert wait_for(lambda: pub.publish(String(data="still spinning")) or got, 10, 0.05)
        assert got[0].data == "still spinning" and spun.thread.is_alive()
        spun.node.destroy_publisher(pub)
        spun.node.destroy_subscription(sub)
    finally:
        spun.close()
    assert not spun.thread.is_alive()


INTERRUPT_SCRIPT = r"""
import os, signal, sys, threading, time
from piezo_ros.client import DeferredInterrupt


class Finalized:
    def __del__(self):                   # SIGINT lands while this runs (rclpy's Future.__del__ did)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            pass


def wait(check, signals=1):
    def send():
        time.sleep(0.1)
        for _ in range(signals):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.7)              # the next one after the finalizer
    threading.Thread(target=send).start()
    Finalized()
    end = time.monotonic() + 2.0
    while time.monotonic() < end:        # the wait loop: the check is its step
        check()
        time.sleep(0.01)
    return "ran on"


mode = sys.argv[1]
try:
    if mode == "plain":
        print(wait(lambda: None))
    elif mode == "deferred":
        with DeferredInterrupt() as d:
            print(wait(d.check))
    elif mode == "twice":                # no check: the second SIGINT (in the wait) raises at once
        with DeferredInterrupt() as d:
            print(wait(lambda: None, signals=2))
    elif mode == "unchecked":            # no check at all: raised as the context ends
        with DeferredInterrupt() as d:
            wait(lambda: None)
        print("ran on")
    elif mode in ("bag", "model"):        # a Session's own short waits (for a bag to close, a model)
        from piezo_bringup.session import Session
        s = Session("sim")                # not started: the waits need no graph
        real, calls = time.monotonic, []

        def monotonic():                  # the wait's first step: SIGINT lands in a finalizer
            calls.append(1)
            if len(calls) == 2:
                threading.Thread(target=lambda: (time.sleep(0.1), os.kill(os.getpid(), signal.SIGINT))).start()
                Finalized()
            return real()
        time.monotonic = monotonic
        try:
            if mode == "bag":
                s._wait_bag(os.path.join(os.path.dirname(os.path.abspath(__file__)), "no-such-bag"), timeout_s=3.0)
            else:
                s._wait_model(1, timeout_s=3.0)
        except Exception as exc:          # the wait ran to its end: the Ctrl-C was lost
            print("ran on: %s" % type(exc).__name__)
        else:
            print("ran on")
        finally:
            time.monotonic = real
    else:                                # not the main thread: nothing installed
        out = []
        def worker():
            with DeferredInterrupt() as d:
                out.append(signal.getsignal(signal.SIGINT) is signal.default_int_handler)
                d.pending = False
                d.check()
        t = threading.Thread(target=worker)
        t.start()
        t.join()
        print("thread", out)
except KeyboardInterrupt:
    print("interrupted")
print("restored", signal.getsignal(signal.SIGINT) is signal.default_int_handler)
"""


@pytest.mark.parametrize("mode, want", [("plain", "ran on"), ("deferred", "interrupted"), ("twice", "interrupted"),
                                        ("unchecked", "interrupted"), ("thread", "thread [True]"),
                                        ("bag", "interrupted"), ("model", "interrupted")])
def test_a_ctrl_c_that_lands_in_a_finalizer_is_not_lost(tmp_path, mode, want):
    """SIGINT while a finalizer runs: Python's own handler raises KeyboardInterrupt inside it, where
    it is printed and dropped, and the wait runs on ("plain": what lost a Ctrl-C in a CI run);
    under DeferredInterrupt the wait's check raises it; a second SIGINT raises at once; one no check
    saw is raised as the context ends; the handler is restored afterwards; in another thread nothing
    is installed.  The Session's short waits (a bag closed, a model applied) take it the same way."""
    import subprocess
    import sys
    script = tmp_path / "interrupt.py"
    script.write_text(INTERRUPT_SCRIPT)
    p = subprocess.run([sys.executable, str(script), mode], capture_output=True, text=True, timeout=60)
    lines = p.stdout.split("\n")
    assert lines[0] == want and lines[1] == "restored True", (p.stdout, p.stderr)
    if mode == "plain":
        assert "Exception ignored" in p.stderr and "KeyboardInterrupt" in p.stderr, p.stderr
