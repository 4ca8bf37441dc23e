"""Reference node: publishes an announced experiment's reference as sequenced blocks, ahead of time.

Listens to ``/piezo/experiment`` (ExperimentSpec, latched) and publishes ``/piezo/reference``
(ReferenceBlock, reliable + KEEP_ALL): position and, for smooth signals, exact velocity and
acceleration.  Signals: sine, multisine, triangle (raster scan), step, chirp, white noise, and a
recorded reference carried by the spec (``{"kind": "samples"}``, e.g. from a bag).  It runs at most
``flow_window_blocks`` ahead of the loop (the loop acknowledges the feed-forward blocks it takes,
piezo_ros.flow), so no queue on the way grows with the experiment's length.
"""
from piezo_msgs.msg import BlockAck, ExperimentSpec, ReferenceBlock
from rclpy.node import Node

from piezo_ros.common import (ACK_QOS, BLOCK_QOS, SPEC_QOS, TOPIC_BLOCK_ACK, TOPIC_EXPERIMENT, TOPIC_FEEDFORWARD,
                              TOPIC_REFERENCE, Param, ParameterSet, to_array_d)
from piezo_ros.flow import ACK_EVERY, WINDOW_BLOCKS, ConsumerWindow
from piezo_ros.conversions import EARLIER, SAME, run_order, run_start_ns, sample_time_ns, spec_from_msg, time_msg

from .experiment import reference_blocks, signal_from_spec

__all__ = ["ReferenceNode", "main"]


class ReferenceNode(Node):
    def __init__(self, **kw):
        super().__init__("reference_node", **kw)
        self.params = ParameterSet(self, {
            "blocks_per_tick": Param(50, "reference blocks published per 10 ms timer tick", (1, 100000)),
            # a deeper window than the telemetry's: the feed-forward node sits in between, and a shallow
            # one starved the loop (100 blocks: about half the throughput of 1000 here)
            "flow_window_blocks": Param(4 * WINDOW_BLOCKS, "run at most this many blocks ahead of the loop's "
                                                           "acknowledged feed-forward blocks", (ACK_EVERY, 10 ** 6),
                                        read_only=True),
            "consumer_timeout_s": Param(5.0, "a loop silent this long is not waited for, s", (0.1, 600.0),
                                        read_only=True),
        })
        self.window = ConsumerWindow(self.params["flow_window_blocks"], self.params["consumer_timeout_s"])
        self.create_subscription(BlockAck, TOPIC_BLOCK_ACK, self._on_ack, ACK_QOS)
        self.pub = self.create_publisher(ReferenceBlock, TOPIC_REFERENCE, BLOCK_QOS)
        self.create_subscription(ExperimentSpec, TOPIC_EXPERIMENT, self._on_spec, SPEC_QOS)
        self._seen = {}             # experiment id -> start of its run, ns (the newest 4096: bounded)
        self._queue = []            # generators of pending experiments
        self.create_timer(0.01, self._tick)

    def _on_spec(self, msg):
        if run_order(self._seen.get(msg.experiment_id), msg) in (EARLIER, SAME):
            return                  # an earlier run of the id, or announced again (latched)
        self._seen.pop(msg.experiment_id, None)
        self._seen[msg.experiment_id] = run_start_ns(msg)    # a new run of a known id too (a restarted loop node)
        while len(self._seen) > 4096:
            self._seen.pop(next(iter(self._seen)))
        spec = spec_from_msg(msg)
        try:
            sig = signal_from_spec(spec)
        except ValueError as exc:
            self.get_logger().error("experiment %s: bad reference: %s" % (msg.experiment_id, exc))
            return
        if sig.n_samples != spec["total_samples"]:
            self.get_logger().error("experiment %s: reference has %d samples, spec says %d"
                                    % (msg.experiment_id, sig.n_samples, spec["total_samples"]))
            return
        self._queue.append([spec, reference_blocks(sig, spec["block_size"]), None])   # [spec, blocks, next one]

    def _on_ack(self, m):
        if m.topic == TOPIC_FEEDFORWARD:
            self.window.ack(m.experiment_id, m.consumer, m.seq)

    def _tick(self):
        if self.pub.get_subscription_count() == 0:
            return                 # nobody matched yet: a block sent now would be lost
        budget = self.params["blocks_per_tick"]
        while self._queue and budget > 0:
            entry = self._queue[0]
            spec = entry[0]
            if entry[2] is None:
                entry[2] = next(entry[1])
            seq, first, pos, vel, acc, last = entry[2]
            room, gone = self.window.has_room(spec["experiment_id"], seq)
            for c in gone:
                self.get_logger().warning("experiment %s: %s acknowledged nothing for %.3g s: not waited for any more"
                                          % (spec["experiment_id"], c, self.window.timeout_s))
            if not room:
                return             # the loop is a window behind: the next tick tries again
            self.pub.publish(self.block_msg(spec, seq, first, pos, vel, acc, last))
            entry[2] = None
            budget -= 1
            if last:
                self._queue.pop(0)

    def block_msg(self, spec, seq, first, pos, vel, acc, last):
        m = ReferenceBlock()
        m.header.stamp = time_msg(sample_time_ns(spec["t0_ns"], first, spec["sample_period_s"]))   # sample time
        m.experiment_id = spec["experiment_id"]
        m.seq = seq
        m.first_sample = first
        m.total_samples = spec["total_samples"]
        m.sample_period_s = spec["sample_period_s"]
        m.position_um = to_array_d(pos)
        if vel is not None:
            m.velocity_um_s = to_array_d(vel)
            m.acceleration_um_s2 = to_array_d(acc)
        m.last = bool(last)
        return m


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([ReferenceNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
