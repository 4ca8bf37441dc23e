"""``piezo_ctl``: the running graph from the shell -- experiments, identification, learning, the
servo, lifecycle, parameters, models and the graph's health.

::

    piezo_ctl status                                   # nodes, lifecycle state, model, diagnostics
    piezo_ctl run composite '{"kind": "sine", "frequency_hz": 40, "amplitude": 2, "offset": 6,
                              "duration_s": 1.8, "ramp_s": 0.2, "fade_s": 0.1}' --settle 0.8 --bag bags/s40
    piezo_ctl run open_loop volts.npy                  # a recorded reference: .npy / .csv / .txt samples
    piezo_ctl identify swarm_size=20 iterations=25     # Identify goal fields
    piezo_ctl check                                    # the model check (CheckModel)
    piezo_ctl learn composite @raster50.json --trials 6 --bag-prefix bags/raster
    piezo_ctl servo off | on ;  piezo_ctl reset
    piezo_ctl lifecycle loop_node deactivate
    piezo_ctl param get loop_node growth_factor ;  piezo_ctl param set loop_node growth_factor=3.0
    piezo_ctl model save m.yaml ;  piezo_ctl model apply m.yaml --renumber

It is what ``ros2 action send_goal``, ``ros2 lifecycle``, ``ros2 param`` and ``ros2 topic echo
/diagnostics`` do for this graph -- where ros2cli is not installed (PyPI wheels) and on a full ROS
install alike -- as a thin layer over :class:`piezo_bringup.session.Session` attached to the graph
(``--namespace /x`` for one axis; the graph's ROS_DOMAIN_ID).  A reference is a JSON signal spec
(``piezo_core.signals``), checked here before anything is sent.  Progress goes to stderr, results
to stdout (``--json``: one JSON document).  Exit codes: 0 done; 1 the graph refused or failed it
(the loop's reason printed; ``status``: the loop not active, or the loop's or the graph's
diagnostic at ERROR -- a latched fault, a node gone); 2 bad input, nothing sent; 3 no graph found;
130 interrupted (a running goal canceled first: the loop ramps to its safe voltage).
"""
import argparse
import json
import os
import re
import sys

import numpy as np

from piezo_core.controller_table import CONTROLLERS

__all__ = ["main", "parse_reference", "parse_fields"]

EXIT_REFUSED, EXIT_USAGE, EXIT_NO_GRAPH, EXIT_INTERRUPTED = 1, 2, 3, 130


class UsageError(ValueError):
    """Bad input of the command line: said and nothing sent."""


def parse_reference(text):
    """A reference argument: a JSON signal spec (``{"kind": ...}``), ``@FILE`` holding one, or the
    path of a file of samples (``.npy``; ``.csv`` / ``.txt``: one column) at the loop's sample rate.
    Returns a spec dict (checked by building its signal) or a 1-D float array."""
    from piezo_core.signals import make_signal
    from piezo_core.validation import PiezoValueError
    text = text.strip()
    if text.startswith("@"):
        try:
            with open(text[1:]) as f:
                text = f.read().strip()
        except OSError as exc:
            raise UsageError("reference file: %s" % exc) from None
    if text.startswith("{"):
        try:
            spec = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError("reference is not valid JSON: %s" % exc) from None
        try:
            make_signal(spec)
        except PiezoValueError as exc:
            raise UsageError("reference: %s" % exc) from None
        return spec
    ext = os.path.splitext(text)[1].lower()
    if ext not in (".npy", ".csv", ".txt"):
        raise UsageError("reference must be a JSON signal spec ('{\"kind\": \"sine\", ...}'), @FILE holding one, or "
                         "a .npy / .csv / .txt file of samples; got %r" % text)
    try:
        samples = np.load(text, allow_pickle=False) if ext == ".npy" else np.loadtxt(
            text, delimiter="," if ext == ".csv" else None, ndmin=1)
    except (OSError, ValueError) as exc:
        raise UsageError("reference samples %s: %s" % (text, exc)) from None
    samples = np.asarray(samples, dtype=float)
    if samples.ndim != 1 or samples.size == 0:
        raise UsageError("reference samples %s: one column of samples, got shape %s" % (text, samples.shape))
    if not np.all(np.isfinite(samples)):
        raise UsageError("reference samples %s: %d samples are not finite (NaN or inf)"
                         % (text, int(np.sum(~np.isfinite(samples)))))
    return samples


