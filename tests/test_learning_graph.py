"""Iterative learning through the graph: the learning node runs trials as experiments of the loop node,
reports each as feedback, records each into a bag, hands the correction to the feed-forward path;
the in-process and topic feed-forward paths give the same samples, bit for bit."""
import json
import math
import os

import numpy as np
import pytest

pytestmark = pytest.mark.ros

REF = {"kind": "raster", "frequency_hz": 50.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.5, "ramp_s": 0.1,
       "fade_s": 0.05}


def _learn(graph, tmp_path, lines):
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.session import Session
    out = tmp_path / graph
    with Session(graph, params={"loop_node": {"stage_profile": "play_hysteresis"},
                                "learning_node": {"correction_dir": str(out / "learned")}},
                 log_dir=str(out / "logs"), progress=lines.append) as s:
        res = s.learn(REF, "composite", trials=3, settle_s=0.25, bag_prefix=str(out / "bags" / "ilc"))
        # the best correction was published: a later experiment names it and runs it again
        again = s.run(REF, "composite", settle_s=0.25, correction_id=res.correction_id, quiet=True)
        # and a scan four times as long: the correction continued periodically
        scan = s.run(dict(REF, duration_s=2.0), "composite", settle_s=0.25, correction_id=res.correction_id,
                     quiet=True)
    bags = [read_telemetry(str(out / "bags" / ("ilc_trial%02d" % k))) for k in res.trial]
    return res, bags, (again, scan)


def test_learning_through_the_graph_in_process_equals_topic_bit_for_bit(ros, tmp_path):
    from piezo_core.learned import load_correction
    lines_a, lines_b = [], []
    a, bags_a, (again_a, scan_a) = _learn("sim", tmp_path, lines_a)
    b, bags_b, (again_b, scan_b) = _learn("multi", tmp_path, lines_b)
    assert a.success and b.success, (a.message, b.message)
    assert list(a.trial) == [0, 1, 2, 3] and a.message == "ok"
    assert list(a.e_rms_um) == list(b.e_rms_um) and a.correction_id == b.correction_id != ""
    # every trial's bag is complete and readable from its own stored definitions; the two paths agree
    for ta, tb in zip(bags_a, bags_b):
        assert ta["complete"] and tb["complete"]
        for k in ("position_um", "u_ff_v", "u_v", "reference_um", "true_position_um"):
            assert np.array_equal(ta[k], tb[k]), k
        # the simulated stage's truth is in the bag too (evaluation only): the measurement is it plus
        # the sensor noise (play_hysteresis: 0.010 um rms) and the 24-bit ADC's rounding
        d = ta["position_um"] - ta["true_position_um"]
        assert abs(float(np.mean(d))) < 0.001 and 0.0095 < float(np.std(d)) < 0.0105
    # learning helped, and the feedback reported every trial
    assert a.e_rms_um[-1] < a.e_rms_um[0] / 2
    assert sum("learning trial" in ln for ln in lines_a) == 4
    # each trial's floor (the error that does not repeat), in the result and in the feedback; on this
    # stage learning does not come within the node's stop_at_floor of it in three trials
    assert len(a.floor_um) == 4 and list(a.floor_um) == list(b.floor_um) and a.at_floor == ""
    assert all(0.5 * 0.01 < f < 2 * 0.01 for f in a.floor_um), list(a.floor_um)
    assert a.e_rms_um[0] > 2 * a.floor_um[0]
    assert sum("x its floor" in ln for ln in lines_a) == 4
    # and its repeatable error beside what the floor leaves in the period average (the 12 whole
    # periods of the 50 Hz raster after 0.25 s: the floor / sqrt(12)), which stop_at_floor compares
    assert list(a.repeatable_um) == list(b.repeatable_um) and len(a.repeatable_noise_um) == 4
    assert all(x == pytest.approx(f / math.sqrt(12), rel=1e-9) for x, f in zip(a.repeatable_noise_um, a.floor_um))
    assert a.repeatable_um[0] > 5 * a.repeatable_noise_um[0] and a.repeatable_um[-1] < a.repeatable_um[0] / 2
    assert sum("x its noise" in ln for ln in lines_a) == 4
    # the feedback's best trial is the one the result keeps (ranked as learning ranks)
    fb_best = [int(ln.split("best trial ")[1].split(",")[0]) for ln in lines_a if "learning trial" in ln]
    assert fb_best[-1] == a.best_trial
    # the trials' u_ff differ by exactly the corrections (trial 0: none)
    corr = load_correction(a.correction_path)
    assert corr.correction_id == a.correction_id and corr.trial == a.best_trial
    best = bags_a[a.best_trial]
    assert np.array_equal(best["u_ff_v"], bags_a[0]["u_ff_v"] + corr.samples)
    # reused later (with the sensor noise of a new experiment): as good as the trial that learned it
    assert again_a.metrics.e_rms_um == again_b.metrics.e_rms_um
    assert again_a.metrics.e_rms_um == pytest.approx(a.e_rms_um[a.best_trial], rel=0.1)
    # the longer scan: both paths continue the correction the same way, and it holds the error
    assert "continued to 2 s" in scan_a.message and scan_a.position_um.size == 40000
    for k in ("position_um", "u_ff_v", "u_v"):
        assert np.array_equal(getattr(scan_a, k), getattr(scan_b, k)), k
    assert np.array_equal(scan_a.u_ff_v[:9000], again_a.u_ff_v[:9000])     # as learned up to the switch
    assert scan_a.metrics.e_rms_um <= 1.2 * again_a.metrics.e_rms_um
    assert 0 < a.q_cutoff_hz and a.convergence_basis in ("measured", "model")
    assert os.path.isfile(a.correction_path)
    spec = json.loads(corr.reference_json)
    assert spec["kind"] == "raster"


