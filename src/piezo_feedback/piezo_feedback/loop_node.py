"""Loop node: the combined executor that owns the sample clock -- a thin node over
:class:`piezo_feedback.runner.LoopRunner`.

Serves ``/piezo/run_experiment`` (RunExperiment: progress feedback, metrics in the result),
``/piezo/set_servo`` and ``/piezo/reset``; publishes every block as TelemetryBlock (reliable,
KEEP_ALL, sequence numbers), each experiment's ExperimentSpec and, in simulation, ``/clock``.
A new model on ``/piezo/model`` applies from the next experiment on.  ``plant: sim`` runs the
in-process simulated stage, ``plant: bridge`` a real-time target over UDP;
``feedforward_source: inprocess | topic`` computes the feed-forward here or takes it from the
feed-forward node (identical samples).  What happens in an experiment -- faults, ramps to the
safe voltage, underruns -- is the runner's (see its module); this node maps goals to requests
and results to answers.  Parameters that only take effect at start are read-only; the sensor
guard, safe-state and soft-limit parameters apply from the next experiment.
"""
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from piezo_msgs.action import RunExperiment
from piezo_msgs.msg import (BlockAck, ExperimentSpec, FeedForwardBlock, LearnedCorrection, LoopSample, ModelCheck,
                            PiezoModel, TelemetryBlock)
from piezo_msgs.srv import ResetLoop, SetServo
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rosgraph_msgs.msg import Clock

from piezo_ros.common import (ACK_QOS, ACTION_EXPERIMENT, BLOCK_QOS, CORRECTION_QOS, LATCHED_QOS, SAMPLE_QOS,
                              SERVICE_RESET, SERVICE_SERVO, SPEC_QOS, TOPIC_CORRECTION, TOPIC_EXPERIMENT,
                              TOPIC_FEEDFORWARD, TOPIC_MODEL, TOPIC_MODEL_CHECK, TOPIC_SAMPLES, TOPIC_BLOCK_ACK,
                              TOPIC_TELEMETRY,
                              TOPIC_DIAGNOSTICS, ParameterSet, as_numpy, model_from_params, block_acker,
                              diagnostic_name, nodes_up, stage_from_params)
from piezo_ros.conversions import experiment_result_msg, model_to_msg, msg_to_check, msg_to_correction, msg_to_model
from piezo_ros.flow import ConsumerWindow
from piezo_ros.lifecycle import guard_change_state
from piezo_ros.node_main import Worker

from .goal_io import GoalIO
from .loop_params import PARAMS, guard_from
from .runner import BridgePlant, BufferedFeedForward, ExperimentRequest, LoopRunner, RunOptions, SimulatedPlant

__all__ = ["LoopNode", "main"]


