"""Two axes in one ROS domain: one graph per namespace (/x, /y), as an XY scanner runs them.

Real node processes over real DDS, started and driven by the Python session with its
``namespace``: the same experiment id runs on both axes at once, each axis's result and bag hold
its own reference only, and each loop node watches the monitor of its own axis.
"""
import signal
import threading

import numpy as np

from conftest import wait_for
from test_graph import SINE


def _run(session, out, key, **kw):
    try:
        out[key] = session.run(**kw)
    except Exception as exc:          # noqa: BLE001 -- handed to the test
        import traceback
        out[key] = exc
        out[key + "_tb"] = traceback.format_exc()


def test_two_axes_in_one_domain_are_two_graphs(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.session import Session
    statuses = []
    sub = ros.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(m.status), 100)
    fast_diag = {"loop_node": {"diagnostics_period_s": 0.2}}
    axes = {ax: Session("sim", namespace="/" + ax, params=fast_diag, log_dir=str(tmp_path / ("logs-" + ax)),
                        progress=False) for ax in ("x", "y")}
    try:
        for s in axes.values():
            s.start(timeout_s=180.0)
        # the same experiment id on both axes at once: a 1 um sine on x, 2 um on y
        out, threads = {}, []
        for ax, amp in (("x", 1.0), ("y", 2.0)):
            t = threading.Thread(target=_run, args=(axes[ax], out, ax), daemon=True,
                                 kwargs=dict(reference=dict(SINE, amplitude=amp), experiment_id="line-1",
                                             settle_s=0.2, bag=str(tmp_path / ("bag-" + ax)), quiet=True))
            t.start()
            threads.append(t)
        for t in threads:
            t.join(300)
        for ax, amp in (("x", 1.0), ("y", 2.0)):
            r = out[ax]
            assert not isinstance(r, Exception), "%s: %r %s" % (ax, r, out.get(ax + "_tb"))
            assert r.success and r.experiment_id == "line-1"
            assert r.amplitude_um == amp and abs(r.reference_um.max() - (SINE["offset"] + amp)) < 1e-3, \
                (ax, r.amplitude_um, r.reference_um.max())
            assert r.metrics.e_rms_um < 0.05 * amp, (ax, r.metrics.e_rms_um)
            bag = read_telemetry(r.bag_path)                   # the axis's recorder: its own samples only
            np.testing.assert_array_equal(bag["reference_um"], r.reference_um)
            np.testing.assert_array_equal(bag["position_um"], r.position_um)
        # diagnostics name their axis; each loop watches its own axis's monitor
        assert wait_for(lambda: {"x/piezo/loop", "y/piezo/loop"} <= {s.name for s in statuses}, 30)
        axes["y"].launcher.procs["monitor_node"].send_signal(signal.SIGKILL)
        assert wait_for(lambda: any(s.name == "y/piezo/loop" and s.level == DiagnosticStatus.ERROR
                                    and "monitor gone: monitor_node" in s.message for s in list(statuses)), 60)
        n = len(statuses)
        assert wait_for(lambda: sum(s.name == "x/piezo/loop" for s in statuses[n:]) >= 3, 30)
        assert not any("monitor gone" in s.message for s in statuses if s.name.startswith("x/")), \
            [s.message for s in statuses if s.name.startswith("x/")][-3:]
    finally:
        codes = {ax: s.close() for ax, s in axes.items()}
        ros.destroy_subscription(sub)
    assert all(c == 0 for c in codes["x"].values()), codes
    assert codes["y"].pop("monitor_node") == -signal.SIGKILL and all(c == 0 for c in codes["y"].values()), codes


def test_namespaces_are_checked_and_names_qualified():
    import pytest
    from piezo_bringup.launcher import Launcher
    from piezo_ros.common import TOPIC_TELEMETRY, bag_topic, live_topic, normalize_namespace, qualified
    assert ([normalize_namespace(n) for n in (None, "", "/", "x", "/x/", "lab/x")]
            == ["/", "/", "/", "/x", "/x", "/lab/x"])
    for bad in ("1x", "/x y", "/x//y", "/x-y"):
        with pytest.raises(ValueError, match="namespace"):
            normalize_namespace(bad)
    with pytest.raises(ValueError, match="namespace"):
        Launcher(namespace="x y")                             # refused before anything starts
    assert qualified("/x", TOPIC_TELEMETRY) == "/x/piezo/telemetry"
    assert qualified("/", TOPIC_TELEMETRY) == "/piezo/telemetry"
    assert qualified("/x", "/diagnostics") == "/diagnostics" and bag_topic(TOPIC_TELEMETRY) == "/piezo/telemetry"
    assert live_topic(bag_topic(TOPIC_TELEMETRY)) == TOPIC_TELEMETRY and live_topic("/diagnostics") == "/diagnostics"
