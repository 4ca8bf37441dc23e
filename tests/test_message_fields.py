"""Every field a message declares is set whenever it has a value: one message of each type the
graph sends, taken from a live multi-process graph (real DDS), walked field by field."""
import json

import pytest

from conftest import ActionCaller, unset_fields, wait_for
from test_graph import SINE

pytestmark = pytest.mark.ros

# fields that legitimately hold their default in this experiment, and why
ALLOWED = {
    "ExperimentSpec": {"samples": "a sine carries no samples", "bag_path": "no bag was asked for",
                       "model_version": "the paper's stated model is version 0",
                       "correction_id": "no learned correction", "correction_v": "", "correction_clipped": "",
                       "correction_reference_json": ""},
    "ReferenceBlock": set(),
    "FeedForwardBlock": {"model_version": "the paper's stated model is version 0"},
    "TelemetryBlock": set(),
    "TrackingMetrics": {"lost_blocks": "none lost", "run_start.nanosec": "may be 0"},
    "PiezoModel": {"pi_tuned.kp": "the paper's model has no auto-tuned PI (has_pi_tuned false)",
                   "pi_tuned.ki": "", "pi_tuned.anti_windup": "", "pi_tuned.kb": "", "pi_tuned.u_fb_min_v": "",
                   "pi_tuned.u_fb_max_v": "", "pi_tuned_target_phase_margin_deg": "", "pi.kb": "conditional: no kb",
                   "pi_quiet.kp": "nor the quiet PI (has_pi_quiet false)", "pi_quiet.ki": "",
                   "pi_quiet.anti_windup": "", "pi_quiet.kb": "", "pi_quiet.u_fb_min_v": "", "pi_quiet.u_fb_max_v": "",
                   "pi_quiet_crossover_hz": "",
                   "pi_without_notch.kb": "", "model_version": "version 0", "u_min_v": "the range starts at 0 V",
                   "header.stamp.nanosec": "may be 0",
                   "frf_f_hz": "the paper's stated model has no measured response", "frf_re": "", "frf_im": "",
                   "frf_coherence": ""},
    "Result": {"position_um": "only for samples references", "lost_blocks": "none lost",
               "metrics.lost_blocks": "none lost", "metrics.header.stamp.nanosec": "may be 0",
               "metrics.run_start.nanosec": "may be 0"},
    "Feedback": set(),
    "BlockAck": set(),
}


def test_every_message_type_of_the_graph_has_every_field_with_a_value_set(ros, tmp_path):
    from piezo_bringup.launcher import GRAPHS, Launcher
    from piezo_msgs.action import RunExperiment
    from piezo_msgs.msg import ExperimentSpec, FeedForwardBlock, PiezoModel, ReferenceBlock, BlockAck, \
        TelemetryBlock, TrackingMetrics
    from piezo_ros.common import ACK_QOS, BLOCK_QOS, LATCHED_QOS, METRICS_QOS, SPEC_QOS
    got = {}
    topics = [(ExperimentSpec, "/piezo/experiment", SPEC_QOS), (ReferenceBlock, "/piezo/reference", BLOCK_QOS),
              (FeedForwardBlock, "/piezo/feedforward", BLOCK_QOS), (TelemetryBlock, "/piezo/telemetry", BLOCK_QOS),
              (TrackingMetrics, "/piezo/metrics", METRICS_QOS), (PiezoModel, "/piezo/model", LATCHED_QOS),
              (BlockAck, "/piezo/block_ack", ACK_QOS)]

    def keep(m):
        if getattr(m, "seq", 1) >= 1:          # a later block: seq and first_sample are not 0 by nature
            got.setdefault(type(m).__name__, m)
    subs = [ros.create_subscription(t, name, keep, qos) for t, name, qos in topics]
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        for n in ("loop_node", "reference_node", "feedforward_node", "monitor_node"):
            p = GRAPHS["multi"][n]
            la.start(n, dict(p, min_telemetry_subscribers=2) if n == "loop_node" else p)
        la.wait_ready(60)
        # every topic's publisher seen before the experiment: a block sent before would be lost to us
        assert wait_for(lambda: all(s.get_publisher_count() >= 1 for s in subs), 30), \
            [t[1] for t, s in zip(topics, subs) if not s.get_publisher_count()]
        cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
        fb = []
        try:
            # Our readers see the writers above, but a writer may not yet have matched our reader
            # (discovery goes both ways; a volatile writer sends nothing to a reader it has not
            # matched): a block of the first experiment can then never reach us (seen once).  The
            # same holds for the action's feedback, whose reader is fresh: on a busy machine a short
            # first goal can be over before it is matched (seen once in CI).  Another goal then has
            # them; fields are checked on whatever arrived, the result on the last goal.
            for attempt in range(3):
                res = cli.call(RunExperiment.Goal(experiment_id="fields-%d" % attempt, controller="composite",
                                                  settle_s=0.5, reference_json=json.dumps(SINE)), 120,
                               feedback=fb.append)
                assert res.success, res.message
                if fb and wait_for(lambda: len(got) == len(topics), 10):
                    break
        finally:
            cli.close()
        assert fb and wait_for(lambda: len(got) == len(topics), 30), sorted(got)
    finally:
        for s in subs:
            ros.destroy_subscription(s)
        la.stop()
    got["Result"], got["Feedback"] = res, fb[-1].feedback
    no_frame = {"header.frame_id", "metrics.header.frame_id"}     # none of this is spatial data
    for name, msg in got.items():
        assert unset_fields(msg, set(ALLOWED[name]) | no_frame) == [], name
    m = got["TrackingMetrics"]
    assert list(m.frequencies_hz) == [40.0] and m.amplitude_um == 2.0 and m.reference == "sine"
    assert list(res.metrics.frequencies_hz) == [40.0] and res.metrics.amplitude_um == 2.0
