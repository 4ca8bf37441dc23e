"""Beyond the paper: stages the model does not describe, scan references, iterative learning control.

For each stage profile (a graph of its own, ``Session("sim")`` with that profile), through the graph:

1. identification (Identify action; the model order, notches and warnings come from the
   measurement -- nothing reads the profile), compared afterwards with the profile's truth; a
   stage entry with ``identified_with`` / ``runs_with`` changes is identified in a graph of its
   own in the first state and its model applied to the graph of the second (a stale model);
2. every reference with ``pi_notch``, ``composite`` and ``composite_tuned``;
3. every periodic reference learned by ILC under ``composite`` (LearnReference action), each trial
   an experiment with a bag of its own.

Metrics come from the telemetry (the session's, or each trial's bag): e_pv / e_rms in um and as %
of the scan range, for rasters also over the linear part of each line, and for the step (a quintic
smooth step of 5 ms) its rise time, overshoot and settling times, on the measurement averaged over
1 ms (``STEP_SMOOTH_SAMPLES``).  :func:`run_beyond` returns the ``stages`` and ``beyond`` rows of
``summary.json``; :func:`beyond_figures` draws them.
"""
import json
import math
import os
import re

import numpy as np

__all__ = ["run_beyond", "beyond_reference_spec", "beyond_figures", "beyond_markdown", "PERIODIC_KINDS"]

PERIODIC_KINDS = ("sine", "multisine", "raster")
STEP_SMOOTH_SAMPLES = 20           # step metrics on the measurement averaged over 1 ms (the noise)


def beyond_reference_spec(cfg, ref):
    """JSON signal spec of a "beyond" reference (the campaign's offset, lead-in and durations)."""
    c = cfg["beyond"]
    dur = cfg["ramp_s"] + cfg["fade_s"] + c["settle_s"] + c["measure_s"]
    common = {"offset": cfg["offset_um"], "duration_s": dur}
    lead = {"ramp_s": cfg["ramp_s"], "fade_s": cfg["fade_s"]}
    kind = ref["kind"]
    if kind == "sine":
        return dict(common, **lead, kind="sine", frequency_hz=ref["frequency_hz"], amplitude=ref["amplitude"])
    if kind == "multisine":
        return dict(common, **lead, kind="multisine", frequencies_hz=ref["frequencies_hz"],
                    amplitudes=ref["amplitudes"])
    if kind == "raster":
        return dict(common, **lead, kind="raster", frequency_hz=ref["frequency_hz"], amplitude=ref["amplitude"],
                    turnaround_fraction=ref.get("turnaround_fraction", 0.2))
    if kind == "step":                  # offset ramped in, settled, then the step; measured after it
        t_step = cfg["ramp_s"] + cfg["fade_s"] + c["settle_s"]
        return dict(common, kind="step", offset=cfg["offset_um"] - ref["amplitude"] / 2, amplitude=ref["amplitude"],
                    t_step_s=t_step, ramp_s=cfg["ramp_s"], transition_s=ref.get("transition_s", 0.0))
    raise ValueError("beyond reference %r: unknown kind %r" % (ref.get("name"), kind))


def _metrics(spec, reference_um, position_um, settle, fs, true_position_um=None):
    """Scan metrics over the window from sample ``settle`` (and the linear part of a raster), or step
    metrics; ``fs`` the sample rate, Hz.  Periodic references also get the repeatable error
    ``e_rep_um`` (rms of the period-averaged error, rasters on their linear part) and
    ``e_rep_noise_um``, what the sensor noise leaves in that average, and ``e_nonrep_um``, the rms of
    the part that does not repeat from period to period (the floor of e_rms for any learned
    feed-forward: :func:`piezo_core.metrics.repeatable_error`).  With a simulated stage's true
    position, ``e_true_rms_um``: e_rms of the stage itself, the sensor noise not in it (rasters on
    their linear part, the step from the step on) -- for evaluation, nothing in control sees it."""
    out = _measured_metrics(spec, reference_um, position_um, settle, fs)
    if true_position_um is not None:
        t = _measured_metrics(spec, reference_um, true_position_um, settle, fs, repeatable=False)
        out["e_true_rms_um"] = t.get("e_rms_linear_um", t["e_rms_um"])
    return out


def _measured_metrics(spec, reference_um, position_um, settle, fs, repeatable=True):
    from piezo_core.metrics import repeatable_error, scan_metrics, step_metrics
    from piezo_core.signals import make_signal, period_samples
    sig = make_signal(dict(spec, sample_rate_hz=fs))
    r, y = np.asarray(reference_um), np.asarray(position_um)
    if spec["kind"] == "step":          # from the step on; % of the step's height
        k0 = sig.step_index
        sm = step_metrics(y, sig.sample_rate_hz, k0, spec["offset"], spec["offset"] + spec["amplitude"],
                          smooth_samples=STEP_SMOOTH_SAMPLES)
        e = (y - r)[k0:]
        rms = float(np.sqrt(np.mean(e * e)))
        h = abs(spec["amplitude"])
        return dict(sm.as_dict(), e_pv_um=float(np.ptp(e)), e_rms_um=rms, e_rms_pct=100 * rms / h,
                    e_pv_pct=100 * float(np.ptp(e)) / h)
    w = slice(settle, None)
    mask = sig.linear_mask()[w] if hasattr(sig, "linear_mask") else None
    m = scan_metrics((y - r)[w], r[w], mask)
    out = {"e_pv_um": m["e_pv_um"], "e_rms_um": m["e_rms_um"], "e_rms_pct": m["e_rms_pct"], "e_pv_pct": m["e_pv_pct"]}
    if "linear" in m:
        out.update(e_rms_linear_um=m["linear"]["e_rms_um"], e_pv_linear_um=m["linear"]["e_pv_um"],
                   linear_fraction=m["linear"]["fraction"])
    P = period_samples(sig) if repeatable and spec["kind"] in PERIODIC_KINDS else None
    rep = repeatable_error(y - r, settle, P, sig.linear_mask() if hasattr(sig, "linear_mask") else None) if P else None
    if rep:
        out.update(e_rep_um=rep["e_rms_um"], e_rep_noise_um=rep["noise_um"], e_nonrep_um=rep["nonrep_um"],
                   e_rep_periods=rep["periods"])
    return out


