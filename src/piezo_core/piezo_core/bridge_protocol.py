"""Wire protocol between the PC (bridge client) and a real-time target that closes the loop.

Specified in ``docs/bridge_protocol.md``; this module is the one implementation both sides use.
UDP datagrams, little-endian.  Every frame::

    offset size field
    0      4    magic    0x505A4252 ("RBZP" on the wire)
    4      2    version  1
    6      2    type     CONFIG=1 START=2 STREAM=3 TELEMETRY=4 HEARTBEAT=5 SERVO=6 FAULT=7 STATUS=8
    8      4    seq      sender's frame counter (per type), +1 per frame
    12     4    length   payload bytes
    16     4    crc32    zlib.crc32 of the header with this field 0, then the payload
    20     ...  payload

Payloads (f64 = float64, u32/u64 unsigned):

* CONFIG:    f64 sample_rate_hz, u32 n_sections, u32 reserved, f64[6 n] sos, f64[8] pi: the PI
             values named in ``PI_FIELDS``, in that order (kp V/um, ki V/(um s), dt_s, u_min_v,
             u_max_v, du_max_v per sample (inf: none), anti_windup 0 none / 1 conditional /
             2 back-calculation, kb 1/s)
* START:     u64 experiment (an id), u64 total_samples, u32 mode (0 closed, 1 open), u32 reserved
* STREAM:    u64 experiment, u64 first_sample, u32 n, u32 reserved, f64[n] reference_um, f64[n] u_ff_v
* TELEMETRY: u64 experiment, u64 first_sample, u32 n, u32 reserved, f64[n] u_v, f64[n] position_um,
             u32[n] flags
* HEARTBEAT: f64 sender time, s
* SERVO:     u32 on (1) / off (0)
* FAULT:     u32 code, then UTF-8 text
* STATUS:    u64 frames_ok, u64 frames_dropped, u64 underrun_samples, u32 servo_on, u32 fault
"""
import struct
import zlib

import numpy as np

from .validation import PiezoValueError

__all__ = ["MAGIC", "VERSION", "CONFIG", "START", "STREAM", "TELEMETRY", "HEARTBEAT", "SERVO", "FAULT", "STATUS",
           "FrameError", "encode", "decode", "config_payload", "parse_config", "start_payload", "parse_start",
           "stream_payload", "parse_stream", "telemetry_payload", "parse_telemetry", "MAX_FRAME_BYTES",
           "FAULT_HEARTBEAT_LOST", "FAULT_SENSOR", "FAULT_UNDERRUN", "PI_FIELDS", "STATUS_FIELDS",
           "status_payload", "parse_status"]

MAGIC = 0x505A4252
VERSION = 1
CONFIG, START, STREAM, TELEMETRY, HEARTBEAT, SERVO, FAULT, STATUS = range(1, 9)
_TYPES = {CONFIG, START, STREAM, TELEMETRY, HEARTBEAT, SERVO, FAULT, STATUS}
_HDR = struct.Struct("<IHHIII")
HEADER_BYTES = _HDR.size
MAX_FRAME_BYTES = 60000
FAULT_HEARTBEAT_LOST, FAULT_SENSOR, FAULT_UNDERRUN = 1, 2, 3
# the PI section of CONFIG, in wire order (the protocol's own layout, not any program's)
PI_FIELDS = ("kp", "ki", "dt_s", "u_min_v", "u_max_v", "du_max_v", "anti_windup", "kb")
# STATUS, in wire order
STATUS_FIELDS = ("frames_ok", "frames_dropped", "underrun_samples", "servo_on", "fault")
_STATUS = struct.Struct("<QQQII")


class FrameError(PiezoValueError):
    """A frame that must be dropped (and counted): says why."""


def encode(ftype, seq, payload=b""):
    if ftype not in _TYPES:
        raise FrameError("unknown frame type %r" % (ftype,))
    payload = bytes(payload)
    if HEADER_BYTES + len(payload) > MAX_FRAME_BYTES:
        raise FrameError("frame of %d bytes exceeds %d" % (HEADER_BYTES + len(payload), MAX_FRAME_BYTES))
    hdr = _HDR.pack(MAGIC, VERSION, ftype, seq & 0xFFFFFFFF, len(payload), 0)
    crc = zlib.crc32(payload, zlib.crc32(hdr)) & 0xFFFFFFFF
    return _HDR.pack(MAGIC, VERSION, ftype, seq & 0xFFFFFFFF, len(payload), crc) + payload


def decode(data):
    """(type, seq, payload) of a datagram; raises FrameError for anything malformed."""
    if len(data) < HEADER_BYTES:
        raise FrameError("truncated: %d bytes, header needs %d" % (len(data), HEADER_BYTES))
    magic, version, ftype, seq, length, crc = _HDR.unpack_from(data)
    if magic != MAGIC:
        raise FrameError("bad magic 0x%08x" % magic)
    if version != VERSION:
        raise FrameError("unsupported version %d" % version)
    if ftype not in _TYPES:
        raise FrameError("unknown frame type %d" % ftype)
    if length != len(data) - HEADER_BYTES:
        raise FrameError("length field %d, payload has %d bytes" % (length, len(data) - HEADER_BYTES))
    payload = bytes(data[HEADER_BYTES:])
    hdr0 = _HDR.pack(magic, version, ftype, seq, length, 0)
    if zlib.crc32(payload, zlib.crc32(hdr0)) & 0xFFFFFFFF != crc:
        raise FrameError("CRC mismatch")
    return ftype, seq, payload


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


def status_payload(**values):
    """STATUS payload from the values named in :data:`STATUS_FIELDS`."""
    return _STATUS.pack(*(int(values[k]) for k in STATUS_FIELDS))


def parse_status(p):
    """The STATUS values as a dict keyed by :data:`STATUS_FIELDS`."""
    if len(p) != _STATUS.size:
        raise FrameError("STATUS payload must be %d bytes, got %d" % (_STATUS.size, len(p)))
    return dict(zip(STATUS_FIELDS, _STATUS.unpack(p)))


def start_payload(experiment, total, mode):
    return struct.pack("<QQII", experiment, total, mode, 0)


def parse_start(p):
    if len(p) != 24:
        raise FrameError("START payload must be 24 bytes, got %d" % len(p))
    exp, total, mode, _ = struct.unpack("<QQII", p)
    if mode not in (0, 1):
        raise FrameError("START mode must be 0 or 1, got %d" % mode)
    return exp, total, mode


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
