"""Monitor node: tracking metrics per experiment, completeness by sequence number, diagnostics.

Subscribes ``/piezo/experiment`` and ``/piezo/telemetry``.  For each experiment it checks that
blocks arrive with consecutive ``seq`` and contiguous ``first_sample`` -- a missing block raises
an alarm at once (log ERROR + diagnostics ERROR) -- accumulates ``error_um`` after the settle
window, and on the last block publishes TrackingMetrics (e_pv, e_rms, max |e|) on
``/piezo/metrics``.  ``/diagnostics`` (1 Hz): telemetry completeness, saturation, slew
limiting, feed-forward underruns, loop overruns (real-time mode), sensor faults, following-error
and growth trips.

A sensor fault (``FLAG_SENSOR_FAULT``), a following-error trip (``FLAG_FOLLOWING_ERROR``) or a
growth trip (``FLAG_GROWING_ERROR``) is an alarm at once (ERROR); the metrics then cover the
samples before it only.  ``watch_nodes`` lists the nodes of the graph (the launcher sets it): one
that was up and is gone is an ERROR on ``piezo/graph`` naming it, within one period.
"""
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from piezo_msgs.msg import ExperimentSpec, TelemetryBlock, TrackingMetrics
from rclpy.node import Node

from piezo_core.metrics import MetricsAccumulator
from piezo_feedforward.experiment import reference_summary
from piezo_ros.common import (BLOCK_QOS, METRICS_QOS, SPEC_QOS, TOPIC_EXPERIMENT, TOPIC_METRICS, TOPIC_TELEMETRY,
                              TOPIC_DIAGNOSTICS, EarlyMessages, Param, ParameterSet, as_numpy, block_acker,
                              diagnostic_name, nodes_up)
from piezo_ros.conversions import EARLIER, LATER, SAME, run_order, run_start_ns, sample_time_ns, spec_from_msg, \
    time_msg

__all__ = ["MonitorNode", "ExperimentTally", "main"]

F = TelemetryBlock
FAULT_BITS = F.FLAG_SENSOR_FAULT | F.FLAG_FOLLOWING_ERROR | F.FLAG_GROWING_ERROR   # the loop's guard latched a fault
KEEP_EXPERIMENTS = 256          # announcements and tallies kept (the oldest go)


class ExperimentTally:
    """Completeness and metrics of one experiment's telemetry (ROS-free)."""

    def __init__(self, experiment_id, total, settle, run_start_ns=None):
        self.experiment_id = experiment_id
        self.run_start_ns = run_start_ns      # when the run's sample 0 was taken, if known
        self.total = int(total)
        self.settle = int(settle)
        self.next_seq = 0
        self.next_sample = 0
        self.received = 0
        self.lost_blocks = 0
        self.accumulator = MetricsAccumulator(self.settle)      # constant memory, whatever the length
        self.flag_counts = {F.FLAG_SATURATED: 0, F.FLAG_SLEW_LIMITED: 0, F.FLAG_FF_UNDERRUN: 0, F.FLAG_SENSOR_FAULT: 0,
                            F.FLAG_OVERRUN: 0, F.FLAG_FOLLOWING_ERROR: 0, F.FLAG_GROWING_ERROR: 0}
        self.fault_sample = None     # first sample flagged SENSOR_FAULT, FOLLOWING_ERROR or GROWING_ERROR
        self.fault_kind = ""
        self.done = False

    def add(self, seq, first, error, flags, last):
        """Returns a gap description when blocks are missing before this one, else None.  A block
        behind the ones before it (it came again, or belongs to something else) is counted as a
        gap and not measured."""
        gap = None
        behind = first < self.next_sample
        if seq != self.next_seq or first != self.next_sample:
            missing = max(seq - self.next_seq, 1)
            self.lost_blocks += missing
            gap = "expected block %d (sample %d), got block %d (sample %d)" % (self.next_seq, self.next_sample, seq,
                                                                               first)
        if behind:
            return gap
        self.next_seq = seq + 1
        self.next_sample = first + error.size
        self.received += error.size
        hit = np.flatnonzero((flags & FAULT_BITS) | ~np.isfinite(error))
        if hit.size and self.fault_sample is None:      # no metrics from a fault (or a non-finite error) on
            self.fault_sample = first + int(hit[0])
            f = flags[hit[0]]
            self.fault_kind = ("following error" if f & F.FLAG_FOLLOWING_ERROR else
                               "growing error" if f & F.FLAG_GROWING_ERROR else "sensor fault")
        lo = max(self.settle - first, 0)
        hi = error.size if self.fault_sample is None else max(min(self.fault_sample - first, error.size), 0)
        if lo < hi:
            self.accumulator.add(first + lo, error[lo:hi])
        for bit in self.flag_counts:
            self.flag_counts[bit] += int(np.count_nonzero(flags & bit))
        self.done = bool(last)
        return gap

    @property
    def complete(self):
        return self.done and self.lost_blocks == 0 and self.received == self.total

    def metrics(self):
        if self.accumulator.n == 0:
            return float("nan"), float("nan"), float("nan"), 0
        m = self.accumulator.result()
        return m.e_pv_um, m.e_rms_um, m.e_max_abs_um, m.n_samples


