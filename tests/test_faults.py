"""Sensor faults: detection latency, the safe ramp, latching -- in the kernel, on the bridge target
(real UDP on loopback) and through the graph (real DDS between processes)."""
import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import wait_for
from piezo_core import flags

FS = 20000.0
AT_S = 0.25
AT = int(AT_S * FS)
KINDS = {  # kind -> (guard fault name, samples from the fault to its detection)
    "nan": ("nonfinite", 0), "offrange": ("range", 0), "stuck": ("stuck", 199), "dropout": ("stuck", 199)}


def _loop(kind=None, at_s=AT_S, controller="composite", **guard):
    from piezo_core.model_file import default_model_dict
    from piezo_core.stage import SimulatedStage, load_stage_profile
    from piezo_feedback.controller_config import controller_config
    from piezo_feedback.guard import GuardParams
    from piezo_feedback.kernel import ClosedLoop
    sp = load_stage_profile("paper_stage")
    if kind:
        sp = sp.with_changes(sensor_fault={"kind": kind, "at_s": at_s})
    cfg = controller_config(default_model_dict(), controller)
    return ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(sp), GuardParams.for_stage(sp, **guard)), cfg


def _sine(duration_s=0.5):
    from piezo_core.signals import Sine
    return Sine(40.0, 2.0, 6.0, duration_s=duration_s).evaluate()[0]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_sensor_fault_detected_within_the_stated_samples_then_safe_ramp(kind):
    from piezo_feedback.guard import FAULT_NAMES
    loop, cfg = _loop(kind)
    rec = loop.run(_sine())
    name, latency = KINDS[kind]
    assert FAULT_NAMES[loop.fault] == name
    k0 = int(np.flatnonzero(rec.flags & flags.SENSOR_FAULT)[0])
    assert k0 == AT + latency == loop.guard.fault_sample
    assert not np.any(rec.flags[:k0] & flags.SENSOR_FAULT)            # nothing before: no false alarm
    assert np.all(rec.flags[k0:] & flags.SENSOR_FAULT) and np.all(rec.flags[k0:] & flags.SERVO_OFF)
    # the ramp, in closed form: from the last command down at 2000 V/s (0.1 V/sample) to 0 V, then held
    du = 2000.0 / FS
    u_before = rec.u_v[k0 - 1]
    want = np.maximum(u_before - du * np.arange(1, rec.u_v.size - k0 + 1), 0.0)
    np.testing.assert_allclose(rec.u_v[k0:], want, rtol=0, atol=1e-12)
    n_ramp = math.ceil(u_before / du)
    assert np.all(rec.flags[k0:k0 + n_ramp - 1] &
                  flags.SAFE_RAMP) and not np.any(rec.flags[k0 + n_ramp:] & flags.SAFE_RAMP)
    assert np.all(np.isfinite(rec.u_v)) and rec.u_v.min() >= cfg.pi.u_min_v and rec.u_v.max() <= cfg.pi.u_max_v
    assert all(np.all(np.isfinite(v)) for v in (loop.notch.zi, loop.pi.ps))   # no NaN got into the filters


def test_sensor_fault_latches_until_reset_and_chunking_does_not_matter():
    r = _sine(0.4)
    whole, _ = _loop("nan")
    a = whole.run(r)
    parts, _ = _loop("nan")
    b = [parts.run(c) for c in np.array_split(r, 7)]
    assert np.array_equal(a.u_v, np.concatenate([x.u_v for x in b]))
    again = whole.run(r)                                   # latched: still at the safe voltage
    assert np.all(again.flags & flags.SENSOR_FAULT) and np.all(again.u_v == 0.0)
    whole.reset()
    assert whole.fault == 0


def test_sensor_guard_off_and_noise_free_stage_raise_no_false_alarm():
    from piezo_core.stage import load_stage_profile
    from piezo_feedback.guard import GuardParams
    ideal = load_stage_profile("paper_stage_ideal")
    assert GuardParams.for_stage(ideal).stuck_samples == 0          # quantised, noise-free readings repeat
    loop, _ = _loop(None)
    rec = loop.run(_sine(2.0))                                      # 40,000 noisy samples: never stuck
    assert loop.fault == 0 and not np.any(rec.flags & flags.SENSOR_FAULT)


