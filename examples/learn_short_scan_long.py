"""Learn a raster line on short trials, then scan with it for a minute.

    tools/with-env.sh python examples/learn_short_scan_long.py [--seconds 60] [--stage realistic]

Iterative learning runs trials of under a second; a scan runs for minutes.  The loop applies a
correction learned for a periodic reference to a longer run of the same reference by repeating
one period of it (the mean of the learned table's last periods; ``piezo_core.learned``), so the
trials stay short.  Here: the ``realistic`` stage (which the paper's model does not describe) is
identified quickly through the graph, a 50 Hz raster line is learned on 0.8 s trials, then the
line is scanned for ``--seconds`` on the best correction and without it; the error of each second
shows whether the learned line holds.
"""
import argparse

import numpy as np

from piezo_bringup.session import Session
from piezo_core.signals import Raster

QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)
LINE = dict(frequency_hz=50.0, amplitude=2.0, offset=6.0, turnaround_fraction=0.25, ramp_s=0.2, fade_s=0.1)
SETTLE_S = 0.3


def per_second(error_um, fs, first):
    """rms of the error over each whole second from sample ``first``."""
    n = int(round(fs))
    return [float(np.sqrt(np.mean(error_um[i:i + n] ** 2))) for i in range(first, error_um.size - n + 1, n)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the scan, s (default 60)")
    ap.add_argument("--stage", default="realistic", help="stage profile of the simulated stage")
    ap.add_argument("--trials", type=int, default=8)
    a = ap.parse_args(argv)
    with Session("sim", params={"loop_node": {"stage_profile": a.stage}}) as s:
        s.identify(**QUICK)
        learned = s.learn(Raster(duration_s=0.8, **LINE), "composite", trials=a.trials, settle_s=SETTLE_S)
        best = learned.e_rms_um[learned.best_trial]
        print("learned on 0.8 s: e_rms %s um, best trial %d (%.4f um), correction %s"
              % (" -> ".join("%.4f" % e for e in learned.e_rms_um), learned.best_trial, best, learned.correction_id))
        if learned.at_floor or learned.message != "ok":
            print("  learning ended early: %s" % (learned.at_floor or learned.message))
        scan = Raster(duration_s=a.seconds, **LINE)
        out = {}
        for name, cid in (("learned", learned.correction_id), ("composite alone", "")):
            r = s.run(scan, "composite", settle_s=SETTLE_S, correction_id=cid)
            sec = per_second(r.error_um, r.sample_rate_hz, int(round(SETTLE_S * r.sample_rate_hz)))
            out[name] = r.metrics.e_rms_um
            print("%.0f s scan, %s: e_rms %.4f um; each second %.4f-%.4f um, the last %.4f um"
                  % (a.seconds, name, r.metrics.e_rms_um, min(sec), max(sec), sec[-1]))
            if cid:
                print("  " + r.message)
    print("the scan on the correction learned on 0.8 s: %.4f um (its best trial %.4f um), %.1f x below composite "
          "alone" % (out["learned"], best, out["composite alone"] / out["learned"]))
    return out, best


if __name__ == "__main__":
    main()
