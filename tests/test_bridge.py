"""Hardware bridge: protocol, target emulator, client; a real-time run through the graph."""
import hashlib
import json
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import BRIDGE_TEST_KEY as KEY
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


def test_start_carries_a_learned_corrections_noise_stream_only_when_there_is_one():
    from piezo_core.stage import noise_stream
    assert bp.start_payload(7, 20000, 1) == struct.pack("<QQII", 7, 20000, 1, 0)       # the 24 bytes as before
    assert bp.parse_start(bp.start_payload(7, 20000, 1)) == (7, 20000, 1, 0)
    stream = noise_stream("lc-0123456789abcdef")
    assert 0 < stream < 2 ** 48 and stream == int(hashlib.sha256(b"lc-0123456789abcdef").hexdigest()[:12], 16)
    p = bp.start_payload(8, 30000, 0, stream)
    assert len(p) == 32 and bp.parse_start(p) == (8, 30000, 0, stream)
    assert noise_stream("") == 0 and bp.start_payload(8, 30000, 0, 0) == bp.start_payload(8, 30000, 0)
    for bad in (p[:28], p + b"\0" * 8, p[:23]):
        with pytest.raises(bp.FrameError, match="24 or 32 bytes"):
            bp.parse_start(bad)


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
    t = TargetEmulator("paper_stage", port=0, heartbeat_timeout_s=0.3, key=KEY)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    yield t
    stop.set()
    th.join(2)
    t.close()


class Peer:
    """A hand-made PC end over a raw UDP socket: opens a version 2 session (HELLO / WELCOME) and
    encodes frames of it -- what a third party would write from docs/bridge_protocol.md."""

    def __init__(self, target_address, key=KEY):
        import socket
        self.address = target_address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.key = key
        self.seq = {}

    def open_session(self):
        import secrets
        nonce = secrets.token_bytes(16)
        self.sock.sendto(bp.V2Codec(self.key).encode(bp.HELLO, 0, nonce), self.address)
        while True:                                  # the old session's frames may still be queued
            try:
                ftype, _, p = bp.V2Codec(self.key).decode(self.sock.recvfrom(65536)[0])
                break
            except bp.AuthError:
                continue
        assert ftype == bp.WELCOME and p[:16] == nonce
        self.codec = bp.V2Codec(*reversed(bp.derive_session(self.key, nonce, p[16:])))
        self.seq = {}
        return self

    def frame(self, ftype, payload=b""):
        s = self.seq.get(ftype, 0)
        self.seq[ftype] = s + 1
        return self.codec.encode(ftype, s, payload)

    def send(self, ftype, payload=b""):
        f = self.frame(ftype, payload)
        self.sock.sendto(f, self.address)
        return f

    def close(self):
        self.sock.close()


def test_auth_right_key_closes_the_loop_exactly_like_the_kernel(target):
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(1.0)
    cfg, rec = _kernel(m, r, uff)
    cli = BridgeClient(port=target.address[1], key=KEY)
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        got = []
        stats = cli.run(r, uff, 0, lambda first, u, y, f: got.append((first, y)))
    finally:
        cli.close()
    assert stats.lost_frames == 0 and stats.late_samples == 0 and stats.dropped_frames == 0
    assert [g[0] for g in got] == list(range(0, r.size, 200))
    assert np.array_equal(np.concatenate([g[1] for g in got]), rec.position_um)
    assert target.version == 2 and target.counts["auth_rejected"] == 0


def test_auth_consecutive_experiments_on_one_target_each_in_a_session_of_its_own(target):
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(0.4)
    cfg, rec = _kernel(m, r, uff)
    cli = BridgeClient(port=target.address[1], key=KEY)
    sessions = []
    try:
        for _ in range(3):
            cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
            sessions.append(cli.codec.session)
            got = []
            stats = cli.run(r, uff, 0, lambda first, u, y, f: got.append(y))
            assert stats.lost_frames == 0 and stats.dropped_frames == 0 and not stats.fault
            assert np.array_equal(np.concatenate(got), rec.position_um)
    finally:
        cli.close()
    assert len(set(sessions)) == 3 and target.codec.session == sessions[-1]
    assert target.counts["auth_rejected"] == target.counts["replay_rejected"] == 0