@pytest.mark.parametrize("bad", [dict(y_min_um=1.0, y_max_um=0.0), dict(stuck_samples=1), dict(stuck_samples=-3),
                                 dict(safe_slew_v_per_s=0.0), dict(safe_voltage_v=float("nan"))])
def test_fault_guard_parameters_rejected_with_a_reason(bad):
    from piezo_core.validation import PiezoValueError
    from piezo_feedback.guard import GuardParams
    with pytest.raises(PiezoValueError, match="guard"):
        GuardParams(**bad)


def test_fault_safe_voltage_outside_the_command_range_is_refused():
    from piezo_core.validation import PiezoValueError
    with pytest.raises(PiezoValueError, match="safe voltage"):
        _loop(None, safe_voltage_v=20.0)


@pytest.mark.parametrize("bad", [{"kind": "melted"}, {"kind": "nan", "at_s": -1}, {"at_s": 1.0},
                                 {"kind": "nan", "when": 2}, "nan"])
def test_fault_injection_profile_rejected_with_a_reason(bad):
    from piezo_core.stage import load_stage_profile
    from piezo_core.validation import PiezoValueError
    with pytest.raises(PiezoValueError, match="sensor_fault"):
        load_stage_profile("paper_stage").with_changes(sensor_fault=bad)


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(sorted(KINDS)), at=st.integers(0, 3000), amp=st.floats(0.0, 5.0),
       offset=st.floats(-5.0, 20.0), chunks=st.integers(1, 5))
def test_property_any_sensor_fault_keeps_the_command_finite_limited_and_safe(kind, at, amp, offset, chunks):
    from piezo_core.signals import Sine
    # the following-error check off: a reference beyond the travel (offset 15 um, from rest) would
    # trip it first, before a stuck sensor is due (tested below)
    loop, cfg = _loop(kind, at_s=at / FS, following_error_um=0.0)
    r = Sine(70.0, amp, offset, duration_s=0.2).evaluate()[0]
    rec = [loop.run(c) for c in np.array_split(r, chunks)]
    u = np.concatenate([x.u_v for x in rec])
    f = np.concatenate([x.flags for x in rec])
    assert np.all(np.isfinite(u)) and u.min() >= cfg.pi.u_min_v and u.max() <= cfg.pi.u_max_v
    du = np.abs(np.diff(np.concatenate([[0.0], u])))
    assert du.max() <= max(cfg.pi.slew_rate_v_per_s, 2000.0) / FS + 1e-12
    hit = np.flatnonzero(f & flags.SENSOR_FAULT)
    assert hit.size and at <= hit[0] <= at + KINDS[kind][1]
    assert u[-1] == 0.0                                              # 0.2 s is ample to ramp down from 10 V


def test_fault_soft_limits_clip_the_tracked_reference_and_flag_it():
    loop, _ = _loop(None, soft_min_um=5.0, soft_max_um=7.0)
    r = _sine(1.0)                                              # 4 .. 8 um
    rec = loop.run(r)
    clipped = (r > 7.0) | (r < 5.0)
    assert np.array_equal((rec.flags & flags.SOFT_LIMIT) != 0, clipped)
    assert rec.true_position_um[10000:].max() < 7.0 + 0.05 and rec.true_position_um[10000:].min() > 5.0 - 0.05
    free, _ = _loop(None)
    assert not np.any(free.run(r).flags & flags.SOFT_LIMIT)


# ---- the following-error guard: an unstable loop trips, servo off, ramped to safe -----------------------
def _following_reference(e, a, limit):
    """First sample where the exponential mean of e^2 (weight ``a``) exceeds limit^2 -- scipy's lfilter,
    not the kernel's recursion -- or None."""
    import scipy.signal
    fe = scipy.signal.lfilter([a], [1.0, -(1.0 - a)], np.asarray(e) ** 2)
    over = np.flatnonzero(fe > limit ** 2)
    return int(over[0]) if over.size else None


