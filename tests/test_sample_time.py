"""Data people can plot: the decimated LoopSample topic live (best effort) and in every bag, and
every message of an experiment stamped -- and logged in the bag -- at the time of its samples;
the bag read with an MCAP reader independent of rosbags (the ``mcap`` package)."""
import time

import numpy as np
import pytest

from conftest import wait_for
from test_graph import Telemetry, record_experiment

pytestmark = pytest.mark.ros
T_NS = 50000                    # one sample at 20 kHz


def test_loop_samples_live_and_in_the_bag_stamped_with_their_sample_time(ros, tmp_path):
    from piezo_bringup.launcher import Launcher
    from piezo_msgs.msg import LoopSample
    from piezo_ros.common import SAMPLE_QOS
    live = []
    sub = ros.create_subscription(LoopSample, "/piezo/samples", live.append, SAMPLE_QOS)
    tel = Telemetry(ros)
    bag = tmp_path / "bags" / "stamps"
    la = Launcher(log_dir=str(tmp_path / "logs"))
    try:
        record_experiment(ros, la, "stamps", "composite", bag)
        assert wait_for(lambda: any(s.experiment_id == "stamps" for s in tel.specs), 10)
        t0 = [s for s in tel.specs if s.experiment_id == "stamps"][0].header.stamp
        t0 = t0.sec * 10 ** 9 + t0.nanosec
        assert abs(t0 - time.time_ns()) < 120e9                 # the experiment's start, on the ROS clock
    finally:
        ros.destroy_subscription(sub)
        tel.close()
        la.stop()
    mine = [m for m in live if m.experiment_id == "stamps"]
    assert mine, "no live LoopSample arrived"
    for m in mine:                                              # best effort: some may be lost, none wrong
        assert m.sample % 20 == 0 and _ns(m.header.stamp) == t0 + m.sample * T_NS
    # the bag, read with the mcap package alone: every message logged at its header stamp
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    counts, samples, blocks = {}, [], []
    with open(next(bag.glob("*.mcap")), "rb") as f:
        for schema, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert message.log_time == _ns(decoded.header.stamp), channel.topic
            if channel.topic == "/piezo/samples":
                samples.append((decoded.sample, message.log_time, decoded.position_um))
            if channel.topic == "/piezo/telemetry":
                blocks.append((decoded.first_sample, message.log_time, np.asarray(decoded.position_um)))
            if channel.topic == "/piezo/experiment":
                assert message.log_time == t0
    assert counts["/piezo/telemetry"] == 20 and counts["/piezo/samples"] == 1000      # 1 s at 1 kHz
    assert [s[0] for s in samples] == list(range(0, 20000, 20))                       # every one, in order
    assert all(lt == t0 + k * T_NS for k, lt, _ in samples)
    assert all(lt == t0 + first * T_NS for first, lt, _ in blocks)
    y = np.concatenate([b[2] for b in sorted(blocks, key=lambda b: b[0])])
    assert np.array_equal([s[2] for s in samples], y[::20])                           # the blocks' own samples


def _ns(stamp):
    return stamp.sec * 10 ** 9 + stamp.nanosec
