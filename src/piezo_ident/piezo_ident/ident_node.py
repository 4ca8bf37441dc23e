"""Identification node: the paper's identification through the graph (Identify action), and the
check of a model against the stage as it is now (CheckModel action).

Each excitation (the 1 Hz voltage sine; band-limited white noise through H^-1) runs as an
open-loop experiment of the loop node (RunExperiment, controller ``open_loop``, the waveform
in the goal's samples); :func:`piezo_ident.identify.identify` fits the models.  The model
is written to YAML (its records and fits beside it, ``<model>_records.npz``) and published latched on
``/piezo/model`` with the next model version;
the loop and feed-forward nodes apply it from their next experiment on, with its identification's
verdict on ``/piezo/model_check`` (:func:`piezo_ident.check.identification_verdict`: measured now,
so a loop node that requires a measured model, ``require_model_check``, closes on it).  A check
(:func:`piezo_ident.check.check_first_mode`: one open-loop noise record of the model the graph runs)
is answered and published latched on ``/piezo/model_check``; the loop node refuses, on that model,
the controllers whose loop the check found beyond its tolerance.
"""
import itertools
import os
import threading
import time

from piezo_msgs.action import CheckModel, Identify, RunExperiment
from piezo_msgs.msg import ModelCheck, PiezoModel
from rclpy.action import ActionServer, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.duration import Duration
from rclpy.node import Node

from piezo_core.model_file import save_model
from piezo_feedback.loop_analysis import describe_tolerance
from piezo_ros.client import ActionCaller
from piezo_ros.common import (ACTION_CHECK_MODEL, ACTION_EXPERIMENT, ACTION_IDENTIFY, LATCHED_QOS, TOPIC_MODEL,
                              TOPIC_MODEL_CHECK, Param, ParameterSet, as_numpy, to_array_d)
from piezo_ros.conversions import check_to_msg, model_to_msg, msg_to_model
from piezo_ros.node_main import Worker

from .check import check_first_mode, check_settings, identification_verdict
from .identify import ExperimentRunner, IdentificationSettings, identify, save_report

__all__ = ["IdentNode", "GraphRunner", "main"]


_EXPERIMENTS = itertools.count(1)       # one numbering for the process: the loop refuses an id it has run


class GraphRunner(ExperimentRunner):
    """Runs open-loop voltage waveforms as experiments of the loop node, ids ``ident-<pid>-<n>``
    numbered across every identification and check of the process."""

    def __init__(self, caller, timeout_s=600.0, bag_dir=""):
        self.caller, self.timeout, self.bag_dir = caller, timeout_s, bag_dir
        self.bags = []

    def run_voltage(self, v):
        exp_id = "ident-%d-%d" % (os.getpid(), next(_EXPERIMENTS))
        bag = os.path.join(self.bag_dir, exp_id) if self.bag_dir else ""
        goal = RunExperiment.Goal(experiment_id=exp_id, controller="open_loop", reference_json='{"kind": "samples"}',
                                  samples=to_array_d(v), settle_s=0.0, bag_path=bag)
        if bag:
            self.bags.append(bag)
        res = self.caller.call(goal, self.timeout)
        if not res.success:
            raise RuntimeError("identification experiment failed: %s" % res.message)
        y = as_numpy(res.position_um).copy()
        if y.size != len(v):
            raise RuntimeError("identification experiment returned %d samples for %d" % (y.size, len(v)))
        return y


