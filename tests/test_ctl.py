"""``piezo_ctl``: the running graph from the shell, each command a process of its own over real DDS.

What it prints is checked against what the graph did: the metrics against the recorded bag, the
saved arrays against the metrics, a reused learned correction against its trial, the exit codes
and reasons of refusals, and that bad input is refused before anything is sent."""
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros

SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.6, "ramp_s": 0.1}
RASTER = {"kind": "raster", "frequency_hz": 50.0, "amplitude": 2.0, "offset": 6.0, "turnaround_fraction": 0.25,
          "duration_s": 0.8, "ramp_s": 0.2, "fade_s": 0.1}
QUICK = ["swarm_size=20", "iterations=25", "noise_duration_s=4.0", "nperseg=16384"]


def ctl(*args, timeout=300, connect=20):
    """(exit code, stdout, stderr) of one piezo_ctl process."""
    from piezo_bringup.launcher import executable_path
    p = subprocess.run([executable_path("piezo_bringup", "piezo_ctl"), "--connect-timeout", str(connect)]
                       + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def ctl_json(*args, **kw):
    code, out, err = ctl(*(args + ("--json",)), **kw)
    return code, json.loads(out), err


def test_bad_input_is_refused_before_anything_is_sent_and_no_graph_is_said(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("6.0\nnan\n6.1\n")
    wide = tmp_path / "wide.csv"
    wide.write_text("6.0,1.0\n6.1,1.0\n")
    for ref, why in (('{"kind": "sine",', "not valid JSON"),
                     ('{"kind": "sine", "frequency_hz": 40}', "missing 1 required positional argument: 'amplitude'"),
                     ('{"kind": "spiral"}', "unknown signal kind 'spiral'"),
                     ('{"kind": "sine", "frequency_hz": 40, "amplitude": 2, "duration_s": -1}', "duration_s"),
                     ("@" + str(tmp_path / "missing.json"), "No such file"),
                     (str(bad), "1 samples are not finite"),
                     (str(wide), "one column of samples, got shape (2, 2)"),
                     ("sine at 40 Hz", "must be a JSON signal spec")):
        code, out, err = ctl("run", "composite", ref, "--json", connect=1)
        assert code == 2 and why in err, (ref, err)
        assert json.loads(out)["status"] == "bad input"
        assert "attached" not in err                     # refused before looking for a graph
    code, _, err = ctl("--namespace", "1x", "status", connect=1)
    assert code == 2 and "each part must start with a letter" in err
    # nothing running in this namespace of the test domain: said, exit 3
    code, out, err = ctl("--namespace", "/nobody_here", "status", "--json", connect=2)
    assert code == 3 and "no loop node is up in /nobody_here" in err and json.loads(out)["status"] == "no graph"


def test_the_shell_runs_identifies_learns_and_manages_the_graph(ros, tmp_path):
    from piezo_bringup.launcher import Launcher
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.replay import analyse
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start_graph("sim", {"loop_node": {"min_telemetry_subscribers": 0}})
        la.wait_ready(60)
        # the graph's health (the monitor may still be discovering the graph it watches: asked again
        # until it has, as a user would)
        end = time.monotonic() + 30
        while True:
            code, st, _ = ctl_json("status")
            if all(d["level"] == "OK" for d in st["diagnostics"]) and len(st["diagnostics"]) == 3:
                break
            assert time.monotonic() < end, st
        assert code == 0, st
        assert {"loop_node", "monitor_node", "recorder_node", "ident_node", "learning_node"} <= set(st["nodes"])
        assert not any(n.startswith("piezo_session") for n in st["nodes"])          # not the CLI's own node
        assert st["loop_state"] == "active" and st["model_version"] == 0
        levels = {d["name"]: d["level"] for d in st["diagnostics"]}
        assert levels == {"piezo/loop": "OK", "piezo/telemetry": "OK", "piezo/graph": "OK"}, st
        code, _, err = ctl("--namespace", "/y", "status", connect=2)                 # another axis: none
        assert code == 3 and "in /y" in err

        # an experiment, recorded, saved and plotted: what it prints is what the bag holds
        bag, npz, png = tmp_path / "bags" / "s40", tmp_path / "s40.npz", tmp_path / "s40.png"
        code, r, err = ctl_json("run", "composite", json.dumps(SINE), "--settle", "0.3", "--bag", bag, "--save", npz,
                                "--plot", png, "--id", "shell-s40")
        assert code == 0 and r["experiment_id"] == "shell-s40" and r["samples"] == 12000, err
        a = analyse(str(bag))
        assert abs(a["e_rms_um"] - r["metrics"]["e_rms_um"]) <= 1e-12
        assert abs(a["e_pv_um"] - r["metrics"]["e_pv_um"]) <= 1e-12
        d = np.load(npz)
        e = d["error_um"][r["metrics"]["first_sample"]:]
        assert abs(float(np.sqrt(np.mean(e * e))) - r["metrics"]["e_rms_um"]) <= 1e-12
        assert d["time_s"].size == 12000 and "true_position_um" in d and png.stat().st_size > 1000
        assert r["metrics"]["e_rms_um"] < 0.03
        # a recorded reference: a file of samples
        np.save(tmp_path / "ref.npy", d["reference_um"])
        code, rec, err = ctl_json("run", "composite", tmp_path / "ref.npy", "--settle", "0.3")
        assert code == 0 and rec["samples"] == 12000 and rec["metrics"]["e_rms_um"] < 0.05, err

        # the paper's PI without its notch: the guard trips; said, latched, cleared by reset only
        code, f, err = ctl_json("run", "pi", json.dumps(dict(SINE, duration_s=1.0)))
        assert code == 1 and f["status"] == "fault" and "following error at sample" in f["message"], err
        code, st, _ = ctl_json("status")
        assert code == 1
        loop = [x for x in st["diagnostics"] if x["name"] == "piezo/loop"][0]
        assert loop["level"] == "ERROR" and loop["message"].startswith("fault latched: following error")
        code, _, err = ctl("servo", "on")
        assert code == 1 and "call reset first" in err
        code, out, _ = ctl("reset")
        assert code == 0 and "fault cleared" in out and "servo on" in out
        # the loop can run again: status says so, the last experiment's verdict still shown
        code, st, _ = ctl_json("status")
        levels = {d["name"]: d["level"] for d in st["diagnostics"]}
        assert code == 0 and levels["piezo/loop"] == "OK" and levels["piezo/telemetry"] == "ERROR", st

        # lifecycle, as ros2 lifecycle get / set
        assert ctl("lifecycle", "loop_node", "deactivate")[:2] == (0, "loop_node: inactive\n")
        assert ctl("status")[0] == 1                                     # not active: cannot run now
        code, _, err = ctl("run", "composite", json.dumps(SINE))
        assert code == 1 and "loop_node is inactive: activate it first" in err
        assert ctl("lifecycle", "loop_node", "activate")[:2] == (0, "loop_node: active\n")
        assert ctl("lifecycle")[:2] == (0, "loop_node: active\n")

        # parameters, as ros2 param get / set: a refusal keeps the value before
        assert ctl_json("param", "set", "loop_node", "growth_factor=3")[:2] == (0, {"growth_factor": 3.0})
        code, _, err = ctl("param", "set", "loop_node", "growth_factor=0.5")
        assert code == 1 and "growth_factor must be > 1" in err
        code, _, err = ctl("param", "set", "loop_node", "plant=bridge")
        assert code == 1 and "read-only" in err
        assert ctl_json("param", "get", "loop_node", "growth_factor", "plant")[:2] == (
            0, {"growth_factor": 3.0, "plant": "sim"})
        assert ctl("param", "get", "loop_node", "magic")[0] == 1
        assert ctl("param", "set", "loop_node", "growth_factor=2.0")[0] == 0

        # models: saved, refused as not newer, applied renumbered
        code, out, _ = ctl("model", "save", tmp_path / "m.yaml")
        assert code == 0 and "model v0 saved" in out
        code, _, err = ctl("model", "apply", tmp_path / "m.yaml")
        assert code == 2 and "--renumber applies it as v1" in err
        code, m, _ = ctl_json("model", "apply", tmp_path / "m.yaml", "--renumber")
        assert code == 0 and m["model_version"] == 1
        assert ctl_json("status")[1]["model_version"] == 1
        # ... and stays on the graph after the process that applied it has gone: the loop latches it
        code, out, _ = ctl("model", "save", tmp_path / "m1.yaml")
        assert code == 0 and "model v1 saved" in out
        from piezo_core.model_file import load_model
        assert load_model(str(tmp_path / "m1.yaml")) == dict(load_model(str(tmp_path / "m.yaml")), model_version=1)

        # identification and the model check through the loop
        assert ctl("identify", "seed=-1")[0] == 2 and ctl("identify", "magic=1")[0] == 2
        code, _, err = ctl("identify", "seed=%d" % 2 ** 32)                  # beyond uint32: said, not sent
        assert code == 2 and "seed must be uint32" in err
        code, ident, err = ctl_json("identify", *QUICK, "--model", tmp_path / "ident.yaml")
        assert code == 0 and ident["model_version"] == 2 and ident["identification"]["order"] == 2, err
        assert (tmp_path / "ident.yaml").exists()
        code, chk, _ = ctl_json("check")
        assert code == 0 and chk["model_version"] == 2 and abs(chk["shift_pct"]) < 1.0
        assert chk["controllers"]["composite"]["within"]

        # learning, then the learned correction reused: that run is its best trial, bit for bit
        (tmp_path / "raster.json").write_text(json.dumps(RASTER))
        code, lr, err = ctl_json("learn", "composite", "@%s" % (tmp_path / "raster.json"), "--trials", "2",
                                 "--settle", "0.3")
        assert code == 0 and [t["trial"] for t in lr["trials"]] == [0, 1, 2], err
        assert lr["best_trial"] > 0 and lr["correction_id"] and lr["convergence_margin"] > 0
        best = lr["trials"][lr["best_trial"]]
        assert best["e_rms_um"] < lr["trials"][0]["e_rms_um"]
        code, again, _ = ctl_json("run", "composite", "@%s" % (tmp_path / "raster.json"), "--settle", "0.3",
                                  "--correction", lr["correction_id"])
        assert code == 0 and again["metrics"]["e_rms_um"] == best["e_rms_um"]
        code, scan, _ = ctl_json("run", "composite", json.dumps(dict(RASTER, duration_s=3.0)), "--settle", "0.3",
                                 "--correction", lr["correction_id"], "--bag", tmp_path / "bags" / "scan")
        assert code == 0 and "continued to 3 s" in scan["message"] and scan["samples"] == 60000
        # ... its samples not kept by the shell (nothing to save or plot), all of them in the bag
        tel = read_telemetry(str(tmp_path / "bags" / "scan"))
        assert tel["complete"] and tel["position_um"].size == 60000
        e = tel["error_um"][scan["metrics"]["first_sample"]:]
        assert abs(float(np.sqrt(np.mean(e * e))) - scan["metrics"]["e_rms_um"]) <= 1e-12
        assert scan["metrics"]["e_rms_um"] <= 1.2 * best["e_rms_um"]
        code, _, err = ctl("learn", "composite", tmp_path / "ref.npy")
        assert code == 2 and "not samples" in err

        # Ctrl-C during a long experiment: the goal is canceled, the loop idle again, exit 130
        from piezo_bringup.launcher import executable_path
        p = subprocess.Popen([executable_path("piezo_bringup", "piezo_ctl"), "run", "composite",
                              json.dumps(dict(SINE, duration_s=300.0))], stderr=subprocess.PIPE, text=True)
        try:
            end = time.monotonic() + 60
            for line in p.stderr:                           # until the experiment is under way
                if "e_rms so far" in line or time.monotonic() > end:
                    break
            p.send_signal(signal.SIGINT)
            rest = p.communicate(timeout=60)[1]
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode == 130 and "interrupted" in rest, rest
        code, r2, _ = ctl_json("run", "composite", json.dumps(SINE), "--settle", "0.3")
        assert code == 0 and r2["samples"] == 12000
    finally:
        codes = la.stop()
    assert all(c == 0 for c in codes.values()), codes
    assert os.path.isdir(bag)