def _envelope(ref, model):
    """(within, why): the issue's scan envelope -- sines up to twice the identified first resonance."""
    f1 = float(model["linear"]["f_n_hz"])
    f = max(ref.get("frequencies_hz") or [ref.get("frequency_hz") or 0.0])
    if ref["kind"] in ("sine", "multisine") and f > 2.0 * f1:
        return False, "%.0f Hz is beyond twice the identified first mode (2 x %.1f Hz)" % (f, f1)
    return True, ""


def _stage_states(entry, root):
    """(name, profile, identification profile, mounted) of a plan's stage entry.

    An entry is a profile name, identified and run as it is (mounted None), or a mapping
    ``{name, profile, identified_with: {...}, runs_with: {...}, why}``: one stage identified in one
    state and then run in another (a payload mounted after identification: the model is stale).
    The two states are written under ``root`` as profile YAMLs; mounted is the entry."""
    from piezo_core.stage import write_derived_profile
    if isinstance(entry, str):
        return os.path.splitext(os.path.basename(entry))[0], entry, entry, None
    if not isinstance(entry, dict) or not {"name", "profile"} <= set(entry):
        raise ValueError("a beyond stage entry is a profile name or a mapping with name and profile, got %r"
                         % (entry,))
    d = os.path.join(root, entry["name"])
    os.makedirs(d, exist_ok=True)
    why = entry.get("why", "")
    run = write_derived_profile(entry["profile"], os.path.join(d, "stage.yaml"), entry["name"],
                                entry.get("runs_with", {}), why)
    ident = write_derived_profile(entry["profile"], os.path.join(d, "stage_identified.yaml"),
                                  entry["name"] + "_as_identified", entry.get("identified_with", {}),
                                  "the state it was identified in")
    return entry["name"], run, ident, dict(entry, why=why or "run in another state")


def _stage_row(profile, model, mounted=None):
    from piezo_core.stage import load_stage_profile
    st = load_stage_profile(profile)
    m0 = st.effective_modes[0]
    idn = model.get("identification", {})
    return {"name": st.name, "description": st.description, "noise_std_um": st.noise_std_um,
            "identified_in_another_state": None if mounted is None else {
                "identified_with": mounted.get("identified_with", {}), "runs_with": mounted.get("runs_with", {}),
                "why": mounted["why"]},
            "mode_shift_tolerance": idn.get("mode_shift_tolerance"),
            "hysteresis": st.hysteresis_kind, "rate_dependent": st.rate_dependence is not None,
            "first_mode_truth": {"f_n_hz": m0.f_n_hz, "zeta": m0.zeta},
            "first_mode_identified": {"f_n_hz": model["linear"]["f_n_hz"], "zeta": model["linear"]["zeta"]},
            "modes_truth": [{"f_n_hz": m.f_n_hz, "zeta": m.zeta} for m in st.effective_modes],
            "modes_identified": idn.get("modes", []), "model_order": len(model["linear"]["den"]) - 1,
            "notches": len(model["notches"]), "warnings": idn.get("warnings", []),
            "holdout_rel_rms_error": idn.get("holdout_rel_rms_error"),
            "bouc_wen": {k: model["bouc_wen"][k] for k in ("alpha", "beta", "gamma", "d", "fitness")}}


def run_beyond(out, cfg, mode="quick", say=print, params_file=None):
    """Run the beyond-the-paper experiments (``mode``: a key of ``cfg["beyond"]["modes"]``) with results
    under ``out``; returns ``{"stages": [...], "beyond": [...], "learning": [...], "records": {...}}``."""
    from .session import Session
    c = cfg["beyond"]
    if mode not in c["modes"]:
        raise ValueError("beyond mode %r unknown (known: %s)" % (mode, ", ".join(c["modes"])))
    plan = c["modes"][mode]
    refs = [r for r in c["references"] if plan["references"] == "all" or r["name"] in plan["references"]]
    settle_s = cfg["ramp_s"] + cfg["fade_s"] + c["settle_s"]
    policy = c.get("model_check", "refuse")
    learners = list(c.get("learning_controllers", ["composite"]))
    if not learners or any(not isinstance(x, str) for x in learners):
        raise ValueError("beyond.learning_controllers must be a non-empty list of controller names, got %r"
                         % (learners,))
    if policy not in ("refuse", "warn"):
        raise ValueError("beyond.model_check must be refuse or warn, got %r" % (policy,))
    fs = None
    stages, rows, learning, records, scans = [], [], [], {}, []
    for entry in plan["stages"]:
        sname, profile, ident_profile, mounted = _stage_states(entry, os.path.join(out, "beyond"))
        base = os.path.join(out, "beyond", sname)
        os.makedirs(os.path.join(base, "bags"), exist_ok=True)

        def session(prof, logs):
            return Session("sim", params={"loop_node": dict(cfg.get("loop_node", {}), **c.get("loop_node", {}),
                                                            stage_profile=prof),
                                          "ident_node": {"model_path": os.path.join(base, "model.yaml")},
                                          "learning_node": {"correction_dir": os.path.join(base, "learned")}},
                           params_file=params_file, log_dir=os.path.join(base, logs), progress=say)
        model = None
        if mounted:                         # identified in one state, the experiments in another
            with session(ident_profile, "logs_identification") as s0:
                model = s0.identify(os.path.join(base, "model.yaml"), **plan.get("identify", {}))
            say("%s: identified as %s; then %s" % (sname, os.path.basename(ident_profile), mounted["why"]))
        with session(profile, "logs") as s:
            if model is None:
                model = s.identify(os.path.join(base, "model.yaml"), **plan.get("identify", {}))
            else:
                model = s.apply_model(model, renumber=True)
            fs = model["sample_rate_hz"]
            settle = int(round(settle_s * fs))
            srow = _stage_row(profile, model, mounted)
            srow["model_file"] = os.path.join("beyond", sname, "model.yaml")      # relative to the run's folder
            if mounted:                     # what a lab would do first: has the first mode moved?
                srow["model_check"] = s.check_model()
            stages.append(srow)
            say("%s: identified order %d, first mode %.2f Hz (truth %.2f Hz), %d notch(es)%s"
                % (sname, srow["model_order"], srow["first_mode_identified"]["f_n_hz"],
                   srow["first_mode_truth"]["f_n_hz"], srow["notches"],
                   "; warnings: " + " | ".join(srow["warnings"]) if srow["warnings"] else ""))
            for ref in refs:
                spec = beyond_reference_spec(cfg, ref)
                for ctrl in c["controllers"]:
                    exp = "%s_%s" % (ctrl, ref["name"])
                    try:
                        r = s.run(spec, ctrl, settle_s=settle_s, bag=os.path.join(base, "bags", exp),
                                  experiment_id="%s-%s" % (sname, exp), timeout_s=300, quiet=True,
                                  ignore_model_check=policy == "warn")
                        met = _metrics(spec, r.reference_um, r.position_um, settle, fs, r.true_position_um)
                        status = "ok"
                        if ctrl == "composite":
                            records[(sname, ref["name"], "composite")] = r.error_um
                    except Exception as exc:       # an unstable or unreachable combination is a result too
                        met, status = {"e_pv_um": math.nan, "e_rms_um": math.nan, "e_rms_pct": math.nan}, str(exc)
                        met["loop_status"] = getattr(exc, "status", "")       # "fault": the loop's guard ended it
                        met["loop_message"] = getattr(exc, "reason", "")
                        if met["loop_status"] == "fault":
                            _recover(s, say)
                    rows.append(dict(stage=sname, reference=ref["name"], controller=ctrl, trial=None, status=status,
                                     **met))
                    say("%-16s %-18s %-16s e_rms %8.4f um (%.3f %%)%s" % (
                        sname, ref["name"], ctrl, met["e_rms_um"], met["e_rms_pct"],
                        "  linear part %.4f um" % met["e_rms_linear_um"] if "e_rms_linear_um" in met else "")
                        if status == "ok" else "%-16s %-18s %-16s %s" % (sname, ref["name"], ctrl, status))
                if ref["kind"] not in PERIODIC_KINDS:
                    continue
                baseline = {}                     # the long scan of composite alone, once per reference
                for lc in learners:
                    _learn(s, sname, ref, spec, lc, plan, base, settle, settle_s, fs, model, policy, c, rows,
                           learning, records, scans, baseline, say)
    from piezo_feedback.loop_params import PARAMS
    loop = dict(cfg.get("loop_node", {}), **c.get("loop_node", {}))
    keys = ("following_error_um", "following_error_window_s", "growth_factor", "growth_span_s")
    guard = {k: loop.get(k, PARAMS[k].default) for k in keys}
    return {"stages": stages, "beyond": rows, "learning": learning, "records": records, "scans": scans,
            "settle_samples": int(round(settle_s * fs)) if fs else 0, "sample_rate_hz": fs, "mode": mode,
            "guard": guard, "model_check": policy}


