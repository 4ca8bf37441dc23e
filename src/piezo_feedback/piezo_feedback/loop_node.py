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
import time

from piezo_msgs.action import RunExperiment
from piezo_msgs.msg import ExperimentSpec, FeedForwardBlock, PiezoModel, TelemetryBlock
from piezo_msgs.srv import ResetLoop, SetServo
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from piezo_ros.common import (ACTION_EXPERIMENT, BLOCK_QOS, LATCHED_QOS, SERVICE_RESET, SERVICE_SERVO, SPEC_QOS,
                              TOPIC_EXPERIMENT, TOPIC_FEEDFORWARD, TOPIC_MODEL, TOPIC_TELEMETRY, ParameterSet, as_numpy,
                              model_from_params, stage_from_params)
from piezo_ros.conversions import experiment_result_msg, model_to_msg, msg_to_model, spec_msg, telemetry_msg
from piezo_ros.node_main import Worker

from .loop_params import PARAMS, guard_from
from .runner import (BridgePlant, BufferedFeedForward, ExperimentIO, ExperimentRequest, LoopRunner, RunOptions,
                     SimulatedPlant)

__all__ = ["LoopNode", "main"]


class LoopNode(Node):
    def __init__(self, **kw):
        super().__init__("loop_node", **kw)
        self.params = ParameterSet(self, PARAMS, on_change=self._on_params, validate=self._check_params)
        stage = stage_from_params(self.params)
        if self.params["plant"] == "bridge":
            if self.params["feedforward_source"] != "inprocess":
                raise ValueError("plant: bridge streams the feed-forward computed in process (feedforward_source: "
                                 "inprocess)")
            from .bridge import BridgeClient
            plant = BridgePlant(BridgeClient(self.params["bridge_host"], self.params["bridge_port"]), stage)
        else:
            plant = SimulatedPlant(stage)
        self.runner = LoopRunner(plant, model_from_params(self.params), guard_from(self.params.values, stage))
        self.worker = Worker(self, "experiment")     # experiments block; the executor keeps serving
        self.pub_tel = self.create_publisher(TelemetryBlock, TOPIC_TELEMETRY, BLOCK_QOS)
        self.pub_spec = self.create_publisher(ExperimentSpec, TOPIC_EXPERIMENT, SPEC_QOS)
        self.pub_model = self.create_publisher(PiezoModel, TOPIC_MODEL, LATCHED_QOS)
        self.pub_clock = self.create_publisher(Clock, "/clock", 10)
        io = ReentrantCallbackGroup()
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS, callback_group=io)
        self.feedforward = None
        if self.params["feedforward_source"] == "topic":
            sub = self.create_subscription(FeedForwardBlock, TOPIC_FEEDFORWARD, self._on_ff, BLOCK_QOS,
                                           callback_group=io)
            self.feedforward = BufferedFeedForward(lambda: sub.get_publisher_count() > 0, self.worker.stopping.is_set)
        self.create_service(SetServo, SERVICE_SERVO, self._on_servo, callback_group=io)
        self.create_service(ResetLoop, SERVICE_RESET, self._on_reset, callback_group=io)
        ActionServer(self, RunExperiment, ACTION_EXPERIMENT, execute_callback=self._execute,
                     goal_callback=self._on_goal, cancel_callback=lambda g: CancelResponse.ACCEPT,
                     callback_group=MutuallyExclusiveCallbackGroup())
        self.runner.warm_up()
        if self.params["publish_model"]:
            self.pub_model.publish(model_to_msg(self.runner.model, self.get_clock().now().to_msg()))
        self.get_logger().info("loop ready: %s on stage %s, model v%d, feed-forward %s%s"
                               % (plant.kind, stage.name, self.runner.model["model_version"],
                                  self.params["feedforward_source"], ", real time" if self.params["realtime"] else ""))

    # ---- parameters, model, services -----------------------------------------------------------
    def _check_params(self, values):
        if not hasattr(self, "runner"):      # at start the constructor builds (and checks) the guard itself
            return None
        try:
            guard_from(values, self.runner.plant.stage)
        except ValueError as exc:
            return str(exc)
        return None

    def _on_params(self, names):
        if hasattr(self, "runner"):
            self.runner.set_guard(guard_from(self.params.values, self.runner.plant.stage))

    def _on_model(self, msg):
        try:
            if self.runner.offer_model(msg_to_model(msg)):
                self.get_logger().info("model v%d received; applies from the next experiment" % msg.model_version)
        except ValueError as exc:
            self.get_logger().error("rejected model message: %s" % exc)

    def _on_ff(self, msg):
        self.feedforward.put(msg.experiment_id, msg.first_sample, as_numpy(msg.reference_um).copy(),
                             as_numpy(msg.u_ff_v).copy(), msg.model_version)

    def _on_servo(self, req, res):
        res.success, res.message = self.runner.set_servo(req.enable)
        res.servo_on = self.runner.servo_on
        return res

    def _on_reset(self, req, res):
        res.success, res.message = self.runner.reset()
        return res

    def _on_goal(self, goal):
        busy = self.runner.busy.locked() or self.worker.stopping.is_set()
        return GoalResponse.REJECT if busy else GoalResponse.ACCEPT

    # ---- experiments ------------------------------------------------------------------------------
    async def _execute(self, goal_handle):
        return await self.worker.run(self._execute_blocking, goal_handle)

    def _execute_blocking(self, goal_handle):
        g = goal_handle.request
        options = RunOptions(block_size=self.params["block_size"], realtime=self.params["realtime"],
                             feedforward_timeout_s=self.params["feedforward_timeout_s"])
        req = ExperimentRequest(g.controller, g.reference_json, as_numpy(g.samples), g.settle_s, g.experiment_id,
                                g.bag_path)
        res = self.runner.run(req, _GoalIO(self, goal_handle), self.feedforward, options)
        if res.status == "fault":
            self.get_logger().error("FAULT: %s; servo off, output at %g V; /piezo/reset clears it"
                                    % (self.runner.fault_reason, self.runner.guard.safe_voltage_v))
        if not res.success:
            self.get_logger().error("experiment %s: %s" % (res.status, res.message))
        {"succeeded": goal_handle.succeed, "canceled": goal_handle.canceled}.get(res.status, goal_handle.abort)()
        return experiment_result_msg(res, self.get_clock().now().to_msg())

    def close(self):
        self.runner.plant.close()


