"""The loop node is a managed (lifecycle) node: every transition through the standard lifecycle
services, goals and commands refused with the reason unless active, a deactivation during an
experiment ramps to the safe voltage and answers the goal; the launcher brings it up active."""
import threading

import numpy as np
import pytest

from conftest import call_service, wait_for
from test_graph import SINE, Telemetry, run_experiment

pytestmark = pytest.mark.ros


def _state(ros):
    from lifecycle_msgs.srv import GetState
    cli = ros.create_client(GetState, "/loop_node/get_state")
    try:
        return call_service(cli, GetState.Request(), again_s=1.0).current_state.label
    finally:
        ros.destroy_client(cli)


def _servo(ros, on):
    from piezo_msgs.srv import SetServo
    cli = ros.create_client(SetServo, "/piezo/set_servo")
    try:
        return call_service(cli, SetServo.Request(enable=on))
    finally:
        ros.destroy_client(cli)


def _taken(tmp_path):
    """How often the loop node's log says it took each transition, and refused one."""
    log = (tmp_path / "logs" / "loop_node.log").read_text()
    lines = {"configured": "loop configured:", "active": "loop active:", "inactive": "loop inactive:",
             "refused": "refused in state"}
    return {k: log.count(line) for k, line in lines.items()}


def test_every_lifecycle_transition_and_only_an_active_loop_runs(ros, tmp_path):
    from piezo_bringup.launcher import Launcher, change_state
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node")
        la.wait_ready(60, activate=False)
        assert _state(ros) == "unconfigured"
        res = run_experiment(ros, "early", "composite", SINE)
        assert not res.success and "unconfigured: activate it first" in res.message, res.message
        walk = [("configure", "inactive"), ("activate", "active"), ("deactivate", "inactive"),
                ("cleanup", "unconfigured"), ("configure", "inactive"), ("activate", "active")]
        for transition, state in walk:
            change_state(ros, "loop_node", transition, spin=False)
            assert _state(ros) == state, transition
            if state == "inactive":
                r = run_experiment(ros, "inactive-%s" % transition, "composite", SINE)
                assert not r.success and "inactive: activate it first" in r.message, r.message
                s = _servo(ros, False)
                assert not s.success and "inactive" in s.message
            if state == "active":
                r = run_experiment(ros, "active-%s" % transition, "composite", SINE)
                assert r.success and r.n_samples == 20000, r.message
                assert _servo(ros, True).success
        for transition, state in (("deactivate", "inactive"), ("cleanup", "unconfigured"),
                                  ("shutdown", "finalized")):
            change_state(ros, "loop_node", transition, spin=False)
            assert _state(ros) == state, transition
        with pytest.raises(RuntimeError, match="refused to configure"):
            change_state(ros, "loop_node", "configure", spin=False)   # finalized: nothing more
    finally:
        codes = la.stop()
    assert codes == {"loop_node": 0}
    # every transition taken once (configure and activate twice in the walk); the configure asked of
    # a finalized node is the only refusal
    assert _taken(tmp_path) == {"configured": 2, "active": 2, "inactive": 2, "refused": 1}


def test_deactivate_during_an_experiment_ramps_to_safe_and_answers_the_goal(ros, tmp_path):
    from piezo_bringup.launcher import Launcher, change_state
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    out = {}
    try:
        la.start("loop_node", {"realtime": True, "min_telemetry_subscribers": 1})
        la.wait_ready(60)                                    # the launcher brings it up active
        assert _state(ros) == "active"
        long_sine = dict(SINE, duration_s=4.0)
        th = threading.Thread(target=lambda: out.update(res=run_experiment(ros, "deact", "composite", long_sine)))
        th.start()
        assert wait_for(lambda: len(tel.of("deact")) >= 10, 30)        # 0.5 s of the experiment ran
        change_state(ros, "loop_node", "deactivate", spin=False)
        th.join(30)
        res = out["res"]
        assert not res.success and "loop deactivated: experiment stopped at sample" in res.message, res.message
        assert "output ramped to 0 V" in res.message
        assert wait_for(lambda: any(b[6] for b in tel.of("deact")), 10)
        blocks = sorted(tel.of("deact"), key=lambda b: b[2])
        u = np.concatenate([b[5] for b in blocks])
        assert u[-1] == 0.0 and u.size < 80000               # at the safe voltage, before the 4 s end
        assert _state(ros) == "inactive"
        r = run_experiment(ros, "after", "composite", SINE)
        assert not r.success and "inactive" in r.message
        change_state(ros, "loop_node", "activate", spin=False)
        assert run_experiment(ros, "again", "composite", dict(SINE, duration_s=0.6), settle_s=0.1).success
    finally:
        tel.close()
        la.stop()


