"""The loop node is a managed (lifecycle) node: every transition through the standard lifecycle
services, goals and commands refused with the reason unless active, a deactivation during an
experiment ramps to the safe voltage and answers the goal; the launcher brings it up active."""
import threading
import time

import numpy as np
import pytest

from conftest import call_service, wait_for
from test_graph import SINE, Telemetry, run_experiment

pytestmark = pytest.mark.ros


def _state(ros):
    from lifecycle_msgs.srv import GetState
    cli = ros.create_client(GetState, "/loop_node/get_state")
    try:
        return call_service(cli, GetState.Request()).current_state.label
    finally:
        ros.destroy_client(cli)


def _servo(ros, on):
    from piezo_msgs.srv import SetServo
    cli = ros.create_client(SetServo, "/piezo/set_servo")
    try:
        return call_service(cli, SetServo.Request(enable=on))
    finally:
        ros.destroy_client(cli)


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
        t0 = time.monotonic()
        change_state(ros, "loop_node", "deactivate", spin=False)
        th.join(30)
        res = out["res"]
        assert not res.success and "loop deactivated: experiment stopped at sample" in res.message, res.message
        assert "output ramped to 0 V" in res.message
        assert time.monotonic() - t0 < 10                    # answered now, not after the 4 s experiment
        assert wait_for(lambda: any(b[6] for b in tel.of("deact")), 10)
        blocks = sorted(tel.of("deact"), key=lambda b: b[2])
        u = np.concatenate([b[5] for b in blocks])
        assert u[-1] == 0.0 and u.size < 80000               # at the safe voltage, before the end
        assert _state(ros) == "inactive"
        r = run_experiment(ros, "after", "composite", SINE)
        assert not r.success and "inactive" in r.message
        change_state(ros, "loop_node", "activate", spin=False)
        assert run_experiment(ros, "again", "composite", dict(SINE, duration_s=0.6), settle_s=0.1).success
    finally:
        tel.close()
        la.stop()