class IdentNode(Node):
    def __init__(self, **kw):
        super().__init__("ident_node", **kw)
        self.params = ParameterSet(self, {
            "model_path": Param("identified_model.yaml", "where the identified model YAML is written",
                                validator=lambda v: None if v else "must not be empty"),
            "loop_delay_samples": Param(2, "loop delay of the hardware (DAC + amplifier + ADC), samples", (0, 32)),
            "target_phase_margin_deg": Param(45.0, "phase margin of the auto-tuned PI, deg", (5.0, 85.0)),
            "min_gain_margin_db": Param(6.0, "gain margin the auto-tuned PI keeps at least, dB", (0.0, 60.0)),
            "quiet_crossover_hz": Param(5.0, "where composite_quiet's loop (for learned references) crosses over, Hz",
                                        (0.1, 200.0)),
            "bag_dir": Param("", "record every identification experiment into a bag here ('' = do not)"),
        })
        self.cb = ReentrantCallbackGroup()
        self.pub_model = self.create_publisher(PiezoModel, TOPIC_MODEL, LATCHED_QOS)
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS, callback_group=self.cb)
        self.pub_check = self.create_publisher(ModelCheck, TOPIC_MODEL_CHECK, LATCHED_QOS)
        self.latest_version = 0
        self.latest_model = None          # the newest model on /piezo/model: the one a check checks
        self.busy = threading.Lock()      # one identification or check at a time
        self.worker = Worker(self, "identification")

        def accept(goal):
            return GoalResponse.REJECT if self.busy.locked() or self.worker.stopping.is_set() else GoalResponse.ACCEPT
        ActionServer(self, Identify, ACTION_IDENTIFY, execute_callback=self._execute, callback_group=self.cb,
                     goal_callback=accept)
        ActionServer(self, CheckModel, ACTION_CHECK_MODEL, execute_callback=self._execute_check,
                     callback_group=self.cb, goal_callback=accept)

    def _on_model(self, msg):
        try:
            m = msg_to_model(msg)
        except ValueError:
            return
        if self.latest_model is None or m["model_version"] >= self.latest_model["model_version"]:
            self.latest_model = m
        self.latest_version = max(self.latest_version, m["model_version"])

    def settings(self, goal):
        kw = dict(loop_delay_samples=self.params["loop_delay_samples"],
                  target_phase_margin_deg=self.params["target_phase_margin_deg"],
                  min_gain_margin_db=self.params["min_gain_margin_db"],
                  quiet_crossover_hz=self.params["quiet_crossover_hz"])
        for field, key in (("sine_amplitude_v", "sine_amplitude_v"), ("sine_offset_v", "sine_offset_v"),
                           ("noise_rms_um", "noise_rms_um"), ("noise_band_hz", "noise_band_hz"),
                           ("noise_duration_s", "noise_duration_s")):
            val = getattr(goal, field)
            if val:
                kw[key] = float(val)
        for field in ("sine_cycles", "swarm_size", "iterations", "seed", "nperseg"):
            val = getattr(goal, field)
            if val:
                kw[field] = int(val)
        return IdentificationSettings(**kw)

    async def _execute(self, goal_handle):
        return await self.worker.run(self._execute_blocking, goal_handle)

    def _execute_blocking(self, goal_handle):
        with self.busy:
            goal = goal_handle.request
            try:
                s = self.settings(goal)

                def progress(stage, fraction, best):
                    self.worker.check()           # shutting down: stop between steps
                    goal_handle.publish_feedback(Identify.Feedback(stage=stage, progress=float(fraction),
                                                                   best_fitness=float(best)))
                # a private client node for the loop's action, only while identifying (a second
                # executor alive at SIGINT made rclpy's teardown crash now and then)
                caller = ActionCaller(RunExperiment, ACTION_EXPERIMENT, "ident_node_client")
                started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())      # when the stage was measured
                try:
                    model, report = identify(GraphRunner(caller, bag_dir=self.params["bag_dir"]), s, progress,
                                             self.latest_version + 1, "identification by %s, started %s"
                                             % (self.get_fully_qualified_name(), started))
                finally:
                    caller.close()
                path = goal.model_path or self.params["model_path"]
                save_model(model, path)
                save_report(report, os.path.splitext(path)[0] + "_records.npz")
                stamp = self.get_clock().now().to_msg()
                msg = model_to_msg(model, stamp)
                self.pub_model.publish(msg)
                self.latest_version = model["model_version"]
                # its identification measured it: the verdict a loop requiring a measured model needs
                try:
                    verdict = identification_verdict(model)
                except ValueError as exc:           # no resonance: nothing to check, nor to give a verdict on
                    self.get_logger().warning("model v%d: no verdict (%s)" % (model["model_version"], exc))
                else:
                    self._publish_verdict(check_to_msg(verdict, model["model_version"], stamp))
            except (ValueError, RuntimeError, TimeoutError) as exc:
                self.get_logger().error("identification failed: %s" % exc)
                goal_handle.abort()
                return Identify.Result(success=False, message=str(exc))
            goal_handle.succeed()
            idn = model.get("identification", {})
            tol = idn.get("mode_shift_tolerance", {})
            self.get_logger().info("model v%d identified: fitness %.4f, f_n %.2f Hz, zeta %.4f -> %s; the first mode "
                                   "may shift %s (composite), %s (composite_tuned) before the loop goes unstable"
                                   % (model["model_version"], model["bouc_wen"]["fitness"],
                                      model["linear"]["f_n_hz"], model["linear"]["zeta"], path,
                                      describe_tolerance(tol.get("pi")), describe_tolerance(tol.get("pi_tuned"))))
            for w in idn.get("warnings", []):
                self.get_logger().warning("identification: %s" % w)
            return Identify.Result(success=True, message="ok", model=msg, model_path=os.path.abspath(path))

    async def _execute_check(self, goal_handle):
        # the check runs in the worker thread; the goal's end state and its feedback are set in the
        # executor's thread (rclpy's action server is not thread-safe)
        ok, result = await self.worker.run(self._check_blocking, goal_handle)
        (goal_handle.succeed if ok else goal_handle.abort)()
        return result

    def _check_blocking(self, goal_handle):
        def feedback(stage, progress):
            self.worker.check()                   # shutting down: stop before the record
            fb = CheckModel.Feedback(stage=stage, progress=float(progress))
            if self.executor is not None:
                self.executor.create_task(goal_handle.publish_feedback, fb)
        with self.busy:
            goal, model = goal_handle.request, self.latest_model
            try:
                if model is None:
                    raise ValueError("no model on /piezo/model to check")
                kw = check_settings(model)
                for field in ("noise_duration_s", "seed", "nperseg"):
                    if getattr(goal, field):
                        kw[field] = getattr(goal, field)
                s = IdentificationSettings(**kw)
                caller = ActionCaller(RunExperiment, ACTION_EXPERIMENT, "ident_node_client")
                try:
                    chk = check_first_mode(_Reporting(GraphRunner(caller), feedback), model, s)
                finally:
                    caller.close()
                msg = check_to_msg(chk, model["model_version"], self.get_clock().now().to_msg())
            except (ValueError, RuntimeError, TimeoutError) as exc:
                self.get_logger().error("model check failed: %s" % exc)
                return False, CheckModel.Result(success=False, message=str(exc))
            self._publish_verdict(msg)
            self.get_logger().info("model check of model v%d: first mode %.2f Hz, model %.2f Hz (%+.2f %%)"
                                   % (model["model_version"], chk["f_measured_hz"], chk["f_model_hz"],
                                      chk["shift_pct"]))
            for w in chk["warnings"]:
                self.get_logger().warning("model check: %s" % w)
            return True, CheckModel.Result(success=True, message="ok", check=msg)

    def _publish_verdict(self, msg):
        self.pub_check.publish(msg)
        # the loop node holds the verdict before the client's next goal can reach it
        if not self.pub_check.wait_for_all_acked(Duration(seconds=10.0)):
            self.get_logger().warning("model v%d's verdict: not every subscriber acknowledged it within 10 s"
                                      % msg.model_version)


class _Reporting(ExperimentRunner):
    """A runner that reports (``feedback(stage, progress)``) when the record is measured and fitted."""

    def __init__(self, runner, feedback):
        self.runner, self.feedback = runner, feedback

    def run_voltage(self, v):
        self.feedback("measuring", 0.0)
        y = self.runner.run_voltage(v)
        self.feedback("fitting", 0.9)
        return y


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([IdentNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
