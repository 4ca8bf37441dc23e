"""Hardware bridge: protocol, target emulator, client; a real-time run through the graph."""
import json
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from piezo_core import bridge_protocol as bp


def test_frames_round_trip():
    r, u = np.linspace(0, 1, 200), np.linspace(1, 2, 200)
    f = bp.encode(bp.STREAM, 7, bp.stream_payload(3, 400, r, u))
    t, seq, p = bp.decode(f)
    exp, first, r2, u2 = bp.parse_stream(p)
    assert (t, seq, exp, first) == (bp.STREAM, 7, 3, 400)
    assert np.array_equal(r2, r) and np.array_equal(u2, u)
    sos = np.arange(12.0).reshape(2, 6)
    sos[:, 3] = 1
    pp = dict(zip(bp.PI_FIELDS, [0.73, 280, 5e-5, 0, 10, 0.5, 1, 0]))
    fs, s2, p2 = bp.parse_config(bp.decode(bp.encode(bp.CONFIG, 0, bp.config_payload(20000.0, sos, pp)))[2])
    assert fs == 20000.0 and np.array_equal(s2, sos) and p2 == pp


@pytest.mark.parametrize("mutate, why", [
    (lambda f: f[:10], "truncated"),
    (lambda f: b"XXXX" + f[4:], "magic"),
    (lambda f: f[:4] + struct.pack("<H", 9) + f[6:], "version"),
    (lambda f: f[:-1] + bytes([f[-1] ^ 1]), "CRC"),
    (lambda f: f + b"\0", "length"),
])
def test_malformed_frames_are_rejected_with_a_reason(mutate, why):
    f = bp.encode(bp.HEARTBEAT, 1, struct.pack("<d", 1.0))
    with pytest.raises(bp.FrameError, match=why):
        bp.decode(mutate(f))


def test_malformed_payloads_are_rejected():
    with pytest.raises(bp.FrameError, match="non-finite"):
        bp.parse_stream(bp.stream_payload(1, 0, [np.nan], [0.0]))
    with pytest.raises(bp.FrameError, match="bytes for"):
        bp.parse_stream(bp.stream_payload(1, 0, [1.0, 2.0], [0.0, 1.0])[:-8])
    with pytest.raises(bp.FrameError, match="invalid"):
        bp.parse_config(bp.config_payload(20000.0, np.zeros((0, 6)), dict(zip(bp.PI_FIELDS, [1, 1, 1, 5, 1, 1, 1, 0]))))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_frame_parser_never_crashes(data):
    try:
        t, seq, p = bp.decode(data)
    except bp.FrameError:
        return
    for parse in (bp.parse_config, bp.parse_start, bp.parse_stream, bp.parse_telemetry):
        try:
            parse(p)
        except bp.FrameError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 8), st.binary(max_size=300), st.integers(0, 2 ** 32 - 1))
def test_fuzz_valid_envelopes_with_random_payloads(ftype, payload, seq):
    try:
        frame = bp.encode(ftype, seq, payload)
    except bp.FrameError:
        return
    t, s, p = bp.decode(frame)
    assert (t, s, p) == (ftype, seq, payload)
    for parse in (bp.parse_config, bp.parse_start, bp.parse_stream, bp.parse_telemetry):
        try:
            parse(p)
        except bp.FrameError:
            pass


def _composite_inputs(duration_s):
    from piezo_core.model_file import default_model_dict
    from piezo_feedforward.experiment import ExperimentFeedForward
    ref = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": duration_s,
           "ramp_s": 0.2, "fade_s": 0.1}
    m = default_model_dict()
    ff = ExperimentFeedForward({"experiment_id": "b", "controller": "composite", "reference_json": json.dumps(ref),
                                "samples": np.zeros(0), "sample_period_s": 5e-5}, m)
    return ref, m, ff.block(0, ff.signal.n_samples)


def _kernel(m, r, uff):
    from piezo_core.stage import SimulatedStage
    from piezo_feedback.controller_config import controller_config
    from piezo_feedback.kernel import ClosedLoop
    cfg = controller_config(m, "composite")
    return cfg, ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage("paper_stage")).run(r, uff)


@pytest.fixture
def target():
    from piezo_plant_sim.target import TargetEmulator
    t = TargetEmulator("paper_stage", port=0, heartbeat_timeout_s=0.3)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    yield t
    stop.set()
    th.join(2)
    t.close()


def test_emulator_closes_the_loop_exactly_like_the_kernel(target):
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(1.0)
    cfg, rec = _kernel(m, r, uff)
    cli = BridgeClient(port=target.address[1])
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        got = []
        stats = cli.run(r, uff, 0, lambda first, u, y, f: got.append((first, y)))
    finally:
        cli.close()
    assert stats.lost_frames == 0 and stats.late_samples == 0 and stats.dropped_frames == 0
    assert [g[0] for g in got] == list(range(0, r.size, 200))
    assert np.array_equal(np.concatenate([g[1] for g in got]), rec.position_um)


