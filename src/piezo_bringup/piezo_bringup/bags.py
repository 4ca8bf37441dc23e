"""rosbag2 bags of the graph's topics, written and read with rosbags (MCAP storage).

The project's message types are registered from the .msg files that piezo_msgs installs, so
every bag stores their full definitions and opens with rosbags' AnyReader alone.

Crash safety: rosbags keeps an MCAP chunk (up to 1 MiB) in memory and writes the summary and
``metadata.yaml`` only at close.  :meth:`BagWriter.flush` closes the pending chunk and hands it
to the operating system, so a writer killed with SIGKILL loses only what arrived since its last
flush (the recorder flushes every ``flush_period_s``).  Such a bag has no summary and no
metadata.yaml; :func:`recover_bag` (``piezo_replay recover``) reads its complete records and
writes a complete bag beside it.
"""
import glob
import os
import struct

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = ["piezo_typestore", "msg_dir", "BagWriter", "RECORDED_TOPICS", "DERIVED_TOPICS", "BAG_TOPICS",
           "header_stamp_ns", "read_telemetry", "scan_mcap", "recover_bag"]

RECORDED_TOPICS = {
    "/piezo/reference": "piezo_msgs/msg/ReferenceBlock",
    "/piezo/feedforward": "piezo_msgs/msg/FeedForwardBlock",
    "/piezo/telemetry": "piezo_msgs/msg/TelemetryBlock",
    "/piezo/model": "piezo_msgs/msg/PiezoModel",
    "/piezo/experiment": "piezo_msgs/msg/ExperimentSpec",
    "/piezo/metrics": "piezo_msgs/msg/TrackingMetrics",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
# topics a bag holds that the recorder derives itself: the decimated samples of the telemetry (the
# live /piezo/samples is best effort, so a bag takes them from the reliable blocks instead)
DERIVED_TOPICS = {"/piezo/samples": "piezo_msgs/msg/LoopSample"}
BAG_TOPICS = dict(RECORDED_TOPICS, **DERIVED_TOPICS)


def msg_dir():
    """The installed piezo_msgs/msg folder (ament index)."""
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory("piezo_msgs"), "msg")


