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
        m = [m for m in tel.metrics if m.experiment_id == "live"][0]
    finally:
        tel.close()
        la.stop()
    assert m.complete and m.samples_received == 20000
    assert abs(m.e_pv_um - live.metrics.e_pv_um) <= 1e-12 and abs(m.e_rms_um - live.metrics.e_rms_um) <= 1e-12


def test_malformed_bag_replay_refuses_an_incomplete_or_foreign_one(tmp_path):
    from piezo_bringup.replay import main
    assert main(["analyse", str(tmp_path / "no_such_bag")]) == 2
