"""Crashes: a node of the graph killed with SIGKILL mid-run (real processes, real DDS, real UDP).

What must hold: the loop goes to its safe state, the monitor names the node that is gone,
nothing recorded so far is lost (a killed recorder's bag recovers all but its last second).
"""
import os
import re
import shutil
import signal
import threading
import time

import numpy as np
import pytest

from conftest import wait_for
from piezo_core import flags
from test_graph import SINE, Telemetry, run_experiment, start_loop_monitor_recorder

pytestmark = pytest.mark.ros


class Diagnostics:
    def __init__(self, ros):
        from diagnostic_msgs.msg import DiagnosticArray
        self.ros, self.msgs = ros, []
        self.sub = ros.create_subscription(DiagnosticArray, "/diagnostics", self.msgs.append, 100)

    def has(self, name, level, text):
        return any(s.name == name and s.level == level and text in s.message for a in list(self.msgs)
                   for s in a.status)

    def close(self):
        self.ros.destroy_subscription(self.sub)


def _in_thread(fn, *a, **kw):
    out = {}

    def body():
        try:
            out["result"] = fn(*a, **kw)
        except Exception as exc:          # noqa: BLE001 -- handed to the test
            out["error"] = exc
    t = threading.Thread(target=body, daemon=True)
    t.start()
    return t, out


