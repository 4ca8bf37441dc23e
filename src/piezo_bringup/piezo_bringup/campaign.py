"""The main job: the paper's experiment campaign end to end through the ROS 2 graph.

``make run`` (``python -m piezo_bringup.campaign``) starts the graph in a Python session
(``piezo_bringup.session``: loop node, monitor, recorder, identification node), then, showing
progress:

1. identifies the stage through the graph (Identify action: 1 Hz Bouc-Wen record and PSO,
   H^-1 check, white-noise frequency response of the compensated stage, Levy fit, design);
2. runs feed-forward-only tracking of a 40 Hz sine (Fig. 8);
3. analyses the loop with and without the notch (Figs. 9-11), continuous and discrete;
4. runs every controller on every reference (Tables 1-2, Figs. 12-14), one MCAP bag each;
5. goes beyond the paper (``piezo_bringup.beyond``): stage profiles the model does not describe,
   each identified through the graph, scan references and a step, and iterative learning control
   -- ``--beyond quick`` (the default: the ``realistic`` stage, a few references), ``full`` (every
   profile, every reference, ten trials) or ``none``;

and writes ``results/<UTC timestamp>/`` (``results/latest`` points to it): ``summary.json``,
``report.md``, ``report.html``, the figures, the model YAML and the bags.
"""
import argparse
import datetime
import os
import shutil
import sys
import time

import yaml

__all__ = ["run_campaign", "main", "load_campaign_config"]


def load_campaign_config(path=None):
    if path is None:
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory("piezo_bringup"), "config", "campaign.yaml")
    with open(path, encoding="utf-8") as f:
        return yaml.safe_load(f)


def reference_spec(cfg, ref):
    """JSON signal spec of a campaign reference."""
    dur = cfg["ramp_s"] + cfg["fade_s"] + cfg["settle_s"] + cfg["measure_s"]
    dur = max(dur, cfg["settle_s"] + cfg["measure_s"])
    common = {"offset": cfg["offset_um"], "duration_s": dur, "ramp_s": cfg["ramp_s"], "fade_s": cfg["fade_s"]}
    if ref["kind"] == "sine":
        return dict(common, kind="sine", frequency_hz=ref["frequencies_hz"][0], amplitude=cfg["sine_amplitude_um"])
    return dict(common, kind="multisine", frequencies_hz=ref["frequencies_hz"],
                amplitudes=[cfg["multisine_amplitude_um"]] * len(ref["frequencies_hz"]))


class Progress:
    def __init__(self, total_steps):
        self.t0 = time.monotonic()
        self.total = total_steps
        self.done = 0

    def say(self, text, step=False):
        if step:
            self.done += 1
        print("[%5.1f s] [%2d/%d] %s" % (time.monotonic() - self.t0, self.done, self.total, text), flush=True)


def _ranges(seq):
    """'0-17, 19-29' for the sequence numbers present."""
    out, seq = [], sorted(int(x) for x in seq)
    for x in seq:
        if out and x == out[-1][1] + 1:
            out[-1][1] = x
        else:
            out.append([x, x])
    return ", ".join("%d-%d" % (a, b) if a != b else "%d" % a for a, b in out) or "none"


