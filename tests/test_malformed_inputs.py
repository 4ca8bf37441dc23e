"""Malformed input to a running graph -- goals, model messages, parameters -- is refused with a
reason; the loop keeps its last good state and what it records next is complete (real DDS)."""
import copy
import json
import math

import pytest

from conftest import call_service, wait_for
from test_graph import SINE, Telemetry, run_experiment, start_loop_monitor_recorder

pytestmark = pytest.mark.ros

BAD_GOALS = [  # (controller, reference_json or dict, settle_s, words the refusal must contain)
    ("nope", SINE, 0.5, "unknown controller"),
    ("composite", "{not json", 0.5, "not valid JSON"),
    ("composite", dict(SINE, amplitude=float("nan")), 0.5, "amplitude"),
    ("composite", dict(SINE, frequency_hz=-40.0), 0.5, "frequencies"),
    ("composite", dict(SINE, kind="sawtooth_of_doom"), 0.5, "kind"),
    ("composite", SINE, -1.0, "settle_s"),
    ("composite", SINE, float("nan"), "settle_s"),
    ("composite", SINE, 5.0, "leaves no samples"),
    ("composite", {"kind": "samples"}, 0.0, "sample"),
    ("composite", dict(SINE, duration_s=1e9), 0.5, "longer than the longest experiment"),
    ("composite", dict(SINE, offset=60.0), 0.5, "beyond what the stage can reach"),
]


def _goal(controller, ref, settle):
    from piezo_msgs.action import RunExperiment
    return RunExperiment.Goal(experiment_id="bad", controller=controller, settle_s=settle,
                              reference_json=ref if isinstance(ref, str) else json.dumps(ref))


def test_malformed_goals_models_and_parameters_are_refused_and_nothing_is_lost(ros, tmp_path):
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import Launcher
    from piezo_core.model_file import default_model_dict
    from piezo_msgs.action import RunExperiment
    from piezo_msgs.msg import PiezoModel
    from piezo_ros.client import ActionCaller
    from piezo_ros.common import LATCHED_QOS
    from piezo_ros.conversions import model_to_msg
    from rcl_interfaces.srv import SetParameters
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    bag = tmp_path / "bags" / "good"
    pub = ros.create_publisher(PiezoModel, "/piezo/model", LATCHED_QOS)
    try:
        start_loop_monitor_recorder(la, subscribers=3)
        caller = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
        try:
            for controller, ref, settle, words in BAD_GOALS:
                res = caller.call(_goal(controller, ref, settle), 60)
                assert not res.success and words.lower() in res.message.lower(), (words, res.message)
        finally:
            caller.close()
        # model messages: beyond the amplifier range, non-finite, inconsistent -> refused, old model kept
        good = default_model_dict()
        stamp = ros.get_clock().now().to_msg()
        too_hot = copy.deepcopy(good)
        too_hot["model_version"], too_hot["limits"]["u_max_v"] = 90, 1000.0
        nan_num = model_to_msg(good, stamp)
        nan_num.model_version, nan_num.linear.num = 91, [math.nan]
        assert wait_for(lambda: pub.get_subscription_count() >= 2, 20)      # loop and recorder
        for msg in (model_to_msg(too_hot, stamp), nan_num):
            pub.publish(msg)
            assert wait_for(lambda: pub.wait_for_all_acked(Duration(seconds=1)), 10)
        # parameters: out of range, non-finite, invalid choice -> refused with the reason
        cli = ros.create_client(SetParameters, "/loop_node/set_parameters")
        for name, value, words in (("block_size", 5, "block_size"), ("safe_voltage_v", math.nan, "safe_voltage_v"),
                                   ("feedforward_source", "telepathy", "read-only")):
            req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            r = call_service(cli, req).results[0]
            assert not r.successful and words in r.reason, (name, r.reason)
        # guard parameters are checked together and really applied (from the next experiment on)
        both = [Parameter("sensor_min_um", value=30.0).to_parameter_msg()]
        r = call_service(cli, SetParameters.Request(parameters=both)).results[0]
        assert not r.successful and "y_min < y_max" in r.reason, r.reason

        def set_soft_max(v):
            req = SetParameters.Request(parameters=[Parameter("soft_max_um", value=v).to_parameter_msg()])
            return call_service(cli, req).results[0].successful
        assert set_soft_max(7.0)
        limited = run_experiment(ros, "limited", "composite", SINE)          # 6 +- 2 um: beyond 7 um
        assert not limited.success and "soft limits" in limited.message, limited.message
        assert set_soft_max(1000.0)
        # the loop still runs, on the model it had, and records it all
        res = run_experiment(ros, "good", "composite", SINE, bag_path=str(bag))
        assert res.success, res.message
        assert wait_for(lambda: (bag / "metadata.yaml").exists(), 30)
        assert wait_for(lambda: any(s.experiment_id == "good" for s in tel.specs), 30)   # another topic: any order
        spec = [s for s in tel.specs if s.experiment_id == "good"][0]
        assert spec.model_version == good["model_version"]
    finally:
        ros.destroy_publisher(pub)
        tel.close()
        la.stop()
    log = open(tmp_path / "logs" / "loop_node.log").read()
    assert log.count("rejected model message") == 2 and "beyond the amplifier input range" in log
    t = read_telemetry(str(bag))
    assert t["complete"] and t["position_um"].size == 20000
