"""Learning node: iterative learning control through the graph (LearnReference action).

Each trial is a RunExperiment of the loop node with ``return_samples`` (and a bag of its own when
asked); the learned correction of the next trial is published first on
``/piezo/learned_correction`` (latched) and named by the goal's ``correction_id``, so the loop
node -- and, through the experiment's announcement, the feed-forward node -- add it to u_ff.
:class:`piezo_feedback.ilc.IterativeLearning` learns; this node maps the action to it, reports each
trial as feedback, writes the best correction to a ``.npz`` file and publishes it (latched) for
later experiments of the same reference.  The model is the one on ``/piezo/model`` (with its
measured frequency response, the convergence check's basis).
"""
import hashlib
import os
import threading
import time

import numpy as np
from piezo_msgs.action import LearnReference, RunExperiment
from piezo_msgs.msg import LearnedCorrection, PiezoModel
from rclpy.action import ActionServer, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from piezo_feedback.ilc import (FLOOR_TESTS, REGULARIZATION_BASES, IlcSettings, IterativeLearning, TrialFault,
                                TrialRecord, TrialRunner)
from piezo_feedforward.experiment import ExperimentFeedForward
from piezo_ros.client import ActionCaller
from piezo_ros.common import (ACTION_EXPERIMENT, ACTION_LEARN, CORRECTION_QOS, LATCHED_QOS, TOPIC_CORRECTION,
                              TOPIC_MODEL, Param, ParameterSet, as_numpy)
from piezo_ros.conversions import correction_to_msg, msg_to_model
from piezo_ros.node_main import Worker

__all__ = ["LearningNode", "GraphTrialRunner", "main"]


class GraphTrialRunner(TrialRunner):
    """Trials as RunExperiment goals of the loop node (``return_samples``); the correction is published
    on ``/piezo/learned_correction`` before the goal that names it.  ``ignore_model_check``: the
    trials run even a controller the latest model check found unstable."""

    UNKNOWN_RETRY_S = 5.0      # a goal may reach the loop before the correction's message does

    def __init__(self, caller, publish_correction, model, timeout_s=600.0, ignore_model_check=False):
        self.caller, self.publish, self.model, self.timeout = caller, publish_correction, model, timeout_s
        self.ignore_model_check = bool(ignore_model_check)

    def run_trial(self, request):
        c = request.correction
        if c is not None:
            self.publish(c)
        goal = RunExperiment.Goal(experiment_id=request.experiment_id, controller=request.controller,
                                  reference_json=request.reference_json, settle_s=float(request.settle_s),
                                  bag_path=request.bag_path, correction_id=c.correction_id if c else "",
                                  return_samples=True, ignore_model_check=self.ignore_model_check)
        end = time.monotonic() + self.UNKNOWN_RETRY_S
        while True:
            res = self.caller.call(goal, self.timeout)
            if res.success or "unknown learned correction" not in res.message or time.monotonic() > end:
                break
            time.sleep(0.05)
        if not res.success:
            raise (TrialFault if res.status == "fault" else RuntimeError)(
                "trial %s %s: %s" % (request.experiment_id, res.status or "failed", res.message))
        y = as_numpy(res.position_um).copy()
        spec = {"experiment_id": request.experiment_id, "controller": request.controller,
                "reference_json": request.reference_json, "samples": np.zeros(0),
                "sample_period_s": 1.0 / self.model["sample_rate_hz"], "correction_id": c.correction_id if c else ""}
        ff = ExperimentFeedForward(spec, self.model, c)       # what the loop added: the same samples
        r, uff = ff.block(0, ff.signal.n_samples)
        if y.size != r.size:
            raise RuntimeError("trial %s returned %d samples for %d" % (request.experiment_id, y.size, r.size))
        return TrialRecord(reference_um=r, position_um=y, u_ff_v=uff, u_v=None, flags=None,
                           experiment_id=request.experiment_id, message=res.message)


