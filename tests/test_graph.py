"""The node graph over real DDS between separate processes (loopback, this session's domain)."""
import json
import os
import re
import threading

import numpy as np
import pytest

from conftest import off_loopback, unset_fields, ActionCaller, wait_for

pytestmark = pytest.mark.ros

SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 1.0,
        "ramp_s": 0.2, "fade_s": 0.1}


class Telemetry:
    def __init__(self, ros):
        from piezo_msgs.msg import ExperimentSpec, TelemetryBlock, TrackingMetrics
        from piezo_ros.common import BLOCK_QOS, METRICS_QOS, SPEC_QOS
        self.blocks, self.metrics, self.specs = [], [], []
        self.lock = threading.Lock()
        self.subs = [ros.create_subscription(TelemetryBlock, "/piezo/telemetry", self._tel, BLOCK_QOS),
                     ros.create_subscription(TrackingMetrics, "/piezo/metrics", self.metrics.append, METRICS_QOS),
                     ros.create_subscription(ExperimentSpec, "/piezo/experiment", self.specs.append, SPEC_QOS)]
        self.ros = ros

    def _tel(self, m):
        from piezo_ros.common import as_numpy
        with self.lock:
            self.blocks.append((m.experiment_id, m.seq, m.first_sample, as_numpy(m.position_um).copy(),
                                as_numpy(m.error).copy(), as_numpy(m.u_v).copy(), m.last,
                                as_numpy(m.flags, np.uint32).copy(), as_numpy(m.true_position_um).copy()))

    def of(self, exp_id):
        with self.lock:
            return [b for b in self.blocks if b[0] == exp_id]

    def close(self):
        for s in self.subs:
            self.ros.destroy_subscription(s)


def run_experiment(ros, exp_id, controller="composite", reference=SINE, settle_s=0.5, bag_path=""):
    from piezo_msgs.action import RunExperiment
    cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
    try:
        goal = RunExperiment.Goal(experiment_id=exp_id, controller=controller, reference_json=json.dumps(reference),
                                  settle_s=settle_s, bag_path=bag_path)
        return cli.call(goal, 180)
    finally:
        cli.close()


def start_loop_monitor_recorder(la, subscribers=2, loop=None, monitor=None):
    """Loop, monitor and recorder processes, up; the loop streams once ``subscribers`` telemetry
    subscribers are matched (monitor, recorder, and the test's own if it listens)."""
    la.start("loop_node", dict(loop or {}, min_telemetry_subscribers=subscribers))
    la.start("monitor_node", monitor or {})
    la.start("recorder_node")
    la.wait_ready(60)


def record_experiment(ros, la, exp_id, controller, bag):
    """Loop, monitor and recorder up; one experiment recorded into ``bag`` (closed); its result."""
    start_loop_monitor_recorder(la)
    res = run_experiment(ros, exp_id, controller, bag_path=str(bag))
    assert res.success, res.message
    assert wait_for(lambda: (bag / "metadata.yaml").exists(), 30), "bag not closed"
    return res


def collect(ros, tmp_path, graph, exp_id, **kw):
    from piezo_bringup.launcher import GRAPHS, Launcher
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / graph))
    nodes = {n: p for n, p in GRAPHS[graph].items() if n in ("loop_node", "reference_node", "feedforward_node",
                                                             "monitor_node")}
    try:
        for n, p in nodes.items():
            la.start(n, dict(p, min_telemetry_subscribers=2) if n == "loop_node" else p)   # monitor + this test
        la.wait_ready(60)
        res = run_experiment(ros, exp_id, **kw)
        assert res.success, res.message
        assert wait_for(lambda: any(b[6] for b in tel.of(exp_id)) and
                        any(m.experiment_id == exp_id for m in tel.metrics), 30), \
            "last block %s, %d blocks, metrics of %s" % (any(b[6] for b in tel.of(exp_id)), len(tel.of(exp_id)),
                                                         [m.experiment_id for m in tel.metrics])
        blocks = tel.of(exp_id)
        monitor = [m for m in tel.metrics if m.experiment_id == exp_id][0]
        # DDS stayed on loopback: UDP on 127.0.0.1 only, no shared memory (the project's profile)
        for n, p in la.procs.items():
            assert off_loopback(p.pid) == [], n
        assert off_loopback(os.getpid()) == []
    finally:
        tel.close()
        codes = la.stop()
    assert all(c == 0 for c in codes.values()), codes
    return res, blocks, monitor


