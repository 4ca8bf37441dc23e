"""rosbag2 bags of the graph's topics, written and read with rosbags (MCAP storage).

The project's message types are registered from the .msg files that piezo_msgs installs, so
every bag stores their full definitions and opens with rosbags' AnyReader alone.
"""
import glob
import os

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = ["piezo_typestore", "msg_dir", "BagWriter", "RECORDED_TOPICS", "read_telemetry"]

RECORDED_TOPICS = {
    "/piezo/reference": "piezo_msgs/msg/ReferenceBlock",
    "/piezo/feedforward": "piezo_msgs/msg/FeedForwardBlock",
    "/piezo/telemetry": "piezo_msgs/msg/TelemetryBlock",
    "/piezo/model": "piezo_msgs/msg/PiezoModel",
    "/piezo/experiment": "piezo_msgs/msg/ExperimentSpec",
    "/piezo/metrics": "piezo_msgs/msg/TrackingMetrics",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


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

    def __init__(self, path, typestore, topics=RECORDED_TOPICS):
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

    def close(self):
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def read_telemetry(path):
    """Telemetry of a bag (only its stored definitions are used) as concatenated numpy arrays.

    Returns a dict with ``reference_um, u_ff_v, u_fb_v, u_v, position_um, error_um, flags``,
    ``first_sample`` per block, ``seq``, ``experiment_id`` and ``complete`` (no sequence gap,
    contiguous samples, last block present, sample count equal to total_samples).
    """
    import numpy as np
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    fields = {"reference_um": "reference_um", "u_ff_v": "u_ff_v", "u_fb_v": "u_fb_v", "u_v": "u_v",
              "position_um": "position_um", "error_um": "error", "flags": "flags"}     # key -> message field
    parts = {f: [] for f in fields}
    seqs, firsts, total, last, exp_id = [], [], 0, False, ""
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic == "/piezo/telemetry"]
        for conn, _, raw in reader.messages(conns):
            m = reader.deserialize(raw, conn.msgtype)
            for f, field in fields.items():
                parts[f].append(np.asarray(getattr(m, field)))
            seqs.append(int(m.seq))
            firsts.append(int(m.first_sample))
            total, last, exp_id = int(m.total_samples), bool(m.last), m.experiment_id
    out = {f: (np.concatenate(v) if v else np.zeros(0)) for f, v in parts.items()}
    n = out["position_um"].size
    contiguous = all(b == a + len(p) for a, b, p in zip(firsts, firsts[1:], parts["position_um"]))
    out.update(seq=np.array(seqs), first_sample=np.array(firsts), experiment_id=exp_id,
               complete=bool(last and seqs == list(range(len(seqs))) and contiguous and n == total and
                             (not firsts or firsts[0] == 0)), total_samples=total)
    return out