def test_watchdog_heartbeat_loss_ramps_to_the_safe_voltage(target):
    import socket
    from piezo_feedback.notch import notch_sos
    _, m, (r, uff) = _composite_inputs(2.0)
    cfg, _ = _kernel(m, r, uff)
    peer = Peer(target.address).open_session()
    s, addr = peer.sock, target.address
    peer.send(bp.CONFIG, bp.config_payload(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config()))
    peer.send(bp.START, bp.start_payload(1, r.size, 0))
    for a in range(0, 4000, 200):
        peer.send(bp.STREAM, bp.stream_payload(1, a, r[a:a + 200], uff[a:a + 200]))
    s.sendto(b"garbage that is no frame", addr)
    s.sendto(peer.codec.encode(bp.STREAM, 0, bp.stream_payload(1, 0, r[:10], uff[:10])), addr)    # duplicate seq
    t_silent = time.monotonic()
    s.settimeout(0.1)
    fault, text = None, b""
    while time.monotonic() - t_silent < 3.0 and fault is None:
        try:
            data, _ = s.recvfrom(65536)
        except socket.timeout:
            continue
        ftype, _, p = peer.codec.decode(data)
        if ftype == bp.FAULT:
            fault, text = struct.unpack_from("<I", p)[0], p[4:]
    elapsed = time.monotonic() - t_silent
    peer.close()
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
        key = la.bridge_key_file()
        la.start("target_emulator", {"port": 47911, "key_file": key})
        la.start("loop_node", {"plant": "bridge", "bridge_port": 47911, "min_telemetry_subscribers": 1,
                               "bridge_key_file": key})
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


IDENT_QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)
SCAN = {"kind": "raster", "frequency_hz": 50.0, "amplitude": 2.0, "offset": 6.0, "turnaround_fraction": 0.25,
        "duration_s": 0.5, "ramp_s": 0.1, "fade_s": 0.05}


def _bring_up(graph, profile, tmp_path):
    """Identify, check, run and learn on ``profile`` through ``graph``; what each step returned."""
    from piezo_bringup.session import Session
    stage = {"target_emulator" if graph == "bridge" else "loop_node": {"stage_profile": profile}}
    params = dict(stage, learning_node={"correction_dir": str(tmp_path / graph / "learned")})
    params.setdefault("loop_node", {})["require_model_check"] = True
    with Session(graph, params=params, log_dir=str(tmp_path / graph / "logs"), progress=False) as s:
        model = s.identify(model_path=str(tmp_path / graph / "model.yaml"), **IDENT_QUICK)
        check = s.check_model()
        run = s.run(SCAN, "composite_tuned", settle_s=0.25, quiet=True)
        learned = s.learn(SCAN, "composite", trials=2, settle_s=0.25, quiet=True)
    return model, check, run, learned


@pytest.mark.ros
def test_the_bridge_graph_identifies_checks_and_learns_exactly_as_the_simulation_does(ros, tmp_path):
    """The stage behind a real-time target is brought up through the loop as a simulated one is:
    identification, the model check, a closed loop on the model they measured and learning, each an
    experiment of the loop node over the authenticated bridge in real time.  The emulator's stage
    is the simulation's, so every number must be the simulation's, bit for bit."""
    sim = _bring_up("sim", "realistic", tmp_path)
    t0 = time.monotonic()
    bridge = _bring_up("bridge", "realistic", tmp_path)
    wall = time.monotonic() - t0
    (m_sim, c_sim, r_sim, l_sim), (m_br, c_br, r_br, l_br) = sim, bridge
    assert set(m_br) == set(m_sim)
    for k in m_sim:
        if k != "source":
            assert m_br[k] == m_sim[k], k
    ident = m_br["identification"]                      # the realistic stage's two modes, from the measurement
    assert ident["order"] == 4 and len(m_br["notches"]) == 2 and ident["warnings"]
    assert c_br == c_sim and c_br["basis"] == "check" and all(v["within"] for v in c_br["controllers"].values())
    assert "0 lost, 0 late samples" in r_br.message and r_br.success
    assert np.array_equal(r_br.position_um, r_sim.position_um) and np.array_equal(r_br.u_v, r_sim.u_v)
    assert r_br.metrics == r_sim.metrics
    # learning too: the learned trials draw their sensor noise from the correction's stream on both
    # (START tells the emulator), never from the noise of the trial the correction was learned from
    assert list(l_br.e_rms_um) == list(l_sim.e_rms_um) and len(l_br.e_rms_um) == 3
    assert l_br.correction_id == l_sim.correction_id != "" and list(l_br.floor_um) == list(l_sim.floor_um)
    assert l_br.e_rms_um[-1] < l_br.e_rms_um[0] / 1.5
    # paced by the wall clock: the excitations, the check's 4 s of noise and the trials are > 10 s of samples
    assert wall > 10.0


