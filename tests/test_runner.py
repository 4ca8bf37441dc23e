"""The experiment runner without ROS: results against the bare kernel, refusals, faults, stops,
feed-forward buffering, the model hand-over and the bridge plant against a live target emulator."""
import json
import threading

import numpy as np
import pytest

from piezo_core import flags
from piezo_core.model_file import default_model_dict
from piezo_core.validation import PiezoValueError
from piezo_core.stage import SimulatedStage, load_stage_profile
from piezo_feedback.controller_config import controller_config
from piezo_feedback.guard import GuardParams
from piezo_feedback.kernel import ClosedLoop
from piezo_feedback.runner import (BufferedFeedForward, ExperimentIO, ExperimentRequest, LoopRunner, RunOptions,
                                   SimulatedPlant)
from piezo_feedforward.experiment import ExperimentFeedForward

SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.5, "ramp_s": 0.1,
        "fade_s": 0.05}
N = 10000


class Recording(ExperimentIO):
    """Keeps what the runner delivers; cancels after ``cancel_after`` blocks."""

    def __init__(self, cancel_after=None, stop_after=None):
        self.blocks, self.progress_calls, self.specs = [], [], []
        self.cancel_after, self.stop_after = cancel_after, stop_after

    def announce(self, spec):
        self.specs.append(spec)

    def block(self, rec, seq, final):
        self.blocks.append((rec, seq, final))

    def progress(self, done, total, e_rms):
        self.progress_calls.append((done, total, e_rms))

    def canceled(self):
        return self.cancel_after is not None and len(self.blocks) >= self.cancel_after

    def stopping(self):
        return "loop shutting down" if self.stop_after is not None and len(self.blocks) >= self.stop_after else None

    def cat(self, name):
        return np.concatenate([getattr(b[0], name) for b in self.blocks])


def _runner(profile="paper_stage", **guard):
    st = load_stage_profile(profile)
    return LoopRunner(SimulatedPlant(st), default_model_dict(), GuardParams.for_stage(st, **guard) if guard else None)


def _request(controller="composite", ref=SINE, **kw):
    return ExperimentRequest(controller, json.dumps(ref), **kw)


def _kernel(controller, ref=SINE, profile="paper_stage"):
    m = default_model_dict()
    spec = {"experiment_id": "k", "controller": controller, "reference_json": json.dumps(ref), "samples": np.zeros(0),
            "sample_period_s": 5e-5}
    ff = ExperimentFeedForward(spec, m)
    r, uff = ff.block(0, ff.signal.n_samples)
    cfg = controller_config(m, controller)
    loop = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(profile))
    return loop.run(r, uff, 0 if cfg.feedback else 1)


@pytest.mark.parametrize("controller", ["composite", "pi_notch", "feedforward"])
def test_runner_equals_the_bare_kernel_block_by_block(controller):
    io = Recording()
    res = _runner().run(_request(controller, settle_s=0.2), io, options=RunOptions(block_size=700))
    assert res.success and res.message == "ok", res.message
    ref = _kernel(controller)
    for name in ("reference_um", "u_ff_v", "u_v", "position_um", "error_um", "flags"):
        assert np.array_equal(io.cat(name), getattr(ref, name)), name
    assert [b[1] for b in io.blocks] == list(range(len(io.blocks)))             # seq from 0, gapless
    assert [len(b[0]) for b in io.blocks[:-1]] == [700] * (len(io.blocks) - 1)
    assert [b[2] for b in io.blocks] == [False] * (len(io.blocks) - 1) + [True]  # only the last is final
    e = ref.error_um[4000:]
    assert res.metrics.e_rms_um == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    assert res.metrics.e_pv_um == pytest.approx(np.ptp(e), rel=1e-12)
    assert res.n_samples == res.samples_received == N and res.reference == "sine" and res.controller == controller
    assert res.flags_seen == int(np.bitwise_or.reduce(ref.flags))
    assert io.progress_calls[-1][:2] == (N, N) and io.specs[0]["total_samples"] == N
    assert io.progress_calls[-1][2] == pytest.approx(np.sqrt(np.mean(ref.error_um ** 2)), rel=1e-12)
    assert len(io.progress_calls) == len(range(0, len(io.blocks), 20)) + 1          # every 20 blocks, and the end


