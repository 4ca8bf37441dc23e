"""Wire protocol between the PC (bridge client) and a real-time target that closes the loop.

Specified in ``docs/bridge_protocol.md``; this module is the one implementation both sides use.
UDP datagrams, little-endian.  Two framings:

* **version 2** (the default): authenticated.  Header ``magic u32, version u16 = 2, type u16,
  seq u32, length u32, session u64`` (24 bytes), the payload, then a 32-byte HMAC-SHA256 tag
  over header and payload.  HELLO / WELCOME (a nonce each way) are tagged with the pre-shared
  key and carry session 0; they agree a per-session key and id (:func:`derive_session`) with
  which every other frame of the session is tagged.  Sequence numbers only grow within a
  session, so a captured frame replayed in the same session is refused by its ``seq``, in a new
  one by its tag.  :class:`V2Codec`.
* **version 1**: CRC-32 only, no authentication; only when explicitly allowed, on loopback.
  Header ``magic, version = 1, type, seq, length, crc32`` (20 bytes), then the payload.
  :class:`V1Codec`; the module's :func:`encode` / :func:`decode` are version 1.

Types: CONFIG=1 START=2 STREAM=3 TELEMETRY=4 HEARTBEAT=5 SERVO=6 FAULT=7 STATUS=8 HELLO=9
WELCOME=10 (the last two in version 2 only).  Payloads (f64 = float64, u32/u64 unsigned):

* CONFIG:    f64 sample_rate_hz, u32 n_sections, u32 reserved, f64[6 n] sos, f64[8] pi: the PI
             values named in ``PI_FIELDS``, in that order (kp V/um, ki V/(um s), dt_s, u_min_v,
             u_max_v, du_max_v per sample (inf: none), anti_windup 0 none / 1 conditional /
             2 back-calculation, kb 1/s)
* START:     u64 experiment (an id), u64 total_samples, u32 mode (0 closed, 1 open), u32 reserved;
             for an experiment with a learned correction also u64 noise_stream (32 bytes): the
             sensor-noise stream a simulated target draws from (``piezo_core.stage.noise_stream``),
             ignored by a target with a real sensor
* STREAM:    u64 experiment, u64 first_sample, u32 n, u32 reserved, f64[n] reference_um, f64[n] u_ff_v
* TELEMETRY: u64 experiment, u64 first_sample, u32 n, u32 reserved, f64[n] u_v, f64[n] position_um,
             u32[n] flags
* HEARTBEAT: f64 sender time, s
* SERVO:     u32 on (1) / off (0)
* FAULT:     u32 code, then UTF-8 text
* STATUS:    u64 frames_ok, u64 frames_dropped, u64 underrun_samples, u32 servo_on, u32 fault;
             version 2 adds u64 auth_rejected, u64 replay_rejected, u64 foreign_rejected
* HELLO:     u8[16] client nonce
* WELCOME:   u8[16] client nonce (echoed), u8[16] target nonce
"""
import hmac
import ipaddress
import os
import secrets
import stat
import struct
import zlib

import numpy as np

from .validation import PiezoValueError

__all__ = ["MAGIC", "VERSION", "VERSION_1", "VERSION_2", "CONFIG", "START", "STREAM", "TELEMETRY", "HEARTBEAT",
           "SERVO", "FAULT", "STATUS", "HELLO", "WELCOME", "FrameError", "AuthError", "ReplayError", "ForeignError",
           "encode", "decode", "V1Codec", "V2Codec", "SeqCheck", "peek_header", "derive_session", "hello_payload",
           "parse_hello",
           "welcome_payload", "parse_welcome", "load_key", "write_key", "is_loopback", "NONCE_BYTES", "TAG_BYTES",
           "config_payload", "parse_config", "start_payload", "parse_start", "stream_payload", "parse_stream",
           "telemetry_payload", "parse_telemetry", "MAX_FRAME_BYTES", "FAULT_HEARTBEAT_LOST", "FAULT_SENSOR",
           "FAULT_UNDERRUN", "FAULT_FOLLOWING", "PI_FIELDS", "STATUS_FIELDS", "STATUS_FIELDS_V2", "status_payload",
           "parse_status"]

