"""A real-time target emulator: the far end of the hardware bridge, on the simulated stage.

It does what a digital piezo controller does: takes the discretised notch/PI coefficients and
limits (CONFIG), buffers reference + feed-forward frames streamed ahead (STREAM), closes the
loop at the sample rate with the same compiled kernel as the loop node, paced by the wall
clock, and sends TELEMETRY frames back.  Malformed, wrong-CRC, duplicated, out-of-order and
foreign-source frames are dropped and counted.  Without a frame from the client for
``heartbeat_timeout_s`` it stops the experiment, ramps the output to ``safe_voltage_v`` at
``safe_slew_v_per_s`` and reports a FAULT; it never resumes by itself (a new START does).
Its sensor guard (piezo_feedback.guard, the target's own safety settings, never configured by
the PC) latches a NaN, out-of-range or stuck measurement: the output ramps to the same safe
voltage, the experiment stops once it is there, the telemetry up to that point is sent, then a
FAULT (code 2) with the reason.  SERVO off during an experiment ramps the output to the safe
voltage the same way and ends the experiment there (no FAULT: the PC asked for it).
A START resets the simulated stage to rest and draws its sensor noise from the stream START
names (that of a learned correction, else the profile's) -- simulation conveniences, so that
bridge and simulation runs of the same experiment give the same samples; real hardware cannot.

Protocol version 2 (given a ``key``): a client opens a session with HELLO (the target answers
WELCOME with its nonce) and its first frame in that session must be a CONFIG; from then on the
target obeys only frames of that session, from that address, with a valid tag and a growing
sequence number.  Everything else is refused and counted (``auth_rejected``,
``replay_rejected``, ``foreign_rejected`` in STATUS).  Version 1 (no key) only with
``allow_v1=True``, on loopback.
"""
import collections
import secrets
import select
import socket
import struct
import time

import numpy as np

from piezo_core import bridge_protocol as bp
from piezo_core.flags import FF_UNDERRUN, SAFE_RAMP
from piezo_core.validation import PiezoValueError
from piezo_core.sos import SosFilter
from piezo_core.stage import SimulatedStage
from piezo_feedback.guard import FAULT_FOLLOWING, FAULT_STOP, GuardParams
from piezo_feedback.kernel import MODE_OPEN, ClosedLoop
from piezo_feedback.pi import PIController, PIParams

__all__ = ["TargetEmulator", "warm_up_kernel"]


def warm_up_kernel(stage="paper_stage", guard=None):
    """Load (or compile) the loop kernel now, on a copy of the stage: a target that compiled during
    its first experiment would fall silent for seconds."""
    from piezo_core.model_file import default_model_dict
    from piezo_feedback.runner import SimulatedPlant
    plant = SimulatedPlant(stage)
    plant.warm_up(default_model_dict(), guard or GuardParams.for_stage(plant.stage))


