"""How much payload each loop holds on the simulated stage, against the identified prediction.

The model (``--model``, e.g. the campaign's ``results/latest/model.yaml``, identified on
``paper_stage``; default the paper's stated model) runs ``paper_stage`` with ``--grams`` of payload
mounted on the ``payload`` profile's moving mass (the first mode moves down as sqrt(m / (m +
payload))), in process, a 3 s 10 Hz sine of 0.5 um around 6 um per controller, once with the
loop's guards as they are and once with the growth guard off (``growth_factor`` 0: what the
following-error limit alone sees).  Prints the predicted tolerance
(``identification.mode_shift_tolerance``, as grams) and per payload each run's status and e_rms
(or the sample its guard tripped at).
"""
import argparse
import json
import os
import sys
import tempfile


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="", help="model YAML ('' = the paper's stated model)")
    ap.add_argument("--controllers", nargs="+", default=["composite_tuned", "pi_notch"])
    ap.add_argument("--grams", type=float, nargs="+", default=[3.0, 3.5, 4.0, 4.5, 5.0, 6.0, 7.0, 7.5, 8.0, 9.0])
    a = ap.parse_args(argv)
    from piezo_core.model_file import default_model_dict, load_model
    from piezo_core.stage import load_stage_profile, write_derived_profile
    from piezo_feedback.guard import GuardParams
    from piezo_feedback.runner import ExperimentRequest, LoopRunner, SimulatedPlant
    model = load_model(a.model) if a.model else dict(default_model_dict(), model_version=1)
    mass = load_stage_profile("payload").payload.moving_mass_kg
    tol = model.get("identification", {}).get("mode_shift_tolerance", {})
    for name, t in sorted(tol.items()):
        print("predicted (%s): mass ratio up to %.4f = %.2f g on %.0f g" % (
            name, t["mass_ratio_max"], 1000 * (t["mass_ratio_max"] - 1.0) * mass, 1000 * mass))
    spec = json.dumps({"kind": "sine", "frequency_hz": 10.0, "amplitude": 0.5, "offset": 6.0, "duration_s": 3.0,
                       "ramp_s": 0.2, "fade_s": 0.1})
    with tempfile.TemporaryDirectory(prefix="piezo-mode-shift-") as tmp:
        for ctrl in a.controllers:
            for g in a.grams:
                prof = write_derived_profile("paper_stage", os.path.join(tmp, "p%g.yaml" % g), "paper_stage_%gg" % g,
                                             {"payload": {"moving_mass_kg": mass, "payload_kg": g / 1000.0}})
                st = load_stage_profile(prof)
                cells = []
                for growth in (None, 0.0):
                    guard = GuardParams.for_stage(st) if growth is None else GuardParams.for_stage(
                        st, growth_factor=growth)
                    res = LoopRunner(SimulatedPlant(st), model, guard).run(ExperimentRequest(ctrl, spec, settle_s=0.5))
                    cells.append("%s %s" % (res.status, "%.4f um" % res.metrics.e_rms_um if res.metrics
                                            else res.message.split(":")[0]))
                print("%-16s %4.1f g   guards on: %-40s growth guard off: %s" % (ctrl, g, cells[0], cells[1]))
                sys.stdout.flush()


if __name__ == "__main__":
    main()