MAGIC = 0x505A4252
VERSION_1, VERSION_2 = 1, 2
VERSION = VERSION_2
CONFIG, START, STREAM, TELEMETRY, HEARTBEAT, SERVO, FAULT, STATUS, HELLO, WELCOME = range(1, 11)
_TYPES_V1 = frozenset(range(1, 9))
_TYPES_V2 = frozenset(range(1, 11))
_HDR = struct.Struct("<IHHIII")          # version 1: ... crc32
_HDR2 = struct.Struct("<IHHIIQ")         # version 2: ... session
_PEEK = struct.Struct("<IHH")
HEADER_BYTES = _HDR.size
HEADER_BYTES_V2 = _HDR2.size
TAG_BYTES = 32
NONCE_BYTES = 16
MIN_KEY_BYTES = 16
MAX_FRAME_BYTES = 60000
FAULT_HEARTBEAT_LOST, FAULT_SENSOR, FAULT_UNDERRUN, FAULT_FOLLOWING = 1, 2, 3, 4
# the PI section of CONFIG, in wire order (the protocol's own layout, not any program's)
PI_FIELDS = ("kp", "ki", "dt_s", "u_min_v", "u_max_v", "du_max_v", "anti_windup", "kb")
# STATUS, in wire order; version 2 appends the counts of refused frames
STATUS_FIELDS = ("frames_ok", "frames_dropped", "underrun_samples", "servo_on", "fault")
STATUS_FIELDS_V2 = STATUS_FIELDS + ("auth_rejected", "replay_rejected", "foreign_rejected")
_STATUS = struct.Struct("<QQQII")
_STATUS_V2 = struct.Struct("<QQQIIQQQ")
_KDF_KEY = b"piezo-bridge v2 session key"
_KDF_ID = b"piezo-bridge v2 session id"


class FrameError(PiezoValueError):
    """A frame that must be dropped (and counted): says why."""


class AuthError(FrameError):
    """A frame without a valid tag for the session it names (or unauthenticated where that is refused)."""


class ReplayError(FrameError):
    """A frame whose sequence number is not greater than the last accepted one of its type."""


class ForeignError(FrameError):
    """A frame from an address other than the session's peer."""


def is_loopback(host):
    """True for 127.0.0.0/8, ::1 and "localhost"."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def peek_header(data):
    """(version, type, session) of a datagram, for dispatch (session None for version 1); FrameError
    if it cannot be a frame.  Nothing is verified: decode with the session's codec."""
    if len(data) < _PEEK.size:
        raise FrameError("truncated: %d bytes" % len(data))
    magic, version, ftype = _PEEK.unpack_from(data)
    if magic != MAGIC:
        raise FrameError("bad magic 0x%08x" % magic)
    session = None
    if version == VERSION_2 and len(data) >= HEADER_BYTES_V2:
        session = _HDR2.unpack_from(data)[5]
    return version, ftype, session


class V1Codec:
    """Version 1 framing: CRC-32, no authentication (loopback only, when explicitly allowed)."""

    version = VERSION_1
    session = 0

    def encode(self, ftype, seq, payload=b""):
        if ftype not in _TYPES_V1:
            raise FrameError("unknown frame type %r" % (ftype,))
        payload = bytes(payload)
        if HEADER_BYTES + len(payload) > MAX_FRAME_BYTES:
            raise FrameError("frame of %d bytes exceeds %d" % (HEADER_BYTES + len(payload), MAX_FRAME_BYTES))
        hdr = _HDR.pack(MAGIC, VERSION_1, ftype, seq & 0xFFFFFFFF, len(payload), 0)
        crc = zlib.crc32(payload, zlib.crc32(hdr)) & 0xFFFFFFFF
        return _HDR.pack(MAGIC, VERSION_1, ftype, seq & 0xFFFFFFFF, len(payload), crc) + payload

    def decode(self, data):
        """(type, seq, payload) of a datagram; raises FrameError for anything malformed."""
        if len(data) < HEADER_BYTES:
            raise FrameError("truncated: %d bytes, header needs %d" % (len(data), HEADER_BYTES))
        magic, version, ftype, seq, length, crc = _HDR.unpack_from(data)
        if magic != MAGIC:
            raise FrameError("bad magic 0x%08x" % magic)
        if version != VERSION_1:
            raise FrameError("unsupported version %d (this side speaks version 1)" % version)
        if ftype not in _TYPES_V1:
            raise FrameError("unknown frame type %d" % ftype)
        if length != len(data) - HEADER_BYTES:
            raise FrameError("length field %d, payload has %d bytes" % (length, len(data) - HEADER_BYTES))
        payload = bytes(data[HEADER_BYTES:])
        hdr0 = _HDR.pack(magic, version, ftype, seq, length, 0)
        if zlib.crc32(payload, zlib.crc32(hdr0)) & 0xFFFFFFFF != crc:
            raise FrameError("CRC mismatch")
        return ftype, seq, payload