def ilc_name(controller):
    """The rows' name of learning under ``controller``: ``composite_ilc``, ``composite_quiet_ilc``."""
    return controller + "_ilc"


def _learn(s, sname, ref, spec, lc, plan, base, settle, settle_s, fs, model, policy, c, rows, learning, records, scans,
           baseline, say):
    """Learn one periodic reference under controller ``lc`` through the session: a ``learning``
    entry, a row per trial (from its bag), the last trial's error in ``records``, the long scan."""
    from .bags import read_telemetry
    tag = ilc_name(lc)
    # bags: ilc_<reference>_trialNN under composite (as before there was a choice), else <tag>_<reference>_...
    prefix = os.path.join(base, "bags", "ilc_%s" % ref["name"] if lc == "composite" else "%s_%s" % (tag, ref["name"]))
    label = "ILC" if lc == "composite" else "ILC (%s)" % lc
    try:
        res = s.learn(spec, lc, trials=plan["trials"], settle_s=settle_s, bag_prefix=prefix,
                      quiet=True, ignore_model_check=policy == "warn")
    except Exception as exc:
        learning.append({"stage": sname, "reference": ref["name"], "controller": lc, "status": str(exc)})
        say("%-16s %-18s %s failed: %s" % (sname, ref["name"], label, exc))
        _recover(s, say)              # trial 0 may have tripped the guard (the loop alone unstable)
        return
    if res.message != "ok":           # stopped early: a tripped trial leaves the fault latched
        _recover(s, say)
    within, why = _envelope(ref, model)
    learning.append({"stage": sname, "reference": ref["name"], "controller": lc, "status": res.message,
                     "q_cutoff_hz": res.q_cutoff_hz, "convergence_margin": res.convergence_margin,
                     "convergence_basis": res.convergence_basis, "monotonic": bool(res.monotonic),
                     "best_trial": int(res.best_trial), "correction_id": res.correction_id,
                     "within_envelope": within, "envelope": why, "warnings": list(res.warnings),
                     "at_floor": res.at_floor, "last_trial": int(res.trial[-1]),
                     "harmonic_estimate": {"f_hz": list(res.harmonic_f_hz),
                                           "ratio_abs": list(res.harmonic_ratio_abs),
                                           "ratio_deg": list(res.harmonic_ratio_deg),
                                           "backoff_f_hz": list(res.harmonic_backoff_f_hz),
                                           "backoff": list(res.harmonic_backoff)}})
    for k in res.trial:
        t = read_telemetry("%s_trial%02d" % (prefix, k))
        met = _metrics(spec, t["reference_um"], t["position_um"], settle, fs, t["true_position_um"])
        rows.append(dict(stage=sname, reference=ref["name"], controller=tag, trial=int(k),
                         status="ok", **met))
        if k == res.trial[-1]:
            records[(sname, ref["name"], "ilc" if lc == "composite" else tag)] = t["error_um"]
    if res.correction_id and c.get("scan_s"):
        scans.append(_long_scan(s, sname, ref, spec, res, c["scan_s"], settle, settle_s, fs, rows, say, lc,
                                baseline))
    last = [x for x in rows if x["controller"] == tag and x["stage"] == sname
            and x["reference"] == ref["name"]]
    key = "e_rms_linear_um" if "e_rms_linear_um" in last[0] else "e_rms_um"
    say("%-16s %-18s %s   %s um (bandwidth %.0f Hz, margin %.2f, %s; repeatable %.4f -> %.4f um)%s%s%s" % (
        sname, ref["name"], label, " -> ".join("%.4f" % x[key] for x in last), res.q_cutoff_hz,
        res.convergence_margin, res.convergence_basis, last[0].get("e_rep_um", math.nan),
        last[-1].get("e_rep_um", math.nan),
        "".join("; " + m for m in (res.message if res.message != "ok" else "", res.at_floor) if m),
        "; " + why if why else "", "".join("; warning: " + w for w in res.warnings)))