def piezo_typestore(directory=None):
    """A Jazzy typestore with the piezo_msgs types registered from their .msg files."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(glob.glob(os.path.join(directory or msg_dir(), "*.msg"))):
        name = "piezo_msgs/msg/" + os.path.splitext(os.path.basename(path))[0]
        with open(path, encoding="utf-8") as f:
            types.update(get_types_from_msg(f.read(), name))
    ts.register(types)
    return ts


class BagWriter:
    """An MCAP bag taking already-serialized (CDR) messages: no decode/encode round trip."""

    def __init__(self, path, typestore, topics=BAG_TOPICS):
        if os.path.exists(path):
            raise FileExistsError("bag %s exists; refusing to overwrite it" % path)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.path = path
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conns = {t: self.writer.add_connection(t, ty, typestore=typestore) for t, ty in topics.items()}
        self.count = 0

    def write(self, topic, timestamp_ns, data):
        self.writer.write(self.conns[topic], int(timestamp_ns), data)
        self.count += 1
        self.unflushed = True

    unflushed = False

    def flush(self):
        """Write the pending chunk to the file now (what a SIGKILL can then no longer take)."""
        st = self.writer.storage if self.writer is not None else None
        if st is None or not self.unflushed:
            return
        if st.chunk.bio.tell():
            st.close_chunk()
        st.bio.flush()
        self.unflushed = False

    def close(self):
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def header_stamp_ns(data):
    """The ``header.stamp`` of a serialized message whose first field is a std_msgs/Header (all the
    recorded types), in ns; 0 if the data is too short or not little-endian CDR."""
    if len(data) < 12 or data[1] != 0x01:
        return 0
    sec, nanosec = struct.unpack_from("<iI", data, 4)
    return sec * 10 ** 9 + nanosec if sec >= 0 else 0


def read_telemetry(path):
    """Telemetry of a bag (only its stored definitions are used) as concatenated numpy arrays.

    Returns a dict with ``reference_um, u_ff_v, u_fb_v, u_v, position_um, error_um, flags``,
    ``true_position_um`` (a simulated stage's truth, for evaluation; None where the bag has none: from
    hardware, or recorded before the field existed),
    ``first_sample`` per block, ``seq``, ``experiment_id`` and ``complete`` (no sequence gap,
    contiguous samples, last block present, sample count equal to total_samples).
    """
    import numpy as np
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    fields = {"reference_um": "reference_um", "u_ff_v": "u_ff_v", "u_fb_v": "u_fb_v", "u_v": "u_v",
              "position_um": "position_um", "error_um": "error", "flags": "flags"}     # key -> message field
    parts = {f: [] for f in fields}
    truth = []
    seqs, firsts, total, last, exp_id = [], [], 0, False, ""
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic == "/piezo/telemetry"]
        for conn, _, raw in reader.messages(conns):
            m = reader.deserialize(raw, conn.msgtype)
            for f, field in fields.items():
                parts[f].append(np.asarray(getattr(m, field)))
            truth.append(np.asarray(getattr(m, "true_position_um", ())))
            seqs.append(int(m.seq))
            firsts.append(int(m.first_sample))
            total, last, exp_id = int(m.total_samples), bool(m.last), m.experiment_id
    out = {f: (np.concatenate(v) if v else np.zeros(0)) for f, v in parts.items()}
    n = out["position_um"].size
    out["true_position_um"] = np.concatenate(truth) if truth and all(
        t.size == p.size for t, p in zip(truth, parts["position_um"])) else None
    contiguous = all(b == a + len(p) for a, b, p in zip(firsts, firsts[1:], parts["position_um"]))
    out.update(seq=np.array(seqs), first_sample=np.array(firsts), experiment_id=exp_id,
               complete=bool(last and seqs == list(range(len(seqs))) and contiguous and n == total and
                             (not firsts or firsts[0] == 0)), total_samples=total)
    return out


_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _str(buf, o):
    (n,) = struct.unpack_from("<I", buf, o)
    return buf[o + 4:o + 4 + n].decode(), o + 4 + n


def scan_mcap(path):
    """Messages of an MCAP file, in file order, up to its first incomplete record.

    Yields ``(topic, msgtype, log_time_ns, data)``; a file cut short (a writer killed before
    its close) simply ends early.  Returns (as StopIteration value) the byte offset reached.
    """
    with open(path, "rb") as f:
        buf = f.read()
    if not buf.startswith(_MCAP_MAGIC):
        raise ValueError("%s is not an MCAP file" % path)
    schemas, channels = {}, {}

    def records(b, o, end):
        while o + 9 <= end:
            op, n = b[o], struct.unpack_from("<Q", b, o + 1)[0]
            if o + 9 + n > end:
                return                      # truncated: the writer died while writing this record
            yield op, o + 9, o + 9 + n
            o += 9 + n

    def handle(b, op, a, z):
        if op == 0x03:                      # schema
            (sid,) = struct.unpack_from("<H", b, a)
            name, _ = _str(b, a + 2)
            schemas[sid] = name
        elif op == 0x04:                    # channel
            cid, sid = struct.unpack_from("<HH", b, a)
            topic, _ = _str(b, a + 4)
            channels[cid] = (topic, schemas.get(sid, ""))
        elif op == 0x05:                    # message
            cid, _seq, log_time = struct.unpack_from("<HIQ", b, a)
            if cid in channels:
                return channels[cid] + (log_time, bytes(b[a + 22:z]))
        return None

    reached = len(_MCAP_MAGIC)
    for op, a, z in records(buf, reached, len(buf)):
        if op == 0x06:                      # chunk: its records, uncompressed or zstd
            o = a + 24 + 4
            comp, o = _str(buf, o)
            (clen,) = struct.unpack_from("<Q", buf, o)
            data = buf[o + 8:o + 8 + clen]
            if comp == "zstd":
                try:
                    import zstandard
                except ImportError:
                    raise ValueError("%s has zstd chunks: recovering them needs the zstandard package" % path) from None
                data = zstandard.ZstdDecompressor().decompress(data, max_output_size=struct.unpack_from("<Q", buf,
                                                                                                        a + 16)[0])
            elif comp:
                raise ValueError("%s: chunk compression %r not supported" % (path, comp))
            for op2, a2, z2 in records(data, 0, len(data)):
                m = handle(data, op2, a2, z2)
                if m is not None:
                    yield m
        else:
            m = handle(buf, op, a, z)
            if m is not None:
                yield m
        reached = z
    return reached


def recover_bag(path, out=None):
    """Rewrite the complete records of a bag whose writer died (no metadata.yaml) as a complete bag.

    ``out`` defaults to ``<path>-recovered``.  Returns a summary dict: messages per topic and,
    for telemetry, the blocks and samples recovered and whether sequence numbers are gapless.
    """
    import numpy as np
    files = sorted(glob.glob(os.path.join(path, "*.mcap")))
    if not files:
        raise FileNotFoundError("no .mcap file in %s" % path)
    out = out or path.rstrip("/") + "-recovered"
    ts = piezo_typestore()
    w = BagWriter(out, ts)
    counts = {}
    seqs, samples, exp_ids = [], 0, set()
    try:
        for fn in files:
            for topic, msgtype, t, data in scan_mcap(fn):
                if RECORDED_TOPICS.get(topic) != msgtype:
                    continue                # not a topic this project records
                w.write(topic, t, data)
                counts[topic] = counts.get(topic, 0) + 1
                if topic == "/piezo/telemetry":
                    m = ts.deserialize_cdr(data, msgtype)
                    seqs.append(int(m.seq))
                    samples += len(m.position_um)
                    exp_ids.add(m.experiment_id)
    finally:
        w.close()
    gapless = seqs == list(range(len(seqs))) if len(exp_ids) <= 1 else None
    return {"bag": out, "messages": counts, "telemetry_blocks": len(seqs), "telemetry_samples": int(samples),
            "last_seq": int(np.max(seqs)) if seqs else -1, "seq_gapless": gapless}