class V2Codec:
    """Version 2 framing: every frame tagged with HMAC-SHA256.

    ``key`` is the pre-shared key (for HELLO / WELCOME, ``session`` 0) or a session key from
    :func:`derive_session` (with its ``session`` id).  :meth:`decode` accepts only frames that name
    this codec's session and carry its valid tag.
    """

    version = VERSION_2

    def __init__(self, key, session=0):
        key = bytes(key)
        if len(key) < MIN_KEY_BYTES:
            raise PiezoValueError("a bridge key needs at least %d bytes, got %d" % (MIN_KEY_BYTES, len(key)))
        self._key = key
        self.session = int(session)

    def __repr__(self):                     # never shows the key
        return "V2Codec(session=0x%016x)" % self.session

    def tag(self, data):
        return hmac.digest(self._key, data, "sha256")

    def encode(self, ftype, seq, payload=b""):
        if ftype not in _TYPES_V2:
            raise FrameError("unknown frame type %r" % (ftype,))
        payload = bytes(payload)
        size = HEADER_BYTES_V2 + len(payload) + TAG_BYTES
        if size > MAX_FRAME_BYTES:
            raise FrameError("frame of %d bytes exceeds %d" % (size, MAX_FRAME_BYTES))
        body = _HDR2.pack(MAGIC, VERSION_2, ftype, seq & 0xFFFFFFFF, len(payload), self.session) + payload
        return body + self.tag(body)

    def decode(self, data):
        """(type, seq, payload); FrameError if malformed, AuthError if not this session's or its tag is wrong."""
        if len(data) < HEADER_BYTES_V2:
            raise FrameError("truncated: %d bytes, header needs %d" % (len(data), HEADER_BYTES_V2))
        magic, version, ftype, seq, length, session = _HDR2.unpack_from(data)
        if magic != MAGIC:
            raise FrameError("bad magic 0x%08x" % magic)
        if version == VERSION_1:
            raise AuthError("unauthenticated version 1 frame refused (this side requires version 2)")
        if version != VERSION_2:
            raise FrameError("unsupported version %d" % version)
        if ftype not in _TYPES_V2:
            raise FrameError("unknown frame type %d" % ftype)
        if length == len(data) - HEADER_BYTES_V2:
            raise AuthError("missing tag")
        if length != len(data) - HEADER_BYTES_V2 - TAG_BYTES:
            raise FrameError("length field %d, frame has %d bytes" % (length, len(data)))
        if session != self.session:
            raise AuthError("unknown session 0x%016x" % session)
        body = bytes(data[:-TAG_BYTES])
        if not hmac.compare_digest(self.tag(body), bytes(data[-TAG_BYTES:])):
            raise AuthError("bad tag")
        return ftype, seq, body[HEADER_BYTES_V2:]


class SeqCheck:
    """Sequence numbers per frame type, as a receiver accepts them: each greater than the last."""

    def __init__(self):
        self.last = {}

    def check(self, ftype, seq):
        last = self.last.get(ftype)
        if last is not None and seq <= last:
            raise ReplayError("replayed, duplicate or out-of-order frame: seq %d after %d" % (seq, last))

    def accept(self, ftype, seq):
        self.last[ftype] = seq

    def reset(self):
        self.last = {}


_V1 = V1Codec()