def _long_scan(s, sname, ref, spec, res, scan_s, settle, settle_s, fs, rows, say, controller="composite",
               baseline=None):
    """The learned reference run ``scan_s`` long under ``controller`` (the one it was learned under)
    with the best correction, which the loop continues periodically past the learned run's length
    (``piezo_core.learned``), and the same scan under composite without it (run once per reference:
    ``baseline`` keeps it for the next learning controller): a row of ``scans``."""
    long_spec = dict(spec, duration_s=float(scan_s))
    key = "e_rms_linear_um" if ref["kind"] == "raster" else "e_rms_um"
    trial = next(x for x in rows if x["controller"] == ilc_name(controller) and x["stage"] == sname
                 and x["reference"] == ref["name"] and x["trial"] == int(res.best_trial))
    out = {"stage": sname, "reference": ref["name"], "controller": controller, "learned_s": spec["duration_s"],
           "scan_s": float(scan_s), "correction_id": res.correction_id, "best_trial": int(res.best_trial),
           "metric": key, "best_trial_e_um": trial.get(key)}
    baseline = {} if baseline is None else baseline
    for name, cid in (("ilc", res.correction_id), ("composite", "")):
        if name == "composite" and "composite" in baseline:
            out[name] = baseline["composite"]
            continue
        try:
            alone = name == "composite"       # the baseline: composite without a correction
            r = s.run(long_spec, "composite" if alone else controller, settle_s=settle_s, correction_id=cid,
                      timeout_s=600, quiet=True, experiment_id="%s-scan_%s_%s" % (
                          sname, ref["name"], name if alone or controller == "composite" else ilc_name(controller)))
        except Exception as exc:           # noqa: BLE001 -- a result too, said in the report
            out[name] = {"status": str(exc)}
            _recover(s, say)
            continue
        met = _metrics(long_spec, r.reference_um, r.position_um, settle, fs, r.true_position_um)
        e = r.error_um[settle:]
        last_s = e[-int(round(fs)):]
        out[name] = dict(met, status="ok", message=r.message,
                         e_rms_last_second_um=float(np.sqrt(np.mean(last_s * last_s))))
    baseline.setdefault("composite", out["composite"])
    say("%-16s %-18s a %.0f s scan on the correction learned on %.1f s under %s: %s %.4f um (best trial %.4f; "
        "composite alone %.4f)" % (sname, ref["name"], scan_s, spec["duration_s"], controller, key,
                                   out["ilc"].get(key, math.nan), out["best_trial_e_um"],
                                   out["composite"].get(key, math.nan)))
    return out


def _recover(session, say):
    """After an experiment the loop's guard may have ended: reset the loop and switch its servo on
    again (a latched fault -- a following-error or growth trip -- would refuse every experiment after
    it; without one the reset changes nothing)."""
    try:
        session.reset(servo_on=True)
    except Exception as exc:                 # the next experiment says what is wrong
        say("loop reset failed: %s" % exc)


def tripped(row):
    """Did the loop's guard end this row's experiment (a latched fault: servo off, output ramped)?"""
    return row.get("loop_status") == "fault"


def refused(row):
    """Was this row's experiment not run: refused by the loop (by a model check's verdict, or for
    another reason its ``loop_message`` gives)?"""
    return row.get("loop_status") == "refused"


def _main_e(row):
    return row.get("e_rms_linear_um", row["e_rms_um"])


def learning_gain(composite, last):
    """(reached, most): how many times below composite's e_rms learning's last trial came, and the
    most it could -- composite's e_rms over the floor, the last trial's part that does not repeat
    (``e_nonrep_um``; rasters on their linear part), which no feed-forward learned from period to
    period can remove.  NaN where a row is missing or has no repeatable error."""
    if not composite or not last:
        return math.nan, math.nan
    c, e = _main_e(composite), _main_e(last)
    floor = last.get("e_nonrep_um", math.nan)
    if not (math.isfinite(c) and math.isfinite(e) and e > 0):
        return math.nan, math.nan
    return c / e, c / floor if math.isfinite(floor) and floor > 0 else math.nan


def true_gain(composite, last):
    """How many times below composite learning's last trial came on the stage's true position
    (``e_true_rms_um``, a simulated stage's; the sensor noise is not in it).  NaN without it."""
    c, e = (r.get("e_true_rms_um", math.nan) if r else math.nan for r in (composite, last))
    return c / e if math.isfinite(c) and math.isfinite(e) and e > 0 else math.nan


