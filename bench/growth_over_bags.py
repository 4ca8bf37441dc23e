"""The growth guard over every bag of a campaign: where would it trip?

    tools/with-env.sh python bench/growth_over_bags.py results/latest [--factor 2] [--span 0.5]

Replays each closed-loop experiment's recorded error and flags, block by block as recorded,
through ``piezo_feedback.growth.GrowthGuard`` (the guard the runner uses, with the experiment's
reference from its stored ExperimentSpec) and prints the bags it trips on, with the sample and its
reason, then a count.  Run on a campaign recorded with the guard off (the paper's part, or a run
from before the guard) it says what the guard would have done; on one with it on, a trip shows in
the bag itself (flag GROWING_ERROR) and the replay trips where the loop did.
"""
import argparse
import glob
import json
import os
import sys


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", help="a campaign's results folder (its bags/ and beyond/*/bags/)")
    ap.add_argument("--factor", type=float, default=2.0, help="growth_factor (default 2)")
    ap.add_argument("--span", type=float, default=0.5, help="growth_span_s (default 0.5)")
    a = ap.parse_args(argv)
    import numpy as np
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.replay import read_spec
    from piezo_core.controller_table import CONTROLLERS
    from piezo_feedback.growth import GrowthGuard
    from piezo_feedforward.experiment import signal_from_spec
    paths = sorted(p for p in glob.glob(os.path.join(a.results, "**", "bags", "*"), recursive=True)
                   if os.path.isdir(p))
    if not paths:
        ap.error("no bags under %s" % a.results)
    watched, trips = 0, []
    for i, path in enumerate(paths):
        spec = read_spec(path)
        closed = spec["controller"] in CONTROLLERS and CONTROLLERS[spec["controller"]].feedback
        sig = signal_from_spec(dict(spec, samples=np.zeros(0)))
        guard = GrowthGuard.for_experiment(sig, closed, a.factor, a.span)
        if guard is None:
            continue
        watched += 1
        t = read_telemetry(path)
        starts = list(t["first_sample"]) + [t["error_um"].size]
        for lo, hi in zip(starts, starts[1:]):           # block by block, as the runner saw them
            guard.add(lo, t["error_um"][lo:hi], t["flags"][lo:hi])
            if guard.tripped:
                break
        if guard.tripped:
            trips.append((os.path.relpath(path, a.results), guard.tripped))
            print("%s: %s" % trips[-1])
        if (i + 1) % 50 == 0:
            print("... %d of %d bags" % (i + 1, len(paths)), file=sys.stderr, flush=True)
    print(json.dumps({"bags": len(paths), "watched": watched, "tripped": len(trips)}))


if __name__ == "__main__":
    main()
