"""The examples/ scripts run against the real graph (processes, DDS) and print their numbers; the
first gives exactly what the campaign (`make run`, here on its 40 Hz rows) reports; the campaign's
HTML report holds every table whole; the session always stops what it started."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from conftest import wait_for
from test_campaign_report import assert_html_tables_whole
from test_graph import Telemetry

pytestmark = pytest.mark.ros

ROOT = os.path.join(os.path.dirname(__file__), "..")
EXAMPLES = os.path.join(ROOT, "examples")


def _run(args, cwd, timeout=600):
    p = subprocess.run([sys.executable] + args, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    print(p.stdout)
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout


@pytest.fixture(scope="module")
def campaign_40hz(tmp_path_factory):
    """The campaign on its 40 Hz reference with pi_notch and composite (the full one is `make run`)."""
    import yaml
    from piezo_bringup.campaign import load_campaign_config
    tmp = tmp_path_factory.mktemp("campaign")
    cfg = load_campaign_config()
    cfg["references"] = [r for r in cfg["references"] if r["name"] == "sine_40hz"]
    cfg["controllers"] = ["pi_notch", "composite"]
    path = tmp / "campaign_40hz.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = _run(["-m", "piezo_bringup.campaign", "--config", str(path), "--out", str(tmp / "results")], tmp)
    folder = out.strip().splitlines()[-1].split("-> ")[1]
    return folder


def test_paper_40hz_example_reproduces_the_campaign_exactly(campaign_40hz, tmp_path):
    out = _run([os.path.join(EXAMPLES, "paper_40hz_comparison.py")], tmp_path)
    got = {m[0]: (float(m[1]), float(m[2])) for m in re.findall(r"(\w+)\s+e_pv_um=(\S+) e_rms_um=(\S+)", out)}
    summary = json.load(open(os.path.join(campaign_40hz, "summary.json")))
    rows = {r["controller"]: r for r in summary["tracking"]
            if r["reference"] == "sine" and r["frequencies_hz"] == [40.0]}
    assert set(got) == {"pi_notch", "composite"}
    for ctrl, (pv, rms) in got.items():
        assert abs(pv - rows[ctrl]["e_pv_um"]) <= 1e-12 and abs(rms - rows[ctrl]["e_rms_um"]) <= 1e-12, ctrl
    assert got["composite"][1] < 0.1 * got["pi_notch"][1]


def test_campaign_html_report_has_every_table_whole(campaign_40hz):
    html = open(os.path.join(campaign_40hz, "report.html")).read()
    md = open(os.path.join(campaign_40hz, "report.md")).read()
    assert_html_tables_whole(html, md)
    assert html.count("data:image/png;base64,") >= 9


def test_identify_and_save_model_example(tmp_path):
    from piezo_core.model_file import load_model
    out = _run([os.path.join(EXAMPLES, "identify_and_save_model.py"), "stage.yaml"], tmp_path)
    m = load_model(str(tmp_path / "stage.yaml"))
    assert "model v%d saved" % m["model_version"] in out and m["linear"]["f_n_hz"] == pytest.approx(95.76, rel=0.01)
    assert "composite stays stable for first-mode shifts of -" in out and "of the moving mass" in out


def test_record_and_reanalyse_example(tmp_path):
    out = _run([os.path.join(EXAMPLES, "record_and_reanalyse.py"), "bags/exp"], tmp_path)
    assert "replay: e_pv_um=" in out and (tmp_path / "bags" / "exp" / "metadata.yaml").exists()
    assert (tmp_path / "bags" / "exp_error.png").stat().st_size > 1000


def test_session_stops_what_it_started_on_an_exception_and_on_ctrl_c(tmp_path):
    """An exception inside the ``with`` block, and SIGINT in the middle of an experiment: the graph
    processes are gone afterwards, the running goal is canceled (the loop ramps to safe)."""
    script = tmp_path / "s.py"
    script.write_text(
        "import os, sys\n"
        "from piezo_bringup.session import Session\n"
        "from piezo_core.signals import Sine\n"
        "mode = sys.argv[1]\n"
        "try:\n"
        "    with Session('sim', params={'loop_node': {'realtime': True}}) as s:\n"
        "        print('pids', ' '.join(str(p.pid) for p in s.launcher.procs.values()), flush=True)\n"
        "        if mode == 'raise':\n"
        "            raise ValueError('boom')\n"
        "        s.run(Sine(40.0, 2.0, 6.0, duration_s=30.0), 'composite')\n"
        "except ValueError as exc:\n"
        "    print('raised', exc, flush=True)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n")
    for mode in ("raise", "interrupt"):
        p = subprocess.Popen([sys.executable, str(script), mode], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
        pids, lines = [], []
        end = time.monotonic() + 90
        while time.monotonic() < end:
            line = p.stdout.readline()
            lines.append(line)
            if line.startswith("pids"):
                pids = [int(x) for x in line.split()[1:]]
            if mode == "interrupt" and "e_rms so far" in line:     # the experiment runs: Ctrl-C now
                p.send_signal(signal.SIGINT)
                break
            if mode == "raise" and (line.startswith("raised") or not line):
                break
        out = "".join(lines) + p.communicate(timeout=60)[0]
        assert p.returncode == 0, out
        assert ("raised boom" if mode == "raise" else "interrupted") in out, out
        assert pids and not any(_alive(pid) for pid in pids), (mode, out)
        if mode == "interrupt":
            assert "canceling the running goal" in out, out


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not open("/proc/%d/stat" % pid).read().split()[2] == "Z"


def _a_model_checks_verdict_refuses_through_the_graph(ros, s):
    """A verdict on /piezo/model_check (as the ident node's CheckModel publishes it) for the model the
    graph runs: the loop refuses pi_notch before a sample and says so in its diagnostics (WARN);
    ignore_model_check runs it; a malformed verdict is rejected and the one before stays."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from piezo_bringup.session import SessionError
    from piezo_core.signals import Sine
    from piezo_msgs.msg import ModelCheck
    from piezo_ros.common import LATCHED_QOS
    diags = []
    sub = ros.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(m.status), 50)
    pub = ros.create_publisher(ModelCheck, "/piezo/model_check", LATCHED_QOS)
    try:
        verdict = ModelCheck(model_version=s.model["model_version"], f_model_hz=95.75, f_measured_hz=91.31,
                             zeta_measured=0.03, shift_pct=-4.637, order=2, controllers=["pi_notch", "composite"],
                             within=[False, True], tolerance=["-3.9 % to +39.7 %", "-6.3 % to > +100 %"])
        pub.publish(verdict)
        assert wait_for(lambda: any(d.name == "piezo/loop" and d.level == DiagnosticStatus.WARN
                                    and "the model check refuses pi_notch on model v7" in d.message for d in diags), 30)
        pub.publish(ModelCheck(model_version=s.model["model_version"], controllers=["pi_notch"], within=[]))
        sine = Sine(40.0, 2.0, 6.0, duration_s=0.3)
        with pytest.raises(SessionError) as no:
            s.run(sine, "pi_notch", quiet=True)
        assert no.value.status == "refused" and no.value.reason.startswith(
            "the model check measured the first mode at 91.31 Hz, -4.6 % from model v7's 95.75 Hz, beyond what "
            "pi_notch's loop tolerates (-3.9 % to +39.7 %)"), no.value.reason
        assert s.run(sine, "composite", quiet=True).success
        assert s.run(sine, "pi_notch", quiet=True, ignore_model_check=True).success
        # a real check (the ident node's CheckModel: the paper's stage on the paper's model) replaces it
        with pytest.raises(ValueError, match="unknown setting.s. noise_band_hz"):
            s.check_model(noise_band_hz=100.0)
        chk = s.check_model()
        assert chk["model_version"] == 7 and abs(chk["shift_pct"]) < 0.5, chk
        assert all(c["within"] for c in chk["controllers"].values()) and chk["warnings"] == []
        n = len(diags)
        assert s.run(sine, "pi_notch", quiet=True).success
        assert wait_for(lambda: any(d.name == "piezo/loop" and d.level == DiagnosticStatus.OK for d in diags[n:]), 30)
    finally:
        ros.destroy_publisher(pub)
        ros.destroy_subscription(sub)