def test_crash_recorder_killed_mid_experiment_bag_recovers_all_but_the_last_second(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import Launcher
    from piezo_bringup.replay import main as replay_main
    bag = tmp_path / "bags" / "crash"
    tel, diag = Telemetry(ros), Diagnostics(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        start_loop_monitor_recorder(la, 3, loop={"realtime": True},
                                    monitor={"watch_nodes": "loop_node,recorder_node", "diagnostics_period_s": 0.2})
        rec = la.procs["recorder_node"]
        th, out = _in_thread(run_experiment, ros, "crash", "composite", dict(SINE, duration_s=4.0),
                             bag_path=str(bag))
        assert wait_for(lambda: len(tel.of("crash")) >= 40, 30)          # 2 s of real-time telemetry
        os.kill(rec.pid, signal.SIGKILL)
        killed_at = len(tel.of("crash"))
        th.join(60)
        assert out["result"].success                                   # the loop does not depend on the recorder
        assert wait_for(lambda: diag.has("piezo/graph", DiagnosticStatus.ERROR, "node gone: recorder_node"), 30)
    finally:
        tel.close()
        diag.close()
        codes = la.stop(check=False)
    assert codes["recorder_node"] == -signal.SIGKILL and codes["loop_node"] == 0 and codes["monitor_node"] == 0
    assert not (bag / "metadata.yaml").exists()                         # the writer never closed
    assert replay_main(["recover", str(bag)]) == 0
    t = read_telemetry(str(bag) + "-recovered")                       # opens with its own definitions
    k = len(t["seq"])
    assert list(t["seq"]) == list(range(k))                              # gapless: what is missing is the tail
    print("recorder killed after %d telemetry blocks; %d recovered" % (killed_at, k))
    assert k >= killed_at - 20, (k, killed_at)                           # all but at most the last second
    assert t["position_um"].size == 1000 * k and not t["complete"]


def test_crash_feedforward_node_killed_loop_ramps_to_safe_and_monitor_names_it(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import Launcher
    bag = tmp_path / "bags" / "ffgone"
    diag = Diagnostics(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        # the reference node paced at 100 blocks/s (5x real time): the feed-forward comes as the loop runs
        la.start_graph("multi", {"monitor_node": {"diagnostics_period_s": 0.2},
                                 "reference_node": {"blocks_per_tick": 1}})
        la.wait_ready(60)
        th, out = _in_thread(run_experiment, ros, "ffgone", "composite", dict(SINE, duration_s=60.0),
                             bag_path=str(bag))
        assert wait_for(lambda: (bag / "ffgone.mcap").exists(), 30)
        time.sleep(1.0)
        la.procs["feedforward_node"].send_signal(signal.SIGKILL)
        th.join(60)
        res = out["result"]
        assert not res.success and "feed-forward publisher gone" in res.message, res.message
        assert "output ramped to 0 V" in res.message
        assert wait_for(lambda: diag.has("piezo/graph", DiagnosticStatus.ERROR, "feedforward_node"), 30)
        assert wait_for(lambda: (bag / "metadata.yaml").exists(), 30)
    finally:
        diag.close()
        codes = la.stop(check=False)
    assert codes["feedforward_node"] == -signal.SIGKILL
    assert all(c == 0 for n, c in codes.items() if n != "feedforward_node"), codes
    t = read_telemetry(str(bag))
    k = len(t["seq"])
    assert list(t["seq"]) == list(range(k)) and k > 10                  # everything up to the stop, recorded
    u, f = t["u_v"], t["flags"]
    stopped = int(np.flatnonzero(f & flags.SERVO_OFF)[0])                  # from the stop on
    print("feed-forward node killed: loop stopped at sample %d, at the safe voltage after %d samples; %s"
          % (stopped, int(np.argmax(u[stopped:] == 0.0)), res.message))
    assert np.all(np.abs(np.diff(u[stopped - 1:])) <= 2000.0 / 20000.0 + 1e-12)   # bounded ramp
    assert u[-1] == 0.0 and not np.any(f & 8)                            # at the safe voltage; no sensor fault


def test_crash_loop_node_killed_bridge_target_ramps_to_safe(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus
    from piezo_bringup.launcher import Launcher
    diag = Diagnostics(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start_graph("bridge", {"target_emulator": {"port": 47991}, "loop_node": {"bridge_port": 47991},
                                  "monitor_node": {"diagnostics_period_s": 0.2}})
        la.wait_ready(60)
        th, out = _in_thread(run_experiment, ros, "loopgone", "composite", dict(SINE, duration_s=10.0))
        time.sleep(2.0)
        la.procs["loop_node"].send_signal(signal.SIGKILL)
        th.join(30)
        assert "action server is gone" in str(out.get("error")), out      # the client is not left waiting
        # heartbeat lost (0.5 s): the target ramps its output to the safe voltage and says so
        assert wait_for(lambda: diag.has("piezo/target_emulator", DiagnosticStatus.ERROR, "fault 1"), 10)
        assert wait_for(lambda: diag.has("piezo/graph", DiagnosticStatus.ERROR, "node gone: loop_node"), 30)
        last = [s for a in diag.msgs for s in a.status if s.name == "piezo/target_emulator"][-1]
        values = {kv.key: kv.value for kv in last.values}
        assert values.get("safe_ramps") == "1" and float(values["u_v"]) == 0.0, values
    finally:
        diag.close()
        codes = la.stop(check=False)
    assert codes["loop_node"] == -signal.SIGKILL
    assert all(c == 0 for n, c in codes.items() if n != "loop_node"), codes


def test_crash_sigint_mid_experiment_every_node_exits_0_and_the_loop_ramps(ros, tmp_path):
    """SIGINT to the whole graph while an experiment runs (what Ctrl-C on a launch does): the
    loop ramps to its safe voltage, aborts the goal with the reason, and every process exits 0."""
    from piezo_bringup.launcher import Launcher
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start_graph("multi", {"loop_node": {"min_telemetry_subscribers": 3}})
        la.wait_ready(60)
        th, out = _in_thread(run_experiment, ros, "sigint", "composite", dict(SINE, duration_s=120.0))
        assert wait_for(lambda: len(tel.of("sigint")) >= 20, 30)
        codes = la.stop(check=False)
        th.join(30)
        # the result and the last block travel on different topics: either may come first
        assert wait_for(lambda: any(b[6] for b in tel.of("sigint")), 10), "no last (ramp) block"
        blocks = tel.of("sigint")
    finally:
        tel.close()
    assert all(c == 0 for c in codes.values()), str(codes)
    if "result" in out:                  # the answer reached the client before the server was gone ...
        res = out["result"]
        assert not res.success and "shutting down" in res.message and "ramped to 0 V" in res.message, res.message
    else:                                # ... or not (rare, see the README): told so, never left waiting
        assert "action server is gone" in str(out.get("error")), out
    u = np.concatenate([b[5] for b in blocks])
    assert blocks[-1][6] and u[-1] == 0.0                               # the last block: at the safe voltage


def test_crash_a_node_hung_at_sigint_is_killed_with_its_stacks_in_its_log(tmp_path):
    """A node that does not exit after SIGINT (here: stopped, SIGSTOP) is escalated by the launcher:
    its Python stacks asked for (SIGUSR1), its native stacks taken with gdb where installed, then
    SIGTERM, then SIGKILL; the exit code says so."""
    import shutil
    from piezo_bringup.launcher import Launcher
    la = Launcher(log_dir=str(tmp_path / "logs"))
    p = la.start("reference_node")
    try:
        la.wait_ready(60, activate=False)
        os.kill(p.pid, signal.SIGSTOP)
        codes = la.stop(timeout_s=2.0, check=False)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert codes == {"reference_node": -signal.SIGKILL}
    log = (tmp_path / "logs" / "reference_node.log").read_text()
    if shutil.which("gdb"):
        assert "reference_node hung at SIGINT: native stacks (gdb)" in log
        assert re.search(r"Thread \d+ .*\n#0 ", log), log[-3000:]
    with pytest.raises(RuntimeError, match="nodes exited uncleanly"):
        la2 = Launcher(log_dir=str(tmp_path / "logs2"))
        q = la2.start("reference_node")
        os.kill(q.pid, signal.SIGSTOP)
        la2.stop(timeout_s=1.0)


def test_crash_monitor_killed_the_loop_says_nobody_watches(ros, tmp_path):
    """The watcher watched: the monitor killed, the loop node's /diagnostics (piezo/loop) goes ERROR
    naming it once the DDS lease has run out; the loop still runs experiments."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from piezo_bringup.launcher import Launcher
    diag = Diagnostics(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node", {"diagnostics_period_s": 0.2, "min_telemetry_subscribers": 0})
        la.start("monitor_node")
        la.wait_ready(60)
        assert wait_for(lambda: diag.has("piezo/loop", DiagnosticStatus.OK, "monitor monitor_node up"), 30)
        la.procs["monitor_node"].send_signal(signal.SIGKILL)
        assert wait_for(lambda: diag.has("piezo/loop", DiagnosticStatus.ERROR, "monitor gone: monitor_node"), 30)
        assert run_experiment(ros, "unwatched", "composite", SINE).success
    finally:
        diag.close()
        codes = la.stop(check=False)
    assert codes["monitor_node"] == -signal.SIGKILL and codes["loop_node"] == 0
    assert "monitor gone: monitor_node" in open(tmp_path / "logs" / "loop_node.log").read()


GUARDED_NODE = r'''
import sys, threading
from rclpy.node import Node
from piezo_ros.node_main import run_nodes

class Stuck(Node):
    def __init__(self):
        super().__init__("teardown_guard_probe")
        open(sys.argv[1] + ".up", "w").close()

    def close(self):                       # the node's own resources: closed before the guard is armed
        with open(sys.argv[1] + ".closed", "w") as f:
            f.write("closed")

    def destroy_node(self):
        if sys.argv[2] == "hang":          # as Fast DDS's participant destruction hangs, now and then
            threading.Event().wait()
        if sys.argv[2] == "hang_holding_gil":   # as it hung in destroy_service: in C, the GIL held
            import ctypes
            mutex = ctypes.create_string_buffer(64)            # PTHREAD_MUTEX_INITIALIZER: zeros
            gil_kept = ctypes.PyDLL(None)                        # calls that do not release the GIL
            gil_kept.pthread_mutex_lock(mutex)
            gil_kept.pthread_mutex_lock(mutex)                   # never returns
        super().destroy_node()

sys.exit(run_nodes([Stuck], teardown_timeout_s=1.0))
'''


@pytest.mark.parametrize("mode", ["hang", "hang_holding_gil", "clean"])
def test_crash_a_teardown_that_hangs_ends_by_its_guard_after_the_node_closed(tmp_path, mode):
    """A node whose DDS teardown never returns (the Fast DDS deadlock seen at SIGINT) still exits,
    with its code, after its files were closed, and says why on stderr with its stacks -- also
    when it hangs in C holding the GIL, where no Python thread can run; a teardown that returns
    says nothing."""
    import subprocess
    import sys
    from piezo_ros.node_main import TEARDOWN_HUNG
    script = tmp_path / "guarded.py"
    script.write_text(GUARDED_NODE)
    mark = str(tmp_path / "node")
    p = subprocess.Popen([sys.executable, str(script), mark, mode], stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: os.path.exists(mark + ".up") or p.poll() is not None, 60), "node not up"
        assert p.poll() is None, p.stderr.read()
        p.send_signal(signal.SIGINT)
        err = p.communicate(timeout=120)[1]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    assert open(mark + ".closed").read() == "closed"
    if mode.startswith("hang"):
        assert err.count(TEARDOWN_HUNG) == 1 and "within 1.0 s" in err, err
        assert "in destroy_node" in err, err                 # the Python stack of the hung main thread
        if mode == "hang_holding_gil" and shutil.which("gdb"):
            assert "pthread_mutex_lock" in err, err          # its native stack
    else:
        assert TEARDOWN_HUNG not in err, err


def test_crash_the_native_exit_refuses_bad_arguments():
    from piezo_ros.node_main import NativeExit
    if not NativeExit.available():
        pytest.skip("no POSIX timers here")
    for after_s, code in ((float("nan"), 0), (-1.0, 0), (1.0, 256), (1.0, -1)):
        with pytest.raises(ValueError, match="after_s must be"):
            NativeExit(after_s, code, "never said")