def test_samples_experiments_return_the_position_and_identification_uses_the_runner():
    from piezo_ident.identify import SimulatedRunner
    v = 5.0 + 2.0 * np.sin(np.arange(4000) * 2 * np.pi / 4000)
    res = _runner().run(ExperimentRequest("open_loop", '{"kind": "samples"}', v))
    assert res.success and np.array_equal(res.position_um, _kernel_open(v))
    assert np.array_equal(SimulatedRunner("paper_stage").run_voltage(v), res.position_um)


def _kernel_open(v):
    cfg = controller_config(default_model_dict(), "open_loop")
    return ClosedLoop.from_design((), cfg.pi, SimulatedStage("paper_stage")).run(np.zeros_like(v), v, 1).position_um


@pytest.mark.parametrize("request_kw, words", [
    (dict(controller="magic"), "unknown controller"),
    (dict(ref={"kind": "sine", "frequency_hz": 40, "amplitude": float("nan"), "duration_s": 1}), "amplitude"),
    (dict(ref={"kind": "samples"}, samples=[1.0, float("nan")]), "non-finite"),
    (dict(settle_s=-1.0), "settle_s"),
    (dict(settle_s=5.0), "leaves no samples"),
    (dict(ref=dict(SINE, offset=2000.0)), "soft limits"),
])
def test_malformed_requests_are_refused_with_the_reason_and_nothing_runs(request_kw, words):
    io = Recording()
    kw = dict(request_kw)
    res = _runner(soft_min_um=-100.0, soft_max_um=100.0).run(
        _request(kw.pop("controller", "composite"), kw.pop("ref", SINE), **kw), io)
    assert res.status == "refused" and words in res.message, res.message
    assert not io.blocks and not io.specs


def test_sensor_fault_ramps_to_safe_latches_and_needs_reset_and_servo():
    prof = load_stage_profile("paper_stage").with_changes(sensor_fault={"kind": "nan", "at_s": 0.25})
    runner = LoopRunner(SimulatedPlant(prof), default_model_dict())
    io = Recording()
    res = runner.run(_request(), io)
    assert res.status == "fault" and "sensor fault at sample 5000" in res.message and "servo off" in res.message
    u, f = io.cat("u_v"), io.cat("flags")
    assert np.all(f[5000:] & flags.SENSOR_FAULT) and not np.any(f[:5000] & flags.SENSOR_FAULT)
    assert u[-1] == 0.0 and not f[-1] & flags.SAFE_RAMP and io.blocks[-1][2]            # at 0 V, final block
    assert np.all(np.abs(np.diff(u[5000:])) <= 2000.0 / 20000 * (1 + 1e-12))              # bounded ramp
    assert not runner.servo_on and runner.fault_reason
    again = runner.run(_request(), Recording())
    assert again.status == "refused" and "fault latched" in again.message
    ok, msg = runner.set_servo(True)
    assert not ok and "reset" in msg
    ok, msg = runner.reset(clear_fault=False)                       # ResetLoop without clear_fault
    assert ok and "fault still latched (sensor fault at sample 5000" in msg and runner.fault_reason
    assert not runner.set_servo(True)[0] and runner.run(_request(), Recording()).status == "refused"
    assert runner.reset()[0] and runner.set_servo(True)[0]
    assert runner.run(_request("feedforward"), Recording()).status == "fault"             # the stage is still broken


def test_a_model_checks_verdict_refuses_the_loops_it_found_unstable_on_that_model_only():
    """The verdict (as the ident node's CheckModel publishes it) refuses pi_notch, whose loop it found
    beyond its tolerance, before a sample; the others run, ignore_model_check runs it, and a new
    model ends the verdict."""
    runner = _runner()
    v = runner.model["model_version"]
    runner.set_model_check({"model_version": v, "f_model_hz": 95.75, "f_measured_hz": 91.31, "zeta_measured": 0.03,
                            "shift_pct": -4.637, "order": 2, "warnings": [],
                            "controllers": {"pi_notch": {"within": False, "tolerance": "-3.9 % to +39.7 %"},
                                            "composite": {"within": True, "tolerance": "-6.3 % to > +100 %"}}})
    io = Recording()
    res = runner.run(_request("pi_notch"), io)
    assert res.status == "refused" and not io.blocks and not io.specs
    assert res.message == ("the model check measured the first mode at 91.31 Hz, -4.6 % from model v{}'s 95.75 Hz, "
                           "beyond what pi_notch's loop tolerates (-3.9 % to +39.7 %): identify again, or use a "
                           "controller whose loop tolerates it (ignore_model_check runs it anyway)".format(v)), \
        res.message
    assert runner.run(_request("composite")).success and runner.run(_request("feedforward")).success
    assert runner.run(_request("pi_notch", ignore_model_check=True)).success
    assert runner.offer_model(dict(runner.model, model_version=v + 1))
    assert runner.run(_request("pi_notch")).success                      # the verdict was on model v


