"""Two axes of one scanner, one graph each, side by side in one ROS domain.

    tools/with-env.sh python examples/two_axes.py [bag_dir]

An XY stage is two piezo axes, each with its own amplifier channel, sensor and model.  Here each
axis is a simulated graph in a namespace of its own (/x, /y): its own loop node, monitor and
recorder, its own topics (/x/piezo/telemetry, ...), actions and parameters, one parameter file
for both.  The fast axis x (the ``realistic`` stage, which the paper's model does not describe) is
identified first, quickly, through its own graph; then it runs a 25 Hz raster line while the slow
axis y (``paper_stage``, on the paper's stated model) steps 0.5 um to the next line: both at once,
from two threads, each recorded into a bag of its own.  The two loops are independent: each keeps
its own 20 kHz clock, so the axes are not sample-synchronous.
"""
import os
import sys
import threading

from piezo_bringup.session import Session
from piezo_core.signals import Raster, Step

QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)
AXES = {
    "x": ("realistic", Raster(25.0, 2.0, 6.0, turnaround_fraction=0.25, duration_s=1.2, ramp_s=0.2, fade_s=0.1)),
    "y": ("paper_stage", Step(0.5, 6.0, t_step_s=0.6, ramp_s=0.2, transition_s=0.005, duration_s=1.2)),
}


def main(bag_dir="two_axes_bags"):
    sessions = {ax: Session("sim", namespace="/" + ax, params={"loop_node": {"stage_profile": stage}})
                for ax, (stage, _) in AXES.items()}
    out = {}

    def run(ax):
        try:
            out[ax] = sessions[ax].run(AXES[ax][1], "composite", settle_s=0.2,
                                       bag=os.path.join(bag_dir, ax), quiet=True)
        except Exception as exc:           # noqa: BLE001 -- reported below, per axis
            out[ax] = exc

    try:
        for s in sessions.values():
            s.start()
        sessions["x"].identify(**QUICK)        # the model applies to the x graph only
        threads = [threading.Thread(target=run, args=(ax,)) for ax in AXES]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        for s in sessions.values():
            s.close()
    failed = False
    for ax, (stage, ref) in AXES.items():
        r = out.get(ax)
        if isinstance(r, Exception) or r is None:
            print("%s: failed: %s" % (ax, r))
            failed = True
            continue
        print("%s (%s, %s): e_rms_um=%.4f e_pv_um=%.4f samples=%d bag=%s"
              % (ax, stage, ref.kind, r.metrics.e_rms_um, r.metrics.e_pv_um, r.position_um.size, r.bag_path))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