def beyond_markdown(result):
    """The report's "Beyond the paper" section (markdown lines)."""
    from piezo_feedback.loop_analysis import describe_tolerance
    lines = ["## Beyond the paper: stages the model does not describe, scans, learning control", "",
             "Mode `%s`. Each stage is identified through the graph (the order, notches and warnings come from the "
             "measurement); then every reference runs with each controller, and the periodic ones are learned by "
             "ILC under %s (each trial recorded). Rasters: e_rms over the linear part of each line. "
             "e_rms includes the sensor noise, the floor no controller can go below; \"the stage itself\" is "
             "e_rms of the simulated stage's true position, which nothing in control sees (the sensor noise is "
             "not in it; the loop's response to it is)." % (
                 result["mode"], " and ".join("`%s`" % x for x in _learning_controllers(result))), "",
             "| stage | noise rms | model order | notches | first mode truth / identified | first-mode shift "
             "composite tolerates | composite_tuned tolerates | warnings |",
             "|---|---|---|---|---|---|---|---|"]
    for s in result["stages"]:
        other = s.get("identified_in_another_state")
        tol = s.get("mode_shift_tolerance") or {}
        chk = s.get("model_check")
        if other and chk:
            other = dict(other, why="%s; checked in open loop: %.2f Hz, %+.1f %%" % (
                other["why"], chk["f_measured_hz"], chk["shift_pct"]))
        lines.append("| %s | %.3f um | %d | %d | %.2f / %.2f Hz%s | %s | %s | %s |" % (
            s["name"], s["noise_std_um"], s["model_order"], s["notches"], s["first_mode_truth"]["f_n_hz"],
            s["first_mode_identified"]["f_n_hz"], " (a stale model: %s)" % other["why"] if other else "",
            describe_tolerance(tol.get("pi")), describe_tolerance(tol.get("pi_tuned")),
            "; ".join(s["warnings"] + ["model check: " + w for w in (chk or {}).get("warnings", [])]) or "none"))
    lines += ["", "First-mode shift tolerated: from the identified model, how far the first mode may move (as a "
              "payload's mass moves it) before the loop with that controller's PI and notches goes unstable.", "",
              "Repeatable error: the rms of the error averaged period by period (what learning can remove; "
              "the sensor noise averages out to the floor given, its rms over sqrt(periods)). Floor: the rms of "
              "the last trial's error that does not repeat from period to period (the loop's response to the "
              "sensor noise), which no learned feed-forward removes; composite / floor is the most learning "
              "could gain on e_rms. Sines beyond twice the identified first mode are outside the scan envelope "
              "(marked).", "",
              "| stage | reference | pi_notch | composite | composite_tuned | ILC trial 1 | ILC last (/ noise) | "
              "composite / last | floor (composite / floor) | repeatable: composite -> ILC (its floor), composite / "
              "ILC | the stage itself: composite -> ILC, composite / ILC | ILC bandwidth, margin |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    noise = {s["name"]: s["noise_std_um"] for s in result["stages"]}
    learn = {(x["stage"], x["reference"]): x for x in result["learning"] if _under(x) == "composite"}
    steps = []
    keys = []
    for r in result["beyond"]:
        if (r["stage"], r["reference"]) not in keys:
            keys.append((r["stage"], r["reference"]))
    for st, ref in keys:
        rs = [r for r in result["beyond"] if r["stage"] == st and r["reference"] == ref]
        by = {r["controller"]: r for r in rs if r["trial"] is None}
        ilc = [r for r in rs if r["controller"] == ilc_name("composite")]

        def f(r):
            if r is not None and (tripped(r) or refused(r)):
                return "tripped" if tripped(r) else "refused"
            return "%.4f" % _main_e(r) if r is not None and math.isfinite(_main_e(r)) else "--"
        if ref.startswith("step"):
            steps.extend(r for r in rs if r["trial"] is None)
            continue
        lr = learn.get((st, ref), {})
        last = ilc[-1] if ilc else None
        comp = by.get("composite")
        ratio, most = learning_gain(comp, last)
        rep, floor = "--", "--"
        if last and comp and "e_rep_um" in last and "e_rep_um" in comp:
            rep = "%.4f -> %.4f (%.4f), %.1f" % (
                comp["e_rep_um"], last["e_rep_um"], last["e_rep_noise_um"], comp["e_rep_um"] / last["e_rep_um"])
        if last and "e_nonrep_um" in last:
            floor = "%.4f (%.1f)" % (last["e_nonrep_um"], most)
        tg = true_gain(comp, last)
        true = "%.4f -> %.4f, %.1f" % (comp["e_true_rms_um"], last["e_true_rms_um"], tg) if math.isfinite(tg) else "--"
        lines.append("| %s | %s%s | %s | %s | %s | %s | %s (%.2f) | %.1f | %s | %s | %s | %s |" % (
            st, ref, "" if lr.get("within_envelope", True) else " (beyond 2 f1)", f(by.get("pi_notch")), f(comp),
            f(by.get("composite_tuned")), f(ilc[1] if len(ilc) > 1 else None),
            f(last), _main_e(last) / noise[st] if last else math.nan, ratio, floor, rep, true,
            "%.0f Hz, %.2f (%s)" % (lr["q_cutoff_hz"], lr["convergence_margin"], lr["convergence_basis"])
            if "q_cutoff_hz" in lr else lr.get("status", "--")))
    trips = [r for r in result["beyond"] if tripped(r)]
    if trips:
        g = result.get("guard", {})
        growth = g.get("growth_factor", 0.0)
        lines += ["", "Tripped: the loop's guard (its following-error check: the rms of reference - measurement over "
                  "%g ms above %g um;%s or a sensor fault) switched the servo off and ramped the output to the safe "
                  "voltage; the loop was reset for the next experiment:" % (
                      1e3 * g.get("following_error_window_s", math.nan), g.get("following_error_um", math.nan),
                      " its growth check: what does not repeat of the error growing x%g over %g s, an unstable loop "
                      "while its error is small;" % (growth, g.get("growth_span_s", math.nan)) if growth else ""), ""]
        lines += ["- %s, %s, %s: %s" % (r["stage"], r["reference"], r["controller"], r["status"]) for r in trips]
    refusals = {}
    for r in result["beyond"]:
        if refused(r):
            refusals.setdefault((r["stage"], r["controller"], r.get("loop_message") or r["status"]),
                                []).append(r["reference"])
    if refusals:
        lines += ["", "Refused, not run, with the loop's reason. A model check (made before a stale model's "
                  "experiments) that finds the first mode moved beyond what a controller's loop tolerates makes the "
                  "loop refuse that controller: closing its loop would be unstable (the campaign's "
                  "`beyond.model_check: warn` runs it anyway, for its guard to trip):", ""]
        lines += ["- %s, %s (%s): %s" % (st, ctrl, ", ".join(refs), why) for (st, ctrl, why), refs in refusals.items()]
    warned = [x for x in result["learning"] if x.get("warnings")]
    if warned:
        lines += ["", "ILC warnings:", ""]
        lines += ["- %s, %s%s: %s" % (x["stage"], x["reference"], _under_text(x), "; ".join(x["warnings"]))
                  for x in warned]
    stopped = [x for x in result["learning"] if "q_cutoff_hz" in x and x.get("status", "ok") != "ok"]
    if stopped:
        lines += ["", "ILC stopped early, the best trial's correction kept (\"ILC last\" is the last trial run):", ""]
        lines += ["- %s, %s%s: %s" % (x["stage"], x["reference"], _under_text(x), x["status"]) for x in stopped]
    ended = [x for x in result["learning"] if x.get("at_floor")]
    if ended:
        lines += ["", "ILC ended at its floor before its last trial (two trials in a row within the learning node's "
                  "`stop_at_floor` of their floor, `floor_test`: under composite e_rms against the error that does not "
                  "repeat, under composite_quiet the repeatable error against its noise): %s." % "; ".join(
                      "%s %s%s after trial %d" % (x["stage"], x["reference"], _under_text(x), x["last_trial"])
                      for x in ended)]
    if result.get("scans"):
        lines += ["", "Long scans: each learned reference run %g s long on its best correction, which the loop "
                  "repeats past the learned run's length (the mean of its last periods; `piezo_core.learned`), "
                  "under the controller it was learned under, against composite alone on the same scan (rasters: "
                  "e_rms on the linear part; the stage itself: the true position's):" % (
                      result["scans"][0]["scan_s"]), "",
                  "| stage | reference | learned under | learned on | best trial | scan | scan, last second | "
                  "composite alone | the stage itself: scan, composite alone |",
                  "|---|---|---|---|---|---|---|---|---|"]

        def e(x, key):
            if x.get("status") != "ok":
                return "failed"
            return "%.4f um" % x[key]
        for x in result["scans"]:
            k = x["metric"]
            tk = "e_true_rms_um"
            lines.append("| %s | %s | %s | %.1f s | %d: %.4f um | %s | %s | %s | %s |" % (
                x["stage"], x["reference"], x.get("controller", "composite"), x["learned_s"], x["best_trial"],
                x["best_trial_e_um"], e(x["ilc"], k), e(x["ilc"], "e_rms_last_second_um"), e(x["composite"], k),
                "%s, %s" % (e(x["ilc"], tk), e(x["composite"], tk)) if tk in x["ilc"] and tk in x["composite"]
                else "--"))
    lines += quiet_markdown(result)
    if steps:
        def ms(x):
            return "not settled" if x is None or not math.isfinite(x) else "%.1f ms" % (1e3 * x)
        lines += ["", "The step (2 um, a 5 ms quintic; metrics on the measurement averaged over 1 ms):", "",
                  "| stage | controller | rise 10-90 % | overshoot | settled to +-1 % | to +-0.1 um | "
                  "e_rms after the step |",
                  "|---|---|---|---|---|---|---|"]
        for r in steps:
            if "rise_time_s" not in r:
                lines.append("| %s | %s | %s | | | | |" % (r["stage"], r["controller"], "tripped" if tripped(r) else
                                                           "refused" if refused(r) else r.get("status", "failed")))
                continue
            lines.append("| %s | %s | %s | %.1f %% | %s | %s | %.4f um |" % (
                r["stage"], r["controller"], ms(r["rise_time_s"]), r["overshoot_pct"], ms(r["settling_time_1pct_s"]),
                ms(r["settling_time_abs_s"]), r["e_rms_um"]))
    return lines + [""]


def beyond_figures(result, out, save):
    """figB1 error vs trial per stage, figB2 the last trial's error against composite's, figB3 the loops
    as the first mode moves, figB4-B6 learning's gains (measured, true, quiet loop); returns names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    figs = {}
    stages = [s["name"] for s in result["stages"]]
    if not stages:
        return figs
    n = len(stages)
    cols = min(n, 3)
    rows_ = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(5 * cols, 3.6 * rows_), squeeze=False)
    for ax, st in zip(axes.flat, stages):
        noise = next(s["noise_std_um"] for s in result["stages"] if s["name"] == st)
        refs = []
        for r in result["beyond"]:
            if r["stage"] == st and r["controller"] == ilc_name("composite") and r["reference"] not in refs:
                refs.append(r["reference"])
        for ref in refs:
            tr = [r for r in result["beyond"] if r["stage"] == st and r["reference"] == ref
                  and r["controller"] == ilc_name("composite")]
            line, = ax.semilogy([r["trial"] for r in tr], [_main_e(r) for r in tr], "o-", ms=3, label=ref)
            tq = [r for r in result["beyond"] if r["stage"] == st and r["reference"] == ref
                  and r["controller"] == ilc_name("composite_quiet")]
            if tq:
                ax.semilogy([r["trial"] for r in tq], [_main_e(r) for r in tq], "s--", ms=2.5, lw=0.8,
                            color=line.get_color())
        ax.axhline(noise, color="k", lw=0.8, ls=":", label="sensor noise")
        ax.axhline(2 * noise, color="k", lw=0.8, ls="--", label="2 x noise")
        if any(r["controller"] == ilc_name("composite_quiet") and r["stage"] == st for r in result["beyond"]):
            ax.plot([], [], "s--", ms=2.5, lw=0.8, color="0.4", label="learned under composite_quiet")
        ax.set(title=st, xlabel="trial (0: composite alone)", ylabel="e_rms [um]")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))      # trials are whole
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Beyond the paper: ILC error vs trial (rasters: linear part)")
    fig.tight_layout()
    figs["figB1"] = save(fig, "figB1_ilc_error_vs_trial.png")
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n), squeeze=False)
    fs = result["sample_rate_hz"]
    for ax, st in zip(axes[:, 0], stages):
        pick = [k for k in result["records"] if k[0] == st and k[2] == "ilc"]
        pick = sorted(pick, key=lambda k: ("raster_50hz", "raster_25hz", "sine_40hz").index(k[1])
                      if k[1] in ("raster_50hz", "raster_25hz", "sine_40hz") else 9)
        if not pick:
            ax.axis("off")
            continue
        ref = pick[0][1]
        settle = result["settle_samples"]
        for label, key in (("composite", (st, ref, "composite")), ("composite + ILC, last trial", (st, ref, "ilc")),
                           ("composite_quiet + ILC, last trial", (st, ref, ilc_name("composite_quiet")))):
            e = result["records"].get(key)
            if e is not None:
                e = np.asarray(e)[settle:]
                ax.plot(np.arange(e.size) / fs, e, lw=0.6, label=label)
        ax.set(title="%s, %s" % (st, ref), xlabel="time in the metrics window [s]", ylabel="error [um]")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    figs["figB2"] = save(fig, "figB2_last_trial_error.png")
    fig = mode_shift_figure(result, out)
    if fig is not None:
        figs["figB3"] = save(fig, "figB3_mode_shift_robustness.png")
    fig = learning_gain_figure(result)
    if fig is not None:
        figs["figB4"] = save(fig, "figB4_learning_gain.png")
    fig = true_gain_figure(result)
    if fig is not None:
        figs["figB5"] = save(fig, "figB5_true_position_gain.png")
    fig = quiet_gain_figure(result)
    if fig is not None:
        figs["figB6"] = save(fig, "figB6_quiet_loop_gain.png")
    return figs


def learning_gain_figure(result, goal=5.0):
    """figB4: per stage and periodic reference, how far below composite learning came against the
    most it could (:func:`learning_gain`), log-log; the diagonal is learning down to its floor, the
    dashed lines the ``goal`` (5x below composite).  None without a learned reference."""
    return _gain_figure(
        result, goal, lambda comp, last: learning_gain(comp, last)[::-1],
        ("learning down to its floor", "the most learning could gain = %gx" % goal),
        ("the most learning could gain: composite e_rms / the last trial's non-repeating error",
         "what it gained: composite e_rms / last trial's e_rms"),
        ("ILC against its floor (x: beyond twice the first mode)", 10))


def true_gain_figure(result, goal=5.0):
    """figB5: per stage and periodic reference, learning's gain over composite on the measurement
    (e_rms, the sensor noise in it) against its gain on the simulated stage's true position
    (:func:`true_gain`), log-log.  None without a learned reference that has the truth."""
    return _gain_figure(
        result, goal, lambda comp, last: (learning_gain(comp, last)[0], true_gain(comp, last)),
        ("the same gain on both", "%gx on the measurement" % goal),
        ("on the measurement: composite e_rms / ILC's last trial e_rms (the sensor noise in both)",
         "on the stage itself: the same on the true position"),
        ("ILC's gain over composite: measured and true (simulated stages; x: beyond twice the first mode)", 9))


def quiet_gain_figure(result, goal=5.0, quiet="composite_quiet"):
    """figB6: per stage and periodic reference learned under both, learning's gain over composite on
    the stage's true position under composite (x) and under ``quiet`` (y), log-log.  None without."""
    return _gain_figure(
        result, goal, lambda comp, last: (true_gain(comp, last[0]), true_gain(comp, last[1])),
        ("the same gain under both", "%gx under composite" % goal),
        ("learning under composite: composite / ILC's last trial, on the true position",
         "learning under %s: the same" % quiet),
        ("ILC's gain over composite on the stage itself: learned under composite and under %s" % quiet, 9),
        learned=_learned_both(result, quiet), label_if=lambda m, r, w: r < 1.5 * goal or r < m or not w)


def _gain_figure(result, goal, point, lines, labels, title, learned=None, label_if=None):
    """A gain figure: ``point(composite row, last ILC row)`` -> (x, y) of each learned reference
    (skipped where not finite), drawn by :func:`_gain_axes` with the diagonal and vertical ``lines``'
    labels, the axes' ``labels`` and ``title`` (text, font size).  ``learned``: what
    :func:`_learned` yields (default: learning under composite); ``label_if(x, y, within envelope)``
    which points get their reference's name (default: all but the crowd near 1).  None without a point."""
    pts = {}
    for st, ref, lr, comp, last in (_learned(result) if learned is None else learned):
        x, y = point(comp, last)
        if math.isfinite(x) and math.isfinite(y):
            pts.setdefault(st, []).append((x, y, ref, lr.get("within_envelope", True)))
    if not pts:
        return None
    fig, ax, todo = _gain_axes(pts, goal, *lines, label_if=label_if)
    ax.set(xlabel=labels[0], ylabel=labels[1])
    ax.set_title(title[0], fontsize=title[1])
    legend = ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()                  # then the labels, placed on the final layout
    _place_labels(fig, ax, todo, [(m, r) for p in pts.values() for m, r, _, _ in p], avoid=[legend])
    return fig


def _under(entry):
    """The controller a learning entry learned under (entries before there was a choice: composite)."""
    return entry.get("controller", "composite")


def _under_text(entry):
    return "" if _under(entry) == "composite" else " (under %s)" % _under(entry)


def _learning_controllers(result):
    out = []
    for x in result["learning"]:
        if _under(x) not in out:
            out.append(_under(x))
    return out or ["composite"]


def _learned(result, controller="composite"):
    """(stage, reference, learning entry, composite's row, the last trial's row of learning under
    ``controller``) of every reference learned under it."""
    for lr in result["learning"]:
        if _under(lr) != controller:
            continue
        st, ref = lr["stage"], lr["reference"]
        rs = [r for r in result["beyond"] if r["stage"] == st and r["reference"] == ref]
        comp = next((r for r in rs if r["controller"] == "composite" and r["trial"] is None), None)
        ilc = [r for r in rs if r["controller"] == ilc_name(controller)]
        yield st, ref, lr, comp, ilc[-1] if ilc else None


def _learned_both(result, quiet="composite_quiet"):
    """(stage, reference, learning entry, composite's row, (last trial under composite, last trial
    under ``quiet``)) of every reference learned under both."""
    other = {(st, ref): last for st, ref, _, _, last in _learned(result, quiet)}
    for st, ref, lr, comp, last in _learned(result):
        if (st, ref) in other:
            yield st, ref, lr, comp, (last, other[(st, ref)])


def quiet_markdown(result, quiet="composite_quiet"):
    """The report's lines on learning under ``quiet`` beside learning under composite (none without it)."""
    both = list(_learned_both(result, quiet))
    if not both:
        return []
    noise = {s["name"]: s["noise_std_um"] for s in result["stages"]}
    lines = ["", "Learning on a quiet loop: `%s` has composite's feed-forward and notches and its PI scaled to cross "
             "over at a few Hz (`pi_quiet` of the model). With the learned correction making the motion, its loop only "
             "holds drift, and the sensor noise it feeds into the stage -- the part of the stage's error that no "
             "learned feed-forward removes -- all but vanishes. e_rms on the measurement (/ sensor noise) and on the "
             "stage itself, the last trial of each:" % quiet, "",
             "| stage | reference | composite: measured, itself | composite + ILC: measured, itself | "
             "%s + ILC: measured, itself (last trial) | the stage itself: composite / %s + ILC (composite + ILC "
             "/ %s + ILC) |" % (quiet, quiet, quiet), "|---|---|---|---|---|---|"]

    def m(r, st):
        if r is None or not math.isfinite(_main_e(r)):
            return "--"
        t = r.get("e_true_rms_um", math.nan)
        return "%.4f (%.2f), %s" % (_main_e(r), _main_e(r) / noise[st], "%.4f" % t if math.isfinite(t) else "--")
    for st, ref, lr, comp, (lc, lq) in both:
        g, gc = true_gain(comp, lq), true_gain(comp, lc)
        lines.append("| %s | %s%s | %s | %s | %s (%s) | %s |" % (
            st, ref, "" if lr.get("within_envelope", True) else " (beyond 2 f1)", m(comp, st), m(lc, st), m(lq, st),
            lq["trial"] if lq else "--",
            "%.1f (%.1f)" % (g, g / gc) if math.isfinite(g) and math.isfinite(gc) else "--"))
    return lines


def reference_label(name):
    """A reference's name as a figure labels it: ``multisine_10_50hz`` -> ``multisine 10-50 Hz``,
    ``sine_40hz`` -> ``sine 40 Hz``."""
    name = re.sub(r"(\d+)_(\d+)hz(?![a-z0-9])", "\\1\u2013\\2 Hz", name)
    return re.sub(r"(\d+)hz(?![a-z0-9])", "\\1 Hz", name).replace("_", " ")


def _gain_axes(pts, goal, diagonal, vertical, label_if=None):
    """Log-log axes of ``pts`` {stage: [(x, y, reference, within envelope)]}: the diagonal and the
    ``goal`` lines (labelled ``diagonal``, ``vertical``), those beyond the envelope as x; returns
    (fig, ax, the labels to place: :func:`_place_labels`), the references off the crowd near 1 (or
    those ``label_if(x, y, within)`` says)."""
    if label_if is None:                # the crowd near 1 (composite already at its floor) unlabelled
        label_if = lambda m, r, w: not (m < 2.0 and r < goal and w)  # noqa: E731
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7.5, 6.0))
    allv = [v for p in pts.values() for m, r, _, _ in p for v in (m, r)]
    lo, hi = min(0.8, min(allv) / 1.3), max(2.0 * goal, max(allv) * 1.3)
    ax.plot([lo, hi], [lo, hi], color="k", lw=0.8, label=diagonal)
    ax.axhline(goal, color="k", lw=0.8, ls="--", label="%gx below composite" % goal)
    ax.axvline(goal, color="k", lw=0.8, ls=":", label=vertical)
    todo = []                           # (x, y, label, colour) of the points to label
    for st, p in pts.items():
        inside = [(m, r) for m, r, _, w in p if w]
        line, = ax.plot([m for m, _ in inside], [r for _, r in inside], "o", ms=5, label=st)
        for m, r, ref, w in p:
            if not w:
                ax.plot([m], [r], "x", ms=8, color=line.get_color())
            if label_if(m, r, w):
                todo.append((m, r, reference_label(ref), line.get_color()))
    ax.set(xscale="log", yscale="log", xlim=(lo, hi), ylim=(lo, hi))
    ax.grid(True, which="both", alpha=0.3)
    return fig, ax, todo


