"""Replay: re-analyse, re-run and play recorded experiments (bags read with their own definitions)."""

import pytest

from conftest import wait_for
from test_graph import Telemetry, record_experiment

pytestmark = pytest.mark.ros


def test_analyse_rerun_and_play_reproduce_the_live_experiment(ros, tmp_path):
    from piezo_bringup.launcher import Launcher
    from piezo_bringup.replay import analyse, play, rerun
    bag = tmp_path / "bags" / "live"
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        live = record_experiment(ros, la, "live", "pi_notch", bag)
        again = rerun(str(bag), controller="composite", experiment_id="rerun")
        assert again.success and again.n_samples == live.n_samples
        assert again.metrics.e_rms_um < 0.5 * live.metrics.e_rms_um     # the composite controller on the same reference
    finally:
        la.stop()
    a = analyse(str(bag), plot=str(tmp_path / "live.png"))
    assert abs(a["e_pv_um"] - live.metrics.e_pv_um) <= 1e-12 and abs(a["e_rms_um"] - live.metrics.e_rms_um) <= 1e-12
    assert (tmp_path / "live.png").stat().st_size > 1000
    # play the bag into a fresh graph: its monitor publishes the same metrics
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path / "logs2"))
    try:
        la.start("monitor_node")
        la.wait_ready(60)
        n = play(str(bag), node=ros, subscribers=2)         # the monitor and this test
        assert n == 20
        assert wait_for(lambda: any(m.experiment_id == "live" for m in tel.metrics), 30)
        # a bag recorded with an older TelemetryBlock (before true_position_um) plays as well
        old = _with_older_telemetry_definition(bag, tmp_path / "bags" / "older", tmp_path / "msg_older", "older")
        assert play(str(old), node=ros, subscribers=2) == 20
        assert wait_for(lambda: any(m.experiment_id == "older" for m in tel.metrics), 30)
        m, m_old = ([m for m in tel.metrics if m.experiment_id == e][0] for e in ("live", "older"))
    finally:
        tel.close()
        la.stop()
    for got in (m, m_old):
        assert got.complete and got.samples_received == 20000
        assert abs(got.e_pv_um - live.metrics.e_pv_um) <= 1e-12 and abs(got.e_rms_um - live.metrics.e_rms_um) <= 1e-12


def _with_older_telemetry_definition(bag, out, msg_dir_older, experiment_id):
    """A copy of ``bag``'s announcement and telemetry as an older piezo_msgs recorded them: the
    TelemetryBlock definition without ``true_position_um`` stored, the messages serialized with it."""
    import glob
    import os
    import shutil
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    from piezo_bringup.bags import BagWriter, msg_dir, piezo_typestore
    os.makedirs(msg_dir_older)
    for f in glob.glob(os.path.join(msg_dir(), "*.msg")):
        shutil.copy(f, msg_dir_older)
    path = os.path.join(msg_dir_older, "TelemetryBlock.msg")
    with open(path) as f:
        lines = f.read().splitlines(True)
    kept = [ln for ln in lines if "true_position_um" not in ln and not ln.lstrip().startswith("# evaluation")]
    assert len(kept) == len(lines) - 2
    with open(path, "w") as f:
        f.writelines(kept)
    ts = piezo_typestore(str(msg_dir_older))
    tel_type = "piezo_msgs/msg/TelemetryBlock"
    assert "true_position_um" not in ts.generate_msgdef(tel_type)[0]
    topics = {"/piezo/experiment": "piezo_msgs/msg/ExperimentSpec", "/piezo/telemetry": tel_type}
    w = BagWriter(str(out), ts, topics)
    with AnyReader([Path(bag)]) as reader:
        for conn, t, raw in reader.messages([c for c in reader.connections if c.topic in topics]):
            m = reader.deserialize(raw, conn.msgtype)
            fields = {k: getattr(m, k) for k in ts.types[conn.msgtype].__dataclass_fields__}
            fields["experiment_id"] = experiment_id
            w.write(conn.topic, t, ts.serialize_cdr(ts.types[conn.msgtype](**fields), conn.msgtype))
    w.close()
    return out


def test_malformed_bag_replay_refuses_an_incomplete_or_foreign_one(tmp_path):
    from piezo_bringup.replay import main
    assert main(["analyse", str(tmp_path / "no_such_bag")]) == 2