def parse_fields(items, known, what):
    """``NAME=VALUE`` items as a dict, each value read as YAML (``3``, ``2.5``, ``true``, ``text``), as
    ``ros2 param set`` reads it; ``known``: the allowed names (None: any)."""
    import yaml
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UsageError("%s: expected NAME=VALUE, got %r" % (what, item))
        if known is not None and name not in known:
            raise UsageError("%s: unknown field %r (known: %s)" % (what, name, ", ".join(sorted(known))))
        try:
            out[name] = yaml.safe_load(value) if value else ""
        except yaml.YAMLError as exc:
            raise UsageError("%s: %s=%r is not a value: %s" % (what, name, value, exc)) from None
    return out


def _goal_fields(goal_type, drop=()):
    """The settable fields of an action goal and a function casting a value to each one's type."""
    types = {k: v for k, v in goal_type.get_fields_and_field_types().items() if k not in drop}

    def cast(name, value):
        t = types[name]
        width = re.fullmatch(r"(u?)int(8|16|32|64)", t)
        if not (width or t in ("double", "float", "boolean", "string")):
            raise UsageError("%s (%s) cannot be set from the command line" % (name, t))
        try:
            if width:
                bits = int(width.group(2))
                lo, hi = (0, 2 ** bits - 1) if width.group(1) else (-2 ** (bits - 1), 2 ** (bits - 1) - 1)
                if isinstance(value, bool) or float(value) != int(value) or not lo <= int(value) <= hi:
                    raise ValueError
                return int(value)
            if t in ("double", "float"):                                 # rosidl: float64 is 'double'
                if isinstance(value, bool):
                    raise ValueError
                return float(value)
            if t == "boolean":
                if not isinstance(value, bool):
                    raise ValueError
                return value
            return str(value)
        except (TypeError, ValueError, OverflowError):
            raise UsageError("%s must be %s, got %r" % (name, t, value)) from None
    return types, cast


def _metrics(m):
    return None if m is None else {"e_pv_um": m.e_pv_um, "e_rms_um": m.e_rms_um, "e_max_abs_um": m.e_max_abs_um,
                                   "first_sample": m.first_sample, "n_samples": m.n_samples}


def _print(args, doc, text):
    print(json.dumps(doc, indent=1) if args.json else text, flush=True)


# ---- the commands ------------------------------------------------------------------------------------
def cmd_status(s, args):
    st = s.status(timeout_s=args.wait)
    lines = ["namespace %s: %s" % (st["namespace"], ", ".join(st["nodes"]) or "no nodes"),
             "loop_node: %s, model v%s" % (st["loop_state"] or "not up",
                                           "?" if st["model_version"] is None else st["model_version"])]
    for d in st["diagnostics"]:
        lines.append("%-5s %s: %s" % (d["level"], d["name"], d["message"]))
    _print(args, st, "\n".join(lines))
    # can the graph run now: the loop (a latched fault, its monitor gone) and the graph (a node gone);
    # the monitor's piezo/telemetry is the last experiment's verdict, shown, not judged
    now = [d for d in st["diagnostics"] if not d["name"].endswith("piezo/telemetry")]
    return EXIT_REFUSED if any(d["level"] == "ERROR" for d in now) or st["loop_state"] != "active" else 0


def cmd_run(s, args):
    # the samples are kept here only to save or plot them: a long scan otherwise costs no memory
    r = s.run(args.reference, args.controller, settle_s=args.settle, bag=args.bag, experiment_id=args.id,
              timeout_s=args.timeout, correction_id=args.correction, ignore_model_check=args.ignore_model_check,
              keep_samples=bool(args.save or args.plot))
    if args.save:
        arrays = {k: getattr(r, k) for k in ("reference_um", "u_ff_v", "u_fb_v", "u_v", "position_um", "error_um",
                                             "flags")}
        if r.true_position_um is not None:
            arrays["true_position_um"] = r.true_position_um
        np.savez(args.save, time_s=r.time_s, **arrays)
    if args.plot:
        from .replay import plot_experiment
        plot_experiment(args.plot, 1.0 / r.sample_rate_hz, r.reference_um, r.position_um, r.error_um,
                        r.metrics.first_sample, r.metrics, "%s (%s)" % (r.experiment_id, r.controller))
    doc = {"experiment_id": r.experiment_id, "controller": r.controller, "message": r.message,
           "samples": r.n_samples, "flags_seen": r.flags_seen, "metrics": _metrics(r.metrics),
           "bag": r.bag_path or None, "saved": args.save or None, "plot": args.plot or None}
    _print(args, doc, "%s %s: e_pv %.6f um, e_rms %.6f um over %d samples after the settle window%s"
           % (r.experiment_id, r.controller, r.metrics.e_pv_um, r.metrics.e_rms_um, r.metrics.n_samples,
              "; bag %s" % r.bag_path if r.bag_path else ""))
    return 0


