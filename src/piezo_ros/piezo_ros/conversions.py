"""Model dict (piezo_core.model_file) <-> piezo_msgs/PiezoModel, telemetry blocks, experiment specs,
learned corrections and results."""
import json
import struct

import numpy as np
from builtin_interfaces.msg import Time
from piezo_msgs.action import RunExperiment
from piezo_msgs.msg import (BoucWenParams, ExperimentSpec, LearnedCorrection as LearnedCorrectionMsg, LinearModel,
                            LoopSample, ModelCheck, NotchParams, PIParams, PiezoModel, TelemetryBlock,
                            TrackingMetrics)

from piezo_core.learned import LearnedCorrection
from piezo_core.model_file import SCHEMA_VERSION, validate_model

from .common import as_numpy, to_array_d, to_array_u32

__all__ = ["model_to_msg", "msg_to_model", "telemetry_msg", "spec_msg", "spec_from_msg", "experiment_result_msg",
           "check_to_msg", "msg_to_check", "time_msg", "stamp_ns", "sample_time_ns", "run_start_ns", "run_order",
           "decimation", "loop_sample_msgs", "loop_samples_cdr", "CHECK_BASES"]

CHECK_BASES = ("check", "identification")      # ModelCheck.basis: what measured the model against the stage


def _pi_msg(m, key):
    aw = m["anti_windup"]
    span = m["limits"]["u_max_v"] - m["limits"]["u_min_v"]
    return PIParams(kp=float(m[key]["kp"]), ki=float(m[key]["ki"]), anti_windup=aw["mode"], kb=float(aw["kb"]),
                    u_fb_min_v=-span, u_fb_max_v=span)


def model_to_msg(model, stamp=None):
    """PiezoModel message of a model dict (validated first)."""
    m = validate_model(model)
    msg = PiezoModel()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.schema_version = SCHEMA_VERSION
    msg.model_version = int(m["model_version"])
    msg.source = m["source"]
    msg.sample_rate_hz = float(m["sample_rate_hz"])
    bw = m["bouc_wen"]
    msg.bouc_wen = BoucWenParams(alpha_um_per_v=bw["alpha"], beta_per_v=bw["beta"], gamma_per_v=bw["gamma"],
                                 d_um_per_v=bw["d"])
    msg.bouc_wen_fitness = float(bw.get("fitness", float("nan")))
    lin = m["linear"]
    msg.linear = LinearModel(num=to_array_d(lin["num"]), den=to_array_d(lin["den"]),
                             f_n_hz=float(lin.get("f_n_hz", float("nan"))), zeta=float(lin.get("zeta", float("nan"))))
    inv = m["inverse"]
    msg.inverse_method = inv["method"]
    msg.inverse_epsilon_s = float(inv["epsilon_s"])
    msg.preview_samples = float(inv["preview_samples"])
    msg.notches = [NotchParams(zeta_n=n["zeta_n"], f_n_hz=n["f_n_hz"], zeta_d=n["zeta_d"], f_d_hz=n["f_d_hz"],
                               k=n["k"]) for n in m["notches"]]
    msg.pi = _pi_msg(m, "pi")
    msg.pi_without_notch = _pi_msg(m, "pi_without_notch")
    msg.has_pi_tuned = "pi_tuned" in m
    if msg.has_pi_tuned:
        msg.pi_tuned = _pi_msg(m, "pi_tuned")
        msg.pi_tuned_target_phase_margin_deg = float(m["pi_tuned"].get("target_phase_margin_deg", float("nan")))
    msg.has_pi_quiet = "pi_quiet" in m
    if msg.has_pi_quiet:
        msg.pi_quiet = _pi_msg(m, "pi_quiet")
        msg.pi_quiet_crossover_hz = float(m["pi_quiet"].get("crossover_hz", float("nan")))
    lim = m["limits"]
    msg.loop_delay_samples = int(m["loop_delay_samples"])
    msg.u_min_v = lim["u_min_v"]
    msg.u_max_v = lim["u_max_v"]
    msg.slew_rate_v_per_s = lim["slew_rate_v_per_s"]
    if "frf" in m:
        for k in ("f_hz", "re", "im", "coherence"):
            setattr(msg, "frf_" + k, to_array_d(m["frf"][k]))
    return msg


