"""`make soak`'s process watch (bench/soak.py): a descriptor or thread a process opens is named,
with when it was first seen -- taken from the real ``/proc`` of a real child process."""
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "bench"))

import soak  # noqa: E402

CHILD = r"""
import sys, threading
hold, renamed = threading.Event(), threading.Event()
def named():
    # what Fast DDS does for its threads (pthread_setname_np): the thread's comm
    with open("/proc/self/task/%d/comm" % threading.get_native_id(), "w") as f:
        f.write("soak.test")
    renamed.set()
    hold.wait()
sys.stdout.write("ready\n"); sys.stdout.flush()
sys.stdin.readline()
t = threading.Thread(target=named, daemon=True); t.start()
renamed.wait()
f = open(sys.argv[1], "w")
sys.stdout.write("opened\n"); sys.stdout.flush()
sys.stdin.readline()
"""


def wait_for(pred, timeout_s=30.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_name_change_is_a_multiset_difference():
    assert soak.name_change(["a", "b", "b"], ["b", "c", "c"]) == "+c, +c, -a, -b"
    assert soak.name_change(["x"], ["x"]) == ""


def test_the_watch_names_the_thread_and_the_file_a_process_opened_and_when(tmp_path):
    path = str(tmp_path / "held-open.txt")
    child = subprocess.Popen([sys.executable, "-c", CHILD, path], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    watch = None
    try:
        assert child.stdout.readline().strip() == "ready"
        watch = soak.Watch({"child": child}, period_s=0.05)
        assert wait_for(lambda: len(watch.samples["child"]) >= 3)
        ta = time.monotonic()
        before = watch.now("child")
        child.stdin.write("go\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "opened"

        def seen():
            threads, fds = watch.names_at("child", time.monotonic())
            return "soak.test" in threads and path in fds
        assert wait_for(seen), watch.snaps["child"]
        assert wait_for(lambda: watch.now("child")[1:] == (before[1] + 1, before[2] + 1)), (before, watch.now("child"))
        tb = time.monotonic()
        threads = watch.what_changed("child", ta, tb, "threads")
        fds = watch.what_changed("child", ta, tb, "descriptors")
        assert threads.startswith("+soak.test (soak.test first at +"), threads
        assert fds.startswith("+%s (%s first at +" % (path, path)), (fds, watch.snaps["child"])
        assert watch.what_changed("child", ta, ta, "threads") == ""          # nothing between a time and itself
        log = watch.change_log(ta)           # one line or more, as the samples fell
        assert "+soak.test" in log and "+" + path in log, log
    finally:
        if watch is not None:
            watch.close()
        child.stdin.write("end\n")
        child.stdin.flush()
        child.wait(30)