def cmd_identify(s, args):
    from piezo_msgs.action import Identify
    types, cast = _goal_fields(Identify.Goal, drop=("model_path",))
    fields = {k: cast(k, v) for k, v in parse_fields(args.fields, types, "identify").items()}
    model = s.identify(model_path=args.model, timeout_s=args.timeout, **fields)
    ident = model.get("identification") or {}
    doc = {"model_version": model["model_version"], "identification": ident}
    _print(args, doc, "model v%d identified (order %s, %d warning%s)" % (
        model["model_version"], ident.get("order", "?"), len(ident.get("warnings", [])),
        "" if len(ident.get("warnings", [])) == 1 else "s"))
    return 0


def cmd_check(s, args):
    from piezo_msgs.action import CheckModel
    types, cast = _goal_fields(CheckModel.Goal)
    fields = {k: cast(k, v) for k, v in parse_fields(args.fields, types, "check").items()}
    chk = s.check_model(timeout_s=args.timeout, **fields)
    _print(args, chk, "model v%d: first mode %+.2f %% (%.2f Hz measured, %.2f Hz in the model)"
           % (chk["model_version"], chk["shift_pct"], chk["f_measured_hz"], chk["f_model_hz"]))
    return 0


def cmd_learn(s, args):
    if not isinstance(args.reference, dict):
        raise UsageError("learning needs a reference given by its JSON signal spec, not samples")
    res = s.learn(args.reference, args.controller, trials=args.trials, settle_s=args.settle,
                  bag_prefix=args.bag_prefix, correction_path=args.correction_path, gain=args.gain,
                  q_cutoff_hz=args.q_cutoff, timeout_s=args.timeout, ignore_model_check=args.ignore_model_check)

    def num(x):
        return None if not np.isfinite(x) else float(x)
    trials = [{"trial": int(k), "e_rms_um": float(e), "e_pv_um": float(p), "e_rms_pct": float(c), "floor_um": num(f),
               "repeatable_um": num(r), "repeatable_noise_um": num(n)}
              for k, e, p, c, f, r, n in zip(res.trial, res.e_rms_um, res.e_pv_um, res.e_rms_pct, res.floor_um,
                                             res.repeatable_um, res.repeatable_noise_um)]
    doc = {"message": res.message, "trials": trials, "best_trial": int(res.best_trial),
           "correction_id": res.correction_id, "correction_path": res.correction_path,
           "q_cutoff_hz": res.q_cutoff_hz, "convergence_margin": res.convergence_margin,
           "convergence_basis": res.convergence_basis, "warnings": list(res.warnings), "at_floor": res.at_floor}
    _print(args, doc, "learned %s: e_rms %s um; best trial %d, correction %s (%s)" % (
        args.controller, " -> ".join("%.4f" % t["e_rms_um"] for t in trials), res.best_trial, res.correction_id,
        res.correction_path))
    return 0


def cmd_servo(s, args):
    msg = s.set_servo(args.state == "on")
    _print(args, {"message": msg}, msg)
    return 0


def cmd_reset(s, args):
    msg = s.reset(servo_on=not args.servo_off)
    _print(args, {"message": msg}, msg)
    return 0


def cmd_lifecycle(s, args):
    state = s.lifecycle(args.transition, node=args.node, timeout_s=args.timeout)
    _print(args, {"node": args.node, "state": state}, "%s: %s" % (args.node, state))
    return 0


def cmd_param(s, args):
    if args.action == "get":
        if not args.items:
            raise UsageError("param get: name at least one parameter")
        values = s.get_parameters(args.node, *args.items)
    else:
        values = s.set_parameters(args.node, **parse_fields(args.items, None, "param set"))
        if not values:
            raise UsageError("param set: give NAME=VALUE")
    _print(args, values, "\n".join("%s.%s: %r" % (args.node, k, v) for k, v in values.items()))
    return 0