def test_a_loop_that_requires_a_measured_model_runs_an_unmeasured_one_open_loop_only():
    """require_model_check: closed loops are refused, before a sample, on a model no verdict has
    measured (the paper's stated model it starts with, a model offered later); open loop and
    feed-forward run (the check itself runs open loop); a verdict of that version -- its
    identification's or a check's -- lets them run; ignore_model_check runs them anyway."""
    runner = _runner(require_model_check=True)
    v = runner.model["model_version"]
    io = Recording()
    res = runner.run(_request("composite"), io)
    assert res.status == "refused" and not io.blocks and not io.specs
    assert res.message == (
        "model v%d has not been measured against the stage since it was applied, and this loop closes only on one "
        "that has (require_model_check): run the model check (Session.check_model, the ident node's CheckModel "
        "action, in open loop) or identify the stage again (ignore_model_check runs it anyway)" % v), res.message
    for c in ("pi", "pi_notch", "composite_tuned"):
        assert runner.run(_request(c)).status == "refused"
    assert runner.run(_request("feedforward")).success
    assert runner.run(_request("open_loop", {"kind": "samples"}, samples=np.full(2000, 1.0))).success
    assert runner.run(_request("composite", ignore_model_check=True)).success
    verdict = {"model_version": v, "f_model_hz": 95.76, "f_measured_hz": 95.76, "zeta_measured": 0.03,
               "shift_pct": 0.0, "order": 2, "warnings": [], "basis": "identification",
               "controllers": {"composite": {"within": True, "tolerance": "-6.3 % to > +100 %"}}}
    runner.set_model_check(dict(verdict, model_version=v + 1))         # another version's verdict
    assert runner.model_unchecked() and runner.run(_request("composite")).status == "refused"
    runner.set_model_check(verdict)
    assert not runner.model_unchecked() and runner.run(_request("composite")).success
    assert runner.run(_request("pi_notch")).success          # measured: a loop the verdict holds no tolerance of too
    assert runner.offer_model(dict(runner.model, model_version=v + 2))
    assert runner.model_unchecked()                          # the next experiment's model: offered, not measured
    assert "model v%d has not been measured" % (v + 2) in runner.run(_request("composite")).message
    runner.set_guard(GuardParams.for_stage(runner.plant.stage))                         # the default: off
    assert runner.run(_request("composite")).success
    with pytest.raises(PiezoValueError, match="require_model_check must be true or false"):
        GuardParams(require_model_check="yes")


@pytest.mark.parametrize("canceled", [True, False])
def test_cancel_and_shutdown_ramp_to_safe_and_say_where(canceled):
    io = Recording(cancel_after=3) if canceled else Recording(stop_after=3)
    res = _runner().run(_request(), io, options=RunOptions(block_size=1000))
    assert res.status == ("canceled" if canceled else "stopped")
    assert ("canceled at sample 3000" if canceled else "shutting down") in res.message
    assert "output ramped to 0 V" in res.message
    u = io.cat("u_v")
    assert u[-1] == 0.0 and np.all(io.cat("flags")[3000:] & flags.SERVO_OFF) and io.blocks[-1][2]
    assert np.array_equal(u[:3000], _kernel("composite").u_v[:3000])


def test_an_experiment_id_used_before_is_refused_and_an_empty_one_is_made_unique():
    """An id names one experiment's telemetry, metrics and bag everywhere in the graph."""
    runner = _runner()
    assert runner.run(_request(experiment_id="once")).success
    io = Recording()
    res = runner.run(_request("pi_notch", experiment_id="once"), io)
    assert res.status == "refused" and "'once' was used before" in res.message, res.message
    assert not io.blocks and not io.specs
    bad = runner.run(_request("magic", experiment_id="fresh"))          # refused for what it is ...
    assert bad.status == "refused" and "unknown controller" in bad.message
    assert runner.run(_request(experiment_id="fresh")).success           # ... and the id is still free
    ids = [runner.run(_request()).experiment_id for _ in range(2)]
    assert ids[0] and ids[1] and ids[0] != ids[1]


