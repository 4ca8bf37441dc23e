"""Bring a stage up through the hardware bridge: identify it, check the model, compare the
controllers on a raster scan, then learn the scan.

    tools/with-env.sh python examples/bring_up_a_stage_over_the_bridge.py             # the emulated target
    tools/with-env.sh python examples/bring_up_a_stage_over_the_bridge.py \\
        --target 192.168.1.20:47800 --key ~/.config/piezo/bridge.key                   # your target

Everything runs in real time through the authenticated UDP bridge (protocol version 2): the loop
node downloads the notch and the PI to the target, streams reference and feed-forward ahead of it
and relays its telemetry; identification, the model check and every learning trial are experiments
of that loop.  Without ``--target`` the project's target emulator plays the target, on a stage the
paper's model does not describe (``--stage``, default ``realistic``); this side never reads it.
With ``--target`` the graph has no emulator (the ``hardware`` graph) and talks to the target that
holds ``--key``.  The loop closes only on a model measured against the stage
(``require_model_check``): the identification's own verdict, then the model check's.
``--quick``: the campaign's shorter identification (4 s of noise, a smaller swarm).
"""
import argparse
import os

from piezo_bringup.session import Session, SessionError
from piezo_core.signals import Raster
from piezo_feedback.loop_analysis import describe_tolerance

SCAN = Raster(50.0, 2.0, 6.0, turnaround_fraction=0.25, duration_s=1.8, ramp_s=0.2, fade_s=0.1)
SETTLE_S = 0.8
QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)


def _target(text):
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError("give the target as HOST:PORT, got %r" % text)
    return host, int(port)


def session(args):
    loop = {"require_model_check": True}
    if args.target is None:
        return Session("bridge", params={"target_emulator": {"stage_profile": args.stage}, "loop_node": loop})
    host, port = args.target
    loop.update(bridge_host=host, bridge_port=port, bridge_key_file=os.path.expanduser(args.key))
    return Session("hardware", params={"loop_node": loop})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", type=_target, metavar="HOST:PORT", help="your real-time target (default: the emulator)")
    ap.add_argument("--key", help="the bridge key file the target holds (with --target)")
    ap.add_argument("--stage", default="realistic", help="the emulated stage's profile (without --target)")
    ap.add_argument("--model", default="bridge_model.yaml", help="where the identified model is written")
    ap.add_argument("--trials", type=int, default=5, help="learning trials after trial 0")
    ap.add_argument("--quick", action="store_true", help="the shorter identification")
    args = ap.parse_args(argv)
    if (args.target is None) != (args.key is None):
        ap.error("--target and --key go together")
    with session(args) as s:
        model = s.identify(model_path=args.model, **(QUICK if args.quick else {}))
        ident = model["identification"]
        print("identified model v%d -> %s: order %d, modes %s, %d notch(es)"
              % (model["model_version"], args.model, ident["order"],
                 ", ".join("%.2f Hz (zeta %.4f)" % (m["f_n_hz"], m["zeta"]) for m in ident["modes"]),
                 len(model["notches"])))
        for w in ident["warnings"]:
            print("identification warning: %s" % w)
        for ctrl, key in (("composite", "pi"), ("composite_tuned", "pi_tuned")):
            print("%s stays stable for first-mode shifts of %s"
                  % (ctrl, describe_tolerance(ident["mode_shift_tolerance"][key])))
        chk = s.check_model()
        print("model check: first mode %.2f Hz measured, %.2f Hz in the model (%+.2f %%); within: %s"
              % (chk["f_measured_hz"], chk["f_model_hz"], chk["shift_pct"],
                 ", ".join(c for c, v in chk["controllers"].items() if v["within"]) or "none"))
        for ctrl in ("pi_notch", "composite", "composite_tuned"):
            try:
                r = s.run(SCAN, ctrl, settle_s=SETTLE_S, quiet=True)
            except SessionError as exc:
                print("%-16s refused: %s" % (ctrl, exc.reason or exc))
                continue
            print("%-16s 50 Hz raster e_rms_um=%.4f e_pv_um=%.4f (%s)"
                  % (ctrl, r.metrics.e_rms_um, r.metrics.e_pv_um, r.message))
        res = s.learn(SCAN, "composite", trials=args.trials, settle_s=SETTLE_S)
        for k, e, floor in zip(res.trial, res.e_rms_um, res.floor_um):
            print("learning trial %d e_rms_um=%.4f floor_um=%.4f (%.2f x)" % (k, e, floor, e / floor))
        if res.at_floor:
            print("learning ended %s" % res.at_floor)
        print("best trial %d: correction %s -> %s" % (res.best_trial, res.correction_id, res.correction_path))


if __name__ == "__main__":
    main()