def cmd_model(s, args):
    import time
    # the loop's word on the model it runs, then the latched models until that one has come (several
    # publishers -- the loop, the ident node -- reach a session that has just joined in any order)
    runs = s.status(timeout_s=args.wait)["model_version"]
    end = time.monotonic() + args.wait
    while (s.model is None or (runs is not None and s.model["model_version"] < runs)) and time.monotonic() < end:
        time.sleep(0.05)
    if args.action in ("save", "show"):
        if s.model is None:
            raise RuntimeError("no model on the graph's piezo/model within %.0f s" % args.wait)
        if runs != s.model["model_version"]:     # e.g. a newer one the loop refused: never save another
            raise RuntimeError("the loop runs model v%s, the newest on piezo/model is v%d"
                               % (runs, s.model["model_version"]))
    if args.action == "show":
        _print(args, s.model, json.dumps(s.model, indent=1, default=str))
    elif args.action == "save":
        if not args.path:
            raise UsageError("model save: give the file to write")
        s.save_model(s.model, args.path)
        _print(args, {"model_version": s.model["model_version"], "path": args.path},
               "model v%d saved to %s" % (s.model["model_version"], args.path))
    else:
        if not args.path:
            raise UsageError("model apply: give the model file")
        try:
            model = s.load_model(args.path)
        except (OSError, ValueError) as exc:
            raise UsageError("model %s: %s" % (args.path, exc)) from None
        if not args.renumber and s.model is not None and model["model_version"] <= s.model["model_version"]:
            raise UsageError("model %s is v%d, the graph runs v%d: --renumber applies it as v%d"
                             % (args.path, model["model_version"], s.model["model_version"],
                                s.model["model_version"] + 1))
        m = s.apply_model(model, renumber=args.renumber)
        _print(args, {"model_version": m["model_version"], "path": args.path},
               "model %s applied as v%d (a model check measures it against the stage)"
               % (args.path, m["model_version"]))
    return 0


COMMANDS = {"status": cmd_status, "run": cmd_run, "identify": cmd_identify, "check": cmd_check, "learn": cmd_learn,
            "servo": cmd_servo, "reset": cmd_reset, "lifecycle": cmd_lifecycle, "param": cmd_param,
            "model": cmd_model}
NEEDS_TELEMETRY = ("run", "identify", "check", "learn")   # the others work on a loop in any lifecycle state