def test_following_error_trips_the_unstable_no_notch_pi_where_an_independent_mean_says():
    """The paper's PI without the notch limit-cycles in the discrete loop: the guard trips at the
    sample where the 50 ms rms of r - y first exceeds 6 um (scipy's filter on the samples of the same
    loop with the check off), identical up to it, then ramps to 0 V and holds it, latched."""
    from piezo_feedback.guard import FAULT_NAMES
    r = _sine(1.5)
    adc = dict(y_min_um=-25.0, y_max_um=25.0)        # the whole ADC range, as the campaign: the rail is no fault
    free, cfg = _loop(None, controller="pi", following_error_um=0.0, **adc)
    a = free.run(r)
    assert free.fault == 0 and np.ptp(a.position_um[-4000:]) > 15.0     # unguarded: rail to rail
    k = _following_reference(-a.error_um, 1.0 / (0.05 * FS), 6.0)
    assert k is not None and 0.05 * FS < k < 0.5 * FS
    loop, _ = _loop(None, controller="pi", **adc)
    b = loop.run(r)
    assert FAULT_NAMES[loop.fault] == "following" and loop.guard.fault_sample == k
    assert "following error at sample %d" % k in loop.guard.describe()
    assert np.array_equal(a.u_v[:k], b.u_v[:k]) and not np.any(b.flags[:k] & (flags.FOLLOWING_ERROR | flags.SERVO_OFF))
    assert np.all(b.flags[k:] & flags.FOLLOWING_ERROR) and np.all(b.flags[k:] & flags.SERVO_OFF)
    assert not np.any(b.flags & flags.SENSOR_FAULT)
    du = 2000.0 / FS
    want = np.maximum(b.u_v[k - 1] - du * np.arange(1, r.size - k + 1), 0.0)
    np.testing.assert_allclose(b.u_v[k:], want, rtol=0, atol=1e-12)
    assert np.all(loop.run(r).u_v == 0.0) and loop.fault                 # latched
    loop.reset()
    assert loop.fault == 0 and loop.guard.following_error_rms == 0.0


def test_following_error_state_is_chunk_invariant_and_open_loop_never_trips():
    r = _sine(0.6)
    whole, _ = _loop(None, controller="pi", following_error_um=2.0)
    a = whole.run(r)
    parts, _ = _loop(None, controller="pi", following_error_um=2.0)
    b = [parts.run(c) for c in np.array_split(r, 9)]
    assert whole.fault and whole.guard.fault_sample == parts.guard.fault_sample
    assert np.array_equal(a.u_v, np.concatenate([x.u_v for x in b]))
    from piezo_feedback.kernel import MODE_OPEN
    ol, _ = _loop(None, following_error_um=0.5)
    rec = ol.run(np.zeros(8000), np.full(8000, 9.0), MODE_OPEN)      # the "error" is 12 um: no servo, no check
    assert ol.fault == 0 and not np.any(rec.flags & flags.FOLLOWING_ERROR)


@pytest.mark.parametrize("controller, ref", [("composite", "sine"), ("pi_notch", "step")])
def test_following_error_raises_no_false_alarm_on_what_the_loops_track(controller, ref):
    """composite on a 40 Hz sine with its feed-forward; pi_notch on a 10 um step from rest (its 50 ms
    rms peaks at 2.2 um): neither comes near 6 um."""
    from piezo_core.model_file import default_model_dict
    from piezo_core.signals import Sine, Step
    from piezo_feedforward.feedforward import FeedForward
    sig = Sine(40.0, 2.0, 6.0, duration_s=1.0, ramp_s=0.2, fade_s=0.1) if ref == "sine" else \
        Step(10.0, offset=2.0, t_step_s=0.4, duration_s=0.8, ramp_s=0.2)
    loop, cfg = _loop(None, controller=controller)
    r, uff = FeedForward(default_model_dict()).compute(sig, 0, sig.n_samples) if cfg.feedforward else \
        (sig.evaluate()[0], np.zeros(sig.n_samples))
    peak = 0.0
    for a, b in zip(np.array_split(r, 80), np.array_split(uff, 80)):
        loop.run(a, b)
        peak = max(peak, loop.guard.following_error_rms)
    assert loop.fault == 0 and peak < 3.0, peak