def msg_to_model(msg):
    """Model dict from a PiezoModel message; raises ValueError naming a bad field."""
    m = {
        "schema_version": int(msg.schema_version),
        "model_version": int(msg.model_version),
        "source": msg.source,
        "sample_rate_hz": msg.sample_rate_hz,
        "loop_delay_samples": int(msg.loop_delay_samples),
        "bouc_wen": {"alpha": msg.bouc_wen.alpha_um_per_v, "beta": msg.bouc_wen.beta_per_v,
                     "gamma": msg.bouc_wen.gamma_per_v, "d": msg.bouc_wen.d_um_per_v},
        "linear": {"num": as_numpy(msg.linear.num).tolist(), "den": as_numpy(msg.linear.den).tolist(),
                   "f_n_hz": msg.linear.f_n_hz, "zeta": msg.linear.zeta},
        "inverse": {"method": msg.inverse_method or "exact", "epsilon_s": msg.inverse_epsilon_s,
                    "preview_samples": msg.preview_samples},
        "notches": [{"zeta_n": n.zeta_n, "f_n_hz": n.f_n_hz, "zeta_d": n.zeta_d, "f_d_hz": n.f_d_hz, "k": n.k}
                    for n in msg.notches],
        "pi": {"kp": msg.pi.kp, "ki": msg.pi.ki},
        "pi_without_notch": {"kp": msg.pi_without_notch.kp, "ki": msg.pi_without_notch.ki},
        "anti_windup": {"mode": msg.pi.anti_windup or "conditional", "kb": msg.pi.kb},
        "limits": {"u_min_v": msg.u_min_v, "u_max_v": msg.u_max_v, "slew_rate_v_per_s": msg.slew_rate_v_per_s},
    }
    if np.isfinite(msg.bouc_wen_fitness):
        m["bouc_wen"]["fitness"] = msg.bouc_wen_fitness
    if len(msg.frf_f_hz):
        m["frf"] = {k: as_numpy(getattr(msg, "frf_" + k)).tolist() for k in ("f_hz", "re", "im", "coherence")}
    if msg.has_pi_tuned:
        m["pi_tuned"] = {"kp": msg.pi_tuned.kp, "ki": msg.pi_tuned.ki}
        if np.isfinite(msg.pi_tuned_target_phase_margin_deg):
            m["pi_tuned"]["target_phase_margin_deg"] = msg.pi_tuned_target_phase_margin_deg
    if msg.has_pi_quiet:
        m["pi_quiet"] = {"kp": msg.pi_quiet.kp, "ki": msg.pi_quiet.ki}
        if np.isfinite(msg.pi_quiet_crossover_hz):
            m["pi_quiet"]["crossover_hz"] = msg.pi_quiet_crossover_hz
    return validate_model(m, "PiezoModel message")


def telemetry_msg(rec, experiment_id, seq, total, period_s, last, extra_flags=0, stamp=None):
    """TelemetryBlock from a :class:`piezo_feedback.kernel.LoopRecord`."""
    msg = TelemetryBlock()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.experiment_id = experiment_id
    msg.seq = int(seq)
    msg.first_sample = int(rec.first_sample)
    msg.total_samples = int(total)
    msg.sample_period_s = float(period_s)
    msg.reference_um = to_array_d(rec.reference_um)
    msg.u_ff_v = to_array_d(rec.u_ff_v)
    msg.u_fb_v = to_array_d(rec.u_fb_v)
    msg.u_v = to_array_d(rec.u_v)
    msg.position_um = to_array_d(rec.position_um)
    msg.error = to_array_d(rec.error_um)
    msg.flags = to_array_u32(np.asarray(rec.flags, dtype=np.uint32) | np.uint32(extra_flags))
    if rec.true_position_um is not None:       # a simulated stage: its truth, for evaluation only
        msg.true_position_um = to_array_d(rec.true_position_um)
    msg.last = bool(last)
    return msg