def bare_kernel(reference, controller="composite"):
    from piezo_core.model_file import default_model_dict
    from piezo_core.stage import SimulatedStage, load_stage_profile
    from piezo_feedback.controller_config import controller_config
    from piezo_feedback.kernel import ClosedLoop
    from piezo_feedforward.experiment import ExperimentFeedForward
    m = default_model_dict()
    spec = {"experiment_id": "k", "controller": controller, "reference_json": json.dumps(reference),
            "samples": np.zeros(0), "sample_period_s": 1 / 20000.0}
    ff = ExperimentFeedForward(spec, m)
    r, uff = ff.block(0, ff.signal.n_samples)
    cfg = controller_config(m, controller)
    return ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(load_stage_profile("paper_stage"))).run(r, uff)


def test_multi_process_equals_single_process_equals_kernel(ros, tmp_path):
    from piezo_core.metrics import compute_metrics
    res_m, blk_m, mon_m = collect(ros, tmp_path, "multi", "acc-multi")
    res_s, blk_s, mon_s = collect(ros, tmp_path, "sim", "acc-single")
    for blocks in (blk_m, blk_s):
        assert [b[1] for b in blocks] == list(range(len(blocks)))            # no sequence gap
        assert [b[2] for b in blocks] == list(range(0, 20000, 1000))         # contiguous samples
        assert sum(b[3].size for b in blocks) == 20000                        # exactly 1 s at 20 kHz
    pos_m = np.concatenate([b[3] for b in blk_m])
    pos_s = np.concatenate([b[3] for b in blk_s])
    assert np.array_equal(pos_m, pos_s)
    rec = bare_kernel(SINE)
    assert np.array_equal(pos_s, rec.position_um)
    for blocks in (blk_m, blk_s):      # the stage's truth in the telemetry, for evaluation
        assert np.array_equal(np.concatenate([b[8] for b in blocks]), rec.true_position_um)
    ref = compute_metrics(rec.error_um, settle_samples=10000)
    for res, mon in ((res_m, mon_m), (res_s, mon_s)):
        for got in (res.metrics, mon):
            assert abs(got.e_pv_um - ref.e_pv_um) <= 1e-12 and abs(got.e_rms_um - ref.e_rms_um) <= 1e-12
        assert mon.complete and mon.lost_blocks == 0 and mon.samples_received == 20000


def test_identification_through_the_graph_feeds_the_next_experiment(ros, tmp_path):
    """Identification through the graph; the loop requires a model measured against the stage
    (require_model_check): nothing closes the loop on the paper's stated model it starts with, and the
    identified model's verdict (basis "identification", shift 0) comes with it, so its loops run."""
    from piezo_core.model_file import load_model
    from piezo_msgs.action import Identify
    from piezo_msgs.msg import ModelCheck
    from piezo_ros.common import LATCHED_QOS
    from piezo_bringup.launcher import Launcher
    tel = Telemetry(ros)
    verdicts = []
    sub = ros.create_subscription(ModelCheck, "/piezo/model_check", verdicts.append, LATCHED_QOS)
    model_path = str(tmp_path / "identified.yaml")
    bag_dir = tmp_path / "ident_bags"
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start("loop_node", {"min_telemetry_subscribers": 2, "require_model_check": True})   # the recorder, this test
        la.start("recorder_node")
        la.start("ident_node", {"model_path": model_path, "bag_dir": str(bag_dir)})
        la.wait_ready(60)
        no = run_experiment(ros, "unmeasured", "composite")
        assert no.status == "refused" and no.message.startswith(
            "model v0 has not been measured against the stage since it was applied, and this loop closes only on "
            "one that has (require_model_check)"), no.message
        fb = []
        cli = ActionCaller(Identify, "/piezo/identify", "piezo_test")
        res = cli.call(Identify.Goal(iterations=40), 600, feedback=lambda m: fb.append(m.feedback))
        cli.close()
        assert res.success, res.message
        assert fb and max(f.progress for f in fb) == pytest.approx(1.0)
        assert unset_fields([f for f in fb if f.stage == "pso"][-1]) == []
        assert unset_fields(res, {"model.header.frame_id", "model.u_min_v", "model.pi.kb", "model.pi_tuned.kb",
                                  "model.pi_quiet.kb", "model.pi_without_notch.kb",
                                  "model.header.stamp.nanosec"}) == []
        model = load_model(model_path)
        assert model["model_version"] == res.model.model_version >= 1
        assert re.fullmatch(r"identification by /ident_node, started 20\d\d-\d\d-\d\dT\d\d:\d\d:\d\dZ",
                            model["source"]), model["source"]
        assert model["bouc_wen"]["fitness"] <= 0.02
        assert model["linear"]["f_n_hz"] == pytest.approx(95.76, rel=0.01)
        assert wait_for(lambda: any(v.model_version == model["model_version"] for v in verdicts), 10)
        v, = [v for v in verdicts if v.model_version == model["model_version"]]
        assert v.basis == "identification" and v.shift_pct == 0.0 and all(v.within) and not v.warnings
        assert v.f_measured_hz == v.f_model_hz == pytest.approx(model["linear"]["f_n_hz"], rel=1e-9)
        assert sorted(v.controllers) == ["composite", "composite_quiet", "composite_tuned", "pi_notch"]
        r = run_experiment(ros, "after-ident", "composite_tuned")    # needs pi_tuned: only the new model has it
        assert r.success, r.message
        quiet = run_experiment(ros, "after-ident-quiet", "composite_quiet")     # and pi_quiet
        assert quiet.success, quiet.message
        assert wait_for(lambda: any(s.experiment_id == "after-ident" for s in tel.specs), 20), \
            [s.experiment_id for s in tel.specs]
        spec = [s for s in tel.specs if s.experiment_id == "after-ident"]
        assert spec[0].model_version == model["model_version"]
        assert r.metrics.e_rms_um < 0.05
        bags = sorted(bag_dir.iterdir(), key=lambda p: int(p.name.rsplit("-", 1)[1]))
        assert len(bags) == 7 and wait_for(lambda: all((b / "metadata.yaml").exists() for b in bags), 30)
    finally:
        ros.destroy_subscription(sub)
        tel.close()
        la.stop()
    # re-identify from the bags alone: the first 1 Hz record and the last white-noise record (the one
    # before the held-out check)
    from piezo_bringup.replay import reidentify
    again = reidentify(str(bags[0]), str(bags[-2]))
    for k in ("alpha", "beta", "gamma", "d"):
        assert again["bouc_wen"][k] == pytest.approx(load_model(model_path)["bouc_wen"][k], rel=0.15)
    assert again["bouc_wen"]["fitness"] <= 0.02
    assert again["linear"]["f_n_hz"] == pytest.approx(95.76, rel=0.01)
    assert again["linear"]["zeta"] == pytest.approx(0.0296, rel=0.15)