def run_campaign(out_root="results", config=None, params_file=None, stage_profile=None, beyond="quick"):
    """Run everything through a :class:`piezo_bringup.session.Session`; returns the results folder."""
    from .bags import read_telemetry
    from .report import analyse_design, write_report
    from .session import Session

    cfg = config or load_campaign_config()
    profile = stage_profile or cfg["stage_profile"]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out = os.path.abspath(os.path.join(out_root, stamp))
    os.makedirs(os.path.join(out, "bags"))
    n_exp = 1 + len(cfg["controllers"]) * len(cfg["references"])
    prog = Progress(3 + n_exp)
    prog.say("results in %s" % out)
    model_path = os.path.join(out, "model.yaml")
    session = Session("sim", params={"loop_node": dict(cfg.get("loop_node", {}), stage_profile=profile),
                                     "ident_node": {"model_path": model_path}},
                      params_file=params_file, log_dir=os.path.join(out, "logs"), progress=prog.say)
    rows = []
    t_start = time.monotonic()
    try:
        session.start()
        model = session.identify()
        prog.say("identified: Bouc-Wen fitness %.4f %%, f_n %.2f Hz, zeta %.4f"
                 % (100 * model["bouc_wen"]["fitness"], model["linear"]["f_n_hz"], model["linear"]["zeta"]), True)

        def experiment(name, controller, ref):
            bag = os.path.join("bags", name)
            spec = reference_spec(cfg, ref)
            r = session.run(spec, controller, settle_s=float(spec["duration_s"] - cfg["measure_s"]),
                            bag=os.path.join(out, bag), experiment_id=name, timeout_s=300, quiet=True)
            row = {"reference": ref["kind"], "name": ref["name"], "frequencies_hz": list(ref["frequencies_hz"]),
                   "amplitude_um": cfg["sine_amplitude_um"] if ref["kind"] == "sine" else cfg["multisine_amplitude_um"],
                   "controller": controller, "e_pv_um": r.metrics.e_pv_um, "e_rms_um": r.metrics.e_rms_um,
                   "e_max_abs_um": r.metrics.e_max_abs_um, "n_samples": int(r.metrics.n_samples), "bag": bag,
                   "table": ref.get("table"), "flags_seen": int(r.flags_seen)}
            prog.say("%-18s %-16s e_pv %8.4f um  e_rms %8.4f um" % (ref["name"], controller, row["e_pv_um"],
                                                                    row["e_rms_um"]), True)
            return row

        ff_ref = {"name": "sine_40hz", "kind": "sine", "frequencies_hz": [40.0]}
        ff_row = experiment("feedforward_sine_40hz", "feedforward", ff_ref)
        for ref in cfg["references"]:
            for ctrl in cfg["controllers"]:
                rows.append(experiment("%s_%s" % (ctrl, ref["name"]), ctrl, ref))
        bags = [os.path.join(out, r["bag"]) for r in rows + [ff_row]]
        broken = []
        for b in bags:                   # every bag must hold its experiment's whole telemetry
            t = read_telemetry(b)
            if not t["complete"]:
                broken.append("%s: %d of %d samples, blocks %s" % (os.path.basename(b), t["position_um"].size,
                                                                   t["total_samples"], _ranges(t["seq"])))
        if broken:
            raise RuntimeError("incomplete bags: %s" % "; ".join(broken))
        prog.say("all %d bags complete" % len(bags))
    finally:
        codes = session.close()
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        # every result is in and every bag was verified closed above; a node that crashed or hung on
        # its way out (rclpy's multi-threaded executor teardown, now and then) is reported, not fatal
        prog.say("WARNING: nodes exited uncleanly after all experiments completed: %s (logs in %s)"
                 % (bad, os.path.join(out, "logs")))
    wall = time.monotonic() - t_start
    prog.say("experiments done in %.1f s; loop analysis and report" % wall, True)
    beyond_result = None
    if beyond != "none":
        from .beyond import run_beyond
        t_b = time.monotonic()
        names = [x if isinstance(x, str) else x["name"] for x in cfg["beyond"]["modes"][beyond]["stages"]]
        prog.say("beyond the paper (%s): %s" % (beyond, ", ".join(names)))
        beyond_result = run_beyond(out, cfg, beyond, prog.say, params_file)
        prog.say("beyond the paper done in %.1f s" % (time.monotonic() - t_b))
    analysis = analyse_design(model)
    write_report(out, cfg, profile, model, analysis, rows, ff_row, wall, node_exit_codes=codes, beyond=beyond_result)
    if bad:
        with open(os.path.join(out, "report.md"), "a") as f:
            f.write("\n**Warning:** after all experiments completed, nodes exited uncleanly: %s (see logs/).\n" % bad)
    latest = os.path.join(out_root, "latest")
    if os.path.islink(latest) or os.path.exists(latest):
        if os.path.isdir(latest) and not os.path.islink(latest):
            shutil.rmtree(latest)
        else:
            os.unlink(latest)
    os.symlink(stamp, latest)
    prog.say("report: %s" % os.path.join(out, "report.md"), True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description="Run the paper's experiment campaign on the simulated stage.")
    ap.add_argument("--out", default="results", help="parent folder of the results (default: results)")
    ap.add_argument("--config", default=None, help="campaign YAML (default: piezo_bringup config/campaign.yaml)")
    ap.add_argument("--params-file", default=None, help="node parameter YAML (default: config/graph.yaml)")
    ap.add_argument("--stage-profile", default=None, help="stage profile name or YAML (default: the config's)")
    ap.add_argument("--beyond", default="quick", choices=("quick", "full", "none"),
                    help="the beyond-the-paper part: quick (default, ~1 min), full (every profile) or none")
    ap.add_argument("--model-check", default=None, choices=("refuse", "warn"),
                    help="a stale model's loops the model check finds unstable: refused (the config's default) or "
                         "run anyway, for their guard to trip (warn)")
    a = ap.parse_args(argv)
    cfg = load_campaign_config(a.config)
    if a.model_check:
        cfg["beyond"]["model_check"] = a.model_check
    out = run_campaign(a.out, cfg, a.params_file, a.stage_profile, a.beyond)
    print("campaign: done -> %s" % out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
