"""The loop kernel of two commits side by side: did a change make it slower?

    git worktree add /tmp/before <commit>
    tools/with-env.sh python bench/kernel_ab.py /tmp/before [--rounds 10]

Each round runs both source trees (this one and the one given) in fresh processes, alternating
which goes first, on the same input: ``paper_stage`` under ``composite`` (notch, PI, limits,
guard, the stage with noise, quantisation, delay and creep), a 1 s 40 Hz sine at 20 kHz, the best
of 30 runs after a warm-up.  Prints both series (ns/sample), the medians and the ratio new / old.
A ratio within about 1 % of 1 is this machine's noise.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
CHILD = r"""
import time
import numpy as np
from piezo_core.model_file import default_model_dict
from piezo_core.signals import Sine
from piezo_core.stage import SimulatedStage, load_stage_profile
from piezo_feedback.controller_config import controller_config
from piezo_feedback.kernel import ClosedLoop
cfg = controller_config(default_model_dict(), "composite")
loop = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(load_stage_profile("paper_stage")))
r = Sine(40.0, 2.0, 6.0, duration_s=1.0).evaluate()[0]
uff = np.zeros_like(r)
loop.run(r, uff)                       # compiled, warm
best = float("inf")
for _ in range(30):
    loop.reset()
    t = time.perf_counter()
    loop.run(r, uff)
    best = min(best, time.perf_counter() - t)
print(best / r.size * 1e9)
"""


def kernel_ns(tree):
    """ns/sample of the kernel of the source tree ``tree`` (its src/ packages first on the path)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [os.path.join(tree, "src", p) for p in ("piezo_core", "piezo_feedback")] + [env.get("PYTHONPATH", "")])
    out = subprocess.check_output([sys.executable, "-c", CHILD], env=env, cwd=tree)
    return float(out.decode().split()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old_tree", help="the source tree to compare with (a git worktree of the commit before)")
    ap.add_argument("--rounds", type=int, default=10)
    a = ap.parse_args()
    new_tree = os.path.dirname(HERE)
    if not os.path.isdir(os.path.join(a.old_tree, "src", "piezo_feedback")):
        ap.error("%s holds no src/piezo_feedback: give a source tree of this project" % a.old_tree)
    res = {"old": [], "new": []}
    for i in range(a.rounds):
        order = (("old", a.old_tree), ("new", new_tree)) if i % 2 else (("new", new_tree), ("old", a.old_tree))
        for name, tree in order:
            res[name].append(kernel_ns(tree))
        print("round %d/%d: old %.1f, new %.1f ns/sample" % (i + 1, a.rounds, res["old"][-1], res["new"][-1]),
              file=sys.stderr, flush=True)
    mo, mn = statistics.median(res["old"]), statistics.median(res["new"])
    print(json.dumps(dict(res, median_old_ns=mo, median_new_ns=mn, ratio_new_over_old=mn / mo)))


if __name__ == "__main__":
    main()