def encode(ftype, seq, payload=b""):
    """A version 1 frame (:class:`V1Codec`)."""
    return _V1.encode(ftype, seq, payload)


def decode(data):
    """(type, seq, payload) of a version 1 frame; raises FrameError for anything malformed."""
    return _V1.decode(data)


def derive_session(key, client_nonce, target_nonce):
    """(session id u64, session key) agreed by HELLO / WELCOME:
    ``key_s = HMAC-SHA256(key, "piezo-bridge v2 session key" | client_nonce | target_nonce)``,
    ``id = u64 little-endian of the first 8 bytes of HMAC-SHA256(key, "piezo-bridge v2 session id" | ...)``."""
    nonces = bytes(client_nonce) + bytes(target_nonce)
    session_key = hmac.digest(bytes(key), _KDF_KEY + nonces, "sha256")
    sid = struct.unpack("<Q", hmac.digest(bytes(key), _KDF_ID + nonces, "sha256")[:8])[0]
    return sid, session_key


def hello_payload(client_nonce):
    return bytes(client_nonce)


def parse_hello(p):
    if len(p) != NONCE_BYTES:
        raise FrameError("HELLO payload must be %d bytes, got %d" % (NONCE_BYTES, len(p)))
    return bytes(p)


def welcome_payload(client_nonce, target_nonce):
    return bytes(client_nonce) + bytes(target_nonce)


def parse_welcome(p):
    """(client nonce, target nonce)."""
    if len(p) != 2 * NONCE_BYTES:
        raise FrameError("WELCOME payload must be %d bytes, got %d" % (2 * NONCE_BYTES, len(p)))
    return bytes(p[:NONCE_BYTES]), bytes(p[NONCE_BYTES:])


def load_key(path):
    """The pre-shared key in file ``path``: hexadecimal text (whitespace ignored), at least 16 bytes.
    Refused (PiezoValueError naming the file, never its content) if the file is readable or writable
    by group or others, missing, or not hex."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise PiezoValueError("bridge key file %s: %s" % (path, exc.strerror)) from None
    if not stat.S_ISREG(st.st_mode):
        raise PiezoValueError("bridge key file %s is not a regular file" % path)
    if st.st_mode & 0o077:
        raise PiezoValueError("bridge key file %s has mode %03o: group and others must have no access "
                              "(chmod 600 %s)" % (path, st.st_mode & 0o777, path))
    with open(path, encoding="ascii", errors="replace") as f:
        text = "".join(f.read().split())
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise PiezoValueError("bridge key file %s does not hold hexadecimal text" % path) from None
    if len(key) < MIN_KEY_BYTES:
        raise PiezoValueError("bridge key file %s holds %d bytes, at least %d are needed"
                              % (path, len(key), MIN_KEY_BYTES))
    return key


def write_key(path, nbytes=32):
    """Create ``path`` (mode 600, refused if it exists) holding a new random key as hex; returns the path."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_hex(int(nbytes)) + "\n")
    return path


def config_payload(sample_rate_hz, sos, pi):
    """CONFIG payload; ``pi`` maps every name of :data:`PI_FIELDS` to its value."""
    sos = np.ascontiguousarray(sos, dtype="<f8").reshape(-1, 6)
    missing = [k for k in PI_FIELDS if k not in pi]
    if missing:
        raise FrameError("PI values missing: %s" % ", ".join(missing))
    vec = np.array([float(pi[k]) for k in PI_FIELDS], dtype="<f8")
    return struct.pack("<dII", sample_rate_hz, sos.shape[0], 0) + sos.tobytes() + vec.tobytes()


def parse_config(p):
    if len(p) < 16:
        raise FrameError("CONFIG payload too short")
    fs, n, _ = struct.unpack_from("<dII", p)
    need = 16 + 48 * n + 64
    if len(p) != need or n > 16:
        raise FrameError("CONFIG payload of %d bytes for %d sections (needs %d)" % (len(p), n, need))
    sos = np.frombuffer(p, "<f8", 6 * n, 16).reshape(n, 6).astype(np.float64)
    pi = dict(zip(PI_FIELDS, np.frombuffer(p, "<f8", len(PI_FIELDS), 16 + 48 * n).tolist()))
    if not (np.all(np.isfinite(sos)) and np.isfinite(fs) and fs > 0):
        raise FrameError("CONFIG holds non-finite values")
    finite = all(np.isfinite(v) for k, v in pi.items() if k != "du_max_v")
    if not finite or np.isnan(pi["du_max_v"]) or not pi["u_min_v"] < pi["u_max_v"]:
        raise FrameError("CONFIG PI values are invalid: %s" % pi)
    return fs, sos, pi


