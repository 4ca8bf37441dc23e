"""Shared fixtures.  DDS stays on loopback with a domain of this session's own (the Makefile's
tools/with-env.sh sets both; set here too when pytest is started some other way)."""
import fcntl
import os
import time

import pytest

# the rule of tools/with-env.sh: the project's Fast DDS profile (UDP on 127.0.0.1 only) with
# ROS_LOCALHOST_ONLY unset, which would override its transports; with any other profile or RMW,
# ROS_LOCALHOST_ONLY=1
PROFILE = os.path.realpath(os.path.join(os.path.dirname(__file__), "..", "src", "piezo_bringup", "config",
                                        "fastdds_profile.xml"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", PROFILE)
if (os.environ["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
        and os.path.realpath(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]) == PROFILE):
    for _v in ("ROS_LOCALHOST_ONLY", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS"):
        os.environ.pop(_v, None)
else:
    os.environ["ROS_LOCALHOST_ONLY"] = "1"
if "ROS_DOMAIN_ID" not in os.environ:
    for _id in range(100, 200):
        _f = open("/tmp/piezo-ros-domain-%d.lock" % _id, "w")
        try:
            fcntl.flock(_f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            _f.close()
            continue
        os.environ["ROS_DOMAIN_ID"] = str(_id)
        _DOMAIN_LOCK = _f   # held for the session
        break


# the bridge key of the tests (protocol version 2); never a key to use anywhere else
BRIDGE_TEST_KEY = bytes.fromhex("000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f")


def wait_for(cond, timeout_s=30.0, period_s=0.02):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period_s)
    return bool(cond())


@pytest.fixture(scope="session")
def ros():
    """A test node spun by a background executor."""
    from piezo_ros.client import SpunNode
    spun = SpunNode("piezo_test")
    yield spun.node
    spun.close()


from piezo_ros.client import ActionCaller, call_service  # noqa: E402,F401  (one home; re-exported for tests)


def unset_fields(msg, allowed=(), prefix=""):
    """Dotted names of the fields of ``msg`` still at their default (0, "", empty, NaN), nested
    messages included (arrays of messages: their first element), less those in ``allowed``.
    Booleans count as set: False is a value."""
    import math
    out = []
    for name in msg.get_fields_and_field_types():
        full = prefix + name
        if full in allowed:
            continue
        v = getattr(msg, name)
        if hasattr(v, "get_fields_and_field_types"):
            out += unset_fields(v, allowed, full + ".")
        elif isinstance(v, bool):
            continue
        elif isinstance(v, (str, bytes)) or hasattr(v, "__len__"):
            if len(v) == 0:
                out.append(full)
            elif hasattr(v[0], "get_fields_and_field_types"):
                out += unset_fields(v[0], allowed, full + "[0].")
        elif v == 0 or (isinstance(v, float) and math.isnan(v)):
            out.append(full)
    return out


def off_loopback(pid):
    """What of process ``pid`` is not confined to loopback: every UDP or TCP socket bound to an
    address other than 127.0.0.1 or the DDS discovery multicast group 239.255.0.1 (read from
    /proc: ``"udp 0.0.0.0:35872"``), and every shared-memory segment of Fast DDS it maps."""
    import socket
    import struct
    inodes = set()
    for fd in os.listdir("/proc/%d/fd" % pid):
        try:
            link = os.readlink("/proc/%d/fd/%s" % (pid, fd))
        except OSError:                 # closed meanwhile
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    found = []
    for proto in ("udp", "tcp", "udp6", "tcp6"):
        for line in open("/proc/%d/net/%s" % (pid, proto)).read().splitlines()[1:]:
            f = line.split()
            if f[9] not in inodes:
                continue
            ip, port = f[1].split(":")
            addr = socket.inet_ntoa(struct.pack("<I", int(ip, 16))) if len(ip) == 8 else "[%s]" % ip
            if addr not in ("127.0.0.1", "239.255.0.1"):
                found.append("%s %s:%d" % (proto, addr, int(port, 16)))
    with open("/proc/%d/maps" % pid) as maps:
        found += sorted({line.split()[-1] for line in maps if "/dev/shm/fastrtps" in line})
    return found
