"""The ROS-free flag bits equal the TelemetryBlock constants (the wire contract)."""
from piezo_core import flags


def test_flag_bits_match_the_message_definition():
    from piezo_msgs.msg import TelemetryBlock
    for name in flags.__all__:
        assert getattr(flags, name) == getattr(TelemetryBlock, "FLAG_" + name), name
    values = [getattr(flags, n) for n in flags.__all__]
    assert len(set(values)) == len(values) and all(v & (v - 1) == 0 for v in values)