def test_servo_off_refuses_feedback_but_not_open_loop():
    runner = _runner()
    runner.set_servo(False)
    assert runner.run(_request("pi_notch")).status == "refused"
    assert runner.run(_request("feedforward")).success


def _fill(buffer, exp_id, controller="composite", version=None, skip=()):
    ff = ExperimentFeedForward({"experiment_id": exp_id, "controller": controller,
                                "reference_json": json.dumps(SINE), "samples": np.zeros(0),
                                "sample_period_s": 5e-5}, default_model_dict())
    version = ff.model_version if version is None else version
    blocks = [(first, ff.block(first, 1000)) for first in range(0, N, 1000)]     # computed in order
    for first, (r, uff) in blocks:
        if first not in skip:
            buffer.put(exp_id, first, r, uff, version)


def test_buffered_feedforward_equals_in_process_bit_for_bit_whatever_the_arrival_order():
    one = Recording()
    assert _runner().run(_request(experiment_id="a"), one).success
    buf = BufferedFeedForward()
    threading.Timer(0.05, _fill, (buf, "b")).start()          # arrives while the runner waits
    two = Recording()
    res = _runner().run(_request(experiment_id="b"), two, source=buf, options=RunOptions(feedforward_timeout_s=5))
    assert res.success, res.message
    for name in ("reference_um", "u_ff_v", "u_v", "position_um", "flags"):
        assert np.array_equal(one.cat(name), two.cat(name)), name


@pytest.mark.parametrize("case, words", [("late", "no feed-forward block"), ("version", "model v7"),
                                         ("gone", "publisher gone")])
def test_feedforward_late_wrong_or_gone_stops_the_experiment_safely(case, words):
    alive = case != "gone"
    buf = BufferedFeedForward(publisher_alive=lambda: alive)
    _fill(buf, "c", version=7 if case == "version" else None, skip=range(3000, N) if case != "version" else ())
    io = Recording()
    res = _runner().run(_request(experiment_id="c"), io, source=buf,
                        options=RunOptions(feedforward_timeout_s=0.2 if case == "late" else 5.0))
    assert res.status == "stopped" and words in res.message and "ramped to 0 V" in res.message, res.message
    assert io.cat("u_v")[-1] == 0.0 and io.blocks[-1][2]
    if case != "version":
        assert "at sample 3000" in res.message or "samples 3000.." in res.message, res.message


def test_realtime_underruns_are_flagged_then_a_starved_run_stops():
    buf = BufferedFeedForward()
    _fill(buf, "d", skip=tuple(range(2000, N, 1000)))
    io = Recording()
    res = _runner().run(_request(experiment_id="d"), io, source=buf,
                        options=RunOptions(block_size=1000, realtime=True, feedforward_timeout_s=0.1))
    assert res.status == "stopped" and "no feed-forward for 0.1 s" in res.message, res.message
    f = io.cat("flags")
    assert not np.any(f[:2000] & flags.FF_UNDERRUN) and np.all(f[2000:3000] & flags.FF_UNDERRUN)
    assert np.all(io.cat("u_ff_v")[2000:3000] == 0.0)


def test_model_handed_over_from_another_thread_applies_from_the_next_experiment():
    runner = _runner()
    new = default_model_dict()
    new["model_version"] = 5
    new["pi"]["ki"] = 200.0
    th = threading.Thread(target=runner.offer_model, args=(new,))
    th.start()
    th.join()
    io = Recording()
    assert runner.run(_request(), io).success and io.specs[0]["model_version"] == 5
    hot = default_model_dict()
    hot["limits"]["u_max_v"] = 1000.0
    with pytest.raises(ValueError, match="beyond the amplifier input range"):
        runner.offer_model(hot)
    assert not runner.offer_model(new)                           # the same model again: nothing to do
    # an older version (a second latched publisher reaching a late joiner after the newer one) is not
    # taken, offered or in use; a newer one is, and the same one again while offered is nothing to do
    assert not runner.offer_model(dict(new, model_version=4))
    newer = dict(new, model_version=6, pi=dict(new["pi"], ki=250.0))
    assert runner.offer_model(newer) and not runner.offer_model(newer)
    assert not runner.offer_model(new) and runner.next_model()["model_version"] == 6
    io = Recording()
    assert runner.run(_request(), io).success and io.specs[0]["model_version"] == 6


