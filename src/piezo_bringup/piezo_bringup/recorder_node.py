"""Recorder node: every /piezo topic (and /diagnostics) into rosbag2 MCAP bags, with rosbags.

Subscriptions are raw: messages are written as the serialized bytes that arrived, with their
definitions stored in the bag.  ``bag_path`` records everything into one bag from start to
stop; an ExperimentSpec with a ``bag_path`` opens a bag of its own for that experiment (the
latest model and the spec are written first).  Messages are routed by their experiment_id --
callbacks of different topics arrive in any order, so one that comes before its experiment's
spec is held until the spec arrives -- and model and diagnostics go to every open bag.  A bag
closes once its last telemetry block and the monitor's metrics are in, or ``close_after_s``
after that last block -- or, if the last block never comes (its sender died), after
``idle_close_s`` without a message for it, with a warning: a bag is never left open.

The graph's topics are subscribed to in the recorder's namespace (``piezo/...``: an axis's graph in
``/x`` records ``/x/piezo/telemetry``) and written under their names in the root one
(``/piezo/telemetry``), so a bag reads the same whatever axis recorded it; ``/diagnostics`` is
global, every axis's.

Every message is logged at its own ``header.stamp`` -- for an experiment's messages that is the
time of their samples (the experiment's start + k T) -- or, without a stamp, when it arrived.  An
experiment bag also holds the decimated per-sample LoopSamples (``/piezo/samples``, every
``round(fs / sample_topic_rate_hz)``-th sample, stamped with its time), derived here from the
reliable telemetry blocks with the loop node's own function: the same messages as the live topic,
none lost.

Every ``flush_period_s`` the open bags hand what they hold to the operating system: killed
with SIGKILL, the recorder loses at most that much of the latest data; ``piezo_replay recover``
turns the bag it left into a complete one (see piezo_bringup.bags).
"""
import time
import importlib

from rclpy.node import Node

from piezo_ros.common import (BLOCK_QOS, LATCHED_QOS, METRICS_QOS, SAMPLE_TOPIC_RATE_HZ, SPEC_QOS, TOPIC_TELEMETRY,
                              EarlyMessages, Param, ParameterSet, block_acker, live_topic)
from piezo_ros.conversions import EARLIER, LATER, SAME, decimation, loop_samples_cdr, run_order, stamp_ns

from .bags import RECORDED_TOPICS, BagWriter, header_stamp_ns, piezo_typestore

__all__ = ["RecorderNode", "main"]

QOS = {"/piezo/model": LATCHED_QOS, "/piezo/experiment": SPEC_QOS, "/piezo/metrics": METRICS_QOS}


TAGGED = ("/piezo/reference", "/piezo/feedforward", "/piezo/telemetry", "/piezo/metrics", "/piezo/experiment")


class _ExperimentBag:
    def __init__(self, writer, t0_ns=0, every=0):
        self.writer = writer
        self.t0_ns, self.every = t0_ns, every       # the experiment's start; the LoopSample decimation
        self.telemetry_done = False
        self.metrics_done = False
        self.close_at = None
        self.last_write = time.monotonic()


