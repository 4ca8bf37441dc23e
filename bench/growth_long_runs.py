"""The growth guard on long runs: slow divergence caught over the longer spans, no false alarm.

    tools/with-env.sh python bench/growth_long_runs.py results/latest [--seconds 60]

After a full campaign (``make run RUN_ARGS="--beyond full"``), in process:

* ``pi_notch`` on ``paper_stage`` with 7.0 and 7.5 g mounted on the ``payload`` profile's moving
  mass, on the campaign's bare model (``<results>/model.yaml``; its loop holds about 7.0 g), a 20 s
  10 Hz sine of 0.5 um: the loop's guards as they are, then with the growth guard off (what the
  following-error limit alone sees);
* ``--seconds`` (60) of stable loops on the stages' own models (``<results>/beyond/<stage>/model.yaml``):
  ``composite`` on ``paper_stage``'s 40 Hz sine, ``realistic``'s 50 Hz raster and
  ``play_hysteresis``' multisine, ``composite_tuned`` on ``realistic``'s 2 um step, ``pi_notch`` on
  the 150 Hz sines of ``paper_stage`` and ``realistic`` (the latter clips a third of its command):
  every span of the guard is judged on the longer ones, and none should trip.

Prints each run's status and its message or e_rms.
"""
import argparse
import json
import os
import sys
import tempfile


def _ramped(spec, seconds):
    more = {"t_step_s": 0.5} if spec["kind"] == "step" else {"fade_s": 0.1}
    return dict(spec, duration_s=seconds, ramp_s=0.2, **more)


STABLE = [
    ("paper_stage", "composite", {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0}),
    ("paper_stage", "pi_notch", {"kind": "sine", "frequency_hz": 150.0, "amplitude": 2.0, "offset": 6.0}),
    ("realistic", "composite", {"kind": "raster", "frequency_hz": 50.0, "amplitude": 2.0, "offset": 6.0,
                                "turnaround_fraction": 0.25}),
    ("realistic", "pi_notch", {"kind": "sine", "frequency_hz": 150.0, "amplitude": 2.0, "offset": 6.0}),
    ("realistic", "composite_tuned", {"kind": "step", "amplitude": 2.0, "offset": 6.0, "transition_s": 0.005}),
    ("play_hysteresis", "composite", {"kind": "multisine", "frequencies_hz": [10.0, 20.0, 30.0, 40.0, 50.0],
                                      "amplitudes": [0.5] * 5, "offset": 6.0}),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", help="a full campaign's results folder")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the stable runs, s (default 60)")
    a = ap.parse_args(argv)
    from piezo_core.model_file import load_model
    from piezo_core.stage import load_stage_profile, write_derived_profile
    from piezo_feedback.guard import GuardParams
    from piezo_feedback.runner import ExperimentRequest, LoopRunner, SimulatedPlant

    def run(stage, model, controller, spec, **guard):
        res = LoopRunner(SimulatedPlant(stage), model, GuardParams.for_stage(stage, **guard)).run(
            ExperimentRequest(controller, json.dumps(spec), settle_s=1.0))
        return "%s: %s" % (res.status, "e_rms %.4f um" % res.metrics.e_rms_um if res.success else res.message)

    bare = load_model(os.path.join(a.results, "model.yaml"))
    mass = load_stage_profile("payload").payload.moving_mass_kg
    sine = _ramped({"kind": "sine", "frequency_hz": 10.0, "amplitude": 0.5, "offset": 6.0}, 20.0)
    with tempfile.TemporaryDirectory(prefix="piezo-growth-") as tmp:
        for grams in (7.0, 7.5):
            prof = write_derived_profile("paper_stage", os.path.join(tmp, "p%g.yaml" % grams),
                                         "paper_stage_%gg" % grams,
                                         {"payload": {"moving_mass_kg": mass, "payload_kg": grams / 1000.0}})
            st = load_stage_profile(prof)
            for label, guard in (("guards on", {}), ("growth guard off", {"growth_factor": 0.0})):
                print("pi_notch, %.1f g, 20 s, %s: %s" % (grams, label, run(st, bare, "pi_notch", sine, **guard)))
                sys.stdout.flush()
    for stage, controller, spec in STABLE:
        model = load_model(os.path.join(a.results, "beyond", stage, "model.yaml"))
        res = run(load_stage_profile(stage), model, controller, _ramped(spec, a.seconds))
        print("%s on %s, %s, %g s: %s" % (controller, stage, spec["kind"], a.seconds, res))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
