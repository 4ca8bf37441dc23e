"""Feedback a fresh action client loses: one loop node, then ``--goals`` short goals, each from a
client process of its own (a fresh DDS participant, as a user's script is), counting the progress
feedback each receives.

``--client caller``: ``piezo_ros.client.ActionCaller`` as it is (feedback delivered until shortly
after the result).  ``--client rclpy``: the same waits and result path through rclpy's own
ActionClient, whose per-goal ``feedback_callback`` rclpy forgets once the result has arrived (what
ActionCaller did before).  Prints how many goals got how many feedback messages.
"""
import argparse
import collections
import json
import os
import subprocess
import sys
import time

CLIENT = r"""
import json, sys, time
from piezo_msgs.action import RunExperiment
from piezo_ros.client import ActionCaller, FEEDBACK_AFTER_RESULT_S
mode, exp_id, duration = sys.argv[1], sys.argv[2], float(sys.argv[3])
ref = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": duration,
       "ramp_s": 0.0, "fade_s": 0.0}
goal = RunExperiment.Goal(experiment_id=exp_id, controller="composite", settle_s=0.0, reference_json=json.dumps(ref))
got = []
c = ActionCaller(RunExperiment, "/piezo/run_experiment", "feedback_race")
if mode == "caller":
    res = c.call(goal, 60, feedback=lambda m: got.append(int(m.feedback.samples_done)))
else:
    # ActionCaller.call's waits, then rclpy's own client and feedback path (the callback dropped at the result)
    from rclpy.action import ActionClient
    c.client.destroy()
    c.client = ActionClient(c.node, RunExperiment, "/piezo/run_experiment")
    assert c.client.wait_for_server(timeout_sec=30.0)
    end = time.monotonic() + 10.0
    while c.node.count_publishers(c.feedback_topic) < 1 and time.monotonic() < end:
        c.executor.spin_once(timeout_sec=0.02)
    c._confirm_result_service()
    handle = c._spin_until(c.client.send_goal_async(goal, feedback_callback=lambda m: got.append(
        int(m.feedback.samples_done))), 60, "goal")
    res = c._result(handle, 60).result
    end = time.monotonic() + FEEDBACK_AFTER_RESULT_S
    while time.monotonic() < end:
        c.executor.spin_once(timeout_sec=0.02)
print("FEEDBACK", json.dumps({"success": res.success, "n_samples": res.n_samples, "feedback": got}))
c.close()
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--client", choices=("caller", "rclpy"), default="caller")
    ap.add_argument("--goals", type=int, default=60)
    ap.add_argument("--duration", type=float, default=0.2, help="s of stage time per goal (20 kHz)")
    a = ap.parse_args(argv)
    from piezo_bringup.launcher import Launcher
    import tempfile
    with tempfile.TemporaryDirectory(prefix="piezo-feedback-race-") as tmp:
        la = Launcher(log_dir=os.path.join(tmp, "logs"))
        counts, failed = collections.Counter(), 0
        try:
            la.start("loop_node", {"min_telemetry_subscribers": 0})
            la.wait_ready(60)
            t0 = time.monotonic()
            for i in range(a.goals):
                out = subprocess.run([sys.executable, "-c", CLIENT, a.client, "race-%d" % i, str(a.duration)],
                                     capture_output=True, text=True, timeout=120)
                line = [ln for ln in out.stdout.splitlines() if ln.startswith("FEEDBACK ")]
                if not line:
                    failed += 1
                    print("goal %d: no answer: %s" % (i, out.stderr.strip().splitlines()[-1:]), file=sys.stderr)
                    continue
                r = json.loads(line[0][len("FEEDBACK "):])
                failed += not r["success"]
                counts[len(r["feedback"])] += 1
                if (i + 1) % 10 == 0:
                    print("feedback_race: %d of %d goals (%.0f s)" % (i + 1, a.goals, time.monotonic() - t0),
                          file=sys.stderr, flush=True)
        finally:
            la.stop(check=False)
    print("feedback_race: --client %s, %d goals of %g s: goals by feedback messages received %s; %d failed"
          % (a.client, a.goals, a.duration, dict(sorted(counts.items())), failed))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