def test_a_stage_identified_bare_then_run_with_a_payload_uses_the_stale_model(ros, tmp_path):
    """The campaign's payload_stale entry through the graph: identification in one session on the bare
    stage, the experiments in another on the loaded one with that model applied; learning beats it."""
    from piezo_bringup.beyond import beyond_figures, beyond_markdown, learning_gain, run_beyond, true_gain
    from piezo_bringup.campaign import load_campaign_config
    cfg = load_campaign_config()
    entry = next(x for x in cfg["beyond"]["modes"]["full"]["stages"] if isinstance(x, dict))
    cfg["beyond"]["controllers"] = ["composite"]
    cfg["beyond"]["learning_controllers"] = ["composite"]
    cfg["beyond"]["modes"]["mini"] = {"stages": [entry], "references": ["sine_100hz"], "trials": 2,
                                      "identify": {"swarm_size": 20, "iterations": 25, "noise_duration_s": 4.0,
                                                   "nperseg": 16384}}
    lines = []
    res = run_beyond(str(tmp_path), cfg, "mini", say=lines.append)
    st, = res["stages"]
    assert st["name"] == entry["name"] and st["identified_in_another_state"]["runs_with"] == entry["runs_with"]
    bare = _first_mode_hz(str(tmp_path / "beyond" / entry["name"] / "stage_identified.yaml"))
    assert st["first_mode_identified"]["f_n_hz"] == pytest.approx(bare, rel=0.005)
    assert st["first_mode_truth"]["f_n_hz"] < 0.98 * bare                  # the payload moved it
    assert st["mode_shift_tolerance"]["pi"]["mass_ratio_max"] > 1.0
    chk = st["model_check"]                                                 # measured through the graph
    assert chk["shift_pct"] == pytest.approx(100 * (st["first_mode_truth"]["f_n_hz"] / bare - 1), abs=0.3)
    assert all(c["within"] for c in chk["controllers"].values()) and "detuned" in chk["warnings"][0]
    comp, = [r for r in res["beyond"] if r["controller"] == "composite"]
    ilc = [r for r in res["beyond"] if r["controller"] == "composite_ilc"]
    assert comp["status"] == "ok" and comp["e_rms_um"] > 10 * st["noise_std_um"]   # the stale model costs
    assert [r["trial"] for r in ilc] == [0, 1, 2] and ilc[-1]["e_rms_um"] < comp["e_rms_um"] / 3
    assert any("identified as stage_identified.yaml" in ln for ln in lines)
    assert any(entry["name"] in ln and "a stale model" in ln for ln in beyond_markdown(res))
    # the long scan on the best correction, continued periodically: as good as the learned trial,
    # far below composite alone on the same scan, to its last second; in the report
    scan, = res["scans"]
    assert scan["scan_s"] == cfg["beyond"]["scan_s"] == 20.0 and scan["ilc"]["status"] == "ok"
    assert "continued to 20 s" in scan["ilc"]["message"]
    assert scan["ilc"]["e_rms_um"] <= 1.2 * scan["best_trial_e_um"] < scan["composite"]["e_rms_um"] / 2.5
    assert scan["ilc"]["e_rms_last_second_um"] <= 1.2 * scan["best_trial_e_um"]
    assert any(ln.startswith("| %s | sine_100hz | composite | 1.8 s |" % entry["name"]) for ln in beyond_markdown(res))
    figs = beyond_figures(res, str(tmp_path), lambda fig, name: (fig.savefig(str(tmp_path / name)), name)[1])
    assert (tmp_path / figs["figB3"]).stat().st_size > 10000              # the loop as the mode moves
    # what learning gained against the most it could: the floor is the part that does not repeat,
    # about the sensor noise (the loop's response to it)
    reached, most = learning_gain(comp, ilc[-1])
    assert reached == pytest.approx(comp["e_rms_um"] / ilc[-1]["e_rms_um"], rel=1e-12) and most > reached
    assert 0.8 * st["noise_std_um"] < ilc[-1]["e_nonrep_um"] < 1.5 * st["noise_std_um"]
    assert (tmp_path / figs["figB4"]).stat().st_size > 10000
    # on the stage's true position (from the bags; the sensor noise not in it) the errors are smaller
    # and learning's gain larger: what the measurement's noise hides
    for r in (comp, ilc[-1]):
        assert r["e_true_rms_um"] ** 2 < r["e_rms_um"] ** 2 - (0.8 * st["noise_std_um"]) ** 2
    assert true_gain(comp, ilc[-1]) == pytest.approx(comp["e_true_rms_um"] / ilc[-1]["e_true_rms_um"], rel=1e-12)
    assert true_gain(comp, ilc[-1]) > reached
    assert (tmp_path / figs["figB5"]).stat().st_size > 10000
    assert any("the stage itself" in ln for ln in beyond_markdown(res))