def test_a_lost_transition_request_or_answer_is_recovered(ros, tmp_path):
    """The loss is made on the client's side: the chosen request is never sent, or it is sent and its
    answer ignored; the transition still happens once, and the counters say which was recovered."""
    from lifecycle_msgs.srv import GetState
    from rclpy.task import Future
    from piezo_bringup.launcher import Launcher
    from piezo_ros.lifecycle import LifecycleClient

    class Lossy(LifecycleClient):
        lose = {"configure": "request", "activate": "answer", "deactivate": "answer"}
        first_state_query_lost = True

        def _send_transition(self, transition, start):
            what = self.lose.pop(transition, None)
            if what == "request":
                return Future()                      # never sent, never answered
            f = super()._send_transition(transition, start)
            return Future() if what == "answer" else f

        def _send_state(self):
            if self.first_state_query_lost:
                self.first_state_query_lost = False
                return Future()
            return super()._send_state()

    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node")
        la.wait_ready(60, activate=False)
        with Lossy(ros, "loop_node", spin=False) as lc:
            assert lc.state() == "unconfigured" and lc.asked_again == {"state": 1, "transition": 0}
            # What the counters must say whatever the machine's load: a request never sent can only be
            # recovered by sending it again; an answer dropped by the state showing the transition
            # done (or, if the node had not yet taken it a second later, by sending it again). On an
            # idle machine that is exactly 1 request again, then 1 and 1 answers lost; under load a
            # slow answer also counts as lost (seen in CI: configure's), which is why these are bounds.
            lc.change("configure")
            assert lc.state() == "inactive" and lc.asked_again["transition"] >= 1

            def recovered():
                return lc.answers_lost + lc.asked_again["transition"]
            before = recovered()
            lc.change("activate")
            assert lc.state() == "active" and recovered() >= before + 1
            assert run_experiment(ros, "after-losses", "composite", dict(SINE, duration_s=0.6), settle_s=0.1).success
            before = recovered()
            lc.change("deactivate")
            assert lc.state() == "inactive" and recovered() >= before + 1
            with pytest.raises(RuntimeError, match="refused to activate in state finalized"):
                lc.change("shutdown")
                lc.change("activate")
            with pytest.raises(ValueError, match="unknown lifecycle transition 'start'"):
                lc.change("start")
        # a query may simply be asked again: call_service's again_s
        cli = ros.create_client(GetState, "/loop_node/get_state")
        real = cli.call_async
        calls = []

        def lose_first(req):
            calls.append(req)
            return Future() if len(calls) == 1 else real(req)
        cli.call_async = lose_first
        try:
            assert call_service(cli, GetState.Request(), 20, again_s=0.3).current_state.label == "finalized"
            assert len(calls) >= 2
            cli.call_async = lambda req: Future()
            with pytest.raises(TimeoutError, match="not answered within 1 s"):
                call_service(cli, GetState.Request(), 1.0, again_s=0.3)
        finally:
            ros.destroy_client(cli)
    finally:
        codes = la.stop()
    assert codes == {"loop_node": 0}
    # each transition taken once; refused: the activate asked of a finalized node (and, on a machine so
    # loaded that a request took over a second to arrive, a request sent again after it, which the
    # node refuses because the first one did it)
    taken = _taken(tmp_path)
    assert (taken["configured"], taken["active"], taken["inactive"]) == (1, 1, 1) and taken["refused"] >= 1, taken