def spec_msg(spec, stamp=None):
    """ExperimentSpec from a dict with the same keys."""
    msg = ExperimentSpec()
    if stamp is not None:
        msg.header.stamp = stamp
    for k in ("experiment_id", "controller", "reference_json", "bag_path"):
        setattr(msg, k, str(spec.get(k, "")))
    msg.samples = to_array_d(spec.get("samples", ()))
    msg.total_samples = int(spec["total_samples"])
    msg.sample_period_s = float(spec["sample_period_s"])
    msg.settle_samples = int(spec.get("settle_samples", 0))
    msg.block_size = int(spec["block_size"])
    msg.model_version = int(spec.get("model_version", 0))
    msg.correction_id = str(spec.get("correction_id", "") or "")
    if msg.correction_id:
        msg.correction_v = to_array_d(spec["correction_v"])
        msg.correction_clipped = [bool(x) for x in spec["correction_clipped"]]
        msg.correction_reference_json = str(spec.get("correction_reference_json", "") or "")
    return msg


def spec_from_msg(msg):
    return {"experiment_id": msg.experiment_id, "controller": msg.controller, "reference_json": msg.reference_json,
            "samples": as_numpy(msg.samples).copy(), "total_samples": int(msg.total_samples),
            "sample_period_s": msg.sample_period_s, "settle_samples": int(msg.settle_samples),
            "block_size": int(msg.block_size), "model_version": int(msg.model_version), "bag_path": msg.bag_path,
            "t0_ns": stamp_ns(msg.header.stamp), "correction_id": msg.correction_id,
            "correction_v": as_numpy(msg.correction_v).copy(),
            "correction_clipped": np.array(msg.correction_clipped, dtype=bool),
            "correction_reference_json": msg.correction_reference_json}


def correction_to_msg(c, stamp=None):
    """LearnedCorrection message of a ``piezo_core.learned.LearnedCorrection``."""
    msg = LearnedCorrectionMsg(correction_id=c.correction_id, reference_json=c.reference_json,
                               controller=c.controller, model_version=c.model_version,
                               sample_rate_hz=c.sample_rate_hz, trial=c.trial, e_rms_um=c.e_rms_um,
                               info_json=json.dumps(c.info))
    if stamp is not None:
        msg.header.stamp = stamp
    msg.samples = to_array_d(c.samples)
    msg.clipped = [bool(x) for x in c.clipped]
    return msg


def msg_to_correction(msg):
    """The LearnedCorrection of a message; ValueError if it is malformed or its id does not match."""
    try:
        info = json.loads(msg.info_json) if msg.info_json else {}
    except ValueError as exc:
        raise ValueError("LearnedCorrection info_json is not JSON: %s" % exc) from None
    c = LearnedCorrection(msg.reference_json, msg.controller, msg.model_version, msg.sample_rate_hz,
                          as_numpy(msg.samples).copy(), np.array(msg.clipped, dtype=bool), msg.trial, msg.e_rms_um,
                          info if isinstance(info, dict) else {})
    if c.correction_id != msg.correction_id:
        raise ValueError("LearnedCorrection %r: its content hashes to %s" % (msg.correction_id, c.correction_id))
    return c


def check_to_msg(check, model_version, stamp=None):
    """ModelCheck message of ``piezo_ident.check.check_first_mode``'s dict for model ``model_version``."""
    names = list(check["controllers"])
    msg = ModelCheck(model_version=int(model_version), f_model_hz=float(check["f_model_hz"]),
                     f_measured_hz=float(check["f_measured_hz"]), zeta_measured=float(check["zeta_measured"]),
                     shift_pct=float(check["shift_pct"]), order=int(check["order"]), controllers=names,
                     within=[bool(check["controllers"][n]["within"]) for n in names],
                     tolerance=[str(check["controllers"][n]["tolerance"]) for n in names],
                     warnings=[str(w) for w in check["warnings"]], basis=str(check.get("basis", "check")))
    if stamp is not None:
        msg.stamp = stamp
    return msg


