"""Bridge client: the PC side of the hardware bridge (protocol: piezo_core.bridge_protocol).

A PC cannot close a 20 kHz loop over a network in Python, so, as real digital piezo
controllers do, the target closes it: the client downloads the discretised notch/PI and limits
(CONFIG), starts an experiment (START), streams reference + u_ff frames ``lookahead_s`` ahead
of the target's progress (STREAM), sends heartbeats, and reassembles the TELEMETRY frames.
It reports lost telemetry frames (sequence gaps), late samples (the target's underruns) and
dropped frames; a missing target is a TimeoutError.  A FAULT from the target during a run ends
it: :meth:`BridgeClient.run` returns with ``fault`` set to the target's reason, after every
telemetry frame that came before it was delivered (the target sends them first).
"""
import socket
import struct
import time


from piezo_core import bridge_protocol as bp

__all__ = ["BridgeClient", "BridgeRun"]


class BridgeRun:
    """Counters of one bridge experiment."""

    def __init__(self):
        self.lost_frames = 0
        self.late_samples = 0
        self.dropped_frames = 0
        self.target_dropped = 0
        self.frames_received = 0
        self.fault = ""              # the target's FAULT text, if it ended the run


class BridgeClient:
    def __init__(self, host="127.0.0.1", port=47800, frame_samples=200, lookahead_s=0.25, heartbeat_s=0.05,
                 timeout_s=2.0):
        self.target = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.frame_samples = int(frame_samples)
        self.lookahead_s = float(lookahead_s)
        self.heartbeat_s = float(heartbeat_s)
        self.timeout_s = float(timeout_s)
        self.seq = {}
        self.experiment = 0

    def _send(self, ftype, payload=b""):
        s = self.seq.get(ftype, 0)
        self.sock.sendto(bp.encode(ftype, s, payload), self.target)
        self.seq[ftype] = s + 1

    def _recv(self, stats=None):
        """One decoded frame from the target, or None (dropping and counting anything malformed)."""
        try:
            data, addr = self.sock.recvfrom(65536)
        except socket.timeout:
            return None
        try:
            if addr[1] != self.target[1]:
                raise bp.FrameError("foreign source %s" % (addr,))
            return bp.decode(data)
        except bp.FrameError:
            if stats is not None:
                stats.dropped_frames += 1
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

    def configure(self, sample_rate_hz, sos, pi):
        """Download the notch sections and the PI (a mapping of ``bp.PI_FIELDS``, e.g.
        ``PIParams.wire_config()``); waits for the target's STATUS."""
        self.fs = float(sample_rate_hz)
        self._send(bp.CONFIG, bp.config_payload(sample_rate_hz, sos, pi))
        self._wait_status("CONFIG")

    def servo(self, on):
        """SERVO on/off; off during an experiment makes the target ramp its output to the safe
        voltage and end the experiment there."""
        self._send(bp.SERVO, struct.pack("<I", 1 if on else 0))

    def run(self, r, uff, mode, on_samples, should_stop=None):
        """Run one experiment; ``on_samples(first, u, y, flags)`` gets telemetry in order.  Returns BridgeRun.

        ``should_stop()`` true aborts the run: the target is told servo off (it ramps to its
        safe output) and a RuntimeError says at which sample.
        """
        self.experiment += 1
        total = r.size
        stats = BridgeRun()
        self._send(bp.START, bp.start_payload(self.experiment, total, mode))
        status0 = self._wait_status("START")
        t0 = time.monotonic()
        sent = 0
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
                self._send(bp.STREAM, bp.stream_payload(self.experiment, sent, r[sent:sent + n], uff[sent:sent + n]))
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