@pytest.mark.parametrize("bad", [dict(following_error_um=-1.0), dict(following_error_um=float("inf")),
                                 dict(following_error_window_s=0.0), dict(following_error_window_s=1e-5)])
def test_following_error_parameters_rejected_with_a_reason(bad):
    from piezo_core.validation import PiezoValueError
    from piezo_feedback.guard import GuardParams
    with pytest.raises(PiezoValueError, match="guard following_error"):
        GuardParams(**bad)


# ---- on the bridge target: its own guard, real UDP on loopback ------------------------------------------
def _on_the_bridge_target(stage_params, cfg, r):
    """Run reference ``r`` with controller config ``cfg`` on a target emulator of ``stage_params``
    over real UDP (protocol version 2); returns (the client's stats, the frames, the target)."""
    from piezo_core.stage import SimulatedStage
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    from conftest import BRIDGE_TEST_KEY
    from piezo_plant_sim.target import TargetEmulator
    t = TargetEmulator(SimulatedStage(stage_params), port=0, key=BRIDGE_TEST_KEY)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    cli = BridgeClient(port=t.address[1], key=BRIDGE_TEST_KEY)
    got = []
    try:
        cli.configure(FS, notch_sos(cfg.notches, FS), cfg.pi.wire_config())
        stats = cli.run(r, np.zeros_like(r), 0, lambda first, u, y, f: got.append((first, u, y, f)))
    finally:
        cli.close()
        stop.set()
        th.join(2)
        t.close()
    return stats, got, t


def test_sensor_fault_on_the_bridge_target_ends_the_run_with_the_reason():
    from piezo_core.stage import load_stage_profile
    sp = load_stage_profile("paper_stage").with_changes(sensor_fault={"kind": "nan", "at_s": AT_S})
    _, cfg = _loop(None)
    r = _sine(1.0)
    stats, got, _ = _on_the_bridge_target(sp, cfg, r)
    assert "sensor fault at sample %d" % AT in stats.fault and "ramped to 0 V" in stats.fault
    firsts = [g[0] for g in got]
    assert firsts == list(range(0, firsts[-1] + 1, 200))               # every frame up to the fault, in order
    u = np.concatenate([g[1] for g in got])
    f = np.concatenate([g[3] for g in got])
    assert AT < u.size < r.size and u[-1] == 0.0 and np.all(f[AT:] & 8) and not np.any(f[:AT] & 8)
    assert np.all(np.isnan(np.concatenate([g[2] for g in got])[AT:]))


def test_following_error_on_the_bridge_target_ends_the_run_with_fault_4():
    """The target's own guard trips the unstable no-notch PI as the in-process loop does (same
    sample), sends the frames up to the end of the ramp, flagged 512 | 16, then FAULT 4 -- once."""
    from piezo_core import bridge_protocol as bp
    from piezo_core.stage import load_stage_profile
    here, cfg = _loop(None, controller="pi")
    r = _sine(1.0)
    here.run(r)
    stats, got, t = _on_the_bridge_target(load_stage_profile("paper_stage"), cfg, r)
    k = here.guard.fault_sample
    assert "following error at sample %d" % k in stats.fault and "ramped to 0 V" in stats.fault, stats.fault
    assert t.fault == bp.FAULT_FOLLOWING and t.counts["following_faults"] == 1
    f = np.concatenate([g[3] for g in got])
    u = np.concatenate([g[1] for g in got])
    assert k < u.size < r.size and u[-1] == 0.0
    assert np.all(f[k:] & (flags.FOLLOWING_ERROR | flags.SERVO_OFF) == flags.FOLLOWING_ERROR | flags.SERVO_OFF)
    assert not np.any(f[:k] & flags.FOLLOWING_ERROR) and not np.any(f & flags.SENSOR_FAULT)


# ---- through the graph: the loop aborts, latches, the monitor says ERROR, the bag keeps it all -----------
pytest_ros = pytest.mark.ros