@pytest.mark.parametrize("policy", ["refuse", "warn"])
def test_a_loop_past_its_tolerance_is_refused_or_trips_and_the_campaign_goes_on(ros, tmp_path, policy):
    """payload_stale_5g through the graph: the model check finds composite_tuned's loop past its
    tolerance. The campaign refuses it (model_check: refuse, the default); or runs it (warn) and its
    growth guard trips it on the 100 Hz sine while its error is small, and the campaign resets the loop. Either way
    composite and learning under it run next, and the report marks the row and lists its reason."""
    from piezo_bringup.beyond import beyond_markdown, refused, run_beyond, tripped
    from piezo_bringup.campaign import load_campaign_config
    cfg = load_campaign_config()
    assert cfg["beyond"]["model_check"] == "refuse"
    entry = next(x for x in cfg["beyond"]["modes"]["full"]["stages"]
                 if isinstance(x, dict) and x["name"] == "payload_stale_5g")
    cfg["beyond"]["controllers"] = ["composite_tuned", "composite"]
    cfg["beyond"]["learning_controllers"] = ["composite"]
    cfg["beyond"]["model_check"] = policy
    cfg["beyond"]["modes"]["mini"] = {"stages": [entry], "references": ["sine_100hz"], "trials": 1,
                                      "identify": {"swarm_size": 20, "iterations": 25, "noise_duration_s": 4.0,
                                                   "nperseg": 16384}}
    lines = []
    res = run_beyond(str(tmp_path), cfg, "mini", say=lines.append)
    chk = res["stages"][0]["model_check"]
    assert not chk["controllers"]["composite_tuned"]["within"] and chk["controllers"]["composite"]["within"]
    by = {r["controller"]: r for r in res["beyond"] if r["trial"] is None}
    tuned = by["composite_tuned"]
    assert not math.isfinite(tuned["e_rms_um"])
    md = beyond_markdown(res)
    if policy == "refuse":
        assert refused(tuned) and not tripped(tuned), tuned
        assert "(composite_tuned) refused: the model check measured the first mode at 91." in tuned["status"]
        assert tuned["loop_message"].startswith("the model check measured the first mode at 91.")
        assert "beyond what composite_tuned's loop tolerates" in tuned["loop_message"]
        assert not any("fault cleared" in ln for ln in lines)             # nothing ran, nothing to reset
        assert any("| refused |" in ln for ln in md)
        assert any(ln.startswith("- payload_stale_5g, composite_tuned (sine_100hz): the model check measured")
                   for ln in md)
    else:
        assert tripped(tuned) and "growing error at sample" in tuned["status"], tuned["status"]
        assert "strongest near 9" in tuned["loop_message"], tuned["loop_message"]      # the moved mode, 91 Hz
        assert any("fault cleared (growing error" in ln for ln in lines)
        assert any("| tripped |" in ln for ln in md)
        assert any(ln.startswith("- payload_stale_5g, sine_100hz, composite_tuned: ") for ln in md)
    assert by["composite"]["status"] == "ok" and not tripped(by["composite"])
    assert [r["trial"] for r in res["beyond"] if r["controller"] == "composite_ilc"] == [0, 1]