def test_recorder_writes_one_complete_bag_per_experiment(ros, tmp_path):
    from rosbags.highlevel import AnyReader
    from pathlib import Path
    from piezo_bringup.launcher import Launcher
    bag = tmp_path / "bags" / "exp-rec"
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        res = record_experiment(ros, la, "exp-rec", "pi_notch", bag)
    finally:
        la.stop()
    with AnyReader([Path(bag)]) as reader:         # only the definitions stored in the bag
        topics = {c.topic for c in reader.connections}
        assert {"/piezo/telemetry", "/piezo/model", "/piezo/experiment", "/piezo/metrics"} <= topics
        n, seqs, errs = 0, [], []
        for conn, _, raw in reader.messages([c for c in reader.connections if c.topic == "/piezo/telemetry"]):
            m = reader.deserialize(raw, conn.msgtype)
            n += len(m.position_um)
            seqs.append(m.seq)
            errs.append(np.asarray(m.error))
    assert n == res.n_samples == 20000 and seqs == list(range(20))
    e = np.concatenate(errs)[10000:]
    assert float(np.sqrt(np.mean(e ** 2))) == pytest.approx(res.metrics.e_rms_um, abs=1e-12)


def test_four_processes_in_lockstep_give_the_kernels_samples(ros, tmp_path):
    """Reference, feed-forward, feedback and plant nodes as four processes, one exchange per sample."""
    from piezo_bringup.launcher import Launcher
    from piezo_msgs.msg import ExperimentSpec
    from piezo_ros.common import SPEC_QOS
    from piezo_ros.conversions import spec_msg
    ref = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.1, "ramp_s": 0.03,
           "fade_s": 0.02}
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path))
    pub = ros.create_publisher(ExperimentSpec, "/piezo/experiment", SPEC_QOS)
    try:
        for n in ("reference_node", "feedforward_node", "feedback_node", "plant_node"):
            la.start(n)
        la.wait_ready(60)
        assert wait_for(lambda: ros.count_subscribers("/piezo/experiment") >= 4, 20)
        pub.publish(spec_msg({"experiment_id": "lockstep", "controller": "composite", "reference_json": json.dumps(ref),
                              "total_samples": 2000, "sample_period_s": 5e-5, "block_size": 500}))
        assert wait_for(lambda: any(b[6] for b in tel.of("lockstep")), 120), "lockstep run did not finish"
        blocks = tel.of("lockstep")
    finally:
        ros.destroy_publisher(pub)
        tel.close()
        la.stop()
    pos = np.concatenate([b[3] for b in blocks])
    u = np.concatenate([b[5] for b in blocks])
    rec = bare_kernel(ref)
    assert pos.size == 2000
    assert np.array_equal(pos, rec.position_um) and np.array_equal(u, rec.u_v)
    # the plant node's truth reaches the telemetry (for evaluation): the kernel's stage position
    truth = np.concatenate([b[8] for b in blocks])
    assert np.array_equal(truth, rec.true_position_um) and not np.array_equal(truth, pos)