@pytest_ros
def test_sensor_fault_through_the_graph_aborts_latches_and_records(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import Launcher
    from piezo_msgs.srv import ResetLoop, SetServo
    from piezo_ros.client import call_service
    from test_graph import SINE, Telemetry, run_experiment, start_loop_monitor_recorder
    import yaml
    from piezo_core.stage import load_stage_profile
    profile = tmp_path / "faulty_stage.yaml"
    d = load_stage_profile("paper_stage").to_dict()
    profile.write_text(yaml.safe_dump({"stage": dict(d, sensor_fault={"kind": "nan", "at_s": AT_S})}))
    diags = []
    sub = ros.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 50)
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    bag = tmp_path / "bags" / "faulty"
    try:
        start_loop_monitor_recorder(la, 3, loop={"stage_profile": str(profile), "soft_max_um": 9.0},
                                    monitor={"watch_nodes": "loop_node,recorder_node", "diagnostics_period_s": 0.2})
        beyond = run_experiment(ros, "beyond", "composite", dict(SINE, amplitude=4.0))    # up to 10 um
        assert not beyond.success and "beyond the position soft limits" in beyond.message, beyond.message
        res = run_experiment(ros, "faulty", "composite", dict(SINE, duration_s=1.0), bag_path=str(bag))
        assert not res.success
        assert "sensor fault at sample %d" % AT in res.message and "servo off" in res.message, res.message
        assert wait_for(lambda: any("sensor fault at sample %d" % AT in s.message and s.level == DiagnosticStatus.ERROR
                                    for a in diags for s in a.status), 20)
        # latched: nothing runs until reset, and the servo stays off until switched on
        again = run_experiment(ros, "after", "composite", SINE)
        assert not again.success and "fault latched" in again.message
        cli_s = ros.create_client(SetServo, "/piezo/set_servo")
        cli_r = ros.create_client(ResetLoop, "/piezo/reset")
        assert not call_service(cli_s, SetServo.Request(enable=True)).success
        assert call_service(cli_r, ResetLoop.Request(clear_fault=True)).success
        assert call_service(cli_s, SetServo.Request(enable=True)).success
        assert wait_for(lambda: (bag / "metadata.yaml").exists(), 30)
    finally:
        tel.close()
        ros.destroy_subscription(sub)
        la.stop()
    t = read_telemetry(str(bag))
    n = t["position_um"].size
    assert not t["complete"] and AT < n < 20000 and n % 1000 == 0      # every block up to the end of the ramp
    assert list(t["seq"]) == list(range(n // 1000)) and np.all(np.isfinite(t["position_um"][:AT]))
    assert np.all(t["flags"][AT:] & flags.SENSOR_FAULT) and t["u_v"][-1] == 0.0


@pytest_ros
def test_fault_feedforward_starved_in_real_time_is_flagged_then_stops_safely(ros, tmp_path):
    """Real time, feed-forward over DDS from a reference node too slow for it (0.5x real time):
    every late block is flagged FF_UNDERRUN (never silently filled); once underruns have lasted
    feedforward_timeout_s the loop ramps to the safe voltage and aborts with the reason."""
    from piezo_bringup.launcher import Launcher
    from test_graph import SINE, Telemetry, run_experiment
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node", {"feedforward_source": "topic", "realtime": True, "block_size": 100,
                               "feedforward_timeout_s": 0.5, "min_telemetry_subscribers": 1})
        la.start("reference_node", {"blocks_per_tick": 1})        # 100 blocks of 100 samples per second
        la.start("feedforward_node")
        la.wait_ready(60)
        res = run_experiment(ros, "starved", "composite", dict(SINE, duration_s=5.0))
        assert wait_for(lambda: any(b[6] for b in tel.of("starved")), 20)
        blocks = tel.of("starved")
    finally:
        tel.close()
        la.stop()
    assert not res.success and "no feed-forward for 0.5 s" in res.message and "ramped to 0 V" in res.message, \
        res.message
    u = np.concatenate([b[5] for b in blocks])
    f = np.concatenate([b[7] for b in blocks])
    assert np.count_nonzero(f & flags.FF_UNDERRUN) >= 0.5 * 20000   # 0.5 s of underruns, flagged sample by sample
    assert u[-1] == 0.0 and len(blocks) < 5 * 200                  # stopped early, at the safe voltage