@pytest.mark.parametrize("block_size", [1000, 333])      # 333: blocks that do not align with the 200-sample frames
def test_bridge_plant_against_a_live_target_equals_the_simulation(block_size):
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.runner import BridgePlant
    from conftest import BRIDGE_TEST_KEY
    from piezo_plant_sim.target import TargetEmulator
    target = TargetEmulator("paper_stage", port=0, key=BRIDGE_TEST_KEY)
    stop = threading.Event()
    th = threading.Thread(target=target.serve, args=(stop,), daemon=True)
    th.start()
    runner = LoopRunner(BridgePlant(BridgeClient(port=target.address[1], key=BRIDGE_TEST_KEY),
                                    load_stage_profile("paper_stage")),
                        default_model_dict())
    try:
        io = Recording()
        res = runner.run(_request(settle_s=0.2), io, options=RunOptions(block_size=block_size))
        sim = Recording()
        assert _runner().run(_request(settle_s=0.2), sim, options=RunOptions(block_size=block_size)).success
    finally:
        stop.set()
        th.join(2)
        runner.plant.close()
        target.close()
    assert res.success and res.message.startswith("ok (bridge: 50 telemetry frames, 0 lost"), res.message
    assert res.reference == "sine" and res.samples_received == N
    for name in ("u_v", "position_um", "error_um"):
        assert np.array_equal(io.cat(name), sim.cat(name)), name
    assert res.metrics == sim_metrics(sim)


def sim_metrics(io):
    from piezo_core.metrics import compute_metrics
    return compute_metrics(io.cat("error_um"), settle_samples=4000)


@pytest.mark.parametrize("ref, words", [
    (dict(SINE, duration_s=1e9), "longer than the longest experiment, 600 s"),
    (dict(SINE, offset=60.0), "beyond what the stage can reach with [0, 10] V"),
    (dict(SINE, amplitude=float("nan")), "non-finite"),
    (dict(SINE, frequency_hz=-40.0), "frequencies must lie in"),
    (dict(SINE, duration_s=-1.0), "duration_s"),
    (dict(SINE, ramp_s=float("inf")), "ramp"),
])
def test_bad_references_are_refused_with_a_message_that_says_why(ref, words):
    res = _runner().run(_request("composite", ref))
    assert res.status == "refused" and res.message and words in res.message, res.message


def test_the_reachable_travel_comes_from_the_model_and_a_voltage_record_is_checked_against_the_command_range():
    from piezo_feedback.runner import TRAVEL_MARGIN, model_travel_um
    from piezo_core.bouc_wen import BoucWen, BoucWenParams
    m = default_model_dict()
    lo, hi = model_travel_um(m)
    up = np.linspace(0.0, 10.0, 4000)
    bw = m["bouc_wen"]
    w = BoucWen(BoucWenParams(bw["alpha"], bw["beta"], bw["gamma"], bw["d"])).process(np.r_[up, up[::-1], up])
    x = w * m["linear"]["num"][-1] / m["linear"]["den"][-1]
    span = x.max() - x.min()
    assert lo == pytest.approx(x.min() - TRAVEL_MARGIN * span) and hi == pytest.approx(x.max() + TRAVEL_MARGIN * span)
    assert 12.0 < hi < 16.0                                     # about 13 um for 10 V (the estimate)
    res = _runner().run(ExperimentRequest("open_loop", '{"kind": "samples"}', [1.0, 12.0]))
    assert res.status == "refused" and "beyond the command range [0, 10] V" in res.message


def test_an_experiment_that_saturates_says_so_in_its_answer():
    ref = dict(SINE, offset=7.0, amplitude=6.9, frequency_hz=10.0)
    io = Recording()
    res = _runner().run(_request("composite", ref, settle_s=0.2), io)
    share = np.count_nonzero(io.cat("flags") & flags.SATURATED) / N
    assert res.success and share > 0.01
    assert "saturated in %.1f %% of the samples" % (100 * share) in res.message, res.message
    assert _runner().run(_request(settle_s=0.2)).message == "ok"              # the nominal 2 um sine does not