def status_payload(version=VERSION_2, **values):
    """STATUS payload from the values named in :data:`STATUS_FIELDS` (version 1) or
    :data:`STATUS_FIELDS_V2` (version 2)."""
    if version == VERSION_1:
        return _STATUS.pack(*(int(values[k]) for k in STATUS_FIELDS))
    return _STATUS_V2.pack(*(int(values[k]) for k in STATUS_FIELDS_V2))


def parse_status(p):
    """The STATUS values as a dict keyed by :data:`STATUS_FIELDS` (and the version 2 counts if present)."""
    if len(p) == _STATUS.size:
        return dict(zip(STATUS_FIELDS, _STATUS.unpack(p)))
    if len(p) == _STATUS_V2.size:
        return dict(zip(STATUS_FIELDS_V2, _STATUS_V2.unpack(p)))
    raise FrameError("STATUS payload must be %d or %d bytes, got %d" % (_STATUS.size, _STATUS_V2.size, len(p)))


def start_payload(experiment, total, mode, noise_stream=0):
    """24 bytes; 32 with a ``noise_stream`` (an experiment with a learned correction)."""
    p = struct.pack("<QQII", experiment, total, mode, 0)
    return p + struct.pack("<Q", noise_stream) if noise_stream else p


def parse_start(p):
    """(experiment, total_samples, mode, noise_stream); noise_stream 0 in a 24-byte START."""
    if len(p) not in (24, 32):
        raise FrameError("START payload must be 24 or 32 bytes, got %d" % len(p))
    exp, total, mode, _ = struct.unpack_from("<QQII", p)
    if mode not in (0, 1):
        raise FrameError("START mode must be 0 or 1, got %d" % mode)
    stream = struct.unpack_from("<Q", p, 24)[0] if len(p) == 32 else 0
    return exp, total, mode, stream


def stream_payload(experiment, first, r, uff):
    r = np.ascontiguousarray(r, "<f8")
    uff = np.ascontiguousarray(uff, "<f8")
    return struct.pack("<QQII", experiment, first, r.size, 0) + r.tobytes() + uff.tobytes()


def _block_header(p, what, bytes_per_sample):
    """(experiment, first_sample, n) of a STREAM/TELEMETRY payload whose length must match n."""
    if len(p) < 24:
        raise FrameError("%s payload too short" % what)
    exp, first, n, _ = struct.unpack_from("<QQII", p)
    if len(p) != 24 + bytes_per_sample * n:
        raise FrameError("%s payload of %d bytes for %d samples" % (what, len(p), n))
    return exp, first, n


def parse_stream(p):
    exp, first, n = _block_header(p, "STREAM", 16)
    r = np.frombuffer(p, "<f8", n, 24).astype(np.float64)
    uff = np.frombuffer(p, "<f8", n, 24 + 8 * n).astype(np.float64)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(uff))):
        raise FrameError("STREAM holds non-finite samples")
    return exp, first, r, uff


def telemetry_payload(experiment, first, u, y, flags):
    u = np.ascontiguousarray(u, "<f8")
    return (struct.pack("<QQII", experiment, first, u.size, 0) + u.tobytes()
            + np.ascontiguousarray(y, "<f8").tobytes() + np.ascontiguousarray(flags, "<u4").tobytes())


def parse_telemetry(p):
    exp, first, n = _block_header(p, "TELEMETRY", 20)
    u = np.frombuffer(p, "<f8", n, 24).astype(np.float64)
    y = np.frombuffer(p, "<f8", n, 24 + 8 * n).astype(np.float64)
    flags = np.frombuffer(p, "<u4", n, 24 + 16 * n).astype(np.uint32)
    return exp, first, u, y, flags