def test_the_campaign_learns_under_composite_and_on_the_quiet_loop(ros, tmp_path):
    """The campaign's learning controllers through the graph: one stage identified, one reference
    learned under composite and under composite_quiet (its model's pi_quiet), each trial in its own
    bag, each learned table scanned under the controller it was learned under against one run of
    composite alone; on the stage's true position the quiet loop leaves less; the report's table
    and figure of it."""
    from piezo_bringup.beyond import beyond_figures, beyond_markdown, run_beyond
    from piezo_bringup.campaign import load_campaign_config
    cfg = load_campaign_config()
    assert cfg["beyond"]["learning_controllers"] == ["composite", "composite_quiet"]
    cfg["beyond"]["controllers"] = ["composite"]
    cfg["beyond"]["scan_s"] = 4.0
    cfg["beyond"]["modes"]["mini"] = {"stages": ["rate_dependent"], "references": ["sine_40hz"], "trials": 4,
                                      "identify": {"swarm_size": 20, "iterations": 25, "noise_duration_s": 4.0,
                                                   "nperseg": 16384}}
    lines = []
    res = run_beyond(str(tmp_path), cfg, "mini", say=lines.append)
    from piezo_core.model_file import load_model
    model = load_model(str(tmp_path / "beyond" / "rate_dependent" / "model.yaml"))
    assert model["pi_quiet"]["crossover_hz"] == 5.0 and model["pi_quiet"]["kp"] < 0.2 * model["pi"]["kp"]
    assert [x["controller"] for x in res["learning"]] == ["composite", "composite_quiet"]
    assert all(x["status"] == "ok" for x in res["learning"]), [(x["controller"], x["status"]) for x in res["learning"]]
    # composite ends at its floor on e_rms; the quiet loop's learning waits for its repeatable error to come
    # within 1.05 x the noise in its period average (floor_test auto, the plant basis): here in 4 trials or not
    assert "e_rms within 1.05 x" in res["learning"][0]["at_floor"], res["learning"][0]["at_floor"]
    quiet_rows = [r for r in res["beyond"] if r["controller"] == "composite_quiet_ilc"]
    assert ("repeatable error within 1.05 x" in res["learning"][1]["at_floor"]
            or (res["learning"][1]["at_floor"] == "" and len(quiet_rows) == 5)), res["learning"][1]["at_floor"]
    assert quiet_rows[-1]["e_rep_um"] < 1.1 * quiet_rows[-1]["e_rep_noise_um"] < 0.2 * quiet_rows[0]["e_rep_um"]
    comp, = [r for r in res["beyond"] if r["controller"] == "composite"]
    last = {}
    for ctrl, bag in (("composite_ilc", "ilc_sine_40hz"), ("composite_quiet_ilc", "composite_quiet_ilc_sine_40hz")):
        trials = [r for r in res["beyond"] if r["controller"] == ctrl]
        assert [r["trial"] for r in trials] == list(range(len(trials))) and len(trials) >= 3
        assert all((tmp_path / "beyond" / "rate_dependent" / "bags" / ("%s_trial%02d" % (bag, r["trial"]))).is_dir()
                   for r in trials)
        last[ctrl] = trials[-1]
        assert trials[-1]["e_rms_um"] < 1.1 * 0.01 < comp["e_rms_um"]            # the 10 nm sensor
    assert last["composite_quiet_ilc"]["e_true_rms_um"] < 0.6 * last["composite_ilc"]["e_true_rms_um"], last
    a, b = res["scans"]
    assert (a["controller"], b["controller"]) == ("composite", "composite_quiet")
    assert a["composite"] is b["composite"] and a["ilc"]["status"] == b["ilc"]["status"] == "ok"   # composite run once
    assert b["ilc"]["e_true_rms_um"] < a["ilc"]["e_true_rms_um"] < a["composite"]["e_true_rms_um"]
    assert any("ILC (composite_quiet)" in ln for ln in lines)
    md = beyond_markdown(res)
    assert any(ln.startswith("Learning on a quiet loop") for ln in md)
    assert any(ln.startswith("| rate_dependent | sine_40hz | 0.0") and ln.count("|") == 7 for ln in md
               if "(%d)" % last["composite_quiet_ilc"]["trial"] in ln)
    assert any(ln.startswith("| rate_dependent | sine_40hz | composite_quiet | 1.8 s |") for ln in md)
    figs = beyond_figures(res, str(tmp_path), lambda fig, name: (fig.savefig(str(tmp_path / name)), name)[1])
    assert (tmp_path / figs["figB6"]).stat().st_size > 10000


def _first_mode_hz(path):
    from piezo_core.stage import load_stage_profile
    return load_stage_profile(path).effective_modes[0].f_n_hz
