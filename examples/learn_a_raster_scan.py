"""Learn a raster scan on a stage the paper's model does not describe, then reuse what was learned.

    tools/with-env.sh python examples/learn_a_raster_scan.py [stage_profile]

Starts the simulated graph on the ``realistic`` stage (play hysteresis, rate dependence, a payload,
a second mode), identifies it through the loop (quick settings: the model order and the notches
come from the measurement), then lets the learning node run iterative learning control on a 50 Hz
raster of 4 um peak-to-peak: trial 0 with the composite controller alone, then five trials, each
with the correction learned from the one before -- fewer if learning reaches its floor first
(two trials in a row within 5 % of the error that does not repeat from period to period: what no
learning removes).  The best correction is kept (a file and a message); a later experiment names it
and runs with it.
"""
import sys

from piezo_bringup.session import Session
from piezo_core.signals import Raster

SCAN = Raster(50.0, 2.0, 6.0, turnaround_fraction=0.25, duration_s=1.8, ramp_s=0.2, fade_s=0.1)
SETTLE_S = 0.8


def main(stage="realistic"):
    with Session("sim", params={"loop_node": {"stage_profile": stage}}) as s:
        s.identify(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)
        res = s.learn(SCAN, "composite", trials=5, settle_s=SETTLE_S)
        print("learning bandwidth %.0f Hz, convergence margin %.2f (%s response)"
              % (res.q_cutoff_hz, res.convergence_margin, res.convergence_basis))
        for k, e, floor in zip(res.trial, res.e_rms_um, res.floor_um):
            print("trial %d e_rms_um=%.4f floor_um=%.4f (%.2f x)" % (k, e, floor, e / floor))
        if res.at_floor:
            print("ended %s" % res.at_floor)
        print("best trial %d: correction %s -> %s" % (res.best_trial, res.correction_id, res.correction_path))
        again = s.run(SCAN, "composite", settle_s=SETTLE_S, correction_id=res.correction_id)
        print("reused: e_rms_um=%.4f" % again.metrics.e_rms_um)


if __name__ == "__main__":
    main(*sys.argv[1:2])