def _place_labels(fig, ax, todo, points, avoid=()):
    """Annotate each (x, y, text, colour) of ``todo`` beside its point where the text overlaps no label
    placed before it, no other point of ``points`` and none of the artists ``avoid`` (a legend):
    right, left, then above and below them, further out in steps; the first that fits, or the last
    tried.  Call it on the final layout (after ``tight_layout``): it measures the text where it lands."""
    renderer = fig.canvas.get_renderer()
    marks = [ax.transData.transform((x, y)) for x, y in points]
    placed = [a.get_window_extent(renderer) for a in avoid]   # display boxes taken so far
    tries = [(dx, dy) for step in range(5) for dy in ((0,) if step == 0 else (7 * step, -7 * step))
             for dx in (4, -4)]

    def clear(box, own):
        if any(box.overlaps(b) for b in placed):
            return False
        return not any(box.x0 - 3 < px < box.x1 + 3 and box.y0 - 3 < py < box.y1 + 3
                       for px, py in marks if math.hypot(px - own[0], py - own[1]) > 0.5)
    for x, y, text, colour in todo:
        own = ax.transData.transform((x, y))
        for dx, dy in tries:
            ann = ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy), va="center",
                              ha="left" if dx > 0 else "right", fontsize=6, color=colour)
            box = ann.get_window_extent(renderer)
            if clear(box, own) or (dx, dy) == tries[-1]:
                placed.append(box)
                break
            ann.remove()


