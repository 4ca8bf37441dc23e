"""What the loop node's experiment runner tells the ROS world for one RunExperiment goal.

The runner (piezo_feedback.runner) runs the experiment; :class:`GoalIO` publishes what it hands over
-- the ExperimentSpec, every TelemetryBlock, the decimated LoopSamples, ``/clock`` in simulation --
all stamped with their samples' time (the experiment's start + k T), answers progress as action
feedback, and tells the runner when the goal is canceled or the node stops.  A simulation (not
real time) keeps within the flow-control window of its consumers (piezo_ros.flow) before each
block, so no queue grows with the experiment's length.
"""
import time

from piezo_msgs.action import RunExperiment
from rosgraph_msgs.msg import Clock

from piezo_ros.conversions import decimation, loop_sample_msgs, sample_time_ns, spec_msg, telemetry_msg, time_msg

from .runner import ExperimentIO

__all__ = ["GoalIO"]


class GoalIO(ExperimentIO):
    """The runner's view of one goal: publishing, progress feedback, cancel and shutdown."""

    def __init__(self, node, goal_handle):
        self.node, self.goal = node, goal_handle
        sim = node.runner.plant.kind == "sim"
        self.clock = node.params["publish_clock"] and sim
        self.flow = sim and not node.params["realtime"]
        self.t0_ns = None                # the time of sample 0, once announced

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
        self.t0_ns = self.node.get_clock().now().nanoseconds      # the experiment's sample 0
        self.rate = self.node.params["sample_topic_rate_hz"]
        self.every = decimation(1.0 / spec["sample_period_s"], self.rate)
        self.budget, self.budget_t = 1.0, time.monotonic()      # live LoopSamples: at most `rate` per s of wall time
        self.node.pub_spec.publish(spec_msg(spec, time_msg(self.t0_ns)))

    def block(self, rec, seq, final):
        s, node = self.spec, self.node
        if self.flow:
            for c in node.consumers.wait_room(s["experiment_id"], seq,
                                              abort=lambda: self.canceled() or self.stopping() is not None):
                node.get_logger().warning("experiment %s: consumer %s acknowledged nothing for %.3g s: not waited "
                                          "for any more" % (s["experiment_id"], c, node.consumers.timeout_s))
        stamp = time_msg(sample_time_ns(self.t0_ns, rec.first_sample, s["sample_period_s"]))
        node.pub_tel.publish(telemetry_msg(rec, s["experiment_id"], seq, s["total_samples"], s["sample_period_s"],
                                           final, stamp=stamp))
        if self.every:
            # in real time every decimated sample; a faster simulation thins the live topic to the same
            # rate of wall time (a plot cannot take more; the bags hold every one)
            now = time.monotonic()
            self.budget = min(self.budget + (now - self.budget_t) * self.rate, self.rate * 0.1 + 1.0)
            self.budget_t = now
            for m in loop_sample_msgs(s["experiment_id"], self.t0_ns, s["sample_period_s"], self.every,
                                      rec.first_sample, rec.reference_um, rec.position_um, rec.error_um, rec.u_v,
                                      rec.u_ff_v, rec.flags, limit=int(self.budget)):
                node.pub_samples.publish(m)
                self.budget -= 1.0
        if self.clock:
            node.pub_clock.publish(Clock(clock=time_msg(sample_time_ns(0, rec.first_sample + len(rec),
                                                                       s["sample_period_s"]))))

    def progress(self, done, total, e_rms):
        fb = RunExperiment.Feedback(samples_done=done, samples_total=total, e_rms_so_far_um=e_rms)
        ex = self.node.executor
        if ex is None:
            self.goal.publish_feedback(fb)
        else:                       # sent from the executor's thread, as every other action-server call
            ex.create_task(self.goal.publish_feedback, fb)

    def canceled(self):
        return self.goal.is_cancel_requested

    def stopping(self):
        return self.node._stop_reason()