def _a_loop_requiring_a_measured_model_waits_for_its_check(ros, s, m):
    """require_model_check set at run time: model v7, checked, runs; a saved model applied (v8) runs
    open loop only -- its closed loops refused with the reason, the loop's diagnostics WARN -- until
    the model check measures it."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from piezo_bringup.session import SessionError
    from piezo_core.signals import Sine
    sine = Sine(40.0, 2.0, 6.0, duration_s=0.3)
    assert s.set_parameters("loop_node", require_model_check=True) == {"require_model_check": True}
    try:
        assert s.run(sine, "composite", quiet=True).success                 # v7 has its check's verdict
        assert s.apply_model(dict(m, model_version=8))["model_version"] == 8
        diags = []
        sub = ros.create_subscription(DiagnosticArray, "/diagnostics", lambda d: diags.extend(d.status), 50)
        try:
            assert wait_for(lambda: any(d.name == "piezo/loop" and d.level == DiagnosticStatus.WARN
                                        and "model v8 not measured against the stage" in d.message for d in diags), 30)
        finally:
            ros.destroy_subscription(sub)
        with pytest.raises(SessionError, match="model v8 has not been measured against the stage") as no:
            s.run(sine, "composite", quiet=True)
        assert no.value.status == "refused"
        assert s.run(sine, "feedforward", quiet=True).success
        chk = s.check_model()
        assert chk["model_version"] == 8 and chk["basis"] == "check" and abs(chk["shift_pct"]) < 0.5, chk
        assert s.run(sine, "composite", quiet=True).success
    finally:
        s.set_parameters("loop_node", require_model_check=False)


def test_session_attaches_to_a_running_graph_and_leaves_it_running(ros, tmp_path):
    from piezo_bringup.launcher import Launcher
    from piezo_bringup.session import Session, SessionError
    from piezo_core.signals import Sine
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        la.start_graph("sim", {"loop_node": {"min_telemetry_subscribers": 0}})
        la.wait_ready(60)
        with Session(attach=True, progress=False) as s:
            r = s.run(Sine(40.0, 2.0, 6.0, duration_s=0.6, ramp_s=0.1), "composite", settle_s=0.3)
            assert r.success and r.position_um.size == 12000 and r.reference_um.size == 12000
            assert abs(r.metrics.e_rms_um - float((r.error_um[6000:] ** 2).mean() ** 0.5)) <= 1e-12
            assert list(r.frequencies_hz) == [40.0] and s.model["model_version"] == 0
            with pytest.raises(SessionError, match="unknown controller") as bad:
                s.run(Sine(40.0, 2.0, 6.0, duration_s=0.1), "magic")
            assert bad.value.status == "refused"
            # the loop's parameters, as ros2 param get / set: an int for a float, a refusal with the
            # node's reason (the one before stays), a read-only one, an unknown one
            assert s.get_parameters("loop_node", "growth_factor", "plant") == {"growth_factor": 2.0, "plant": "sim"}
            assert s.set_parameters("loop_node", growth_factor=3) == {"growth_factor": 3.0}
            with pytest.raises(SessionError, match="growth_factor must be > 1") as low:
                s.set_parameters("loop_node", growth_factor=0.5)
            assert low.value.status == "refused" and s.get_parameters("loop_node", "growth_factor") == {
                "growth_factor": 3.0}
            with pytest.raises(SessionError, match="refused plant: Trying to set a read-only parameter"):
                s.set_parameters("loop_node", plant="bridge")
            with pytest.raises(SessionError, match="loop_node has no parameter magic$"):
                s.get_parameters("loop_node", "growth_factor", "magic")
            assert s.set_parameters("loop_node", growth_factor=2.0) == {"growth_factor": 2.0}
            # the paper's PI without its notch is unstable: the following-error guard trips, latched
            with pytest.raises(SessionError, match="following error at sample") as trip:
                s.run(Sine(40.0, 2.0, 6.0, duration_s=1.0, ramp_s=0.1), "pi", experiment_id="unstable")
            assert trip.value.status == "fault" and "servo off" in str(trip.value)
            with pytest.raises(SessionError, match="fault latched") as latched:
                s.run(Sine(40.0, 2.0, 6.0, duration_s=0.1), "composite")
            assert latched.value.status == "refused"
            from piezo_msgs.srv import ResetLoop
            from piezo_ros.common import SERVICE_RESET
            kept = s._service(ResetLoop, SERVICE_RESET, ResetLoop.Request(clear_fault=False), 30.0)
            assert kept.success and "fault still latched (following error at sample" in kept.message, kept.message
            with pytest.raises(SessionError, match="fault latched"):
                s.set_servo(True)
            assert "fault cleared (following error" in s.reset()        # then the servo on again
            # a model saved, loaded and applied: the next experiment runs it
            m = dict(s.model, model_version=7, pi=dict(s.model["pi"], ki=200.0))
            s.save_model(m, str(tmp_path / "m.yaml"))
            applied = s.apply_model(s.load_model(str(tmp_path / "m.yaml")))
            assert applied["model_version"] == 7 and s.model["pi"]["ki"] == 200.0
            tel = Telemetry(ros)
            r2 = s.run(Sine(40.0, 2.0, 6.0, duration_s=0.6, ramp_s=0.1), "composite", settle_s=0.3,
                       experiment_id="after-apply")
            assert wait_for(lambda: any(x.experiment_id == "after-apply" for x in tel.specs), 10)
            assert [x for x in tel.specs if x.experiment_id == "after-apply"][0].model_version == 7
            assert r2.metrics.e_rms_um != r.metrics.e_rms_um                  # another PI: other samples
            tel.close()
            _a_model_checks_verdict_refuses_through_the_graph(ros, s)
            with pytest.raises(ValueError, match="does not exceed"):
                s.apply_model(m)
            _a_loop_requiring_a_measured_model_waits_for_its_check(ros, s, m)
        assert all(p.poll() is None for p in la.procs.values())          # not the session's to stop
    finally:
        codes = la.stop()
    assert all(c == 0 for c in codes.values()), codes


def test_a_session_brings_the_graph_up_with_the_loop_active(ros, tmp_path):
    from piezo_bringup.session import Session
    from test_lifecycle import _state
    with Session("sim", log_dir=str(tmp_path / "logs"), progress=False) as s:
        assert _state(ros) == "active"
        procs = list(s.launcher.procs.values())
    assert all(p.poll() is not None for p in procs)


def test_learn_a_raster_scan_example(tmp_path):
    out = _run([os.path.join(EXAMPLES, "learn_a_raster_scan.py")], tmp_path)
    errs = [float(x) for x in re.findall(r"trial \d+ e_rms_um=(\S+)", out)]
    floors = [float(x) for x in re.findall(r"trial \d+ e_rms_um=\S+ floor_um=(\S+)", out)]
    assert len(floors) == len(errs) and all(0.5 * 0.015 < f < 2 * 0.015 for f in floors), floors   # 15 nm noise
    assert errs[-1] < errs[0] / 2 and (len(errs) == 6 or ("at its floor" in out and errs[-1] < 1.05 * floors[-1]))
    reused = float(re.search(r"reused: e_rms_um=(\S+)", out).group(1))
    assert reused < errs[0] / 2
    assert re.search(r"correction lc-[0-9a-f]{16} -> \S+\.npz", out)


def test_learn_short_scan_long_example(tmp_path):
    """A raster line learned on 0.8 s trials holds a 6 s scan (a minute by default): its error, and
    that of its last second, at the learned trial's, far below composite alone on the same scan."""
    out = _run([os.path.join(EXAMPLES, "learn_short_scan_long.py"), "--seconds", "6"], tmp_path)
    best = float(re.search(r"best trial \d+ \((\S+) um\)", out).group(1))
    m = re.search(r"6 s scan, learned: e_rms (\S+) um; each second \S+-(\S+) um, the last (\S+) um", out)
    alone = float(re.search(r"6 s scan, composite alone: e_rms (\S+) um", out).group(1))
    scan, worst, last = (float(x) for x in m.groups())
    assert "continued to 6 s" in out and scan <= 1.15 * best and worst <= 1.25 * best and last <= 1.2 * best
    assert scan < alone / 2.5