def test_fault_bridge_reconnects_after_the_target_restarts():
    """The target goes away (power cycle, crash) and comes back on its port: the client's next
    CONFIG finds it; meanwhile a clear TimeoutError, never a hang."""
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.notch import notch_sos
    from piezo_plant_sim.target import TargetEmulator
    _, m, (r, uff) = _composite_inputs(0.4)
    cfg, rec = _kernel(m, r, uff)

    def serve(port):
        t = TargetEmulator("paper_stage", port=port, key=KEY)
        stop = threading.Event()
        th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
        th.start()
        return t, stop, th

    t1, stop1, th1 = serve(0)
    port = t1.address[1]
    cli = BridgeClient(port=port, timeout_s=0.5, key=KEY)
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
                with pytest.raises(TimeoutError, match="did not answer HELLO"):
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
    peer = Peer(addr).open_session()
    s = peer.sock
    hb = lambda seq: peer.codec.encode(bp.HEARTBEAT, seq, struct.pack("<d", 1.0))   # noqa: E731
    peer.send(bp.CONFIG, bp.config_payload(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config()))
    s.sendto(hb(5), addr)
    assert wait_for_value(lambda: target.counts["ok"], 3)          # HELLO, CONFIG, the heartbeat
    bad = [hb(6)[:10],                                            # truncated
           hb(7)[:-1] + bytes([hb(7)[-1] ^ 0xFF]),                # wrong tag
           b"XXXX" + hb(8)[4:],                                   # wrong magic
           hb(9)[:4] + struct.pack("<H", 3) + hb(9)[6:],          # wrong version
           bp.encode(bp.HEARTBEAT, 10, struct.pack("<d", 1.0)),    # version 1, unauthenticated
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
    cli = BridgeClient(port=addr[1], key=KEY)
    stop = threading.Event()

    def spray():
        i = 0
        while not stop.is_set():
            foreign.sendto(peer.codec.encode(bp.TELEMETRY, i, bp.telemetry_payload(
                1, 0, np.zeros(5), np.zeros(5), np.zeros(5, np.uint32))), cli.sock.getsockname())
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
        peer.close()
        foreign.close()
    assert stats.dropped_frames > 0 and stats.lost_frames == 0
    assert np.array_equal(np.concatenate(got), rec.position_um)
    kinds = {k for k in target.counts if k.startswith("dropped: ")}
    assert len(kinds) >= 5, target.counts                         # the reasons are told apart
    assert target.counts["auth_rejected"] == 2 and target.counts["replay_rejected"] == 2
    assert target.counts["foreign_rejected"] == 1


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
    cli = BridgeClient(port=target.address[1], key=KEY)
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
    t = TargetEmulator("paper_stage", port=0, key=KEY)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    cli = BridgeClient(port=t.address[1], timeout_s=0.5, key=KEY)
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


# ---- protocol version 2: authentication and replay protection ------------------------------------------
def _config(m=None):
    from piezo_core.model_file import default_model_dict
    from piezo_feedback.controller_config import controller_config
    from piezo_feedback.notch import notch_sos
    cfg = controller_config(m or default_model_dict(), "composite")
    return bp.config_payload(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())


def _snapshot(t):
    """What would show that the target was moved: its loop (a CONFIG builds a new one), the PI
    gain, experiment state, servo, streamed samples, the output."""
    return (id(t.loop), t.loop.pi.params.kp if t.loop is not None else None, t.running, t.servo_on,
            len(t.buffer), getattr(t, "experiment", None), t.u_last, t.counts["ok"])


def _attack_frames(peer):
    """A CONFIG (other gains), START, STREAM and SERVO off, tagged in ``peer``'s session (not sent)."""
    pi = dict(zip(bp.PI_FIELDS, [9.0, 9.0, 5e-5, 0.0, 10.0, np.inf, 0, 0.0]))
    return [peer.frame(bp.CONFIG, bp.config_payload(20000.0, np.zeros((0, 6)), pi)),
            peer.frame(bp.START, bp.start_payload(99, 20000, 1)),
            peer.frame(bp.STREAM, bp.stream_payload(99, 0, np.full(200, 9.0), np.full(200, 10.0))),
            peer.frame(bp.SERVO, struct.pack("<I", 0))]


def _configured_peer(target):
    peer = Peer(target.address).open_session()
    peer.send(bp.CONFIG, _config())
    assert bp.parse_status(peer.codec.decode(peer.sock.recvfrom(65536)[0])[2])["auth_rejected"] == 0
    assert wait_for_value(lambda: target.counts["ok"], 2)        # counted just after the answer went out
    return peer


def _settle(target, count, want):
    assert wait_for_value(lambda: target.counts[count], want), dict(target.counts)
    time.sleep(0.05)                       # nothing else is pending on the socket


def _status(peer):
    """The target's counters as STATUS tells them (it answers a CONFIG of the legitimate peer with it)."""
    peer.sock.settimeout(0.05)
    try:
        while True:                                  # earlier answers still queued go first
            peer.sock.recvfrom(65536)
    except OSError:
        pass
    peer.sock.settimeout(2.0)
    peer.send(bp.CONFIG, _config())
    while True:
        ftype, _, p = peer.codec.decode(peer.sock.recvfrom(65536)[0])
        if ftype == bp.STATUS:
            return bp.parse_status(p)


def test_auth_wrong_key_moves_nothing_and_is_counted(target):
    from piezo_feedback.bridge import BridgeClient
    peer = _configured_peer(target)
    before = _snapshot(target)
    wrong = bytes(reversed(KEY))
    # a client with the wrong key: its HELLO is refused, it never gets a session
    cli = BridgeClient(port=target.address[1], key=wrong, timeout_s=0.3)
    with pytest.raises(TimeoutError, match="did not answer HELLO"):
        cli.configure(20000.0, np.zeros((0, 6)), dict(zip(bp.PI_FIELDS, [1, 1, 5e-5, 0, 10, np.inf, 0, 0])))
    cli.close()
    hellos = cli.hellos                     # sent again every 0.25 s until the timeout; each refused
    assert hellos >= 1
    # frames in the live session (its id is on the wire) tagged with a wrong key, from the peer's own address
    forger = bp.V2Codec(wrong, peer.codec.session)
    for i, f in enumerate(_attack_frames(peer)):
        ftype, seq = struct.unpack_from("<HI", f, 6)
        peer.sock.sendto(forger.encode(ftype, seq + 100, f[24:-32]), target.address)
    _settle(target, "auth_rejected", 4 + hellos)
    assert _snapshot(target) == before
    st = _status(peer)
    assert st["auth_rejected"] == 4 + hellos and st["replay_rejected"] == 0 and st["foreign_rejected"] == 0, st
    peer.close()


def test_forged_missing_tag_and_flipped_bits_move_nothing_and_are_counted(target):
    peer = _configured_peer(target)
    before = _snapshot(target)
    frames = _attack_frames(peer)
    forged = [f[:-32] for f in frames]                                       # the tag left off
    forged += [f[:30] + bytes([f[30] ^ 0x01]) + f[31:] for f in frames]      # one payload bit flipped
    forged += [f[:-1] + bytes([f[-1] ^ 0x80]) for f in frames]              # one tag bit flipped
    forged += [f[:16] + bytes([f[16] ^ 0x04]) + f[17:] for f in frames]      # one session-id bit flipped
    for f in forged:
        peer.sock.sendto(f, target.address)
    _settle(target, "auth_rejected", len(forged))
    assert _snapshot(target) == before
    assert _status(peer)["auth_rejected"] == len(forged) == 16
    peer.close()


def test_replayed_frames_in_the_same_and_in_a_new_session_move_nothing_and_are_counted(target):
    peer = _configured_peer(target)
    captured = [peer.send(bp.HEARTBEAT, struct.pack("<d", 1.0)) for _ in range(3)]
    captured.append(peer.frame(bp.SERVO, struct.pack("<I", 1)))
    peer.sock.sendto(captured[-1], target.address)                 # accepted once: servo stays on
    captured.insert(0, peer.frame(bp.CONFIG, _config()))
    peer.sock.sendto(captured[0], target.address)                  # a CONFIG, accepted once
    assert wait_for_value(lambda: target.counts["ok"], 7)         # HELLO, CONFIG, 3 HB, SERVO, CONFIG
    time.sleep(0.05)
    before = _snapshot(target)
    for f in captured:                                             # the same session: seq already seen
        peer.sock.sendto(f, target.address)
    _settle(target, "replay_rejected", len(captured))
    assert _snapshot(target) == before
    # a new session (the legitimate PC reconnects): the old session's frames are worth nothing
    peer.open_session()
    peer.send(bp.CONFIG, _config())
    assert wait_for_value(lambda: target.counts["ok"], 9)
    time.sleep(0.05)
    before = _snapshot(target)
    attack = captured
    for f in attack:
        peer.sock.sendto(f, target.address)
    _settle(target, "auth_rejected", len(attack))
    assert _snapshot(target) == before
    st = _status(peer)
    assert st["replay_rejected"] == len(captured) and st["auth_rejected"] == len(attack), st
    peer.close()


def test_forged_source_a_valid_tag_from_another_address_moves_nothing_and_is_counted(target):
    peer = _configured_peer(target)
    other = Peer(target.address)                  # another host on the network, replaying captured frames
    current = _attack_frames(peer)                # valid tags of the live session
    old_peer = Peer(target.address).open_session()  # an old session's frames (a valid tag, once)
    old = _attack_frames(old_peer)
    old_peer.close()
    assert wait_for_value(lambda: target.counts["ok"], 3)         # HELLO, CONFIG, the old peer's HELLO
    before = _snapshot(target)
    for f in current + old:
        other.sock.sendto(f, target.address)
    _settle(target, "dropped", len(current) + len(old))
    assert _snapshot(target) == before
    st = _status(peer)
    assert st["foreign_rejected"] == len(current) + len(old) == 8, st      # the address is checked first
    # ... and the live session still works for its owner
    peer.send(bp.SERVO, struct.pack("<I", 1))
    assert wait_for_value(lambda: target.counts["ok"], before[-1] + 2)
    other.close()
    peer.close()


def test_forged_and_replayed_telemetry_is_dropped_by_the_pc():
    """A hand-made target: the PC takes only its session's tagged, growing telemetry."""
    import socket
    from piezo_feedback.bridge import BridgeClient
    tsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tsock.bind(("127.0.0.1", 0))
    tsock.settimeout(2.0)
    cli = BridgeClient(port=tsock.getsockname()[1], key=KEY, timeout_s=2.0)
    n = 400
    done = {}

    def fake_target():
        data, pc = tsock.recvfrom(65536)
        _, _, nonce = bp.V2Codec(KEY).decode(data)
        tn = bytes(16)
        tsock.sendto(bp.V2Codec(KEY).encode(bp.WELCOME, 0, bp.welcome_payload(nonce, tn)), pc)
        codec = bp.V2Codec(*reversed(bp.derive_session(KEY, nonce, tn)))
        wrong = bp.V2Codec(bytes(reversed(KEY)), codec.session)
        tsock.recvfrom(65536)                                                   # CONFIG
        tsock.sendto(codec.encode(bp.STATUS, 0, bp.status_payload(
            frames_ok=2, frames_dropped=0, underrun_samples=0, servo_on=1, fault=0, auth_rejected=0,
            replay_rejected=0, foreign_rejected=0)), pc)
        tsock.recvfrom(65536)                                                   # START
        tsock.sendto(codec.encode(bp.STATUS, 1, bp.status_payload(
            frames_ok=3, frames_dropped=0, underrun_samples=0, servo_on=1, fault=0, auth_rejected=0,
            replay_rejected=0, foreign_rejected=0)), pc)
        tel = lambda c, seq, first, v: c.encode(bp.TELEMETRY, seq, bp.telemetry_payload(   # noqa: E731
            cli.experiment, first, np.full(200, v), np.full(200, v), np.zeros(200, np.uint32)))
        good0 = tel(codec, 0, 0, 1.0)
        tsock.sendto(tel(wrong, 0, 0, 66.0), pc)                                # forged: wrong key
        tsock.sendto(good0[:-32], pc)                                           # no tag
        tsock.sendto(good0, pc)
        tsock.sendto(good0, pc)                                                 # replayed
        tsock.sendto(tel(bp.V1Codec(), 1, 200, 77.0), pc)                       # version 1
        tsock.sendto(tel(codec, 1, 200, 2.0), pc)
        tsock.sendto(codec.encode(bp.STATUS, 2, bp.status_payload(
            frames_ok=9, frames_dropped=0, underrun_samples=0, servo_on=1, fault=0, auth_rejected=0,
            replay_rejected=0, foreign_rejected=0)), pc)
        done["ok"] = True
    th = threading.Thread(target=fake_target, daemon=True)
    th.start()
    got = []
    try:
        cli.configure(20000.0, np.zeros((0, 6)), dict(zip(bp.PI_FIELDS, [1, 1, 5e-5, 0, 10, np.inf, 0, 0])))
        stats = cli.run(np.zeros(n), np.zeros(n), 0, lambda first, u, y, f: got.append((first, y[0])))
    finally:
        th.join(5)
        cli.close()
        tsock.close()
    assert done and got == [(0, 1.0), (200, 2.0)]
    assert stats.auth_rejected == 3 and stats.replay_rejected == 1 and stats.dropped_frames == 4


def test_auth_protocol_test_vectors_match_the_document():
    """docs/bridge_protocol.md's test vectors, computed here by an independent implementation
    (hmac/struct by hand, not piezo_core's codec), and by the codec."""
    import hashlib
    import hmac
    import os
    key = bytes(range(32))
    cn, tn = bytes(range(16)), bytes(range(16, 32))
    ks = hmac.new(key, b"piezo-bridge v2 session key" + cn + tn, hashlib.sha256).digest()
    sid = int.from_bytes(hmac.new(key, b"piezo-bridge v2 session id" + cn + tn, hashlib.sha256).digest()[:8],
                         "little")
    payload = struct.pack("<d", 1.5)
    header = struct.pack("<IHHIIQ", 0x505A4252, 2, 5, 7, len(payload), sid)
    frame = header + payload + hmac.new(ks, header + payload, hashlib.sha256).digest()
    hello_hdr = struct.pack("<IHHIIQ", 0x505A4252, 2, 9, 0, 16, 0)
    hello = hello_hdr + cn + hmac.new(key, hello_hdr + cn, hashlib.sha256).digest()
    assert bp.derive_session(key, cn, tn) == (sid, ks)
    assert bp.V2Codec(ks, sid).encode(bp.HEARTBEAT, 7, payload) == frame
    assert bp.V2Codec(key).encode(bp.HELLO, 0, cn) == hello
    doc = open(os.path.join(os.path.dirname(__file__), "..", "docs", "bridge_protocol.md")).read()
    flat = "".join(doc.replace("`", "").split())
    for name, value in (("session key", ks.hex()), ("session id", "%016x" % sid), ("HELLO", hello.hex()),
                        ("HEARTBEAT", frame.hex())):
        assert value in flat, "docs/bridge_protocol.md lacks the %s test vector %s" % (name, value)


@pytest.mark.ros
def test_auth_the_hardware_graph_without_a_key_refuses_to_configure_and_says_why(ros, tmp_path):
    """Your own target, no key given: the loop node does not configure (nothing is sent to any
    target), the session says the loop node's own reason and stops every process it started."""
    from piezo_bringup.session import Session
    s = Session("hardware", log_dir=str(tmp_path), progress=False)
    with pytest.raises(RuntimeError, match=r"loop_node refused to configure in state unconfigured \(its log says "
                                           r"why\): configure failed: the bridge needs a key \(protocol version 2\)"):
        s.start()
    assert s.launcher is None                                # stopped again
    assert "configure failed" in (tmp_path / "loop_node.log").read_text()


@pytest.mark.ros
def test_the_hardware_graph_closes_loops_only_on_a_model_measured_against_the_stage(ros, tmp_path):
    """Your own target (here a target process started on its own port and key): before anything has
    measured the stage, the hardware graph refuses composite on the paper's stated model with what to
    do, and runs the feed-forward alone (open loop), in real time."""
    from piezo_bringup.launcher import Launcher
    from piezo_bringup.session import Session, SessionError
    from piezo_core.signals import Sine
    la = Launcher(log_dir=str(tmp_path / "target"))
    try:
        key = la.bridge_key_file()
        la.start("target_emulator", {"port": 47935, "key_file": key})
        la.wait_ready(60)
        with Session("hardware", params={"loop_node": {"bridge_port": 47935, "bridge_key_file": key}},
                     log_dir=str(tmp_path / "logs"), progress=False) as s:
            assert s.get_parameters("loop_node", "require_model_check") == {"require_model_check": True}
            with pytest.raises(SessionError, match="has not been measured against the stage") as refused:
                s.run(Sine(40.0, 1.0, 6.0, duration_s=0.3), "composite")
            assert refused.value.status == "refused"
            r = s.run(Sine(40.0, 1.0, 6.0, duration_s=0.3), "feedforward")
            assert r.success and r.position_um.size == 6000
    finally:
        la.stop()


def test_auth_key_files_are_checked_and_never_shown(tmp_path):
    import os
    good = bp.write_key(str(tmp_path / "bridge.key"))
    assert os.stat(good).st_mode & 0o777 == 0o600
    key = bp.load_key(good)
    assert len(key) == 32
    with pytest.raises(FileExistsError):
        bp.write_key(good)                                    # a key is never overwritten
    loose = tmp_path / "loose.key"
    loose.write_text(key.hex())
    for mode in (0o640, 0o604, 0o620):
        os.chmod(loose, mode)
        with pytest.raises(ValueError, match="group and others must have no access") as e:
            bp.load_key(str(loose))
        assert key.hex() not in str(e.value)
    os.chmod(loose, 0o600)
    assert bp.load_key(str(loose)) == key
    for text, why in (("zz" * 32, "hexadecimal"), ("ab" * 8 + "a", "hexadecimal"), ("ab" * 4, "at least 16")):
        loose.write_text(text)
        with pytest.raises(ValueError, match=why) as e:
            bp.load_key(str(loose))
        assert text not in str(e.value)
    with pytest.raises(ValueError, match="No such file"):
        bp.load_key(str(tmp_path / "missing.key"))
    assert key.hex() not in repr(bp.V2Codec(key))


def test_auth_version_1_only_when_allowed_and_on_loopback():
    from piezo_feedback.bridge import BridgeClient
    from piezo_plant_sim.target import TargetEmulator
    with pytest.raises(ValueError, match="needs a key"):
        TargetEmulator("paper_stage", port=0)
    with pytest.raises(ValueError, match="needs a key"):
        BridgeClient(port=47999)
    with pytest.raises(ValueError, match="loopback target only"):
        BridgeClient(host="192.0.2.7", port=47999, allow_v1=True)
    t = TargetEmulator("paper_stage", port=0, allow_v1=True)
    stop = threading.Event()
    th = threading.Thread(target=t.serve, args=(stop,), daemon=True)
    th.start()
    _, m, (r, uff) = _composite_inputs(0.4)
    cfg, rec = _kernel(m, r, uff)
    from piezo_feedback.notch import notch_sos
    cli = BridgeClient(port=t.address[1], allow_v1=True)
    v2 = BridgeClient(port=t.address[1], key=KEY, timeout_s=0.3)
    try:
        cli.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
        got = []
        cli.run(r, uff, 0, lambda first, u, y, f: got.append(y))
        with pytest.raises(TimeoutError):                    # a version 1 target does not speak version 2
            v2.configure(20000.0, notch_sos(cfg.notches, 20000.0), cfg.pi.wire_config())
    finally:
        cli.close()
        v2.close()
        stop.set()
        th.join(2)
        t.close()
    assert t.version == 1 and np.array_equal(np.concatenate(got), rec.position_um)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_v2_decoder_never_crashes(data):
    codec = bp.V2Codec(KEY, 5)
    try:
        bp.peek_header(data)
        codec.decode(data)
    except bp.FrameError:
        pass
