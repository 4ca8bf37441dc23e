"""Recorder node: every /piezo topic (and /diagnostics) into rosbag2 MCAP bags, with rosbags.

Subscriptions are raw: messages are written as the serialized bytes that arrived, with their
definitions stored in the bag.  ``bag_path`` records everything into one bag from start to
stop; an ExperimentSpec with a ``bag_path`` opens a bag of its own for that experiment (the
latest model and the spec are written first), which closes when the monitor's metrics for it
arrive after its last telemetry block (callbacks of different topics come in any order), or
``close_after_s`` after that last block.
"""
import time
import importlib

from rclpy.node import Node

from piezo_ros.common import BLOCK_QOS, LATCHED_QOS, SPEC_QOS, ParameterSet

from .bags import RECORDED_TOPICS, BagWriter, piezo_typestore

__all__ = ["RecorderNode", "main"]

QOS = {"/piezo/model": LATCHED_QOS, "/piezo/experiment": SPEC_QOS}


class RecorderNode(Node):
    def __init__(self, **kw):
        super().__init__("recorder_node", **kw)
        self.params = ParameterSet(self, {
            "bag_path": ("", "one bag for the whole run ('' = only per-experiment bags)", None, None),
            "close_after_s": (2.0, "close an experiment's bag this long after its last block, s", (0.0, 600.0), None),
        })
        self.ts = piezo_typestore()
        self.run_bag = BagWriter(self.params["bag_path"], self.ts) if self.params["bag_path"] else None
        self.exp_bag = None
        self.exp_id = None
        self.close_at = None
        self.telemetry_done = self.metrics_done = False
        self.latest = {}
        for topic, ty in RECORDED_TOPICS.items():
            pkg, _, name = ty.split("/")
            cls = getattr(importlib.import_module(pkg + ".msg"), name)
            self.create_subscription(cls, topic, lambda data, t=topic: self._on_raw(t, data),
                                     QOS.get(topic, BLOCK_QOS if topic.startswith("/piezo/") else 10), raw=True)
        self.create_timer(0.2, self._maybe_close)

    def _on_raw(self, topic, data):
        now = time.time_ns()
        if self.run_bag is not None:
            self.run_bag.write(topic, now, data)
        if topic in ("/piezo/model", "/piezo/experiment"):
            self.latest[topic] = (now, data)
        if topic == "/piezo/experiment":
            spec = self.ts.deserialize_cdr(data, RECORDED_TOPICS[topic])
            if spec.bag_path:
                self._open(spec.experiment_id, spec.bag_path)   # writes the latest model and this spec
                return
        if self.exp_bag is None:
            return
        self.exp_bag.write(topic, now, data)
        if topic == "/piezo/telemetry":
            t = self.ts.deserialize_cdr(data, RECORDED_TOPICS[topic])
            if t.last and t.experiment_id == self.exp_id:
                self.telemetry_done = True
                self.close_at = time.monotonic() + self.params["close_after_s"]
        elif topic == "/piezo/metrics":
            m = self.ts.deserialize_cdr(data, RECORDED_TOPICS[topic])
            if m.experiment_id == self.exp_id:
                self.metrics_done = True
        if self.telemetry_done and self.metrics_done:
            self._close()

    def _open(self, exp_id, path):
        self._close()
        try:
            self.exp_bag = BagWriter(path, self.ts)
        except (OSError, FileExistsError) as exc:
            self.get_logger().error("experiment %s not recorded: %s" % (exp_id, exc))
            return
        self.exp_id = exp_id
        self.telemetry_done = self.metrics_done = False
        for topic in ("/piezo/model", "/piezo/experiment"):
            if topic in self.latest:
                self.exp_bag.write(topic, *self.latest[topic])

    def _maybe_close(self):
        if self.close_at is not None and time.monotonic() >= self.close_at:
            self._close()

    def _close(self):
        if self.exp_bag is not None:
            self.exp_bag.close()
            self.get_logger().info("bag %s closed (%d messages)" % (self.exp_bag.path, self.exp_bag.count))
        self.exp_bag, self.exp_id, self.close_at = None, None, None

    def close(self):
        self._close()
        if self.run_bag is not None:
            self.run_bag.close()
            self.run_bag = None


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([RecorderNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