class _GoalIO(ExperimentIO):
    """The runner's view of one goal: publishing, progress feedback, cancel and shutdown."""

    def __init__(self, node, goal_handle):
        self.node, self.goal = node, goal_handle
        self.clock = node.params["publish_clock"] and node.runner.plant.kind == "sim"

    def wait_ready(self):
        node, need = self.node, self.node.params["min_telemetry_subscribers"]
        end = time.monotonic() + node.params["subscriber_timeout_s"]
        while node.pub_tel.get_subscription_count() < need:
            node.worker.check()
            if time.monotonic() > end:
                raise TimeoutError("only %d of %d telemetry subscribers matched after %.3g s"
                                   % (node.pub_tel.get_subscription_count(), need,
                                      node.params["subscriber_timeout_s"]))
            time.sleep(0.01)

    def announce(self, spec):
        self.spec = spec
        self.node.pub_spec.publish(spec_msg(spec))

    def block(self, rec, seq, final):
        s, node = self.spec, self.node
        node.pub_tel.publish(telemetry_msg(rec, s["experiment_id"], seq, s["total_samples"], s["sample_period_s"],
                                           final, stamp=node.get_clock().now().to_msg()))
        if self.clock:
            c = Clock()
            c.clock.sec, c.clock.nanosec = divmod(int(round((rec.first_sample + len(rec)) * s["sample_period_s"]
                                                            * 1e9)), 10 ** 9)
            node.pub_clock.publish(c)

    def progress(self, done, total, e_rms):
        self.goal.publish_feedback(RunExperiment.Feedback(samples_done=done, samples_total=total,
                                                          e_rms_so_far_um=e_rms))

    def canceled(self):
        return self.goal.is_cancel_requested

    def stopping(self):
        return self.node.worker.stopping.is_set()


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([LoopNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
