"""The loop node's parameters: one table (name -> Param) and what is built from it.

Read-only ones take effect only at start (``ros2 param set`` refuses them with the reason); the
others are read for every experiment, and the sensor guard, safe-state and soft-limit ones are
applied from the next experiment on (:func:`guard_from`).
"""
from piezo_ros.common import MODEL_PARAMS, SAMPLE_TOPIC_RATE_HZ, STAGE_PARAMS, Param
from piezo_ros.flow import ACK_EVERY, WINDOW_BLOCKS

from .guard import GuardParams

__all__ = ["PARAMS", "guard_from"]

_START = dict(read_only=True)
PARAMS = {
    **MODEL_PARAMS,
    **STAGE_PARAMS,             # bridge: the profile declares the target's sample rate and amplifier range
    "plant": Param("sim", "sim (in-process simulated stage) | bridge (a real-time target over UDP)",
                   choices=("sim", "bridge"), **_START),
    "bridge_host": Param("127.0.0.1", "bridge target address", **_START),
    "bridge_port": Param(47800, "bridge target UDP port", (1, 65535), **_START),
    "bridge_key_file": Param("", "file holding the bridge's pre-shared key (hex, mode 600; protocol version 2)",
                             **_START),
    "bridge_allow_v1": Param(False, "allow the unauthenticated bridge protocol version 1 (loopback target only) "
                                    "when no bridge_key_file is given", **_START),
    "feedforward_source": Param("inprocess", "inprocess | topic", choices=("inprocess", "topic"), **_START),
    "publish_model": Param(True, "publish the model the loop runs on /piezo/model (latched): the loaded one at "
                           "start, then each newer one it takes, so a late joiner gets it", **_START),
    "watch_monitor": Param("monitor_node", "the monitor the loop watches: once seen and then gone from the graph, "
                                           "the loop's /diagnostics (piezo/loop) says so ('' = none)", **_START),
    "diagnostics_period_s": Param(1.0, "period of the loop's /diagnostics, s", (0.05, 60.0), **_START),
    "block_size": Param(1000, "samples per block (telemetry message)", (10, 100000)),
    "realtime": Param(False, "pace blocks by the wall clock (else as fast as possible)"),
    "max_experiment_s": Param(600.0, "the longest experiment accepted, s (a longer goal is refused with the reason)",
                              (0.001, 1e6)),
    "sample_topic_rate_hz": Param(SAMPLE_TOPIC_RATE_HZ, "rate of the decimated per-sample topic /piezo/samples, Hz "
                                                        "(every round(fs / rate)-th sample; 0: off)", (0.0, 1e6)),
    "publish_clock": Param(True, "publish /clock (simulated time)"),
    "feedforward_timeout_s": Param(10.0, "longest wait for a feed-forward block (simulation), longest run of "
                                         "feed-forward underruns (real time), s", (0.01, 600.0)),
    "min_telemetry_subscribers": Param(0, "an experiment waits (up to subscriber_timeout_s) until this many "
                                          "telemetry subscribers are matched: a block sent before is lost to them",
                                       (0, 1000)),
    "subscriber_timeout_s": Param(10.0, "longest wait for the telemetry subscribers, s", (0.0, 600.0)),
    "flow_window_blocks": Param(WINDOW_BLOCKS, "simulation: run at most this many telemetry blocks ahead of the "
                                               "slowest consumer that acknowledges (BlockAck); real time: unused",
                                (ACK_EVERY, 10 ** 6), **_START),
    "consumer_timeout_s": Param(5.0, "a consumer silent this long while waited for is given up for the experiment, s",
                                (0.1, 600.0), **_START),
    "sensor_min_um": Param(-24.9, "lowest valid measurement, um (below: sensor fault)", (-1e6, 1e6)),
    "sensor_max_um": Param(24.9, "highest valid measurement, um (above: sensor fault)", (-1e6, 1e6)),
    "sensor_stuck_samples": Param(-1, "identical measurements in a row that make a stuck sensor (0 off, -1 auto: "
                                      "200 if the simulated sensor is noisy, else off)", (-1, 10 ** 7)),
    "safe_voltage_v": Param(0.0, "command after a fault, V", (-1e4, 1e4)),
    "safe_slew_v_per_s": Param(2000.0, "slew of the ramp to the safe voltage, V/s", (1.0, 1e7)),
    "soft_min_um": Param(-1000.0, "position soft limit, um: a reference below is refused (the kernel clips and "
                                  "flags SOFT_LIMIT as a last line)", (-1e6, 1e6)),
    "soft_max_um": Param(1000.0, "position soft limit, um: a reference above is refused", (-1e6, 1e6)),
    "following_error_um": Param(6.0, "closed loop: the rms following error (reference - measurement) that latches a "
                                     "fault, servo off and output ramped to the safe voltage, um (0: off)",
                                (0.0, 1e6)),
    "following_error_window_s": Param(0.05, "time constant of the exponential window of that rms, s", (0.001, 60.0)),
    "growth_factor": Param(2.0, "closed loop: the growth over growth_span_s of the error's non-repeating part "
                                "(rising in 8 of 10 windows, 4 times its floor) that latches a fault: an unstable "
                                "loop while its error is small; > 1, 0: off", (0.0, 1e6)),
    "growth_span_s": Param(0.5, "the span that growth is judged over, s", (0.01, 600.0)),
    "require_model_check": Param(False, "close a loop only on a model measured against the stage since it was "
                                        "applied (by its identification or a model check, /piezo/model_check); "
                                        "any other runs open loop only"),
}


def guard_from(values, stage):
    """GuardParams from the node's parameter values (raises ValueError)."""
    stuck = values["sensor_stuck_samples"]
    return GuardParams(y_min_um=values["sensor_min_um"], y_max_um=values["sensor_max_um"],
                       stuck_samples=GuardParams.for_stage(stage).stuck_samples if stuck < 0 else stuck,
                       safe_voltage_v=values["safe_voltage_v"], safe_slew_v_per_s=values["safe_slew_v_per_s"],
                       sample_rate_hz=stage.sample_rate_hz, soft_min_um=values["soft_min_um"],
                       soft_max_um=values["soft_max_um"], following_error_um=values["following_error_um"],
                       following_error_window_s=values["following_error_window_s"],
                       growth_factor=values["growth_factor"], growth_span_s=values["growth_span_s"],
                       require_model_check=values["require_model_check"])