def msg_to_check(msg):
    """The check's dict (as ``check_first_mode`` returns it, plus ``model_version``) of a ModelCheck
    message; ValueError if it is malformed."""
    n = len(msg.controllers)
    if len(msg.within) != n or len(msg.tolerance) != n:
        raise ValueError("ModelCheck: %d controllers, %d within, %d tolerance" % (n, len(msg.within),
                                                                                  len(msg.tolerance)))
    vals = (msg.f_model_hz, msg.f_measured_hz, msg.shift_pct)
    if not all(np.isfinite(v) for v in vals) or msg.f_model_hz <= 0 or msg.f_measured_hz <= 0:
        raise ValueError("ModelCheck of model v%d: first modes %r Hz, shift %r %%"
                         % (msg.model_version, (msg.f_model_hz, msg.f_measured_hz), msg.shift_pct))
    basis = msg.basis or "check"
    if basis not in CHECK_BASES:
        raise ValueError("ModelCheck of model v%d: basis %r is none of %s"
                         % (msg.model_version, msg.basis, ", ".join(CHECK_BASES)))
    return {"model_version": int(msg.model_version), "f_model_hz": msg.f_model_hz, "f_measured_hz": msg.f_measured_hz,
            "zeta_measured": msg.zeta_measured, "shift_pct": msg.shift_pct, "order": int(msg.order),
            "controllers": {c: {"within": bool(w), "tolerance": t}
                            for c, w, t in zip(msg.controllers, msg.within, msg.tolerance)},
            "warnings": list(msg.warnings), "basis": basis}


def experiment_result_msg(res, stamp=None, run_start_ns=None):
    """RunExperiment.Result of a ``piezo_feedback.runner.ExperimentResult``: the one place results are
    built.  ``stamp``: the metrics' header stamp; ``run_start_ns``: when the run's sample 0 was taken."""
    out = RunExperiment.Result(success=res.success, status=res.status, message=res.message,
                               n_samples=res.n_samples, lost_blocks=res.lost_blocks, flags_seen=res.flags_seen)
    if res.metrics is not None:
        m = res.metrics
        out.metrics = TrackingMetrics(experiment_id=res.experiment_id, controller=res.controller,
                                      reference=res.reference, frequencies_hz=list(res.frequencies_hz),
                                      amplitude_um=float(res.amplitude_um), e_pv_um=m.e_pv_um, e_rms_um=m.e_rms_um,
                                      e_max_abs_um=m.e_max_abs_um, first_sample=m.first_sample, n_samples=m.n_samples,
                                      samples_received=res.samples_received, lost_blocks=res.lost_blocks,
                                      complete=res.lost_blocks == 0 and res.samples_received == res.n_samples)
        if stamp is not None:
            out.metrics.header.stamp = stamp
        if run_start_ns is not None:
            out.metrics.run_start = time_msg(run_start_ns)
    if res.position_um is not None:
        out.position_um = to_array_d(res.position_um)
    return out


# ---- sample time ------------------------------------------------------------------------------
# Every message of an experiment is stamped with the time of its samples: the experiment starts at
# its ExperimentSpec's stamp t0 and sample k is at t0 + k T (in real time that is the wall clock;
# a simulation runs ahead of it).  The recorder logs every message at its stamp.
def time_msg(ns):
    """builtin_interfaces/Time of ``ns`` nanoseconds."""
    sec, nanosec = divmod(int(ns), 10 ** 9)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(stamp):
    return int(stamp.sec) * 10 ** 9 + int(stamp.nanosec)


def sample_time_ns(t0_ns, k, period_s):
    """Time of sample ``k`` of an experiment that started at ``t0_ns``."""
    return int(t0_ns) + int(round(int(k) * float(period_s) * 1e9))


def run_start_ns(msg):
    """When sample 0 of the run ``msg`` belongs to was taken, ns: an ExperimentSpec's stamp, a
    block's (reference, feed-forward, telemetry) stamp less its first sample's offset, or the
    ``run_start`` a TrackingMetrics carries.

    Experiment ids are unique among the experiments of one loop node's lifetime (it refuses one used
    before); after a restart of the loop node an id may come again, and this tells the runs apart."""
    if hasattr(msg, "run_start"):
        return stamp_ns(msg.run_start)
    ns = stamp_ns(msg.header.stamp)
    if not hasattr(msg, "first_sample"):
        return ns
    return ns - sample_time_ns(0, msg.first_sample, msg.sample_period_s)


EARLIER, SAME, LATER = -1, 0, 1


