"""Every piezo_msgs message, service and action type makes a round trip between two processes over DDS.

The echo process (tests/ros_echo.py) republishes / answers; arrays are filled from numpy
(seeded) and everything is compared exactly.
"""
import importlib
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ActionCaller, call_service, wait_for

pytestmark = pytest.mark.ros
HERE = os.path.dirname(os.path.abspath(__file__))


def fill(msg, rng, depth=0):
    from piezo_ros.common import to_array_d, to_array_u32
    for name, ty in msg.get_fields_and_field_types().items():
        if ty == "double":
            v = float(rng.standard_normal())
        elif ty == "float":
            v = float(np.float32(rng.standard_normal()))
        elif ty in ("uint64", "uint32", "int32", "uint8", "int64"):
            v = int(rng.integers(0, 2 ** 31 - 1))
        elif ty == "boolean":
            v = bool(rng.integers(0, 2))
        elif ty == "string":
            v = "s%d" % rng.integers(0, 10 ** 6)
        elif ty == "sequence<double>":
            v = to_array_d(rng.standard_normal(int(rng.integers(1, 2000))))
        elif ty == "sequence<string>":
            v = ["s%d" % x for x in rng.integers(0, 10 ** 6, int(rng.integers(1, 6)))]
        elif ty == "sequence<boolean>":
            v = [bool(x) for x in rng.integers(0, 2, int(rng.integers(1, 2000)))]
        elif ty == "sequence<uint32>":
            v = to_array_u32(rng.integers(0, 2 ** 32 - 1, int(rng.integers(1, 2000)), dtype=np.uint64))
        elif ty.startswith("sequence<"):
            cls = _cls(ty[len("sequence<"):-1])
            v = [fill(cls(), rng, depth + 1) for _ in range(int(rng.integers(1, 4)))]
        elif "/" in ty:
            v = fill(_cls(ty)(), rng, depth + 1)
        else:
            raise AssertionError("no filler for field %s of type %s" % (name, ty))
        setattr(msg, name, v)
    return msg


def _cls(ty):
    pkg, name = ty.split("/")
    return getattr(importlib.import_module(pkg + ".msg"), name)


@pytest.fixture(scope="module")
def echo():
    p = subprocess.Popen([sys.executable, os.path.join(HERE, "ros_echo.py")], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ros_echo ready"
    yield p
    p.send_signal(2)
    assert p.wait(20) == 0


MSGS = ["ReferenceBlock", "FeedForwardBlock", "TelemetryBlock", "BoucWenParams", "LinearModel", "NotchParams",
        "PIParams", "PiezoModel", "TrackingMetrics", "ExperimentSpec", "LoopSample", "BlockAck",
        "LearnedCorrection", "ModelCheck"]   # every one


@pytest.mark.parametrize("name", MSGS)
def test_message_round_trip(ros, echo, name):
    import piezo_msgs.msg as M
    from piezo_ros.common import BLOCK_QOS
    cls = getattr(M, name)
    rng = np.random.default_rng(abs(hash(name)) % 2 ** 32)
    sent = [fill(cls(), rng) for _ in range(3)]
    got = []
    sub = ros.create_subscription(cls, "/rt/out/" + name, got.append, BLOCK_QOS)
    pub = ros.create_publisher(cls, "/rt/in/" + name, BLOCK_QOS)
    try:
        assert wait_for(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 20)
        for m in sent:
            pub.publish(m)
        assert wait_for(lambda: len(got) == 3, 20), "echoed %d of 3" % len(got)
        assert got == sent
    finally:
        ros.destroy_publisher(pub)
        ros.destroy_subscription(sub)


@pytest.mark.parametrize("name", ["SetServo", "ResetLoop"])
def test_service_round_trip(ros, echo, name):
    import piezo_msgs.srv as S
    cls = getattr(S, name)
    cli = ros.create_client(cls, "/rt/srv/" + name)
    try:
        for seed in (1, 2, 3):
            req = fill(cls.Request(), np.random.default_rng(seed))
            flag = [getattr(req, f) for f, ty in req.get_fields_and_field_types().items() if ty == "boolean"][0]
            res = call_service(cli, req)
            for f, ty in res.get_fields_and_field_types().items():
                assert getattr(res, f) == (flag if ty == "boolean" else repr(req))
    finally:
        ros.destroy_client(cli)


@pytest.mark.parametrize("name", ["RunExperiment", "Identify", "LearnReference", "CheckModel"])
def test_action_round_trip(ros, echo, name):
    import piezo_msgs.action as A
    cls = getattr(A, name)
    goal = fill(cls.Goal(), np.random.default_rng(2))
    fb = []
    cli = ActionCaller(cls, "/rt/act/" + name, "piezo_test")
    try:
        res = cli.call(goal, feedback=lambda m: fb.append(m.feedback))
        for part in [res] + ([fb[0]] if wait_for(lambda: fb, 5) else []):
            common = set(goal.get_fields_and_field_types()) & set(part.get_fields_and_field_types())
            assert all(getattr(part, f) == getattr(goal, f) for f in common)
        assert fb, "no feedback received"
    finally:
        cli.close()


def test_every_message_type_is_round_tripped():
    import piezo_msgs.msg as M
    assert sorted(MSGS) == sorted(n for n in dir(M) if not n.startswith("_")
                                  and hasattr(getattr(M, n), "get_fields_and_field_types"))


@pytest.mark.parametrize("experiment_id, first, n", [("", 0, 1000), ("a", 7, 333), ("exp-12345", 1000, 1000),
                                                     ("ünï", 19, 41)])
def test_loop_samples_cdr_equals_rclpy_serialization(experiment_id, first, n):
    """The recorder's numpy CDR writer against rclpy's serializer: same length, the same message
    when rclpy deserializes it (padding bytes are free), and what rclpy gives for the same fields."""
    from piezo_msgs.msg import LoopSample
    from rclpy.serialization import deserialize_message, serialize_message
    from piezo_ros.conversions import loop_sample_msgs, loop_samples_cdr
    rng = np.random.default_rng(first + n)
    cols = [rng.normal(size=n) for _ in range(5)] + [rng.integers(0, 255, n).astype(np.uint32)]
    t0 = 1797200000 * 10 ** 9 + 123456789
    fast = loop_samples_cdr(experiment_id, t0, 5e-5, 20, first, *cols)
    slow = loop_sample_msgs(experiment_id, t0, 5e-5, 20, first, *cols)
    assert len(fast) == len(slow) == len(range((-first) % 20, n, 20))
    for (t, data), m in zip(fast, slow):
        assert len(data) == len(serialize_message(m))
        back = deserialize_message(data, LoopSample)
        assert back == m and t == m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
