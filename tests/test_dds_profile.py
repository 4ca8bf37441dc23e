"""The project's Fast DDS profile: UDP on loopback only, and reliable data lost in the last second
before its writer exits is still repaired.

A reader process is stopped (SIGSTOP) while a writer process sends a burst of 2000 samples of 60 kB
(history 1000) and then a last small one; the reader is resumed and the writer exits 1 s after its
last sample, as a node stopped by SIGINT answers its goal and spins 1 s before it goes.

* Over the profile's own transport (UDPv4 on 127.0.0.1, what every process of the project uses)
  every sample still in the writer's history reaches the reader, the last one included.
* Over shared memory (what rmw_fastrtps uses instead under ROS_LOCALHOST_ONLY=1, which a user may
  well set) the heartbeat period decides: with the profile's 0.1 s the last sample arrives, with
  Fast DDS's default 3 s (the same profile without its writer section) it never does (10 of 10
  runs each way; under the load of a full test run the 0.1 s repair once outlasted the writer's
  last second, so it gets up to three bursts).  Over UDP both periods repaired this burst in
  time, so the contrast is shown where it exists.
Whether the rare goal left unanswered at a graph's SIGINT (seen under shared memory) was this could
not be shown here (1 in 390 shutdowns, and this kernel cannot drop packets on purpose); this is the
repair it needs.
"""
import os
import re
import signal
import subprocess
import sys

import pytest

from conftest import off_loopback

pytestmark = pytest.mark.ros

HERE = os.path.dirname(os.path.abspath(__file__))
PROFILE = os.path.join(HERE, "..", "src", "piezo_bringup", "config", "fastdds_profile.xml")