class LearningNode(Node):
    def __init__(self, **kw):
        super().__init__("learning_node", **kw)
        self.params = ParameterSet(self, {
            "correction_dir": Param("learned", "where learned corrections are written (.npz)",
                                    validator=lambda v: None if v else "must not be empty"),
            "trials": Param(10, "learning trials after the first, by default", (1, 1000)),
            "controller": Param("composite", "controller the trials run by default",
                                validator=lambda v: None if v else "must not be empty"),
            "margin": Param(0.2, "convergence margin demanded of the learning bandwidth", (0.0, 0.99)),
            "divergence_factor": Param(1.5, "a trial whose e_rms is this much above the lowest so far stops learning",
                                       (1.0, 100.0)),
            "saturation_patience": Param(2, "with the stage found saturated, trials without a new best before "
                                         "learning stops (0: never)", (0, 1000)),
            "learn_lead_in": Param(False, "periodic references: the lead-in learns its own error (true) or the "
                                   "steady part's under the reference's fade-in (false: robust to a stale model)"),
            "stop_at_floor": Param(1.05, "periodic references: learning ends once two trials in a row are within "
                                   "this factor of their floor (floor_test; 0: every trial runs)", (0.0, 10.0),
                                   validator=lambda v: None if v == 0.0 or v >= 1.0 else "0 (off) or a factor >= 1"),
            "regularization_basis": Param("auto", "what L's regularisation is relative to: peak (max |P_S|: learning "
                                          "fades out below the loop's crossover), plant (|P|: learns wherever the "
                                          "loop leaves 2 percent of an error), auto (plant for composite_quiet's loop)",
                                          validator=lambda v: None if v in REGULARIZATION_BASES else
                                          "one of %s" % ", ".join(REGULARIZATION_BASES)),
            "floor_test": Param("auto", "what stop_at_floor tests: e_rms (against the error that does not repeat), "
                                "repeatable (the period-averaged error against what the noise leaves in it), auto "
                                "(repeatable on the plant regularisation basis, else e_rms)",
                                validator=lambda v: None if v in FLOOR_TESTS else "one of %s" % ", ".join(FLOOR_TESTS)),
            "trial_timeout_s": Param(600.0, "longest wait for one trial, s", (1.0, 1e6)),
        })
        self.cb = ReentrantCallbackGroup()
        self.model = None
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS, callback_group=self.cb)
        self.pub = self.create_publisher(LearnedCorrection, TOPIC_CORRECTION, CORRECTION_QOS)
        self.busy = threading.Lock()
        self.count = 0
        self.token = "%x" % (time.time_ns() // 1_000_000)   # this process's: trial ids never repeat a restart's
        self.worker = Worker(self, "learning")
        ActionServer(self, LearnReference, ACTION_LEARN, execute_callback=self._execute, callback_group=self.cb,
                     goal_callback=lambda g: GoalResponse.REJECT if self.busy.locked() or self.worker.stopping.is_set()
                     else GoalResponse.ACCEPT)

    def _on_model(self, msg):
        try:
            m = msg_to_model(msg)
        except ValueError as exc:
            self.get_logger().error("rejected model message: %s" % exc)
            return
        if self.model is None or m["model_version"] >= self.model["model_version"]:
            self.model = m

    def _publish(self, correction):
        self.pub.publish(correction_to_msg(correction, self.get_clock().now().to_msg()))

    async def _execute(self, goal_handle):
        status, result = await self.worker.run(self._execute_blocking, goal_handle)
        (goal_handle.succeed if status == "succeeded" else goal_handle.abort)()
        return result

    def _execute_blocking(self, goal_handle):
        g = goal_handle.request
        with self.busy:
            self.count += 1                     # trial ids: learn<token>.<count>-<reference digest>-trial<k>
            try:
                if self.model is None:
                    raise ValueError("no model on %s yet" % TOPIC_MODEL)
                model = self.model
                s = IlcSettings(trials=int(g.trials) or self.params["trials"], gain=float(g.gain) or 1.0,
                                q_cutoff_hz=float(g.q_cutoff_hz) or None, margin=self.params["margin"],
                                divergence_factor=self.params["divergence_factor"],
                                saturation_patience=self.params["saturation_patience"],
                                learn_lead_in=self.params["learn_lead_in"],
                                stop_at_floor=self.params["stop_at_floor"],
                                regularization_basis=self.params["regularization_basis"],
                                floor_test=self.params["floor_test"])
                controller = g.controller or self.params["controller"]
                ilc = IterativeLearning(model, controller, g.reference_json, float(g.settle_s), s)
                rep = ilc.report
                self.get_logger().info("learning %s under %s: bandwidth %.4g Hz, convergence margin %.3f (%s response)"
                                       % (ilc.signal.kind, controller, rep.q_cutoff_hz, rep.margin, rep.basis))

                def progress(t):
                    self.worker.check()
                    fb = LearnReference.Feedback(trial=t.trial, e_rms_um=t.e_rms_um, e_pv_um=t.e_pv_um,
                                                 e_rms_pct=t.e_rms_pct, best_trial=ilc.best_trial,
                                                 n_clipped=t.n_clipped,
                                                 floor_um=t.floor_um, repeatable_um=t.repeatable_um,
                                                 repeatable_noise_um=t.repeatable_noise_um)
                    if self.executor is None:
                        goal_handle.publish_feedback(fb)
                    else:                   # from the executor's thread, as every other action-server call
                        self.executor.create_task(goal_handle.publish_feedback, fb)
                prefix = g.bag_prefix
                caller = ActionCaller(RunExperiment, ACTION_EXPERIMENT, "learning_node_client")
                try:
                    res = ilc.run(GraphTrialRunner(caller, self._publish, model, self.params["trial_timeout_s"],
                                                   g.ignore_model_check),
                                  progress=progress, bag_path=(lambda k: "%s_trial%02d" % (prefix, k)) if prefix
                                  else None, id_prefix="learn%s.%d-%s" % (self.token, self.count, hashlib.sha256(
                                      ilc.reference_json.encode()).hexdigest()[:8]))
                finally:
                    caller.close()
                path = ""
                if res.best is not None:
                    path = g.correction_path or os.path.join(self.params["correction_dir"],
                                                             "%s.npz" % res.best.correction_id)
                    res.best.save(path)
                    self._publish(res.best)
            except (ValueError, RuntimeError, TimeoutError) as exc:
                self.get_logger().error("learning failed: %s" % exc)
                return "aborted", LearnReference.Result(success=False, message=str(exc))
        t = res.trials
        h = res.harmonic or {}
        msg = "ok" if not res.stopped else res.stopped
        self.get_logger().info("learned: e_rms %.4g -> %.4g um (best trial %d); %s"
                               % (t[0].e_rms_um, t[res.best_trial].e_rms_um, res.best_trial, res.at_floor or msg))
        for w in res.warnings:
            self.get_logger().warning("learning: %s" % w)
        return "succeeded", LearnReference.Result(
            success=True, message=msg, correction_id=res.best.correction_id if res.best else "",
            correction_path=os.path.abspath(path) if path else "", best_trial=res.best_trial,
            trial=[x.trial for x in t], e_rms_um=[x.e_rms_um for x in t], e_pv_um=[x.e_pv_um for x in t],
            e_rms_pct=[x.e_rms_pct for x in t], floor_um=[x.floor_um for x in t],
            repeatable_um=[x.repeatable_um for x in t], repeatable_noise_um=[x.repeatable_noise_um for x in t],
            at_floor=res.at_floor,
            q_cutoff_hz=rep.q_cutoff_hz, convergence_margin=rep.margin,
            convergence_basis=rep.basis, monotonic=rep.monotonic,
            harmonic_f_hz=list(h.get("f_hz", [])), harmonic_ratio_abs=list(h.get("ratio_abs", [])),
            harmonic_ratio_deg=list(h.get("ratio_deg", [])), harmonic_backoff_f_hz=list(h.get("backoff_f_hz", [])),
            harmonic_backoff=list(h.get("backoff", [])), warnings=list(res.warnings))


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([LearningNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