def parser():
    ap = argparse.ArgumentParser(prog="piezo_ctl", description="The running graph from the shell: experiments, "
                                 "identification, learning, the servo, lifecycle, parameters, models and the graph's "
                                 "health (exit codes: 0 done, 1 refused or failed, 2 bad input, 3 no graph, "
                                 "130 interrupted).")
    ap.add_argument("--namespace", default=None, help="the graph's namespace, e.g. /x (default: the root one)")
    ap.add_argument("--connect-timeout", type=float, default=20.0, metavar="S",
                    help="seconds to find the graph (default 20)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def add(name, text, timeout=60.0):
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("--json", action="store_true", help="print the result as JSON")
        p.add_argument("--timeout", type=float, default=timeout, metavar="S",
                       help="seconds the call may take (default %g)" % timeout)
        return p

    p = add("status", "nodes up, the loop's lifecycle state, the model and every diagnostic of the graph")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="seconds to wait for the diagnostics")
    ref_help = "a JSON signal spec, @FILE holding one, or a .npy / .csv / .txt file of samples (um; V for open_loop)"
    p = add("run", "run one experiment", timeout=600.0)
    p.add_argument("controller", help=", ".join(CONTROLLERS))
    p.add_argument("reference", help=ref_help)
    p.add_argument("--settle", type=float, default=0.0, metavar="S", help="seconds left out of the metrics")
    p.add_argument("--bag", default=None, metavar="DIR", help="record the experiment into this bag")
    p.add_argument("--id", default=None, help="experiment id (default: a fresh one)")
    p.add_argument("--correction", default="", metavar="ID", help="a learned correction to add to the feed-forward")
    p.add_argument("--ignore-model-check", action="store_true", help="run a loop the model check refuses")
    p.add_argument("--save", default=None, metavar="NPZ", help="every signal per sample into this .npz")
    p.add_argument("--plot", default=None, metavar="PNG", help="a plot of reference, position and error")
    p = add("identify", "identify the stage through the loop (the model is applied)", timeout=900.0)
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="Identify goal fields (swarm_size=20, seed=3)")
    p.add_argument("--model", default=None, metavar="PATH", help="where to write the model YAML")
    p = add("check", "measure the model's first mode against the stage", timeout=600.0)
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="CheckModel goal fields (noise_duration_s=4)")
    p = add("learn", "iterative learning control for a periodic reference", timeout=1800.0)
    p.add_argument("controller", help="composite, or composite_quiet (its loop crosses over at a few Hz: the "
                   "learned feed-forward makes the motion and next to no sensor noise reaches the stage)")
    p.add_argument("reference", help="a JSON signal spec or @FILE holding one")
    p.add_argument("--trials", type=int, default=0, help="learning trials (0: the learning node's default)")
    p.add_argument("--settle", type=float, default=0.0, metavar="S")
    p.add_argument("--bag-prefix", default=None, help="record every trial into <prefix>_trialNN")
    p.add_argument("--correction-path", default="", help="where to write the learned correction")
    p.add_argument("--gain", type=float, default=0.0, help="learning gain (0: the node's)")
    p.add_argument("--q-cutoff", type=float, default=0.0, metavar="HZ", help="Q filter cut-off (0: from the model)")
    p.add_argument("--ignore-model-check", action="store_true")
    p = add("servo", "switch the loop's servo on (bumpless) or off")
    p.add_argument("state", choices=("on", "off"))
    p = add("reset", "clear a latched fault and switch the servo on again")
    p.add_argument("--servo-off", action="store_true", help="clear the fault, leave the servo off")
    p = add("lifecycle", "a managed node's lifecycle state, after a transition if one is given")
    p.add_argument("node", nargs="?", default="loop_node")
    p.add_argument("transition", nargs="?", choices=("configure", "activate", "deactivate", "cleanup", "shutdown"))
    p = add("param", "get or set a node's parameters")
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("node")
    p.add_argument("items", nargs="*", metavar="NAME[=VALUE]")
    p = add("model", "show, save or apply the graph's model")
    p.add_argument("action", choices=("show", "save", "apply"))
    p.add_argument("path", nargs="?", default=None)
    p.add_argument("--renumber", action="store_true", help="apply: raise model_version above the graph's")
    p.add_argument("--wait", type=float, default=10.0, metavar="S", help=argparse.SUPPRESS)
    return ap


def _fail(args, code, exc):
    """Say why on stderr (and, with --json, on stdout as a document a script can read); return ``code``."""
    print("piezo_ctl: %s" % exc, file=sys.stderr, flush=True)
    if getattr(args, "json", False):
        status = {EXIT_USAGE: "bad input", EXIT_NO_GRAPH: "no graph", EXIT_INTERRUPTED: "interrupted"}.get(
            code, getattr(exc, "status", "") or "failed")
        print(json.dumps({"success": False, "status": status, "message": str(exc),
                          "reason": getattr(exc, "reason", "")}, indent=1), flush=True)
    return code


def main(argv=None):
    args = parser().parse_args(argv)
    progress = False if args.quiet else (lambda text: print("piezo_ctl: %s" % text, file=sys.stderr, flush=True))
    from .session import Session, SessionError
    try:
        if getattr(args, "reference", None) is not None:
            args.reference = parse_reference(args.reference)        # checked before anything is sent
        s = Session(attach=True, progress=progress, namespace=args.namespace)
    except ValueError as exc:                                       # UsageError, a malformed namespace
        return _fail(args, EXIT_USAGE, exc)
    try:
        try:
            s.start(args.connect_timeout, telemetry=args.cmd in NEEDS_TELEMETRY)
        except TimeoutError as exc:
            return _fail(args, EXIT_NO_GRAPH, exc)
        return COMMANDS[args.cmd](s, args)
    except (UsageError, ValueError) as exc:     # PiezoValueError too: bad values, nothing run
        return _fail(args, EXIT_USAGE, exc)
    except (SessionError, RuntimeError, TimeoutError) as exc:
        return _fail(args, EXIT_REFUSED, exc)
    except KeyboardInterrupt:
        return _fail(args, EXIT_INTERRUPTED, "interrupted")
    finally:
        s.close()


if __name__ == "__main__":
    sys.exit(main())