def test_watchdog_heartbeat_loss_ramps_to_the_safe_voltage(target):
    import socket
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(2.0)
    cfg, _ = _kernel(m, r, uff)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    addr = target.address
    s.sendto(bp.encode(bp.CONFIG, 0, bp.config_payload(20000.0, notch_sos(cfg.notches, 20000.0),
                                                       cfg.pi.wire_config())), addr)
    s.sendto(bp.encode(bp.START, 0, bp.start_payload(1, r.size, 0)), addr)
    for i, a in enumerate(range(0, 4000, 200)):
        s.sendto(bp.encode(bp.STREAM, i, bp.stream_payload(1, a, r[a:a + 200], uff[a:a + 200])), addr)
    s.sendto(b"garbage that is no frame", addr)
    s.sendto(bp.encode(bp.STREAM, 0, bp.stream_payload(1, 0, r[:10], uff[:10])), addr)    # duplicate seq
    t_silent = time.monotonic()
    s.settimeout(0.1)
    fault, text = None, b""
    while time.monotonic() - t_silent < 3.0 and fault is None:
        try:
            data, _ = s.recvfrom(65536)
        except socket.timeout:
            continue
        ftype, _, p = bp.decode(data)
        if ftype == bp.FAULT:
            fault, text = struct.unpack_from("<I", p)[0], p[4:]
    elapsed = time.monotonic() - t_silent
    s.close()
    assert fault == bp.FAULT_HEARTBEAT_LOST, text
    assert elapsed >= 0.3 - 0.02        # never before the stated heartbeat timeout (no wall-clock upper bound
    #                                     is asserted on a shared machine; the bench and README state it)
    assert target.stage.amplifier_voltage_v == pytest.approx(0.0, abs=1e-9)   # output at the safe voltage
    assert target.counts["safe_ramps"] == 1 and not target.running
    assert target.counts["dropped"] >= 2     # the garbage and the duplicate


@pytest.mark.ros
def test_bridge_run_real_time_10s_through_the_graph(ros, tmp_path):
    from conftest import ActionCaller
    from piezo_msgs.action import RunExperiment
    from piezo_bringup.launcher import Launcher
    from test_graph import Telemetry
    ref, m, (r, uff) = _composite_inputs(10.5)
    _, rec = _kernel(m, r, uff)
    tel = Telemetry(ros)
    la = Launcher(log_dir=str(tmp_path))
    try:
        la.start("target_emulator", {"port": 47911})
        la.start("loop_node", {"plant": "bridge", "bridge_port": 47911, "min_telemetry_subscribers": 1})
        la.wait_ready(60)
        cli = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_test")
        t0 = time.monotonic()
        res = cli.call(RunExperiment.Goal(experiment_id="bridge-10s", controller="composite",
                                          reference_json=json.dumps(ref), settle_s=0.5), 120)
        wall = time.monotonic() - t0
        cli.close()
        assert res.success, res.message
        assert "0 lost, 0 late samples" in res.message, res.message
        from conftest import wait_for
        assert wait_for(lambda: any(b[6] for b in tel.of("bridge-10s")), 20)
        blocks = tel.of("bridge-10s")
    finally:
        tel.close()
        la.stop()
    assert wall >= 10.0                               # paced by the wall clock
    assert [b[1] for b in blocks] == list(range(len(blocks)))
    pos = np.concatenate([b[3] for b in blocks])
    assert pos.size == r.size == 210000
    assert np.array_equal(pos, rec.position_um)       # same samples as the simulated loop
    assert res.lost_blocks == 0


def test_fault_bridge_reconnects_after_the_target_restarts():
    """The target goes away (power cycle, crash) and comes back on its port: the client's next
    CONFIG finds it; meanwhile a clear TimeoutError, never a hang."""
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    from piezo_plant_sim.target import TargetEmulator
    _, m, (r, uff) = _composite_inputs(0.4)
    cfg, rec = _kernel(m, r, uff)

    def serve(port):
        t = TargetEmulator("paper_stage", port=port)
        stop = threading.Event()
        th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
        th.start()
        return t, stop, th

    t1, stop1, th1 = serve(0)
    port = t1.address[1]
    cli = BridgeClient(port=port, timeout_s=0.5)
    runs = []
    try:
        for attempt in range(2):
            cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
            got = []
            stats = cli.run(r, uff, 0, lambda first, u, y, f: got.append(y))
            assert stats.lost_frames == 0 and not stats.fault
            runs.append(np.concatenate(got))
            if attempt == 0:
                stop1.set()
                th1.join(2)
                t1.close()                               # the target is gone
                with pytest.raises(TimeoutError, match="did not answer CONFIG"):
                    cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
                t1, stop1, th1 = serve(port)             # ... and back on the same port
    finally:
        cli.close()
        stop1.set()
        th1.join(2)
        t1.close()
    assert np.array_equal(runs[0], rec.position_um) and np.array_equal(runs[1], rec.position_um)