def _burst(env, depth, n, linger_s=1.0):
    """What the stalled reader printed after the writer had gone."""
    script = os.path.join(HERE, "dds_burst.py")
    rd = subprocess.Popen([sys.executable, script, "reader", str(depth)], stdout=subprocess.PIPE, text=True, env=env)
    wr = None
    try:
        assert rd.stdout.readline().strip() == "up"
        wr = subprocess.Popen([sys.executable, script, "writer", str(depth), str(n), str(linger_s)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        assert wr.stdout.readline().strip() == "ready"
        os.kill(rd.pid, signal.SIGSTOP)
        try:
            wr.stdin.write("go\n")
            wr.stdin.flush()
            assert wr.stdout.readline().strip() == "sent"
        finally:
            os.kill(rd.pid, signal.SIGCONT)
        assert wr.wait(30) == 0
        # the writer is gone: whatever the reader will get, it has in its own history by now
        rd.send_signal(signal.SIGINT)
        out = rd.communicate(timeout=30)[0]
    finally:
        for p in (rd, wr):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    return out


def test_the_profile_is_well_formed_and_sets_the_lease_and_the_heartbeat():
    """Fast DDS's own parser is lenient (it read a comment holding "--"); a strict one must read it too."""
    import xml.etree.ElementTree as ET
    ns = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(PROFILE).getroot()
    lease = root.find(".//p:participant/p:rtps/p:builtin/p:discovery_config/p:leaseDuration", ns)
    hb = root.find(".//p:data_writer[@is_default_profile='true']/p:times/p:heartbeatPeriod", ns)
    assert (lease.find("p:sec", ns).text, lease.find("p:nanosec", ns).text) == ("6", "0")
    assert (hb.find("p:sec", ns).text, hb.find("p:nanosec", ns).text) == ("0", "100000000")


def _project_env(**extra):
    """The environment of tools/with-env.sh: the project's profile, ROS_LOCALHOST_ONLY unset."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_LOCALHOST_ONLY", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS")}
    return dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=os.path.abspath(PROFILE), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
                **extra)


def _last_arrived(out):
    m = re.search(r"last after (\d+)", out)
    assert m, "the last sample never arrived: %r" % out
    assert int(m.group(1)) >= 999              # and every big one the writer's history still held


def test_a_node_under_the_profile_stays_on_loopback_udp():
    """Sockets on 127.0.0.1 (and the discovery multicast group) only, no shared memory; under
    ROS_LOCALHOST_ONLY=1 the same node has both (the profile's transports are overridden)."""
    code = ("import rclpy, sys; rclpy.init(); n = rclpy.create_node('loopback_probe'); print('up', flush=True); "
            "sys.stdin.read()")
    for env, confined in ((_project_env(), True), (_project_env(ROS_LOCALHOST_ONLY="1"), False)):
        p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             env=env)
        try:
            assert p.stdout.readline().strip() == "up"
            found = off_loopback(p.pid)
        finally:
            p.stdin.close()
            assert p.wait(30) == 0
        if confined:
            assert found == []
        else:
            assert any(f.startswith("/dev/shm/fastrtps") for f in found), found


def test_a_sample_lost_in_the_last_second_of_its_writer_is_repaired(tmp_path):
    _last_arrived(_burst(_project_env(), 1000, 2000))                      # UDP on loopback

    # over shared memory: with the profile's 0.1 s heartbeat, and with Fast DDS's default 3 s
    # (a repair of 1000 samples of 60 kB in the writer's last second can take longer than that second
    # on a loaded machine -- seen once, late in a full test run beside nothing else but the suite --
    # so the 0.1 s heartbeat gets up to three bursts to show it repairs; the 3 s one gets a single
    # burst, in which it must not)
    shm = _project_env(ROS_LOCALHOST_ONLY="1")
    outs = []
    for _ in range(3):
        outs.append(_burst(shm, 1000, 2000))
        if "last after" in outs[-1]:
            break
    _last_arrived(outs[-1])
    xml = open(PROFILE).read()
    default_hb = re.sub(r"\s*<data_writer .*?</data_writer>", "", xml, flags=re.S)
    assert default_hb != xml and "heartbeatPeriod" not in default_hb
    (tmp_path / "default_hb.xml").write_text(default_hb)
    out = _burst(dict(shm, FASTRTPS_DEFAULT_PROFILES_FILE=str(tmp_path / "default_hb.xml")), 1000, 2000)
    assert "last after" not in out, "with a 3 s heartbeat the last sample arrived too: the test shows nothing"


WITH_ENV = os.path.join(os.path.dirname(__file__), "..", "tools", "with-env.sh")


def _free_domain():
    """A domain in 10..99 that no run holds now (its lock taken and given back)."""
    import fcntl
    for d in range(99, 9, -1):
        with open("/tmp/piezo-ros-domain-%d.lock" % d, "w") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue
            return d
    pytest.skip("every domain 10..99 is held")


def test_with_env_holds_a_domain_the_caller_chose_shared_and_says_when_a_run_owns_it():
    """tools/with-env.sh gives each command a free domain, held exclusively.  A domain the caller
    exports (the README's first session: a graph and the piezo_ctl commands on it) is held shared
    for each command's lifetime: they run on it together, no run that picks a free domain takes it,
    and where one already has it the command says so (it still runs)."""
    import fcntl
    d = _free_domain()
    env = {k: v for k, v in os.environ.items() if k != "PIEZO_DOMAIN_HELD"}
    env["ROS_DOMAIN_ID"] = str(d)
    lock = "/tmp/piezo-ros-domain-%d.lock" % d
    code = "import os, sys; print('up', os.environ['ROS_DOMAIN_ID'], flush=True); sys.stdin.read()"
    held = subprocess.Popen([WITH_ENV, sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert held.stdout.readline().split() == ["up", str(d)]
        with open(lock, "w") as f:
            with pytest.raises(OSError):                                 # no automatic pick takes it
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)               # another command of that domain does
        again = subprocess.run([WITH_ENV, "true"], env=env, capture_output=True, text=True, timeout=60)
        assert again.returncode == 0 and again.stderr == ""
    finally:
        held.stdin.close()
        assert held.wait(60) == 0
        assert held.stderr.read() == ""
    with open(lock, "w") as f:                                           # a run that picked it as its own
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        p = subprocess.run([WITH_ENV, "true"], env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and "ROS_DOMAIN_ID %d is in use by another run" % d in p.stderr, p.stderr
        inner = subprocess.run([WITH_ENV, "true"], env=dict(env, PIEZO_DOMAIN_HELD=str(d)), capture_output=True,
                               text=True, timeout=60)                    # inside that run: its own, no warning
        assert inner.returncode == 0 and inner.stderr == ""
