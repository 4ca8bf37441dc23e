"""Bridge client: the PC side of the hardware bridge (protocol: piezo_core.bridge_protocol).

A PC cannot close a 20 kHz loop over a network in Python, so, as real digital piezo
controllers do, the target closes it: the client downloads the discretised notch/PI and limits
(CONFIG), starts an experiment (START), streams reference + u_ff frames ``lookahead_s`` ahead
of the target's progress (STREAM), sends heartbeats, and reassembles the TELEMETRY frames.
It reports lost telemetry frames (sequence gaps), late samples (the target's underruns) and
dropped frames; a missing target is a TimeoutError.  A FAULT from the target during a run ends
it: :meth:`BridgeClient.run` returns with ``fault`` set to the target's reason, after every
telemetry frame that came before it was delivered (the target sends them first).

Protocol version 2 (the default, ``key`` given): every :meth:`BridgeClient.configure` opens a
new session (HELLO / WELCOME, fresh nonces) before its CONFIG, so a restarted target is found
again and frames captured in an earlier session are worth nothing.  Telemetry, STATUS and
FAULT are accepted only with the session's valid tag, from the target's address, with a
growing sequence number; anything else is dropped and counted.  Version 1 (no key) only with
``allow_v1=True`` and a loopback target.
"""
import secrets
import socket
import struct
import time

import numpy as np

from piezo_core import bridge_protocol as bp

__all__ = ["BridgeClient", "BridgeRun"]

HELLO_RESEND_S = 0.25           # a HELLO not answered is sent again after this long (until timeout_s)


class BridgeRun:
    """Counters of one bridge experiment."""

    def __init__(self):
        self.lost_frames = 0
        self.late_samples = 0
        self.dropped_frames = 0
        self.target_dropped = 0
        self.frames_received = 0
        self.auth_rejected = 0           # of the dropped frames: without a valid tag of this session
        self.replay_rejected = 0         # ... with a sequence number already seen
        self.fault = ""              # the target's FAULT text, if it ended the run


