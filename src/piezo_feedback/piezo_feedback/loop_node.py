"""Loop node: the combined executor that owns the sample clock.

Serves ``/piezo/run_experiment`` (RunExperiment action, progress feedback, metrics in the
result).  Per experiment it announces an ExperimentSpec, then runs the loop kernel block by
block -- notch + PI + limits + the simulated stage, all state in one compiled loop -- and
publishes every block as TelemetryBlock (reliable, KEEP_ALL, sequence numbers) and, in
simulation, ``/clock``.  Feed-forward comes one of two ways, with identical samples:

* ``feedforward_source: inprocess`` -- the reference and feed-forward code runs in this
  process, called directly block by block (the default: fastest);
* ``feedforward_source: topic`` -- FeedForwardBlocks from the feed-forward node are buffered
  ahead; in simulation the loop waits for them (bounded by ``feedforward_timeout_s``), in
  real-time mode a block that is not there in time is an underrun: flagged FLAG_FF_UNDERRUN,
  u_ff held at 0 V for it, never silently filled.

``realtime: true`` paces the blocks by the wall clock (otherwise as fast as possible).
A new model on ``/piezo/model`` applies from the next experiment on; ``/piezo/set_servo``
switches feedback, ``/piezo/reset`` resets the stage and clears a latched fault.

Safety: the kernel's sensor guard (piezo_feedback.guard; ``sensor_*`` and ``safe_*``
parameters) latches a NaN/inf, out-of-range or stuck measurement.  The command then ramps to
``safe_voltage_v`` at ``safe_slew_v_per_s``; the loop runs until it is there, publishes those
blocks (the last one flagged ``last``), switches the servo off, latches the fault and aborts
the experiment with the reason.  Nothing runs again until ``/piezo/reset`` clears the fault
and ``/piezo/set_servo`` switches the servo back on: never by itself.  On shutdown a running
experiment stops at the next block (bridge: the target is told servo off).
"""
import itertools
import json
import threading
import time

import numpy as np
from piezo_msgs.action import RunExperiment
from piezo_msgs.msg import ExperimentSpec, FeedForwardBlock, PiezoModel, TelemetryBlock, TrackingMetrics
from piezo_msgs.srv import ResetLoop, SetServo
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from piezo_core.metrics import compute_metrics
from piezo_core.model_file import default_model_dict, load_model
from piezo_core.stage import SimulatedStage, load_stage_profile
from piezo_feedforward.experiment import ExperimentFeedForward, signal_from_spec, warm_up
from piezo_ros.common import (ACTION_EXPERIMENT, BLOCK_QOS, LATCHED_QOS, SERVICE_RESET, SERVICE_SERVO, SPEC_QOS,
                              TOPIC_EXPERIMENT, TOPIC_FEEDFORWARD, TOPIC_MODEL, TOPIC_TELEMETRY, ParameterSet,
                              as_numpy, to_array_d)
from piezo_ros.conversions import model_to_msg, msg_to_model, spec_msg, telemetry_msg
from piezo_ros.node_main import StopRequested, Worker

from piezo_core.flags import SAFE_RAMP

from .controllers import controller_config
from .guard import GuardParams
from .kernel import MODE_CLOSED, MODE_OPEN, ClosedLoop

__all__ = ["LoopNode", "main"]

FLAG_FF_UNDERRUN = TelemetryBlock.FLAG_FF_UNDERRUN


def _one_of(*choices):
    return lambda v: None if v in choices else "must be one of %s, got %r" % (", ".join(choices), v)