class RecorderNode(Node):
    def __init__(self, **kw):
        super().__init__("recorder_node", **kw)
        self.params = ParameterSet(self, {
            "bag_path": Param("", "one bag for the whole run ('' = only per-experiment bags)", read_only=True),
            "close_after_s": Param(2.0, "close an experiment's bag this long after its last block, s", (0.0, 600.0)),
            "idle_close_s": Param(10.0, "close a bag whose last block never came after this long without a "
                                        "message, s", (0.1, 3600.0)),
            "max_early_messages": Param(20000, "messages held per experiment until its spec arrives",
                                        (0, 10 ** 7), read_only=True),
            "flush_period_s": Param(0.5, "open bags are flushed this often: a crash loses at most this much, s",
                                    (0.05, 60.0), read_only=True),
            "sample_topic_rate_hz": Param(SAMPLE_TOPIC_RATE_HZ, "rate of the LoopSamples written into experiment "
                                                                "bags, Hz (as the loop node's; 0: none)", (0.0, 1e6)),
        })
        self.ts = piezo_typestore()
        self.started_ns = self.get_clock().now().nanoseconds     # the clock the loop stamps its runs by
        self.run_bag = BagWriter(self.params["bag_path"], self.ts) if self.params["bag_path"] else None
        self.bags = {}          # experiment_id -> _ExperimentBag
        self.early = EarlyMessages(self.params["max_early_messages"])   # (topic, t, data) before the spec
        self.unrecorded = {}     # experiments announced without a bag_path, or whose bag is closed (the newest):
        #                          experiment id -> the start of its run, ns
        self.latest_model = None
        self.acker = block_acker(self, TOPIC_TELEMETRY)      # flow control: a simulation waits for what was recorded
        for topic, ty in RECORDED_TOPICS.items():
            pkg, _, name = ty.split("/")
            cls = getattr(importlib.import_module(pkg + ".msg"), name)
            self.create_subscription(cls, live_topic(topic), lambda data, t=topic: self._on_raw(t, data),
                                     QOS.get(topic, BLOCK_QOS if topic.startswith("/piezo/") else 10), raw=True)
        self.create_timer(0.2, self._maybe_close)
        self.create_timer(self.params["flush_period_s"], self._flush)

    @property
    def open_bags(self):
        return {k: b.writer.path for k, b in self.bags.items()}

    def _on_raw(self, topic, data):
        now = header_stamp_ns(data) or time.time_ns()        # the sample time the message carries
        if self.run_bag is not None:
            self.run_bag.write(topic, now, data)
        if topic not in TAGGED:                         # model, diagnostics: every open experiment bag
            if topic == "/piezo/model":
                self.latest_model = (now, data)
            for b in self.bags.values():
                b.writer.write(topic, now, data)
            return
        self._route(topic, now, data, self.ts.deserialize_cdr(data, RECORDED_TOPICS[topic]))

    def _run_start(self, exp_id):
        """The start of the run of ``exp_id`` this recorder knows (ns), or None."""
        bag = self.bags.get(exp_id)
        return bag.t0_ns if bag is not None else self.unrecorded.get(exp_id)

    def _route(self, topic, now, data, msg):
        exp_id = msg.experiment_id
        known = self._run_start(exp_id)
        if topic == "/piezo/experiment":
            order = run_order(known, msg)
            if order in (EARLIER, SAME):
                return                   # an earlier run of the id, or announced again (a latched spec)
            if order == LATER:
                if exp_id in self.bags:  # a new run of the id (a restarted loop node) while its bag is open
                    self.get_logger().warning("experiment %s announced again, with a later start: bag %s closed, "
                                              "a new run begins" % (exp_id, self.bags[exp_id].writer.path))
                    self._close(exp_id)
                self.unrecorded.pop(exp_id, None)
            self.acker.announce(exp_id)
            if msg.bag_path:
                self._open(exp_id, msg.bag_path, now, data, msg)
            else:
                self._unrecorded(exp_id, now)
                self.early.discard(exp_id)
            return
        order = run_order(known, msg)    # blocks and metrics (their run_start) alike
        if order == EARLIER:
            return                       # of an earlier run of the id (a latched metrics one, say): over
        if order == LATER:               # of a later run: it waits for its announcement
            self.early.hold(exp_id, (topic, now, data))
            return
        bag = self.bags.get(exp_id)
        if bag is None:
            if exp_id not in self.unrecorded:
                self.early.hold(exp_id, (topic, now, data))
            elif topic == "/piezo/telemetry":
                self.acker.processed(exp_id, int(msg.seq), msg.last)     # not recorded: nothing to wait for
            return
        self._write(exp_id, bag, topic, now, data, msg)

    def _write(self, exp_id, bag, topic, now, data, msg):
        bag.writer.write(topic, now, data)
        bag.last_write = time.monotonic()
        if topic == "/piezo/telemetry" and bag.every:
            for t, cdr in loop_samples_cdr(exp_id, bag.t0_ns, msg.sample_period_s, bag.every, msg.first_sample,
                                           msg.reference_um, msg.position_um, msg.error, msg.u_v, msg.u_ff_v,
                                           msg.flags):
                bag.writer.write("/piezo/samples", t, cdr)
        if topic == "/piezo/telemetry":
            self.acker.processed(exp_id, int(msg.seq), msg.last)
        if topic == "/piezo/telemetry" and msg.last:
            bag.telemetry_done = True
            bag.close_at = time.monotonic() + self.params["close_after_s"]
        elif topic == "/piezo/metrics":
            bag.metrics_done = True
        if bag.telemetry_done and bag.metrics_done:
            self._close(exp_id)

    def _open(self, exp_id, path, now, spec_data, spec):
        try:
            w = BagWriter(path, self.ts)
        except (OSError, FileExistsError) as exc:
            if isinstance(exc, FileExistsError) and stamp_ns(spec.header.stamp) < self.started_ns:
                # a latched announcement of a run from before this recorder, recorded then
                self.get_logger().info("experiment %s began before this recorder started and has its bag "
                                       "already: %s" % (exp_id, path))
            else:
                self.get_logger().error("experiment %s not recorded: %s" % (exp_id, exc))
            self._unrecorded(exp_id, stamp_ns(spec.header.stamp))
            return
        every = decimation(1.0 / spec.sample_period_s, self.params["sample_topic_rate_hz"])
        self.bags[exp_id] = _ExperimentBag(w, stamp_ns(spec.header.stamp), every)
        if self.latest_model is not None:
            w.write("/piezo/model", *self.latest_model)
        w.write("/piezo/experiment", now, spec_data)
        for topic, t, data in self.early.release(exp_id):
            self._route(topic, t, data, self.ts.deserialize_cdr(data, RECORDED_TOPICS[topic]))

    def _unrecorded(self, exp_id, t0_ns, keep=4096):
        self.unrecorded[exp_id] = int(t0_ns)
        while len(self.unrecorded) > keep:          # bounded, however many experiments run
            self.unrecorded.pop(next(iter(self.unrecorded)))

    def _flush(self):
        for b in self.bags.values():
            b.writer.flush()
        if self.run_bag is not None:
            self.run_bag.flush()

    def _maybe_close(self):
        now = time.monotonic()
        for exp_id in [k for k, b in self.bags.items() if b.close_at is not None and now >= b.close_at]:
            self._close(exp_id)
        idle = self.params["idle_close_s"]
        for exp_id in [k for k, b in self.bags.items() if b.close_at is None and now - b.last_write > idle]:
            self.get_logger().warning("experiment %s: no message for %.3g s and no last telemetry block: bag closed "
                                      "incomplete" % (exp_id, idle))
            self._close(exp_id)

    def _close(self, exp_id):
        bag = self.bags.pop(exp_id, None)
        if bag is not None:           # what comes after the close is not held for a bag that will not reopen
            self._unrecorded(exp_id, bag.t0_ns)
            bag.writer.close()
            self.get_logger().info("bag %s closed (%d messages)" % (bag.writer.path, bag.writer.count))

    def close(self):
        for exp_id in list(self.bags):
            self._close(exp_id)
        if self.run_bag is not None:
            self.run_bag.close()
            self.run_bag = None


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([RecorderNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