def _learned(out):
    m = re.search(r"learned around the detuned model: trial e_rms_um ([0-9. ]+)", out)
    assert m, out
    again = float(re.search(r"composite \+ learned correction lc-[0-9a-f]{16}: e_rms_um=(\S+)", out).group(1))
    return [float(x) for x in m.group(1).split()], again


def test_check_after_mounting_a_sample_example(tmp_path):
    """3 g: every loop tolerates it (a detuned warning), all four controllers run, and learning
    around the detuned model takes composite's 100 Hz error to the noise floor (the stage's 10 nm,
    within 2x); 6 g: composite_tuned's loop does not, so the session refuses it and says why, the
    other three run, and learning still removes most of composite's error."""
    out = _run([os.path.join(EXAMPLES, "check_after_mounting_a_sample.py"), "3"], tmp_path)
    assert re.search(r"with 3 g: first mode 93\.\d\d Hz \(-2\.[5-9]\d %\)", out), out
    assert out.count("100 Hz sine e_rms_um=") == 4 and "NOT" not in out and "detuned" in out
    errs, again = _learned(out)
    assert (len(errs) == 11 or "at its floor" in out) and errs[0] > 0.2 and errs[-1] < 0.02 and again < 0.02, \
        (errs, again)
    out = _run([os.path.join(EXAMPLES, "check_after_mounting_a_sample.py"), "6"], tmp_path)
    assert re.search(r"composite_tuned +tolerates .* NOT$", out, re.M), out
    assert out.count("100 Hz sine e_rms_um=") == 3 and "beyond what the loop of composite_tuned" in out
    assert re.search(r"^composite_tuned +refused: the model check measured the first mode at "
                     r"9[01]\.\d\d Hz, -[4-6]\.\d % from model v\d+'s 95\.\d\d Hz", out, re.M), out
    errs, again = _learned(out)
    assert (len(errs) == 11 or "at its floor" in out) and errs[-1] < errs[0] / 5 and again < errs[0] / 5, \
        (errs, again)