class MonitorNode(Node):
    def __init__(self, **kw):
        super().__init__("monitor_node", **kw)
        self.params = ParameterSet(self, {
            "diagnostics_period_s": Param(1.0, "period of /diagnostics, s", (0.05, 60.0), read_only=True),
            "watch_nodes": Param("", "comma-separated nodes of the graph to watch (one that was up and is gone is an "
                                     "ERROR); '' watches none", read_only=True),
        })
        self.watch = [n.strip() for n in self.params["watch_nodes"].split(",") if n.strip()]
        self.seen_nodes = set()
        self.gone_nodes = set()
        self.pub_metrics = self.create_publisher(TrackingMetrics, TOPIC_METRICS, METRICS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        self.create_subscription(ExperimentSpec, TOPIC_EXPERIMENT, self._on_spec, SPEC_QOS)
        self.create_subscription(TelemetryBlock, TOPIC_TELEMETRY, self._on_telemetry, BLOCK_QOS)
        self.specs = {}
        self.tallies = {}
        self.acker = block_acker(self, TOPIC_TELEMETRY)      # flow control: a simulation waits for what it processed
        self.early = EarlyMessages()   # telemetry that came before its experiment's announcement
        self.last = None
        self.alarm = None
        self.create_timer(self.params["diagnostics_period_s"], self._diagnostics)
        self.create_timer(0.5, self._unannounced)

    def _on_spec(self, msg):
        order = run_order(self._start(msg.experiment_id), msg)
        if order in (EARLIER, SAME):
            return                  # an earlier run of the id, or announced again (latched)
        if order == LATER:          # a new run of the id (a restarted loop node)
            self.specs.pop(msg.experiment_id)
            self.tallies.pop(msg.experiment_id, None)
        if msg.experiment_id not in self.specs and msg.experiment_id not in self.tallies:
            self.acker.announce(msg.experiment_id)
        self.specs[msg.experiment_id] = spec_from_msg(msg)
        while len(self.specs) > KEEP_EXPERIMENTS:          # bounded, however many experiments run
            self.specs.pop(next(iter(self.specs)))
        for m in self.early.release(msg.experiment_id):
            self._on_telemetry(m)

    def _unannounced(self, grace_s=10.0):
        """Telemetry whose announcement never came: tallied without a settle window, after a grace."""
        for exp_id in self.early.waiting_longer_than(grace_s):
            if self.specs.get(exp_id):          # the announcement of an earlier run: not this one's
                self.tallies.pop(exp_id, None)
            self.specs[exp_id] = {}
            self.get_logger().warning("experiment %s was never announced: metrics over all its samples" % exp_id)
            for m in self.early.release(exp_id):
                self._on_telemetry(m)

    def _start(self, experiment_id):
        """The start of the announced run of ``experiment_id`` (ns), or None."""
        return (self.specs.get(experiment_id) or {}).get("t0_ns")

    def _on_telemetry(self, msg):
        order = run_order(self._start(msg.experiment_id), msg)
        if order == EARLIER:
            return                                      # an earlier run of the id: over
        if (msg.experiment_id not in self.specs and msg.experiment_id not in self.tallies) or order == LATER:
            self.early.hold(msg.experiment_id, msg)     # the announcement is on another topic: any order
            return
        t = self.tallies.get(msg.experiment_id)
        if t is None:
            spec = self.specs.get(msg.experiment_id, {})
            t = self.tallies[msg.experiment_id] = ExperimentTally(msg.experiment_id, msg.total_samples,
                                                                  spec.get("settle_samples", 0), run_start_ns(msg))
            while len(self.tallies) > KEEP_EXPERIMENTS:
                self.tallies.pop(next(iter(self.tallies)))
        had_fault = t.fault_sample is not None
        gap = t.add(int(msg.seq), int(msg.first_sample), as_numpy(msg.error), as_numpy(msg.flags, np.uint32),
                    msg.last)
        if t.fault_sample is not None and not had_fault:
            self.alarm = ("experiment %s: %s at sample %d: servo off, output ramped to the safe voltage"
                          % (msg.experiment_id, t.fault_kind, t.fault_sample))
            self.get_logger().error(self.alarm)
            self._diagnostics()
        if gap:
            self.alarm = "experiment %s: telemetry block missing: %s" % (msg.experiment_id, gap)
            self.get_logger().error(self.alarm)
            self._diagnostics()
        self.last = t
        if msg.last:
            self.publish_metrics(t)
        self.acker.processed(msg.experiment_id, int(msg.seq), msg.last)

    def publish_metrics(self, t):
        pv, rms, mx, n = t.metrics()
        spec = self.specs.get(t.experiment_id, {})
        try:
            kind, freqs, amplitude = reference_summary(spec)
        except (KeyError, ValueError):          # no (valid) announcement: the blocks alone were measured
            kind, freqs, amplitude = "", [], 0.0
        m = TrackingMetrics(experiment_id=t.experiment_id, controller=spec.get("controller", ""), reference=kind,
                            frequencies_hz=freqs, amplitude_um=amplitude, e_pv_um=pv, e_rms_um=rms, e_max_abs_um=mx,
                            first_sample=t.settle, n_samples=n,
                            samples_received=t.received, lost_blocks=t.lost_blocks, complete=t.complete)
        if t.run_start_ns is not None:
            m.run_start = time_msg(t.run_start_ns)
        t0 = spec.get("t0_ns")          # the time of the experiment's end, or now
        m.header.stamp = time_msg(sample_time_ns(t0, t.total, spec["sample_period_s"])) if t0 else \
            self.get_clock().now().to_msg()
        self.pub_metrics.publish(m)
        self.get_logger().info("experiment %s: e_pv %.4f um, e_rms %.4f um over %d samples%s"
                               % (t.experiment_id, pv, rms, n, "" if t.complete else " (INCOMPLETE)"))

    def _diagnostics(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        st = DiagnosticStatus(name=diagnostic_name(self, "piezo/telemetry"), hardware_id="piezo_loop")
        t = self.last
        if self.alarm:
            st.level, st.message = DiagnosticStatus.ERROR, self.alarm
        elif t is None:
            st.level, st.message = DiagnosticStatus.OK, "no experiment yet"
        else:
            st.level = DiagnosticStatus.OK
            st.message = "%s: %d/%d samples, %d blocks lost" % (t.experiment_id, t.received, t.total, t.lost_blocks)
        if t is not None:
            st.values = [KeyValue(key="experiment_id", value=t.experiment_id),
                         KeyValue(key="samples_received", value=str(t.received)),
                         KeyValue(key="lost_blocks", value=str(t.lost_blocks)),
                         KeyValue(key="saturated_samples", value=str(t.flag_counts[F.FLAG_SATURATED])),
                         KeyValue(key="slew_limited_samples", value=str(t.flag_counts[F.FLAG_SLEW_LIMITED])),
                         KeyValue(key="ff_underrun_samples", value=str(t.flag_counts[F.FLAG_FF_UNDERRUN])),
                         KeyValue(key="sensor_fault_samples", value=str(t.flag_counts[F.FLAG_SENSOR_FAULT])),
                         KeyValue(key="following_error_samples",
                                  value=str(t.flag_counts[F.FLAG_FOLLOWING_ERROR])),
                         KeyValue(key="growing_error_samples", value=str(t.flag_counts[F.FLAG_GROWING_ERROR])),
                         KeyValue(key="loop_overrun_samples", value=str(t.flag_counts[F.FLAG_OVERRUN]))]
            if st.level == DiagnosticStatus.OK and (t.flag_counts[F.FLAG_SATURATED] or t.flag_counts[F.FLAG_FF_UNDERRUN]
                                                    or t.flag_counts[F.FLAG_OVERRUN]):
                st.level, st.message = DiagnosticStatus.WARN, st.message + " (saturation, underruns or overruns)"
        arr.status = [st, self._graph_status()]
        self.pub_diag.publish(arr)

    def _graph_status(self):
        """piezo/graph: which watched nodes are up, which were up and are gone."""
        g = DiagnosticStatus(name=diagnostic_name(self, "piezo/graph"), hardware_id="ros_graph")
        if not self.watch:
            g.level, g.message = DiagnosticStatus.OK, "no nodes watched"
            return g
        up = nodes_up(self)
        for n in self.watch:
            if n in up:
                self.seen_nodes.add(n)
                if n in self.gone_nodes:
                    self.gone_nodes.discard(n)
                    self.get_logger().warning("node %s is back" % n)
            elif n in self.seen_nodes and n not in self.gone_nodes:
                self.gone_nodes.add(n)
                self.get_logger().error("node %s is gone" % n)
        waiting = [n for n in self.watch if n not in self.seen_nodes]
        if self.gone_nodes:
            g.level, g.message = DiagnosticStatus.ERROR, "node gone: %s" % ", ".join(sorted(self.gone_nodes))
        elif waiting:
            g.level, g.message = DiagnosticStatus.WARN, "not up yet: %s" % ", ".join(waiting)
        else:
            g.level, g.message = DiagnosticStatus.OK, "all %d nodes up" % len(self.watch)
        g.values = [KeyValue(key=n, value="gone" if n in self.gone_nodes else "up" if n in up else "not seen")
                    for n in self.watch]
        return g


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([MonitorNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