class TargetEmulator:
    """UDP target on ``host:port`` (loopback only).  Call :meth:`serve` in a thread."""

    def __init__(self, stage="paper_stage", host="127.0.0.1", port=0, telemetry_samples=200,
                 heartbeat_timeout_s=0.5, safe_voltage_v=0.0, safe_slew_v_per_s=2000.0, chunk_samples=20,
                 guard=None, key=None, allow_v1=False, following_error_um=None):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the target emulator binds to loopback only, got host %r" % host)
        if key is None and not allow_v1:
            raise ValueError("the bridge target needs a key (protocol version 2); unauthenticated version 1 "
                             "only with allow_v1=True, on loopback")
        self.version = bp.VERSION_1 if key is None else bp.VERSION_2
        self._key = key
        self.hello_codec = bp.V2Codec(key) if key is not None else None
        self.codec = bp.V1Codec() if key is None else None      # version 2: the session's, after CONFIG
        self.handshakes = {}                                      # version 2: session id -> (address, codec)
        self.stage = stage if isinstance(stage, SimulatedStage) else SimulatedStage(stage)
        self.fs = self.stage.params.sample_rate_hz
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", int(port)))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.telemetry_samples = int(telemetry_samples)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.chunk = int(chunk_samples)
        fe = {} if following_error_um is None else {"following_error_um": following_error_um}
        self.guard = guard or GuardParams.for_stage(self.stage.params, safe_voltage_v=safe_voltage_v,
                                                    safe_slew_v_per_s=safe_slew_v_per_s, **fe)
        self.client = None
        self.loop = None
        self.running = False
        self.fault = 0
        self.servo_on = True
        self.last_rx = time.monotonic()
        self.rx_seq = bp.SeqCheck()
        self.tx_seq = collections.Counter()
        self.counts = collections.Counter()
        self.buffer = {}
        self.u_last = self.stage.params.dac_range_v[0]
        warm_up_kernel(self.stage.params, self.guard)

    # ---- frames in ---------------------------------------------------------------------------
    def _send(self, ftype, payload=b""):
        if self.client is not None:
            self.sock.sendto(self.codec.encode(ftype, self.tx_seq[ftype], payload), self.client)
            self.tx_seq[ftype] += 1

    def _status(self):
        c = self.counts
        self._send(bp.STATUS, bp.status_payload(
            self.version, frames_ok=c["ok"], frames_dropped=c["dropped"], underrun_samples=c["underrun_samples"],
            servo_on=self.servo_on, fault=self.fault, auth_rejected=c["auth_rejected"],
            replay_rejected=c["replay_rejected"], foreign_rejected=c["foreign_rejected"]))

    def poll(self):
        """Handle every datagram waiting on the socket."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            try:
                if self.version == bp.VERSION_1:
                    self._receive_v1(data, addr)
                else:
                    self._receive_v2(data, addr)
                self.counts["ok"] += 1
                self.last_rx = time.monotonic()
            except bp.FrameError as exc:
                self.counts["dropped"] += 1
                self.counts["dropped: " + str(exc).split(":")[0][:40]] += 1
                for kind, key in ((bp.AuthError, "auth_rejected"), (bp.ReplayError, "replay_rejected"),
                                  (bp.ForeignError, "foreign_rejected")):
                    if isinstance(exc, kind):
                        self.counts[key] += 1

    def _receive_v1(self, data, addr):
        ftype, seq, payload = self.codec.decode(data)
        if self.client is not None and addr != self.client and ftype != bp.CONFIG:
            raise bp.ForeignError("foreign source %s" % (addr,))
        if ftype != bp.CONFIG:
            self.rx_seq.check(ftype, seq)
        self._handle(ftype, payload, addr)
        if ftype == bp.CONFIG:                    # a (re)starting client counts from 0 again
            self.rx_seq.reset()
        self.rx_seq.accept(ftype, seq)

    def _receive_v2(self, data, addr):
        version, ftype, sid = bp.peek_header(data)
        if version == bp.VERSION_2 and ftype == bp.HELLO:
            _, _, payload = self.hello_codec.decode(data)
            self._hello(bp.parse_hello(payload), addr)
            return
        if self.codec is not None and sid == self.codec.session:
            if addr != self.client:
                raise bp.ForeignError("foreign source %s for the session of %s" % (addr, self.client))
            ftype, seq, payload = self.codec.decode(data)
            self.rx_seq.check(ftype, seq)
            self._handle(ftype, payload, addr)
            self.rx_seq.accept(ftype, seq)
            return
        if sid in self.handshakes:
            peer, codec = self.handshakes[sid]
            if addr != peer:
                raise bp.ForeignError("foreign source %s for the session opened by %s" % (addr, peer))
            ftype, seq, payload = codec.decode(data)
            if ftype != bp.CONFIG:
                raise bp.FrameError("a new session starts with CONFIG, got type %d" % ftype)
            self._handle(ftype, payload, addr, codec=codec)      # the session starts if CONFIG is taken
            del self.handshakes[sid]
            self.rx_seq.reset()
            self.rx_seq.accept(ftype, seq)
            return
        self.hello_codec.decode(data)       # raises what is wrong: malformed, version 1, unknown session, bad tag
        raise bp.AuthError("frame type %d outside a session (only HELLO opens one)" % ftype)

    def _hello(self, client_nonce, addr):
        if self.running:
            raise bp.FrameError("HELLO during an experiment")
        target_nonce = secrets.token_bytes(bp.NONCE_BYTES)
        sid, session_key = bp.derive_session(self._key, client_nonce, target_nonce)
        self.handshakes[sid] = (addr, bp.V2Codec(session_key, sid))
        while len(self.handshakes) > 8:                               # the oldest unfinished handshakes go
            del self.handshakes[next(iter(self.handshakes))]
        self.sock.sendto(self.hello_codec.encode(bp.WELCOME, 0, bp.welcome_payload(client_nonce, target_nonce)),
                         addr)

    def _handle(self, ftype, payload, addr, codec=None):
        if ftype == bp.CONFIG:
            fs, sos, pi = bp.parse_config(payload)
            if abs(fs - self.fs) > 1e-9:
                raise bp.FrameError("CONFIG at %g Hz, the target runs at %g Hz" % (fs, self.fs))
            if self.running:
                raise bp.FrameError("CONFIG during an experiment")
            lo, hi = self.stage.params.dac_range_v
            if not lo <= pi["u_min_v"] < pi["u_max_v"] <= hi:
                raise bp.FrameError("CONFIG refused: command range [%g, %g] V beyond the amplifier input range "
                                    "[%g, %g] V" % (pi["u_min_v"], pi["u_max_v"], lo, hi))
            try:
                self.loop = ClosedLoop(SosFilter(sos, fs), PIController(PIParams.from_wire_config(pi, fs)),
                                       self.stage, self.guard)
            except PiezoValueError as exc:
                raise bp.FrameError("CONFIG refused: %s" % exc) from None
            self.client = addr
            if codec is not None:                   # version 2: the session that sent it is the session now
                self.codec = codec
                self.tx_seq.clear()                 # each session counts from 0
            self._status()
        elif self.loop is None:
            raise bp.FrameError("frame before CONFIG")
        elif ftype == bp.START:
            exp, total, mode, stream = bp.parse_start(payload)
            self.stage.set_noise_stream(stream)     # as the simulated plant draws it (a learned correction's)
            self.loop.reset()
            self.experiment, self.total, self.mode = exp, total, mode
            self.done = 0
            self.buffer = {}
            self.pending = []
            self.fault = 0
            self.running = True
            self.t_start = None
            self._status()
        elif ftype == bp.STREAM:
            exp, first, r, uff = bp.parse_stream(payload)
            if not self.running or exp != self.experiment:
                raise bp.FrameError("STREAM for experiment %d, running %s" % (exp, getattr(self, "experiment", None)))
            self.buffer[first] = (r, uff)
        elif ftype == bp.SERVO:
            (on,) = struct.unpack("<I", payload[:4])
            self.servo_on = bool(on)
            if self.running and not on:          # stop now: ramp to the safe voltage, then end the experiment
                self.loop.guard.trip(self.loop.sample_index)
            self._status()
        elif ftype == bp.HEARTBEAT:
            pass

    # ---- the real-time loop ------------------------------------------------------------------
    def _take(self, n):
        """Reference and u_ff for the next n samples from the stream buffer; missing ones are underruns."""
        r = np.empty(n)
        uff = np.empty(n)
        flags = np.zeros(n, dtype=np.uint32)
        i = 0
        while i < n:
            k = self.done + i
            blk = None
            for first in list(self.buffer):
                br, bu = self.buffer[first]
                if first <= k < first + br.size:
                    blk = (first, br, bu)
                    break
            if blk is None:
                m = n - i
                r[i:] = getattr(self, "r_last", 0.0)
                uff[i:] = getattr(self, "uff_last", 0.0)
                flags[i:] = FF_UNDERRUN
                self.counts["underrun_samples"] += m
                break
            first, br, bu = blk
            m = min(n - i, first + br.size - k)
            r[i:i + m] = br[k - first:k - first + m]
            uff[i:i + m] = bu[k - first:k - first + m]
            if k - first + m >= br.size:
                del self.buffer[first]
            i += m
        self.r_last, self.uff_last = r[-1], uff[-1]
        return r, uff, flags

    def _run_chunk(self, n):
        r, uff, extra = self._take(n)
        rec = self.loop.run(r, uff, self.mode if self.servo_on else MODE_OPEN)
        self.u_last = float(rec.u_v[-1])
        self.pending.append((rec.u_v, rec.position_um, rec.flags | extra))
        self.done += n
        at_safe = self.loop.fault != 0 and not (int(rec.flags[-1]) & SAFE_RAMP)   # faulted/stopped, ramp done
        guard_fault = at_safe and self.loop.fault != FAULT_STOP       # a sensor fault or a following error
        if at_safe:
            self.total = self.done          # the experiment ends here; what was run is sent
        buffered = sum(p[0].size for p in self.pending)
        if buffered >= self.telemetry_samples or self.done >= self.total:
            u, y, f = (np.concatenate([p[i] for p in self.pending]) for i in range(3))
            first = self.done - u.size
            m = self.telemetry_samples
            cut = u.size if self.done >= self.total else (u.size // m) * m    # whole frames, the rest waits
            for a in range(0, cut, m):
                b = min(a + m, cut)
                self._send(bp.TELEMETRY, bp.telemetry_payload(self.experiment, first + a, u[a:b], y[a:b], f[a:b]))
            self.pending = [(u[cut:], y[cut:], f[cut:])] if cut < u.size else []
        if guard_fault:
            self.fault = bp.FAULT_FOLLOWING if self.loop.fault == FAULT_FOLLOWING else bp.FAULT_SENSOR
            self.counts["following_faults" if self.fault == bp.FAULT_FOLLOWING else "sensor_faults"] += 1
            self._send(bp.FAULT, struct.pack("<I", self.fault) + (
                "%s; output ramped to %g V" % (self.loop.guard.describe(), self.guard.safe_voltage_v)).encode())
        if self.done >= self.total:
            self.running = False
            self._status()

    def _safe_ramp(self):
        """Heartbeat lost: stop, ramp the output to the safe voltage at a bounded slew, report."""
        self.running = False
        self.fault = bp.FAULT_HEARTBEAT_LOST
        self.loop.guard.trip(self.loop.sample_index)     # the guard's ramp, as after any other stop
        while True:                       # the PC is gone: no pacing to keep, ramp at once
            rec = self.loop.run(np.zeros(self.chunk), np.zeros(self.chunk), MODE_OPEN)
            if not int(rec.flags[-1]) & SAFE_RAMP:
                break
        # hold until the delayed command has reached the amplifier
        self.loop.run(np.zeros(self.stage.params.delay_samples + 2), None, MODE_OPEN)
        self.u_last = float(rec.u_v[-1])
        self.counts["safe_ramps"] += 1
        self._send(bp.FAULT, struct.pack("<I", self.fault) + b"heartbeat lost: output ramped to the safe voltage")

    def serve(self, stop, idle_sleep_s=0.0005):
        """Run until ``stop.is_set()``."""
        while not stop.is_set():
            self.poll()
            now = time.monotonic()
            if self.running:
                if self.t_start is None:
                    if 0 not in self.buffer:      # the sample clock starts with the first streamed samples
                        time.sleep(idle_sleep_s)
                        if now - self.last_rx > self.heartbeat_timeout_s:
                            self._safe_ramp()
                        continue
                    self.t_start = now
                if now - self.last_rx > self.heartbeat_timeout_s:
                    self._safe_ramp()
                    continue
                due = min(int((now - self.t_start) * self.fs), self.total) - self.done
                while due > 0 and self.running:      # a fault ends the experiment within a chunk: nothing after it
                    n = min(self.chunk, due)
                    self._run_chunk(n)
                    due -= n
                next_t = self.t_start + (self.done + self.chunk) / self.fs
                time.sleep(max(0.0, min(next_t - time.monotonic(), 0.002)))
            else:                                    # idle: sleep until a datagram comes (or 10 ms)
                select.select([self.sock], [], [], 0.01)

    def close(self):
        self.sock.close()
