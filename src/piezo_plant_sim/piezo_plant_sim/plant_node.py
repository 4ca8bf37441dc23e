"""Plant node: the simulated stage as a node of its own, stepped in lockstep over topics.

For inspecting or replacing a stage, not for speed (one DDS exchange per sample).  When an
experiment is announced (``/piezo/experiment``) the stage is reset to rest and publishes the
measurement y_0 on ``/piezo/lockstep/measurement``; each command u_k arriving on
``/piezo/lockstep/command`` is applied for one sample and answered with y_{k+1}.
Messages are one-sample TelemetryBlocks (``first_sample`` = k); a measurement carries the stage's
true position too, which the feedback node only passes on to the telemetry (for evaluation).  A measurement that gets no
command within ``resend_after_s`` is sent again (the feedback node answers a repeat with the
same command): one lost message must not stall the lockstep for good.
"""
import time

from piezo_msgs.msg import ExperimentSpec, TelemetryBlock
from rclpy.node import Node

from piezo_core.stage import SimulatedStage
from piezo_ros.common import (BLOCK_QOS, SPEC_QOS, STAGE_PARAMS, TOPIC_EXPERIMENT, TOPIC_LOCKSTEP_COMMAND,
                              TOPIC_LOCKSTEP_MEASUREMENT, Param, ParameterSet, as_numpy, stage_from_params, to_array_d)

__all__ = ["PlantNode", "main"]


class PlantNode(Node):
    def __init__(self, **kw):
        super().__init__("plant_node", **kw)
        self.params = ParameterSet(self, dict(STAGE_PARAMS, resend_after_s=Param(
            0.2, "re-send an unanswered measurement after this long, s", (0.001, 60.0))))
        self.stage = SimulatedStage(stage_from_params(self.params))
        self.pub = self.create_publisher(TelemetryBlock, TOPIC_LOCKSTEP_MEASUREMENT, BLOCK_QOS)
        self.create_subscription(ExperimentSpec, TOPIC_EXPERIMENT, self._on_spec, SPEC_QOS)
        self.create_subscription(TelemetryBlock, TOPIC_LOCKSTEP_COMMAND, self._on_command, BLOCK_QOS)
        self.experiment = None
        self.total = 0
        self.first_pending = False
        self.last_sent = None      # (time, message) of the measurement awaiting its command
        self.create_timer(0.005, self._start_when_matched)
        self.create_timer(0.05, self._resend)

    def _publish(self, y):
        m = TelemetryBlock(experiment_id=self.experiment, seq=self.stage.sample_index,
                           first_sample=self.stage.sample_index, total_samples=self.total,
                           sample_period_s=self.stage.params.dt_s)
        m.position_um = to_array_d([y])
        m.true_position_um = to_array_d([self.stage.true_position()])    # for the telemetry's evaluation only
        self.pub.publish(m)
        self.last_sent = (time.monotonic(), m)

    def _resend(self):
        if self.last_sent is not None and time.monotonic() - self.last_sent[0] > self.params["resend_after_s"]:
            self.get_logger().warning("no command for sample %d: measurement sent again" %
                                      self.last_sent[1].first_sample)
            self.pub.publish(self.last_sent[1])
            self.last_sent = (time.monotonic(), self.last_sent[1])

    def _on_spec(self, msg):
        if msg.experiment_id == self.experiment:
            return
        self.experiment, self.total = msg.experiment_id, int(msg.total_samples)
        self.stage.reset()
        self.first_pending = True
        self._start_when_matched()

    def _start_when_matched(self):
        # y_0 starts the lockstep: sent before the feedback node is matched, it would be lost
        if self.first_pending and self.pub.get_subscription_count() > 0:
            self.first_pending = False
            self._publish(self.stage.measure())

    def _on_command(self, msg):
        if msg.experiment_id == self.experiment and int(msg.first_sample) < self.stage.sample_index:
            return                 # a repeat of a command already applied
        if msg.experiment_id != self.experiment or int(msg.first_sample) != self.stage.sample_index:
            self.get_logger().error("command for %s sample %d ignored (at %s sample %d)"
                                    % (msg.experiment_id, msg.first_sample, self.experiment, self.stage.sample_index))
            return
        y = self.stage.step(float(as_numpy(msg.u_v)[0]))
        self.last_sent = None
        if self.stage.sample_index < self.total:
            self._publish(y)


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([PlantNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
