"""Feedback node: notch + PI as a node of its own, in lockstep with a plant node over topics.

For inspecting, re-tuning or replacing the feedback stage, not for speed (one DDS exchange per
sample).  Takes reference and u_ff from ``/piezo/feedforward``, the measurement y_k from
``/piezo/lockstep/measurement``; computes u_k = limits(u_ff,k + PI(N_f(r_k - y_k))) with the
same compiled primitives as the loop kernel (so the samples equal the kernel's), sends it on
``/piezo/lockstep/command``, and publishes TelemetryBlocks of ``block_size`` samples.
The controller comes from the model (``model_file``) and the experiment's controller name;
parameter changes apply from the next experiment.  Callbacks of different topics arrive in any
order: measurements and feed-forward of an experiment whose announcement has not arrived yet are
held until it does, and commands wait until the plant's subscription is matched.  The plant
re-sends a measurement that got no answer (plant_node): a repeated measurement of a sample
already computed is answered with the same command again, never computed twice.
"""
import numpy as np
from piezo_msgs.msg import ExperimentSpec, FeedForwardBlock, TelemetryBlock
from rclpy.node import Node

from piezo_core.flags import SERVO_OFF
from piezo_ros.common import (BLOCK_QOS, MODEL_PARAMS, SPEC_QOS, TOPIC_EXPERIMENT, TOPIC_FEEDFORWARD,
                              TOPIC_LOCKSTEP_COMMAND, TOPIC_LOCKSTEP_MEASUREMENT, TOPIC_TELEMETRY, EarlyMessages,
                              Outbox, Param, ParameterSet, as_numpy, model_from_params, to_array_d)
from piezo_ros.conversions import telemetry_msg

from .controller_config import controller_config
from .kernel import LoopRecord
from .notch import NotchFilter
from .pi import PIController

__all__ = ["FeedbackNode", "main"]


class FeedbackNode(Node):
    def __init__(self, **kw):
        super().__init__("feedback_node", **kw)
        self.params = ParameterSet(self, dict(MODEL_PARAMS, **{
            "block_size": Param(1000, "samples per telemetry block", (1, 100000)),
            "v0_v": Param(0.0, "amplifier voltage of the stage at rest, V (bumpless start)", (-1000.0, 1000.0)),
        }))
        self.model = model_from_params(self.params)
        self.pub_cmd = self.create_publisher(TelemetryBlock, TOPIC_LOCKSTEP_COMMAND, BLOCK_QOS)
        self.pub_tel = self.create_publisher(TelemetryBlock, TOPIC_TELEMETRY, BLOCK_QOS)
        self.create_subscription(ExperimentSpec, TOPIC_EXPERIMENT, self._on_spec, SPEC_QOS)
        self.create_subscription(FeedForwardBlock, TOPIC_FEEDFORWARD, self._on_ff, BLOCK_QOS)
        self.create_subscription(TelemetryBlock, TOPIC_LOCKSTEP_MEASUREMENT, self._on_measurement, BLOCK_QOS)
        self.experiment = None
        self.early = EarlyMessages()   # (callback, msg) that came before their experiment's spec
        self.outbox = Outbox(self.pub_cmd)      # commands held until the plant is matched
        self.create_timer(0.005, self.outbox.flush)

    def _on_spec(self, msg):
        if msg.experiment_id == self.experiment:
            return
        cfg = controller_config(self.model, msg.controller)
        self.experiment, self.total = msg.experiment_id, int(msg.total_samples)
        self.period = msg.sample_period_s
        self.closed = cfg.feedback
        self.notch = NotchFilter(cfg.notches, cfg.pi.sample_rate_hz)
        self.pi = PIController(cfg.pi)
        self.pi.reset_bumpless(self.params["v0_v"])
        self.r = np.full(self.total, np.nan)
        self.uff = np.full(self.total, np.nan)
        self.waiting = {}
        self.sent = {}             # k -> command, kept for a plant that asks again
        self.next_k = 0
        self.acc = []
        self.seq = 0
        for cb, m in self.early.release(msg.experiment_id):
            cb(m)

    def _on_ff(self, msg):
        if msg.experiment_id != self.experiment:
            self.early.hold(msg.experiment_id, (self._on_ff, msg))
            return
        a = int(msg.first_sample)
        r = as_numpy(msg.reference_um)
        self.r[a:a + r.size] = r
        self.uff[a:a + r.size] = as_numpy(msg.u_ff_v)
        self._advance()

    def _on_measurement(self, msg):
        if msg.experiment_id != self.experiment:
            self.early.hold(msg.experiment_id, (self._on_measurement, msg))
            return
        k = int(msg.first_sample)
        if k < self.next_k:        # asked again: the command got lost on the way
            if k in self.sent:
                self.outbox.send(self.sent[k])
            return
        x = as_numpy(msg.true_position_um)         # the stage's truth, if it sends it: telemetry only
        self.waiting[k] = (float(as_numpy(msg.position_um)[0]), float(x[0]) if x.size else np.nan)
        self._advance()

    def _advance(self):
        for k in sorted(self.waiting):
            if np.isnan(self.uff[k]):
                return            # its feed-forward has not arrived yet
            y, x = self.waiting.pop(k)
            if self.closed:
                u = self.pi.step(self.notch.step(self.r[k] - y), self.uff[k])
                f = self.pi.last_flags
            else:                 # open loop: the kernel's limits on u_ff alone
                u, f = self.pi.limit_open_loop(self.uff[k])
                f |= SERVO_OFF
            cmd = TelemetryBlock(experiment_id=self.experiment, seq=k, first_sample=k, total_samples=self.total,
                                 sample_period_s=self.period)
            cmd.u_v = to_array_d([u])
            self.outbox.send(cmd)
            self.sent[k] = cmd
            self.sent.pop(k - 8, None)
            self.next_k = k + 1
            self.acc.append((k, y, u, f, x))
            if len(self.acc) >= self.params["block_size"] or k + 1 >= self.total:
                self._flush(k + 1 >= self.total)

    def _flush(self, last):
        ks, ys, us, fs, xs = (np.array(x) for x in zip(*self.acc))
        a = int(ks[0])
        rec = LoopRecord(a, self.r[a:a + ks.size], self.uff[a:a + ks.size], us, ys,
                         None if np.isnan(xs).any() else xs, fs.astype(np.uint32))
        self.pub_tel.publish(telemetry_msg(rec, self.experiment, self.seq, self.total, self.period, last,
                                           stamp=self.get_clock().now().to_msg()))
        self.seq += 1
        self.acc = []


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([FeedbackNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