def test_an_id_run_again_after_a_loop_restart_is_a_new_experiment_to_every_node(ros, tmp_path):
    """A loop node refuses an experiment id it has run; once it is restarted, the id is new to it but
    not to the nodes that stayed up, which tell the runs apart by their start (sample 0's time). The
    second run gets its reference and feed-forward blocks, the monitor measures it (and does not
    take its blocks for the first run's), and a recorder started after the first run records only
    the second run's spec, telemetry and metrics -- not the first run's latched metrics."""
    import signal
    from rosbags.highlevel import AnyReader
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import GRAPHS, Launcher
    from piezo_msgs.msg import TrackingMetrics
    from piezo_ros.common import METRICS_QOS
    from piezo_ros.conversions import run_start_ns
    metrics = []
    sub = ros.create_subscription(TrackingMetrics, "/piezo/metrics", metrics.append, METRICS_QOS)
    la = Launcher(log_dir=str(tmp_path / "logs"))
    names = ("loop_node", "reference_node", "feedforward_node", "monitor_node", "recorder_node")
    params = {n: GRAPHS["multi"][n] for n in names}
    params["loop_node"] = dict(params["loop_node"], min_telemetry_subscribers=2)        # monitor, recorder

    def restart(name):
        old = la.procs.pop(name)
        old.send_signal(signal.SIGINT)
        assert old.wait(30) == 0, name
        la.start(name, params[name])
    try:
        for n, p in params.items():
            la.start(n, p)
        la.wait_ready(60)
        first = run_experiment(ros, "same-id", bag_path=str(tmp_path / "first"))
        assert first.success, first.message
        assert wait_for(lambda: (tmp_path / "first" / "metadata.yaml").exists(), 30), "bag not closed"
        again = run_experiment(ros, "same-id")
        assert not again.success and "used before" in again.message, again.message
        restart("loop_node")
        restart("recorder_node")
        la.wait_ready(60)
        second = run_experiment(ros, "same-id", bag_path=str(tmp_path / "second"))
        assert second.success, second.message
        assert wait_for(lambda: (tmp_path / "second" / "metadata.yaml").exists(), 30), "bag not closed"
        assert wait_for(lambda: len([m for m in metrics if m.experiment_id == "same-id"]) == 2, 30), metrics
        # a recorder started while the loop stays up gets the latched announcement of the run before
        # it, whose bag exists: not an error; a new run asking for an existing bag is one
        restart("recorder_node")
        la.wait_ready(60, activate=False)                   # the loop node stayed active
        clash = run_experiment(ros, "clash", bag_path=str(tmp_path / "first"))
        assert clash.success, clash.message                              # not recorded, but run
    finally:
        ros.destroy_subscription(sub)
        codes = la.stop(check=False)
    assert all(c == 0 for c in codes.values()), codes               # the monitor too
    log = (tmp_path / "logs" / "recorder_node.log").read_text()
    assert "experiment same-id began before this recorder started and has its bag already" in log, log
    assert "experiment clash not recorded: bag %s exists; refusing to overwrite it" % (tmp_path / "first") in log, log
    assert "same-id not recorded" not in log, log
    got = [m for m in metrics if m.experiment_id == "same-id"]
    for m, res in zip(got, (first, second)):
        assert m.complete and m.lost_blocks == 0 and m.samples_received == res.n_samples
        assert m.e_rms_um == pytest.approx(res.metrics.e_rms_um, abs=1e-12)
    # the metrics say which run they measured: its start, the one the loop's result gives
    assert [run_start_ns(m) for m in got] == [run_start_ns(r.metrics) for r in (first, second)]
    assert 0 < run_start_ns(got[0]) < run_start_ns(got[1])
    with AnyReader([tmp_path / "second"]) as reader:
        specs = [t for c, t, _ in reader.messages() if c.topic == "/piezo/experiment"]
        stamps = [t for c, t, _ in reader.messages() if c.topic == "/piezo/metrics"]
        starts = [reader.deserialize(raw, c.msgtype).run_start for c, _, raw in reader.messages()
                  if c.topic == "/piezo/metrics"]
    assert len(specs) == 1 and len(stamps) == 1 and stamps[0] > specs[0], (specs, stamps)
    assert starts[0].sec * 10**9 + starts[0].nanosec == specs[0] == run_start_ns(second.metrics)
    t1, t2 = read_telemetry(tmp_path / "first"), read_telemetry(tmp_path / "second")
    assert t2["complete"] and t2["position_um"].size == second.n_samples
    assert np.array_equal(t1["reference_um"], t2["reference_um"])