class BridgeClient:
    """The PC end of the bridge to the target at ``host:port``.

    ``key``: the pre-shared key (bytes, e.g. :func:`piezo_core.bridge_protocol.load_key`), for
    protocol version 2.  Without it, ``allow_v1=True`` speaks the unauthenticated version 1, to a
    loopback target only.
    """

    def __init__(self, host="127.0.0.1", port=47800, frame_samples=200, lookahead_s=0.25, heartbeat_s=0.05,
                 timeout_s=2.0, key=None, allow_v1=False):
        if key is None and not allow_v1:
            raise ValueError("the bridge needs a key (protocol version 2): give bridge_key_file; unauthenticated "
                             "version 1 only when allowed (allow_v1), on loopback")
        if key is None and not bp.is_loopback(host):
            raise ValueError("unauthenticated bridge protocol version 1 is for a loopback target only, got %s"
                             % host)
        self.target = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1" if bp.is_loopback(host) else "0.0.0.0", 0))
        self.sock.settimeout(0.005)
        self.frame_samples = int(frame_samples)
        self.lookahead_s = float(lookahead_s)
        self.heartbeat_s = float(heartbeat_s)
        self.timeout_s = float(timeout_s)
        self.hello_codec = bp.V2Codec(key) if key is not None else None
        self._key = key
        self.codec = bp.V1Codec() if key is None else None      # version 2: the session's
        self.seq = {}
        self.rx_seq = bp.SeqCheck()
        self.hellos = 0
        self.experiment = 0

    @property
    def version(self):
        return bp.VERSION_1 if self.hello_codec is None else bp.VERSION_2

    def _send(self, ftype, payload=b""):
        s = self.seq.get(ftype, 0)
        self.sock.sendto(self.codec.encode(ftype, s, payload), self.target)
        self.seq[ftype] = s + 1

    def _datagram(self):
        try:
            data, addr = self.sock.recvfrom(65536)
        except socket.timeout:
            return None, None
        return data, addr

    def _recv(self, stats=None):
        """One decoded frame of the target's session, or None (dropping and counting anything else)."""
        data, addr = self._datagram()
        if data is None:
            return None
        try:
            if addr[1] != self.target[1]:
                raise bp.ForeignError("foreign source %s" % (addr,))
            ftype, seq, payload = self.codec.decode(data)
            self.rx_seq.check(ftype, seq)
            self.rx_seq.accept(ftype, seq)
            return ftype, seq, payload
        except bp.FrameError as exc:
            if stats is not None:
                stats.dropped_frames += 1
                stats.auth_rejected += isinstance(exc, bp.AuthError)
                stats.replay_rejected += isinstance(exc, bp.ReplayError)
            return None

    def _wait_status(self, what):
        end = time.monotonic() + self.timeout_s
        while time.monotonic() < end:
            f = self._recv()
            if f is not None and f[0] == bp.STATUS:
                return bp.parse_status(f[2])
            if f is not None and f[0] == bp.FAULT:
                raise RuntimeError("target fault: %s" % f[2][4:].decode(errors="replace"))
        raise TimeoutError("target %s:%d did not answer %s within %.1f s" % (self.target + (what, self.timeout_s)))

    def _open_session(self):
        """HELLO with a fresh nonce; the WELCOME that echoes it (tagged with the key) gives the session."""
        nonce = secrets.token_bytes(bp.NONCE_BYTES)
        end = time.monotonic() + self.timeout_s
        resend = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= resend:          # UDP: a HELLO (or its WELCOME) may be lost; same nonce again
                self.sock.sendto(self.hello_codec.encode(bp.HELLO, self.hellos, bp.hello_payload(nonce)),
                                 self.target)
                self.hellos += 1
                resend = time.monotonic() + HELLO_RESEND_S
            data, addr = self._datagram()
            if data is None or addr[1] != self.target[1]:
                continue
            try:
                ftype, _, payload = self.hello_codec.decode(data)
                if ftype != bp.WELCOME:
                    continue
                echoed, target_nonce = bp.parse_welcome(payload)
            except bp.FrameError:
                continue                            # an old session's frame, a forgery: not the answer
            if echoed != nonce:
                continue                            # an answer to an earlier HELLO
            sid, session_key = bp.derive_session(self._key, nonce, target_nonce)
            self.codec = bp.V2Codec(session_key, sid)
            self.seq = {}
            self.rx_seq.reset()
            return
        raise TimeoutError("target %s:%d did not answer HELLO within %.1f s (is it running, with the same key?)"
                           % (self.target + (self.timeout_s,)))

    def configure(self, sample_rate_hz, sos, pi):
        """Download the notch sections and the PI (a mapping of ``bp.PI_FIELDS``, e.g.
        ``PIParams.wire_config()``); waits for the target's STATUS.  Version 2: in a new session."""
        self.fs = float(sample_rate_hz)
        if self.version == bp.VERSION_2:
            self._open_session()
        else:
            self.rx_seq.reset()
        self._send(bp.CONFIG, bp.config_payload(sample_rate_hz, sos, pi))
        self._wait_status("CONFIG")

    def servo(self, on):
        """SERVO on/off; off during an experiment makes the target ramp its output to the safe
        voltage and end the experiment there."""
        self._send(bp.SERVO, struct.pack("<I", 1 if on else 0))

    def run(self, r, uff, mode, on_samples, should_stop=None):
        """Run one experiment of the samples ``r`` (reference, um) and ``uff`` (feed-forward, V); see
        :meth:`run_stream`."""
        r, uff = np.asarray(r, dtype=float), np.asarray(uff, dtype=float)
        return self.run_stream(r.size, lambda a, n: (r[a:a + n], uff[a:a + n]), mode, on_samples, should_stop)

    def run_stream(self, total, source, mode, on_samples, should_stop=None, noise_stream=0):
        """Run one experiment of ``total`` samples; ``source(first, n)`` gives the next ``(reference,
        u_ff)`` samples, asked for in order and only ``lookahead_s`` ahead of the target (constant
        memory, whatever the length); ``on_samples(first, u, y, flags)`` gets telemetry in order.
        Returns BridgeRun.  ``noise_stream``: told the target in START (an experiment with a learned
        correction, :func:`piezo_core.stage.noise_stream`; a simulated target draws its noise from it).

        ``should_stop()`` true aborts the run: the target is told servo off (it ramps to its
        safe output) and a RuntimeError says at which sample.
        """
        self.experiment += 1
        total = int(total)
        stats = BridgeRun()
        self._send(bp.START, bp.start_payload(self.experiment, total, mode, noise_stream))
        status0 = self._wait_status("START")
        # the target's clock starts with the first STREAM frame: the first lookahead is computed first
        sent = 0
        first_frames = []
        while sent < min(total, int(self.lookahead_s * self.fs)):
            n = min(self.frame_samples, total - sent)
            first_frames.append(bp.stream_payload(self.experiment, sent, *source(sent, n)))
            sent += n
        t0 = time.monotonic()
        for payload in first_frames:
            self._send(bp.STREAM, payload)
        del first_frames
        received = 0
        last_seq = None
        last_hb = 0.0
        held = {}
        deadline = t0 + total / self.fs + 10.0
        heard = time.monotonic()                 # the last frame from the target
        while received < total:
            if should_stop is not None and should_stop():
                self.servo(False)
                raise RuntimeError("bridge run stopped at sample %d of %d: target told servo off" % (received, total))
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError("bridge: %d of %d samples received" % (received, total))
            ahead = min(total, int((now - t0 + self.lookahead_s) * self.fs))
            while sent < ahead:
                n = min(self.frame_samples, total - sent)
                r, uff = source(sent, n)
                self._send(bp.STREAM, bp.stream_payload(self.experiment, sent, r, uff))
                sent += n
            if now - last_hb >= self.heartbeat_s:
                self._send(bp.HEARTBEAT, struct.pack("<d", now))
                last_hb = now
            f = self._recv(stats)
            if f is None:
                if time.monotonic() - heard > self.timeout_s:
                    raise TimeoutError("bridge: target %s:%d silent for %.1f s at sample %d of %d"
                                       % (self.target + (self.timeout_s, received, total)))
                continue
            heard = time.monotonic()
            ftype, seq, payload = f
            if ftype == bp.FAULT:
                # every frame before it was delivered as it came (the target sends them first)
                stats.fault = "target fault: %s" % payload[4:].decode(errors="replace")
                return stats
            if ftype != bp.TELEMETRY:
                continue
            exp, first, u, y, flags = bp.parse_telemetry(payload)
            if exp != self.experiment:
                continue
            if last_seq is not None and seq != last_seq + 1:
                stats.lost_frames += max(seq - last_seq - 1, 0)
            last_seq = seq
            stats.frames_received += 1
            held[first] = (u, y, flags)
            while received in held:
                u, y, flags = held.pop(received)
                on_samples(received, u, y, flags)
                received += u.size
        status = self._wait_status("the end of the experiment")
        stats.late_samples = int(status["underrun_samples"] - status0["underrun_samples"])
        stats.target_dropped = int(status["frames_dropped"] - status0["frames_dropped"])
        return stats

    def close(self):
        self.sock.close()