def test_bring_up_a_stage_over_the_bridge_example_against_a_target_of_its_own(tmp_path):
    """The "hardware" graph (no emulator of its own) against a target started here, on its port with
    its key, as a lab's target would be: the example identifies the realistic stage behind it,
    checks the model, runs the three controllers and learns the raster, all in real time."""
    from piezo_bringup.launcher import Launcher
    la = Launcher(log_dir=str(tmp_path / "target"))
    try:
        key = la.bridge_key_file()
        la.start("target_emulator", {"port": 47933, "key_file": key, "stage_profile": "realistic"})
        la.wait_ready(60)
        out = _run([os.path.join(EXAMPLES, "bring_up_a_stage_over_the_bridge.py"), "--target", "127.0.0.1:47933",
                    "--key", key, "--quick", "--trials", "4", "--model", str(tmp_path / "stage.yaml")], tmp_path)
    finally:
        la.stop()
    m = re.search(r"identified model v1 -> \S+stage\.yaml: order 4, modes (8\d\.\d\d) Hz .*, (3\d\d\.\d\d) Hz .*"
                  r", 2 notch\(es\)", out)
    assert m and abs(float(m.group(1)) - 80.9) < 1.0 and abs(float(m.group(2)) - 390) < 5, out
    assert "held-out record" in out and os.path.isfile(str(tmp_path / "stage.yaml"))
    assert "within: pi_notch, composite, composite_tuned" in out
    runs = re.findall(r"^(\w+) +50 Hz raster e_rms_um=(\S+) .*"
                      r"\(ok \(bridge: 180 telemetry frames, 0 lost, 0 late samples", out, re.M)
    assert [c for c, _ in runs] == ["pi_notch", "composite", "composite_tuned"], out
    e = {c: float(v) for c, v in runs}
    assert e["composite"] < e["pi_notch"] / 5
    errs = [float(x) for x in re.findall(r"^learning trial \d+ e_rms_um=(\S+)", out, re.M)]
    assert errs[0] == e["composite"]          # trial 0 is that experiment again: the same samples, the same noise
    assert errs[-1] < errs[0] / 2 and re.search(r"correction lc-[0-9a-f]{16} -> \S+\.npz", out)


def test_two_axes_example(tmp_path):
    """Two graphs, /x and /y, at once: each axis's line with its bag, in the axis's own folder."""
    out = _run([os.path.join(EXAMPLES, "two_axes.py"), "bags"], tmp_path)
    for ax, kind in (("x", "raster"), ("y", "step")):
        m = re.search(r"^%s \([a-z_]+, %s\): e_rms_um=([0-9.]+) .* bag=(\S+)$" % (ax, kind), out, re.M)
        assert m, out
        assert float(m.group(1)) < 0.2 and os.path.isfile(os.path.join(m.group(2), "metadata.yaml"))
        assert m.group(2).endswith(os.path.join("bags", ax))