def run_order(known_start_ns, msg):
    """Where the run of ``msg`` stands against the run of its id a node knows, started at
    ``known_start_ns``: EARLIER (over: drop it), SAME, or LATER (a new run of the id: an announcement
    takes it on, a block waits for its announcement).  None when the node knows none."""
    if known_start_ns is None:
        return None
    d = run_start_ns(msg) - int(known_start_ns)
    return EARLIER if d < 0 else LATER if d > 0 else SAME


def decimation(sample_rate_hz, rate_hz):
    """Every how many samples one LoopSample is taken (0: none)."""
    return 0 if rate_hz <= 0 else max(1, int(round(sample_rate_hz / rate_hz)))


def _decimated(first, n, every):
    """Indices i in a block (sample k = first + i) of the samples with k % every == 0."""
    return np.arange((-int(first)) % every, n, every) if every > 0 else np.zeros(0, dtype=np.int64)


def loop_sample_msgs(experiment_id, t0_ns, period_s, every, first, reference_um, position_um, error_um, u_v, u_ff_v,
                     flags, limit=None):
    """LoopSample messages of the samples k of a block with k % every == 0, stamped with their time
    (at most ``limit`` of them, evenly spread, when given)."""
    out = []
    idx = _decimated(first, len(position_um), every)
    if limit is not None and idx.size > limit:
        idx = idx[np.linspace(0, idx.size - 1, int(limit)).astype(np.int64)] if limit > 0 else idx[:0]
    for i in idx:
        k = int(first) + int(i)
        m = LoopSample(experiment_id=experiment_id, sample=k, reference_um=float(reference_um[i]),
                       position_um=float(position_um[i]), error_um=float(error_um[i]), u_v=float(u_v[i]),
                       u_ff_v=float(u_ff_v[i]), flags=int(flags[i]))
        m.header.stamp = time_msg(sample_time_ns(t0_ns, k, period_s))
        out.append(m)
    return out


def loop_samples_cdr(experiment_id, t0_ns, period_s, every, first, reference_um, position_um, error_um, u_v, u_ff_v,
                     flags):
    """The LoopSamples of :func:`loop_sample_msgs` as serialized CDR (little endian) -- what
    ``rclpy.serialization.serialize_message`` gives, built for a whole block at once with numpy
    (per message in Python that costs 40 us; here well under 1 us).  Returns [(stamp_ns, bytes)]."""
    idx = _decimated(first, len(position_um), every)
    if idx.size == 0:
        return []
    eid = experiment_id.encode()
    # data offsets (after the 4-byte encapsulation header): stamp 0..8, frame_id "" 8..13,
    # experiment_id at 16 (length, bytes, NUL), then sample (uint64, 8-aligned), 5 float64, flags
    o8 = -(-(21 + len(eid)) // 8) * 8
    names = ["sec", "nanosec", "sample", "reference_um", "position_um", "error_um", "u_v", "u_ff_v", "flags"]
    dt = np.dtype({"names": names, "formats": ["<i4", "<u4", "<u8"] + ["<f8"] * 5 + ["<u4"],
                   "offsets": [4, 8] + [4 + o8 + 8 * j for j in range(6)] + [4 + o8 + 48], "itemsize": 4 + o8 + 52})
    rec = np.zeros(idx.size, dt)
    raw = rec.view(np.uint8).reshape(idx.size, dt.itemsize)
    prefix = (b"\x00\x01\x00\x00" + bytes(8) + struct.pack("<I", 1) + b"\x00" + bytes(3)
              + struct.pack("<I", len(eid) + 1) + eid + b"\x00")
    raw[:, :len(prefix)] = np.frombuffer(prefix, np.uint8)
    k = int(first) + idx
    t = int(t0_ns) + np.round(k * float(period_s) * 1e9).astype(np.int64)
    rec["sec"], rec["nanosec"] = t // 10 ** 9, t % 10 ** 9
    rec["sample"] = k
    for name, arr in zip(names[3:8], (reference_um, position_um, error_um, u_v, u_ff_v)):
        rec[name] = np.asarray(arr, dtype=np.float64)[idx]
    rec["flags"] = np.asarray(flags, dtype=np.uint32)[idx]
    return [(int(ti), raw[j].tobytes()) for j, ti in enumerate(t)]