class LoopNode(LifecycleNode):
    """The loop, managed: *configure* loads the model and the stage or bridge and warms the kernel
    (nothing moves); *activate* allows experiments and commands; *deactivate* ramps a running
    experiment's output to the safe voltage, answers its goal and refuses new ones; *cleanup* and
    *shutdown* release the plant (the bridge socket)."""

    def __init__(self, **kw):
        super().__init__("loop_node", **kw)
        guard_change_state(self)
        self.params = ParameterSet(self, PARAMS, on_change=self._on_params, validate=self._check_params)
        if self.params["plant"] == "bridge" and self.params["feedforward_source"] != "inprocess":
            raise ValueError("plant: bridge streams the feed-forward computed in process (feedforward_source: "
                             "inprocess)")
        self.runner = None                           # built by configure
        self.active = False
        self.deactivating = threading.Event()
        self._model_msg = None                       # a model that came before configure
        self._published_version = -1                 # of the model last published here (publish_model)
        self._check = None                           # a model check's verdict that came before configure
        self.worker = Worker(self, "experiment")     # experiments block; the executor keeps serving
        self.pub_tel = self.create_publisher(TelemetryBlock, TOPIC_TELEMETRY, BLOCK_QOS)
        self.pub_spec = self.create_publisher(ExperimentSpec, TOPIC_EXPERIMENT, SPEC_QOS)
        self.pub_model = self.create_publisher(PiezoModel, TOPIC_MODEL, LATCHED_QOS)
        self.pub_clock = self.create_publisher(Clock, "/clock", 10)
        self.pub_samples = self.create_publisher(LoopSample, TOPIC_SAMPLES, SAMPLE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        self.monitor_seen = self.monitor_gone = False
        self.create_timer(self.params["diagnostics_period_s"], self._diagnostics)
        io = ReentrantCallbackGroup()
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS, callback_group=io)
        self.create_subscription(ModelCheck, TOPIC_MODEL_CHECK, self._on_check, LATCHED_QOS, callback_group=io)
        self.consumers = ConsumerWindow(self.params["flow_window_blocks"], self.params["consumer_timeout_s"])
        self.create_subscription(BlockAck, TOPIC_BLOCK_ACK, self._on_ack, ACK_QOS, callback_group=io)
        self._corrections = []                       # corrections that came before configure
        self.create_subscription(LearnedCorrection, TOPIC_CORRECTION, self._on_correction, CORRECTION_QOS,
                                 callback_group=io)
        self.feedforward = None
        if self.params["feedforward_source"] == "topic":
            sub = self.create_subscription(FeedForwardBlock, TOPIC_FEEDFORWARD, self._on_ff, BLOCK_QOS,
                                           callback_group=io)
            acker = block_acker(self, TOPIC_FEEDFORWARD)        # the reference node paces itself by it
            self.feedforward = BufferedFeedForward(lambda: sub.get_publisher_count() > 0, self._stop_reason,
                                                   taken=acker.processed, announced=acker.announce)
        self.create_service(SetServo, SERVICE_SERVO, self._on_servo, callback_group=io)
        self.create_service(ResetLoop, SERVICE_RESET, self._on_reset, callback_group=io)
        ActionServer(self, RunExperiment, ACTION_EXPERIMENT, execute_callback=self._execute,
                     goal_callback=self._on_goal, cancel_callback=lambda g: CancelResponse.ACCEPT,
                     callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info("loop node up (unconfigured): configure, then activate it")

    # ---- lifecycle ------------------------------------------------------------------------------
    @property
    def state(self):
        return self._state_machine.current_state[1]

    def on_configure(self, state):
        try:
            stage = stage_from_params(self.params)
            if self.params["plant"] == "bridge":
                from piezo_core import bridge_protocol as bp
                from .bridge import BridgeClient
                key_file = self.params["bridge_key_file"]
                plant = BridgePlant(BridgeClient(self.params["bridge_host"], self.params["bridge_port"],
                                                 key=bp.load_key(key_file) if key_file else None,
                                                 allow_v1=self.params["bridge_allow_v1"]), stage)
            else:
                plant = SimulatedPlant(stage)
            self.runner = LoopRunner(plant, model_from_params(self.params), guard_from(self.params.values, stage))
            self.runner.warm_up()
        except (ValueError, OSError) as exc:
            self.get_logger().error("configure failed: %s" % exc)
            self.runner = None
            return TransitionCallbackReturn.FAILURE
        if self._model_msg is not None:
            self._on_model(self._model_msg)
        if self._check is not None:
            self.runner.set_model_check(self._check)
        for c in self._corrections:
            self.runner.offer_correction(c)
        self._corrections = []
        if self.params["publish_model"]:
            self.pub_model.publish(model_to_msg(self.runner.model, self.get_clock().now().to_msg()))
            self._published_version = self.runner.model["model_version"]
        self.get_logger().info("loop configured: %s on stage %s, model v%d, feed-forward %s%s"
                               % (plant.kind, stage.name, self.runner.model["model_version"],
                                  self.params["feedforward_source"], ", real time" if self.params["realtime"] else ""))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state):
        self.deactivating.clear()
        self.active = True
        self.get_logger().info("loop active: experiments and commands allowed")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state):
        self.active = False
        self.deactivating.set()                      # a running experiment ramps to safe and answers
        end = time.monotonic() + 30.0
        while self.runner.busy.locked() and time.monotonic() < end:
            time.sleep(0.01)
        self.get_logger().info("loop inactive: output at the safe voltage, goals refused")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state):
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state):
        if self.active:
            self.on_deactivate(state)
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state):
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self):
        if self.runner is not None:
            self.runner.plant.close()
            self.runner = None

    def _on_ack(self, m):
        if m.topic == TOPIC_TELEMETRY:
            self.consumers.ack(m.experiment_id, m.consumer, m.seq)

    def _stop_reason(self):
        if self.worker.stopping.is_set():
            return "loop shutting down"
        return "loop deactivated" if self.deactivating.is_set() else None

    def _diagnostics(self):
        """piezo/loop: the lifecycle state and the monitor -- the watcher watched (a monitor that was up
        and is gone leaves nobody checking the telemetry)."""
        st = DiagnosticStatus(name=diagnostic_name(self, "piezo/loop"), hardware_id="piezo_loop")
        refused = self.runner.refused_by_model_check() if self.runner is not None else []
        unchecked = self.runner is not None and self.runner.guard.require_model_check and self.runner.model_unchecked()
        name = self.params["watch_monitor"]
        if name and name in nodes_up(self):
            if self.monitor_gone:
                self.get_logger().warning("monitor %s is back" % name)
            self.monitor_seen, self.monitor_gone = True, False
        elif name and self.monitor_seen and not self.monitor_gone:
            self.monitor_gone = True
            self.get_logger().error("monitor gone: %s (nobody checks the telemetry)" % name)
        if self.monitor_gone:
            st.level, st.message = DiagnosticStatus.ERROR, "monitor gone: %s (nobody checks the telemetry)" % name
        elif self.runner is not None and self.runner.fault_reason:
            st.level, st.message = DiagnosticStatus.ERROR, "fault latched: %s" % self.runner.fault_reason
        elif refused:
            st.level = DiagnosticStatus.WARN
            st.message = "%s; the model check refuses %s on model v%d (first mode %+.1f %%)" % (
                self.state, ", ".join(refused), self.runner.next_model()["model_version"],
                self.runner.model_check["shift_pct"])
        elif unchecked:
            st.level = DiagnosticStatus.WARN
            st.message = "%s; model v%d not measured against the stage: closed loops refused until a model check " \
                         "(require_model_check)" % (self.state, self.runner.next_model()["model_version"])
        else:
            st.level, st.message = DiagnosticStatus.OK, "%s%s" % (
                self.state, "; monitor %s %s" % (name, "up" if self.monitor_seen else "not seen yet") if name else "")
        st.values = [KeyValue(key="state", value=self.state), KeyValue(key="monitor", value=name or "none"),
                     KeyValue(key="model_version", value="none" if self.runner is None
                              else str(self.runner.next_model()["model_version"])),
                     KeyValue(key="refused_by_model_check", value=", ".join(refused) or "none"),
                     KeyValue(key="model_checked", value="no" if self.runner is None or self.runner.model_unchecked()
                              else self.runner.model_check.get("basis", "check"))]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def _inactive(self):
        """Why nothing may run now, or None."""
        return None if self.active else "loop_node is %s: activate it first (lifecycle)" % self.state

    # ---- parameters, model, services -----------------------------------------------------------
    def _check_params(self, values):
        if getattr(self, "runner", None) is None:      # unconfigured: configure builds (and checks) the guard
            return None
        try:
            guard_from(values, self.runner.plant.stage)
        except ValueError as exc:
            return str(exc)
        return None

    def _on_params(self, names):
        if getattr(self, "runner", None) is not None:
            self.runner.set_guard(guard_from(self.params.values, self.runner.plant.stage))

    def _on_model(self, msg):
        if self.runner is None:
            self._model_msg = msg               # offered once configured
            return
        try:
            if self.runner.offer_model(msg_to_model(msg)):
                self.get_logger().info("model v%d received (%s); applies from the next experiment"
                                       % (msg.model_version, msg.source or "no source given"))
                # latched here too: the model stays on the topic after its publisher (a session, a
                # shell command) has gone, so whoever joins later gets the model the loop runs
                if self.params["publish_model"] and msg.model_version > self._published_version:
                    self._published_version = msg.model_version
                    self.pub_model.publish(msg)
        except ValueError as exc:
            self.get_logger().error("rejected model message: %s" % exc)

    def _on_check(self, msg):
        try:
            chk = msg_to_check(msg)
        except ValueError as exc:
            self.get_logger().error("rejected model check: %s" % exc)
            return
        refused = [c for c, v in chk["controllers"].items() if not v["within"]]
        self.get_logger().info("%s of model v%d: first mode %+.2f %%%s" % (
            "model check" if chk["basis"] == "check" else "verdict of the identification", chk["model_version"],
            chk["shift_pct"], "; refused on it: " + ", ".join(refused) if refused else ""))
        self._check = chk
        if self.runner is not None:
            self.runner.set_model_check(chk)

    def _on_correction(self, msg):
        try:
            c = msg_to_correction(msg)
        except ValueError as exc:
            self.get_logger().error("rejected learned correction: %s" % exc)
            return
        if self.runner is None:
            self._corrections = (self._corrections + [c])[-8:]
        else:
            self.runner.offer_correction(c)

    def _on_ff(self, msg):
        self.feedforward.put(msg.experiment_id, msg.first_sample, as_numpy(msg.reference_um).copy(),
                             as_numpy(msg.u_ff_v).copy(), msg.model_version)

    def _on_servo(self, req, res):
        why = self._inactive()
        res.success, res.message = (False, why) if why else self.runner.set_servo(req.enable)
        res.servo_on = bool(self.runner and self.runner.servo_on)
        return res

    def _on_reset(self, req, res):
        why = self._inactive()
        res.success, res.message = (False, why) if why else self.runner.reset(bool(req.clear_fault))
        return res

    def _on_goal(self, goal):
        # an inactive node accepts, then aborts with the reason (a rejection could not say why)
        busy = (self.runner is not None and self.runner.busy.locked()) or self.worker.stopping.is_set()
        return GoalResponse.REJECT if busy else GoalResponse.ACCEPT

    # ---- experiments ------------------------------------------------------------------------------
    async def _execute(self, goal_handle):
        # the experiment runs in the worker thread; the goal's end state is set here, in the executor's
        # thread, like every other action-server call (rclpy's action server is not thread-safe)
        status, result = await self.worker.run(self._execute_blocking, goal_handle)
        {"succeeded": goal_handle.succeed, "canceled": goal_handle.canceled}.get(status, goal_handle.abort)()
        self.get_logger().info("goal %s answered: %s" % (goal_handle.request.experiment_id or "(no id)", status))
        return result

    def _execute_blocking(self, goal_handle):
        why = self._inactive()
        if why:
            return "refused", RunExperiment.Result(success=False, status="refused", message=why)
        g = goal_handle.request
        options = RunOptions(block_size=self.params["block_size"], realtime=self.params["realtime"],
                             feedforward_timeout_s=self.params["feedforward_timeout_s"],
                             max_experiment_s=self.params["max_experiment_s"])
        req = ExperimentRequest(g.controller, g.reference_json, as_numpy(g.samples), g.settle_s, g.experiment_id,
                                g.bag_path, g.correction_id, bool(g.return_samples), bool(g.ignore_model_check))
        io = GoalIO(self, goal_handle)
        res = self.runner.run(req, io, self.feedforward, options)
        if res.status == "fault":
            self.get_logger().error("FAULT: %s; servo off, output at %g V; /piezo/reset (clear_fault) clears it"
                                    % (self.runner.fault_reason, self.runner.guard.safe_voltage_v))
        if not res.success:
            self.get_logger().error("experiment %s: %s" % (res.status, res.message))
        return res.status, experiment_result_msg(res, self.get_clock().now().to_msg(), io.t0_ns)

    def close(self):
        self._release()


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([LoopNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
