"""Learning from a stale model: a payload mounted after identification, swept in mass.

The model of the bare stage (``--model``, e.g. the campaign's ``beyond/payload_stale/model.yaml``,
identified with no payload; default the paper's stated model) runs the ``payload`` profile with
``--grams`` of payload mounted (the first mode moves down as sqrt(m / (m + payload))), and
iterative learning under ``composite`` learns each of the campaign's periodic "beyond" references
(``--references``, default all), in process (``piezo_feedback.ilc.LoopTrialRunner``), once with
the lead-in learning its own error (``learn_lead_in``) and once without (the default);
``--seeds`` repeats it with other sensor-noise seeds of the stage.

Prints, per payload and reference, each trial's e_rms (rasters on their linear part) and why
learning stopped; ``--json`` writes the rows.  Each learning run takes a few seconds here.
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="", help="bare-stage model YAML ('' = the paper's stated model)")
    ap.add_argument("--grams", type=float, nargs="+", default=[3.0, 4.0, 5.0, 6.0, 7.0])
    ap.add_argument("--references", nargs="*", default=None, help="names in campaign.yaml's beyond references")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="+", default=[None],
                    help="sensor-noise seeds of the stage (default: the profile's)")
    ap.add_argument("--json", default="", help="write the rows here")
    a = ap.parse_args(argv)

    import tempfile
    import yaml
    from piezo_bringup.beyond import PERIODIC_KINDS, beyond_reference_spec
    from piezo_core.model_file import default_model_dict, load_model
    from piezo_core.stage import load_stage_profile, write_derived_profile
    from piezo_feedback.ilc import IlcSettings, IterativeLearning, LoopTrialRunner
    from piezo_feedback.runner import LoopRunner, SimulatedPlant

    cfg_path = os.path.join(HERE, "..", "src", "piezo_bringup", "config", "campaign.yaml")
    with open(cfg_path) as f:
        cfg = yaml.safe_load(f)
    refs = [r for r in cfg["beyond"]["references"] if r["kind"] in PERIODIC_KINDS]
    if a.references:
        unknown = set(a.references) - {r["name"] for r in refs}
        if unknown:
            ap.error("unknown periodic references: %s" % ", ".join(sorted(unknown)))
        refs = [r for r in refs if r["name"] in a.references]
    if a.model:
        model = load_model(a.model)
    else:
        model = default_model_dict()
        model["model_version"] = 1
    settle_s = cfg["ramp_s"] + cfg["fade_s"] + cfg["beyond"]["settle_s"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="piezo-stale-payload-") as tmp:
        for grams, seed in [(g, sd) for g in a.grams for sd in a.seeds]:
            changes = {"payload": {"payload_kg": grams / 1000.0}}
            if seed is not None:
                changes["seed"] = seed
            stage = write_derived_profile("payload", os.path.join(tmp, "payload_%gg_%s.yaml" % (grams, seed)),
                                          "payload_%gg" % grams, changes,
                                          why="%g g mounted after identification" % grams)
            params = load_stage_profile(stage)
            for ref in refs:
                spec = json.dumps(beyond_reference_spec(cfg, ref))
                for lead in (True, False):
                    ilc = IterativeLearning(model, "composite", spec, settle_s=settle_s,
                                            settings=IlcSettings(trials=a.trials, learn_lead_in=lead))
                    res = ilc.run(LoopTrialRunner(LoopRunner(SimulatedPlant(stage), model)))
                    errs = [t.linear["e_rms_um"] if t.linear else t.e_rms_um for t in res.trials]
                    row = {"payload_g": grams, "seed": params.seed, "reference": ref["name"], "learn_lead_in": lead,
                           "noise_std_um": params.noise_std_um, "e_rms_um": errs, "best_trial": res.best_trial,
                           "stopped": res.stopped}
                    rows.append(row)
                    print("%4.1f g seed %-3d %-18s learn_lead_in=%-5s %s%s" % (
                        grams, params.seed, ref["name"], lead, " ".join("%.4f" % e for e in errs),
                        "  | stopped at trial %d, best %d" % (len(errs) - 1, res.best_trial) if res.stopped else ""),
                        flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