def test_malformed_frames_dropped_and_counted_by_a_running_target_and_client(target):
    """Every kind of bad frame reaches a live target (and a live client): each is dropped and
    counted, and the loop that follows is still exactly the kernel's."""
    import socket
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(0.4)
    cfg, rec = _kernel(m, r, uff)
    addr = target.address
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    hb = lambda seq: bp.encode(bp.HEARTBEAT, seq, struct.pack("<d", 1.0))   # noqa: E731
    s.sendto(bp.encode(bp.CONFIG, 0, bp.config_payload(20000.0, notch_sos(cfg.notches, 20000.0),
                                                       cfg.pi.wire_config())), addr)
    s.sendto(hb(5), addr)
    bad = [hb(6)[:10],                                            # truncated
           hb(7)[:-1] + bytes([hb(7)[-1] ^ 0xFF]),                # wrong CRC
           b"XXXX" + hb(8)[4:],                                   # wrong magic
           hb(9)[:4] + struct.pack("<H", 2) + hb(9)[6:],          # wrong version
           b"\x00" * 64,                                          # garbage
           hb(5),                                                 # duplicate
           hb(3)]                                                 # out of order
    for f in bad:
        s.sendto(f, addr)
    foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign.bind(("127.0.0.1", 0))
    foreign.sendto(hb(100), addr)                                 # foreign source
    assert wait_for_value(lambda: target.counts["dropped"], len(bad) + 1)
    # the target still serves: a client takes over and gets the kernel's samples, while the
    # foreign socket sprays telemetry-looking frames at the client
    cli = BridgeClient(port=addr[1])
    stop = threading.Event()

    def spray():
        i = 0
        while not stop.is_set():
            foreign.sendto(bp.encode(bp.TELEMETRY, i, bp.telemetry_payload(1, 0, np.zeros(5), np.zeros(5),
                                                                           np.zeros(5, np.uint32))),
                           cli.sock.getsockname())
            i += 1
            time.sleep(0.005)
    th = threading.Thread(target=spray, daemon=True)
    th.start()
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        got = []
        stats = cli.run(r, uff, 0, lambda first, u, y, f: got.append(y))
    finally:
        stop.set()
        th.join(2)
        cli.close()
        s.close()
        foreign.close()
    assert stats.dropped_frames > 0 and stats.lost_frames == 0
    assert np.array_equal(np.concatenate(got), rec.position_um)
    kinds = {k for k in target.counts if k.startswith("dropped: ")}
    assert len(kinds) >= 4, target.counts                         # the reasons are told apart


def wait_for_value(get, want, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and get() < want:
        time.sleep(0.01)
    return get() == want


def test_fault_bridge_client_stop_makes_the_target_ramp_to_safe(target):
    """The PC stops a run early (its node shutting down): SERVO off, the target ramps its output
    to the safe voltage at the bounded slew and ends the experiment; no wait for the watchdog."""
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(2.0)
    cfg, _ = _kernel(m, r, uff)
    cli = BridgeClient(port=target.address[1])
    got = []
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        with pytest.raises(RuntimeError, match="stopped at sample"):
            cli.run(r, uff, 0, lambda first, u, y, f: got.append(first),
                    should_stop=lambda: len(got) >= 20)             # after 4000 samples
        assert wait_for_value(lambda: int(not target.running), 1)
    finally:
        cli.close()
    assert target.u_last == 0.0 and target.fault == 0 and target.counts["safe_ramps"] == 0


def test_fault_bridge_target_dies_mid_run_is_a_prompt_timeout_with_the_data_so_far():
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    from piezo_plant_sim.target import TargetEmulator
    _, m, (r, uff) = _composite_inputs(10.0)
    cfg, rec = _kernel(m, r, uff)
    t = TargetEmulator("paper_stage", port=0)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    cli = BridgeClient(port=t.address[1], timeout_s=0.5)
    got = []

    def on_samples(first, u, y, f):
        got.append(y)
        if len(got) == 50:                       # 10,000 samples in: the target process dies
            stop.set()
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        with pytest.raises(TimeoutError, match="silent for 0.5 s at sample"):
            cli.run(r, uff, 0, on_samples)
    finally:
        cli.close()
        stop.set()
        th.join(2)
        t.close()
    y = np.concatenate(got)
    assert 10000 <= y.size < r.size and np.array_equal(y, rec.position_um[:y.size])   # what came is exact
