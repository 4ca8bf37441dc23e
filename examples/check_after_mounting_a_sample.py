"""Mount a sample after identification: check the model before closing the loop on it.

    tools/with-env.sh python examples/check_after_mounting_a_sample.py [sample_grams]

A lab identifies its stage once, then mounts samples of different masses.  The sample lowers the
first mode; the notch and G^-1 of the model stay where they were.  The loop tolerates a little of
that and goes unstable past it.  This script plays it on the simulated stage:

1. the bare stage (the ``payload`` profile with nothing on it) is identified and the model saved;
2. a sample of ``sample_grams`` (default 3 g) goes on: a new graph on the loaded stage, the saved
   model applied to it -- nothing re-identified;
3. ``Session.check_model`` measures the first mode in open loop (safe whatever the loop would do)
   and says which controllers' loops still tolerate the shift;
4. a 100 Hz sine runs with every controller whose loop does; the session refuses the others (it
   would close an unstable loop) and says why;
5. iterative learning (the learning node, 10 trials) learns that sine under ``composite`` around
   the detuned model -- still nothing re-identified -- and the learned correction is run once more.
"""
import os
import sys
import tempfile

from piezo_bringup.session import Session, SessionError
from piezo_core.signals import Sine
from piezo_core.stage import write_derived_profile

SINE = Sine(100.0, 2.0, 6.0, duration_s=1.8, ramp_s=0.2, fade_s=0.1)
QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)


def main(sample_grams="3"):
    grams = float(sample_grams)
    d = tempfile.mkdtemp(prefix="sample-")
    bare = write_derived_profile("payload", os.path.join(d, "bare.yaml"), "bare", {"payload": {"payload_kg": 0.0}})
    loaded = write_derived_profile("payload", os.path.join(d, "loaded.yaml"), "loaded",
                                   {"payload": {"payload_kg": grams / 1000.0}}, "%g g sample mounted" % grams)
    with Session("sim", params={"loop_node": {"stage_profile": bare}}) as s:
        model = s.identify(os.path.join(d, "model.yaml"), **QUICK)
    print("identified bare: first mode %.2f Hz" % model["linear"]["f_n_hz"])
    with Session("sim", params={"loop_node": {"stage_profile": loaded}}) as s:
        s.apply_model(model, renumber=True)     # a saved model on a new graph: the next version
        check = s.check_model()
        print("with %g g: first mode %.2f Hz (%+.2f %%)" % (grams, check["f_measured_hz"], check["shift_pct"]))
        for ctrl, c in check["controllers"].items():
            print("  %-16s tolerates %-22s %s" % (ctrl, c["tolerance"], "ok" if c["within"] else "NOT"))
        for w in check["warnings"]:
            print("warning:", w)
        for ctrl in check["controllers"]:
            try:
                r = s.run(SINE, ctrl, settle_s=0.8, quiet=True)
            except SessionError as exc:          # status "refused": the check found this loop unstable
                print("%-16s %s: %s" % (ctrl, exc.status, exc.reason or exc))
                continue
            print("%-16s 100 Hz sine e_rms_um=%.4f" % (ctrl, r.metrics.e_rms_um))
        if check["controllers"]["composite"]["within"]:
            res = s.learn(SINE, "composite", trials=10, settle_s=0.8, quiet=True)
            print("learned around the detuned model: trial e_rms_um " + " ".join("%.4f" % e for e in res.e_rms_um)
                  + ("" if res.message == "ok" else " (%s)" % res.message)
                  + (" (ended %s)" % res.at_floor if res.at_floor else ""))
            again = s.run(SINE, "composite", settle_s=0.8, correction_id=res.correction_id, quiet=True)
            print("composite + learned correction %s: e_rms_um=%.4f" % (res.correction_id, again.metrics.e_rms_um))


if __name__ == "__main__":
    main(*sys.argv[1:2])
