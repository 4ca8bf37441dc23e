"""Feed-forward node: H^-1 . G^-1 on reference blocks -> feed-forward blocks.

For every ReferenceBlock of an announced experiment it publishes a FeedForwardBlock with the
same indices on ``/piezo/feedforward``.  The preview (look-ahead) of the feed-forward needs the
reference a few samples beyond the block; the node rebuilds the experiment's signal from its
spec (a pure function of it) and checks that it reproduces the received block exactly, so the
samples are bit-identical to the loop node's in-process feed-forward.  Controllers without
feed-forward get u_ff = 0; ``open_loop`` passes the reference through as the voltage.
A new model (``/piezo/model``) applies from the next experiment on.
"""
from piezo_msgs.msg import ExperimentSpec, FeedForwardBlock, PiezoModel, ReferenceBlock
from rclpy.node import Node

from piezo_ros.common import (BLOCK_QOS, LATCHED_QOS, MODEL_PARAMS, SPEC_QOS, TOPIC_EXPERIMENT, TOPIC_FEEDFORWARD,
                              TOPIC_MODEL, TOPIC_REFERENCE, EarlyMessages, Outbox, ParameterSet, as_numpy,
                              model_from_params, to_array_d)
from piezo_ros.conversions import EARLIER, SAME, msg_to_model, run_order, spec_from_msg

from .experiment import ExperimentFeedForward, warm_up

__all__ = ["FeedForwardNode", "main"]


class FeedForwardNode(Node):
    def __init__(self, **kw):
        super().__init__("feedforward_node", **kw)
        self.params = ParameterSet(self, MODEL_PARAMS)
        self.model = model_from_params(self.params)
        warm_up(self.model)        # compiled kernels loaded before the first experiment
        self.pub = self.create_publisher(FeedForwardBlock, TOPIC_FEEDFORWARD, BLOCK_QOS)
        self.create_subscription(PiezoModel, TOPIC_MODEL, self._on_model, LATCHED_QOS)
        self.create_subscription(ExperimentSpec, TOPIC_EXPERIMENT, self._on_spec, SPEC_QOS)
        self.create_subscription(ReferenceBlock, TOPIC_REFERENCE, self._on_reference, BLOCK_QOS)
        self.experiments = {}
        self.early = EarlyMessages()   # reference blocks that came before their experiment's spec
        self.pending_model = None
        self.outbox = Outbox(self.pub)       # blocks held until the loop's subscription is matched
        self.create_timer(0.01, self.outbox.flush)

    def _on_model(self, msg):
        try:
            m = msg_to_model(msg)
        except ValueError as exc:
            self.get_logger().error("rejected model message: %s" % exc)
            return
        newest = self.pending_model or self.model
        if m["model_version"] < newest["model_version"]:
            # several latched publishers (the loop, the ident node) reach a late joiner in any order
            self.get_logger().info("model v%d ignored: older than v%d" % (m["model_version"], newest["model_version"]))
            return
        self.pending_model = m

    def _on_spec(self, msg):
        if run_order(self._start(msg.experiment_id), msg) in (EARLIER, SAME):
            return                  # an earlier run of the id, or announced again (latched)
        self.experiments.pop(msg.experiment_id, None)     # a new run of a known id (a restarted loop node)
        if self.pending_model is not None:
            self.model, self.pending_model = self.pending_model, None
        try:
            self.experiments[msg.experiment_id] = ExperimentFeedForward(spec_from_msg(msg), self.model)
        except ValueError as exc:
            self.get_logger().error("experiment %s: %s" % (msg.experiment_id, exc))
        while len(self.experiments) > 64:
            self.experiments.pop(next(iter(self.experiments)))
        for m in self.early.release(msg.experiment_id):
            self._on_reference(m)

    def _start(self, experiment_id):
        exp = self.experiments.get(experiment_id)
        return exp.spec["t0_ns"] if exp is not None else None

    def _on_reference(self, msg):
        order = run_order(self._start(msg.experiment_id), msg)
        if order == EARLIER:
            return              # an earlier run of the id: over
        exp = self.experiments.get(msg.experiment_id) if order == SAME else None
        if exp is None:         # its announcement is still on the way (another publisher, another order)
            if not self.early.hold(msg.experiment_id, msg):
                self.get_logger().error("reference blocks of unannounced experiment %s: too many, dropped"
                                        % msg.experiment_id)
            return
        pos = as_numpy(msg.position_um)
        try:
            r, uff = exp.block(int(msg.first_sample), pos.size, pos)
        except ValueError as exc:
            self.get_logger().error("experiment %s: %s" % (msg.experiment_id, exc))
            return
        out = FeedForwardBlock()
        out.header.stamp = msg.header.stamp          # the time of its samples, as the reference block's
        out.experiment_id = msg.experiment_id
        out.seq = msg.seq
        out.first_sample = msg.first_sample
        out.total_samples = msg.total_samples
        out.sample_period_s = msg.sample_period_s
        out.model_version = exp.model_version
        out.reference_um = to_array_d(r)
        out.u_ff_v = to_array_d(uff)
        out.last = msg.last
        self.outbox.send(out)


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([FeedForwardNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