class LoopNode(Node):
    def __init__(self, **kw):
        super().__init__("loop_node", **kw)
        self.params = ParameterSet(self, {
            "model_file": ("", "model YAML ('' = the paper's stated model)", None, None),
            "stage_profile": ("paper_stage", "simulated stage profile name or YAML path", None, None),
            "stage_seed": (-1, "sensor-noise seed of the stage (-1 = the profile's)", (-1, 2 ** 31 - 1), None),
            "block_size": (1000, "samples per block (telemetry message)", (10, 100000), None),
            "feedforward_source": ("inprocess", "inprocess | topic", None, _one_of("inprocess", "topic")),
            "plant": ("sim", "sim (in-process simulated stage) | bridge (a real-time target over UDP)", None,
                      _one_of("sim", "bridge")),
            "bridge_host": ("127.0.0.1", "bridge target address", None, None),
            "bridge_port": (47800, "bridge target UDP port", (1, 65535), None),
            "realtime": (False, "pace blocks by the wall clock (else as fast as possible)", None, None),
            "publish_clock": (True, "publish /clock (simulated time)", None, None),
            "publish_model": (True, "publish the loaded model on /piezo/model at start", None, None),
            "feedforward_timeout_s": (10.0, "longest wait for a feed-forward block (simulation), longest run of "
                                            "feed-forward underruns (real time), s", (0.01, 600.0), None),
            "min_telemetry_subscribers": (0, "an experiment waits (up to subscriber_timeout_s) until this many "
                                          "telemetry subscribers are matched: a block sent before is lost to them",
                                          (0, 1000), None),
            "subscriber_timeout_s": (10.0, "longest wait for the telemetry subscribers, s", (0.0, 600.0), None),
            "sensor_min_um": (-24.9, "lowest valid measurement, um (below: sensor fault)", (-1e6, 1e6), None),
            "sensor_max_um": (24.9, "highest valid measurement, um (above: sensor fault)", (-1e6, 1e6), None),
            "sensor_stuck_samples": (-1, "identical measurements in a row that make a stuck sensor (0 off, "
                                         "-1 auto: 200 if the simulated sensor is noisy, else off)", (-1, 10 ** 7),
                                     None),
            "safe_voltage_v": (0.0, "command after a fault, V", (-1e4, 1e4), None),
            "safe_slew_v_per_s": (2000.0, "slew of the ramp to the safe voltage, V/s", (1.0, 1e7), None),
            "soft_min_um": (-1000.0, "position soft limit, um: a reference below is refused (the kernel "
                                     "clips and flags SOFT_LIMIT as a last line)", (-1e6, 1e6), None),
            "soft_max_um": (1000.0, "position soft limit, um: a reference above is refused", (-1e6, 1e6), None),
        })
        path = self.params["model_file"]
        seed = self.params["stage_seed"]
        self.stage_params = load_stage_profile(self.params["stage_profile"], **({"seed": seed} if seed >= 0 else {}))
        self.model = self.check_limits(load_model(path) if path else default_model_dict())
        if abs(self.stage_params.sample_rate_hz - self.model["sample_rate_hz"]) > 1e-9:
            raise ValueError("stage runs at %g Hz, model at %g Hz" % (self.stage_params.sample_rate_hz,
                                                                      self.model["sample_rate_hz"]))
        if self.params["plant"] == "bridge" and self.params["feedforward_source"] != "inprocess":
            raise ValueError("plant: bridge streams the feed-forward computed in process (feedforward_source: "
                             "inprocess)")
        stuck = self.params["sensor_stuck_samples"]
        self.guard = GuardParams(y_min_um=self.params["sensor_min_um"], y_max_um=self.params["sensor_max_um"],
                                 stuck_samples=GuardParams.for_stage(self.stage_params).stuck_samples if stuck < 0
                                 else stuck, safe_voltage_v=self.params["safe_voltage_v"],
                                 safe_slew_v_per_s=self.params["safe_slew_v_per_s"],
                                 sample_rate_hz=self.stage_params.sample_rate_hz,
                                 soft_min_um=self.params["soft_min_um"], soft_max_um=self.params["soft_max_um"])
        self.fault_reason = ""           # a latched fault: nothing runs until /piezo/reset
        self.bridge = None
        if self.params["plant"] == "bridge":
            from .bridge import BridgeClient
            self.bridge = BridgeClient(self.params["bridge_host"], self.params["bridge_port"])
        self.pending_model = None
        self.servo_on = True
        self.busy = threading.Lock()
        self.worker = Worker(self, "experiment")     # experiments block; the executor keeps serving
        self._counter = itertools.count(1)
        self._ff = {}
        self._ff_cv = threading.Condition()
        self.pub_tel = self.create_publisher(TelemetryBlock, TOPIC_TELEMETRY, BLOCK_QOS)
        self.pub_spec = self.create_publisher(ExperimentSpec, TOPIC_EXPERIMENT, SPEC_QOS)
        self.pub_model = self.create_publisher(PiezoModel, TOPIC_MODEL, LATCHED_QOS)
        self.pub_clock = self.create_publisher(Clock, "/clock", 10)
        io = ReentrantCallbackGroup()
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS, callback_group=io)
        self.sub_ff = self.create_subscription(FeedForwardBlock, TOPIC_FEEDFORWARD, self._on_ff, BLOCK_QOS,
                                               callback_group=io)
        self.create_service(SetServo, SERVICE_SERVO, self._on_servo, callback_group=io)
        self.create_service(ResetLoop, SERVICE_RESET, self._on_reset, callback_group=io)
        self.action = ActionServer(self, RunExperiment, ACTION_EXPERIMENT, execute_callback=self._execute,
                                   goal_callback=self._on_goal, cancel_callback=lambda g: CancelResponse.ACCEPT,
                                   callback_group=MutuallyExclusiveCallbackGroup())
        self._warm_up()
        if self.params["publish_model"]:
            self.pub_model.publish(model_to_msg(self.model, self.get_clock().now().to_msg()))
        self.get_logger().info("loop ready: stage %s, model v%d, feed-forward %s%s"
                               % (self.stage_params.name, self.model["model_version"],
                                  self.params["feedforward_source"], ", real time" if self.params["realtime"] else ""))

    def _warm_up(self):
        """Load the compiled kernels now, not in the first experiment (which then runs at full speed)."""
        r, uff = warm_up(self.model)
        cfg = controller_config(self.model, "composite")
        for mode in (MODE_CLOSED, MODE_OPEN):
            ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(self.stage_params), self.guard).run(r, uff, mode)

    # ---- inputs ------------------------------------------------------------------------------
    def check_limits(self, model):
        """The model, if its command range lies within the amplifier input range; else ValueError."""
        lim, (lo, hi) = model["limits"], self.stage_params.dac_range_v
        if lim["u_min_v"] < lo or lim["u_max_v"] > hi:
            raise ValueError("model v%d commands [%g, %g] V, beyond the amplifier input range [%g, %g] V of stage %s"
                             % (model["model_version"], lim["u_min_v"], lim["u_max_v"], lo, hi,
                                self.stage_params.name))
        return model

    def _on_model(self, msg):
        try:
            m = self.check_limits(msg_to_model(msg))
        except ValueError as exc:
            self.get_logger().error("rejected model message: %s" % exc)
            return
        if m["model_version"] != self.model["model_version"] or m != self.model:
            self.pending_model = m
            self.get_logger().info("model v%d received; applies from the next experiment" % m["model_version"])

    def _on_ff(self, msg):
        with self._ff_cv:
            buf = self._ff.setdefault(msg.experiment_id, {})
            buf[int(msg.first_sample)] = (as_numpy(msg.reference_um).copy(), as_numpy(msg.u_ff_v).copy(),
                                          int(msg.model_version))
            self._ff_cv.notify_all()

    def _on_servo(self, req, res):
        if req.enable and self.fault_reason:
            res.success, res.servo_on = False, self.servo_on
            res.message = "fault latched (%s): call /piezo/reset first" % self.fault_reason
            return res
        self.servo_on = bool(req.enable)
        res.success, res.servo_on = True, self.servo_on
        res.message = "servo %s" % ("on (bumpless from the next experiment)" if self.servo_on else "off")
        return res

    def _on_reset(self, req, res):
        if self.busy.locked():
            res.success, res.message = False, "an experiment is running: reset refused"
        else:
            cleared = self.fault_reason
            self.fault_reason = ""
            res.success, res.message = True, "loop reset: stage at rest, filters and integrator zero" + (
                "; fault cleared (%s); servo stays off until /piezo/set_servo" % cleared if cleared else "")
        return res

    def latch_fault(self, reason):
        """Servo off and the fault latched: digital piezo controllers never switch back on by themselves."""
        self.fault_reason = reason
        self.servo_on = False
        self.get_logger().error("FAULT: %s; servo off, output at %g V; /piezo/reset clears it"
                                % (reason, self.guard.safe_voltage_v))

    def _on_goal(self, goal):
        return GoalResponse.REJECT if self.busy.locked() or self.worker.stopping.is_set() else GoalResponse.ACCEPT

    # ---- the experiment ----------------------------------------------------------------------
    def make_spec(self, goal):
        """(spec dict, signal) of a goal; raises ValueError saying what is wrong."""
        fs = self.stage_params.sample_rate_hz
        spec = {"experiment_id": goal.experiment_id or "exp-%d-%d" % (int(time.time()), next(self._counter)),
                "controller": goal.controller, "reference_json": goal.reference_json,
                "samples": as_numpy(goal.samples), "sample_period_s": 1.0 / fs,
                "block_size": int(self.params["block_size"]), "bag_path": goal.bag_path,
                "model_version": int(self.model["model_version"])}
        if not np.all(np.isfinite(spec["samples"])):
            raise ValueError("goal samples hold non-finite values")
        sig = signal_from_spec(dict(spec))
        spec["total_samples"] = sig.n_samples
        pos = sig.evaluate(0, sig.n_samples)[0]
        lo, hi = self.guard.soft_min_um, self.guard.soft_max_um
        if pos.size and (pos.min() < lo or pos.max() > hi):
            raise ValueError("reference spans [%.4g, %.4g] um, beyond the position soft limits [%.4g, %.4g] um"
                             % (pos.min(), pos.max(), lo, hi))
        if not np.isfinite(goal.settle_s) or goal.settle_s < 0:
            raise ValueError("settle_s must be finite and >= 0, got %r" % goal.settle_s)
        spec["settle_samples"] = int(round(goal.settle_s * fs))
        if spec["settle_samples"] >= sig.n_samples:
            raise ValueError("settle_s %.3g s leaves no samples of a %.3g s experiment"
                             % (goal.settle_s, sig.n_samples / fs))
        return spec, sig

    def _ff_block(self, exp_id, first, n, deadline, realtime, model_version):
        lost = None
        with self._ff_cv:
            while True:
                blk = self._ff.get(exp_id, {}).pop(first, None)
                if blk is not None:
                    if blk[0].size != n:
                        raise ValueError("feed-forward block at %d has %d samples, expected %d"
                                         % (first, blk[0].size, n))
                    if blk[2] != model_version:
                        raise ValueError("feed-forward block at %d comes from model v%d, the experiment runs model "
                                         "v%d" % (first, blk[2], model_version))
                    return blk[0], blk[1], 0
                self.worker.check()
                if self.sub_ff.get_publisher_count() == 0:
                    lost = lost or time.monotonic()
                    if time.monotonic() - lost > 0.5:
                        raise RuntimeError("feed-forward publisher gone (no /piezo/feedforward publisher for 0.5 s) "
                                           "at sample %d" % first)
                else:
                    lost = None
                left = deadline - time.monotonic()
                if left <= 0:
                    if realtime:
                        return None, np.zeros(n), FLAG_FF_UNDERRUN
                    raise TimeoutError("no feed-forward block for samples %d.. within %.3g s"
                                       % (first, self.params["feedforward_timeout_s"]))
                self._ff_cv.wait(min(left, 0.1))

    async def _execute(self, goal_handle):
        return await self.worker.run(self._execute_blocking, goal_handle)

    def _execute_blocking(self, goal_handle):
        with self.busy:
            try:
                return self._run(goal_handle)
            except (ValueError, TimeoutError, RuntimeError) as exc:     # StopRequested included
                self.get_logger().error("experiment aborted: %s" % exc)
                goal_handle.abort()
                return RunExperiment.Result(success=False, message=str(exc))

    def _run(self, goal_handle):
        goal = goal_handle.request
        if self.pending_model is not None:
            self.model, self.pending_model = self.pending_model, None
        spec, signal = self.make_spec(goal)
        cfg = controller_config(self.model, spec["controller"])
        if self.fault_reason:
            raise ValueError("fault latched (%s): call /piezo/reset, then /piezo/set_servo" % self.fault_reason)
        if cfg.feedback and not self.servo_on:
            raise ValueError("servo is off: controller %r needs feedback" % spec["controller"])
        loop = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(self.stage_params), self.guard)
        mode = MODE_CLOSED if cfg.feedback else MODE_OPEN
        exp_id, total, bs = spec["experiment_id"], spec["total_samples"], spec["block_size"]
        fs = self.stage_params.sample_rate_hz
        topic = self.params["feedforward_source"] == "topic"
        realtime = bool(self.params["realtime"])
        local = None if topic else ExperimentFeedForward(spec, self.model)
        if self.bridge is not None:
            return self._run_bridge(goal_handle, spec, cfg, mode, local)
        need = self.params["min_telemetry_subscribers"]
        end = time.monotonic() + self.params["subscriber_timeout_s"]
        while self.pub_tel.get_subscription_count() < need:
            self.worker.check()
            if time.monotonic() > end:
                raise TimeoutError("only %d of %d telemetry subscribers matched after %.3g s"
                                   % (self.pub_tel.get_subscription_count(), need, self.params["subscriber_timeout_s"]))
            time.sleep(0.01)
        self.pub_spec.publish(spec_msg(spec))
        error = np.empty(total)
        position = np.empty(total) if json.loads(spec["reference_json"]).get("kind") == "samples" else None
        flags_seen = 0
        t0 = time.monotonic()
        timeout = self.params["feedforward_timeout_s"]
        stop = None          # why the experiment ends early: the output first ramps to the safe voltage
        canceled = False
        seq, first = 0, 0
        r_hold = 0.0
        ramped = False
        starved = None       # first sample of a run of feed-forward underruns (real-time mode)
        while first < total or (loop.fault and not ramped):
            n = min(bs, total - first) if first < total else bs       # past the end only to finish a ramp
            if stop is None and goal_handle.is_cancel_requested:
                stop, canceled = "canceled at sample %d" % first, True
            elif stop is None and self.worker.stopping.is_set():
                stop = "loop node shutting down: experiment stopped at sample %d" % first
            extra = 0
            if stop is None and topic:
                deadline = t0 + first / fs if realtime else time.monotonic() + timeout
                try:
                    r, uff, extra = self._ff_block(exp_id, first, n, deadline, realtime, spec["model_version"])
                except (TimeoutError, RuntimeError, ValueError) as exc:   # feed-forward late, wrong or gone
                    stop = str(exc)
                else:
                    if r is None:     # underrun: the reference itself is known from the spec
                        r = signal.evaluate(first, n)[0]
                        starved = starved if starved is not None else first
                        if (first + n - starved) / fs > timeout:     # not a hiccup: its source is gone
                            stop = "no feed-forward for %.3g s (samples %d..%d underran)" % (
                                timeout, starved, first + n - 1)
                    else:
                        starved = None
            elif stop is None:
                r, uff = local.block(first, n)
            if stop is not None:
                loop.guard.trip(loop.sample_index)          # from now on: ramp to the safe voltage, then hold
                r, uff = np.full(n, r_hold), np.zeros(n)
            rec = loop.run(r, uff, mode)
            r_hold = float(r[-1])
            if realtime and time.monotonic() - (t0 + (first + n) / fs) > bs / fs:
                extra |= TelemetryBlock.FLAG_OVERRUN        # more than one block behind the wall clock
            # a fault or a stop ends the experiment once the output is at the safe voltage
            ramped = loop.fault != 0 and not (int(rec.flags[-1]) & SAFE_RAMP)
            self.pub_tel.publish(telemetry_msg(rec, exp_id, seq, total, 1.0 / fs, ramped or first + n >= total,
                                               extra, self.get_clock().now().to_msg()))
            if first < total:
                m = min(n, total - first)
                error[first:first + m] = rec.error_um[:m]
                if position is not None:
                    position[first:first + m] = rec.position_um[:m]
            flags_seen |= int(np.bitwise_or.reduce(rec.flags)) | extra
            if self.params["publish_clock"]:
                c = Clock()
                c.clock.sec, c.clock.nanosec = divmod(int(round((first + n) / fs * 1e9)), 10 ** 9)
                self.pub_clock.publish(c)
            first += n
            seq += 1
            if seq % 20 == 1 or first >= total:
                fb = RunExperiment.Feedback(samples_done=min(first, total), samples_total=total,
                                            e_rms_so_far_um=float(np.sqrt(np.mean(error[:min(first, total)] ** 2))))
                goal_handle.publish_feedback(fb)
            if ramped:
                break
            if realtime:
                lag = t0 + first / fs - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        with self._ff_cv:
            self._ff.pop(exp_id, None)
        if loop.fault:
            how = "output ramped to %g V at %g V/s (%d samples recorded)" % (
                self.guard.safe_voltage_v, self.guard.safe_slew_v_per_s, first)
            if stop is None:                                   # the sensor guard: latched until reset
                self.latch_fault(loop.guard.describe())
                raise RuntimeError("%s; servo off, %s" % (self.fault_reason, how))
            if canceled:
                goal_handle.canceled()
                return RunExperiment.Result(success=False, message="%s; %s" % (stop, how))
            raise StopRequested("%s; %s" % (stop, how))
        met = compute_metrics(error, settle_samples=spec["settle_samples"])
        goal_handle.succeed()
        res = RunExperiment.Result(success=True, message="ok", n_samples=total, lost_blocks=0, flags_seen=flags_seen)
        ref = json.loads(spec["reference_json"])
        res.metrics = TrackingMetrics(experiment_id=exp_id, controller=spec["controller"],
                                      reference=str(ref.get("kind", "")), e_pv_um=met.e_pv_um, e_rms_um=met.e_rms_um,
                                      e_max_abs_um=met.e_max_abs_um, first_sample=met.first_sample,
                                      n_samples=met.n_samples, samples_received=total, lost_blocks=0, complete=True)
        res.metrics.header.stamp = self.get_clock().now().to_msg()
        if position is not None:
            res.position_um = to_array_d(position)
        return res


    def _run_bridge(self, goal_handle, spec, cfg, mode, local):
        """The experiment on a real-time target: it closes the loop; this node streams and relays."""
        from .notch import notch_sos
        from .kernel import LoopRecord
        exp_id, total, bs = spec["experiment_id"], spec["total_samples"], spec["block_size"]
        fs = self.stage_params.sample_rate_hz
        r, uff = local.block(0, total)
        self.bridge.configure(fs, notch_sos(cfg.notches, fs), cfg.pi.param_vector())
        self.pub_spec.publish(spec_msg(spec))
        error = np.empty(total)
        acc = {"u": [], "y": [], "f": [], "first": 0, "seq": 0, "flags": 0}

        def flush(final):
            if not acc["u"]:
                return
            u, y, f = (np.concatenate(acc[k]) for k in ("u", "y", "f"))
            a = acc["first"]
            rec = LoopRecord(a, r[a:a + u.size], uff[a:a + u.size], u, y, None, f)
            error[a:a + u.size] = rec.error_um
            self.pub_tel.publish(telemetry_msg(rec, exp_id, acc["seq"], total, 1.0 / fs, final,
                                               stamp=self.get_clock().now().to_msg()))
            acc.update(u=[], y=[], f=[], first=a + u.size, seq=acc["seq"] + 1, flags=acc["flags"] | int(np.bitwise_or.reduce(f)))
            goal_handle.publish_feedback(RunExperiment.Feedback(samples_done=a + u.size, samples_total=total))

        def on_samples(first, u, y, f):
            acc["u"].append(u)
            acc["y"].append(y)
            acc["f"].append(f)
            if sum(x.size for x in acc["u"]) >= bs:
                flush(first + u.size >= total)

        try:
            stats = self.bridge.run(r, uff, mode, on_samples, should_stop=self.worker.stopping.is_set)
        finally:
            flush(True)                   # what arrived is published (and recorded), whatever happened
        if stats.fault:
            self.latch_fault(stats.fault)
            raise RuntimeError("%s (%d samples recorded)" % (stats.fault, acc["first"]))
        met = compute_metrics(error, settle_samples=spec["settle_samples"])
        goal_handle.succeed()
        msg = "ok (bridge: %d telemetry frames, %d lost, %d late samples, %d dropped here, %d dropped by the target)" % (
            stats.frames_received, stats.lost_frames, stats.late_samples, stats.dropped_frames, stats.target_dropped)
        res = RunExperiment.Result(success=True, message=msg, n_samples=total, lost_blocks=stats.lost_frames,
                                   flags_seen=acc["flags"])
        res.metrics = TrackingMetrics(experiment_id=exp_id, controller=spec["controller"], e_pv_um=met.e_pv_um,
                                      e_rms_um=met.e_rms_um, e_max_abs_um=met.e_max_abs_um,
                                      first_sample=met.first_sample, n_samples=met.n_samples, samples_received=total,
                                      lost_blocks=stats.lost_frames, complete=stats.lost_frames == 0)
        self.last_bridge_stats = stats
        return res

    def close(self):
        if self.bridge is not None:
            self.bridge.close()


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([LoopNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