def mode_shift_figure(result, out, shifts_pct=np.linspace(-10.0, 10.0, 81)):
    """figB3: each stage's loops (from its identified model) as the first mode moves -- the peak
    sensitivity max |S| of the discrete loop, drawn while it stays stable; a stale stage's measured
    shift marked.  None when no stage has a model file."""
    import matplotlib.pyplot as plt
    from piezo_core.model_file import load_model
    from piezo_feedback.loop_analysis import analyse_loop, frequency_grid, model_design, with_mass_ratio
    stages = [s for s in result["stages"] if s.get("model_file")
              and os.path.isfile(os.path.join(out, s["model_file"]))]
    if not stages:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    f = frequency_grid(f_min_hz=1.0, n=3000)
    ratios = (1.0 + shifts_pct / 100.0) ** -2.0           # the mass ratio that moves f_1 by that much
    for ax, (ctrl, key) in zip(axes, (("composite (and pi_notch)", "pi"), ("composite_tuned", "pi_tuned"))):
        for s in stages:
            model = load_model(os.path.join(out, s["model_file"]))
            base = model_design(model, key)
            ms = []
            for r in ratios:
                a = analyse_loop(with_mass_ratio(base, r), discrete=True, f_hz=f, refine=False)
                ms.append(a.peak_sensitivity_db if a.stable else np.nan)
            line, = ax.plot(shifts_pct, ms, lw=1.2, label=s["name"])
            chk = s.get("model_check")
            if chk:
                ax.axvline(chk["shift_pct"], color=line.get_color(), ls=":", lw=1.0)
                ax.annotate("%s now (%+.1f %%)" % (s["name"], chk["shift_pct"]), (chk["shift_pct"], 0.02),
                            xycoords=("data", "axes fraction"), rotation=90, fontsize=7, color=line.get_color())
        ax.axvline(0.0, color="k", lw=0.6)
        ax.set(title="%s: loop as the first mode moves" % ctrl, xlabel="first-mode shift from the model [%]",
               ylabel="peak sensitivity max |S| [dB] (gap: unstable)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("How far the first mode may move (a payload) before each loop goes unstable")
    fig.tight_layout()
    return fig


def summary_rows(result):
    """What summary.json keeps: stages, beyond rows (trial null for non-learning controllers), learning."""
    def clean(d):
        return json.loads(json.dumps(d, default=float).replace("NaN", "null"))
    return {"stages": clean(result["stages"]), "beyond": clean(result["beyond"]),
            "beyond_learning": clean(result["learning"]), "beyond_scans": clean(result.get("scans", [])),
            "beyond_mode": result["mode"]}
