"""The identified model: one YAML file holding everything the controllers need.

Schema (version 1), units in the key names::

    schema_version: 1
    model_version: 3                 # increases with each identification
    source: "identification by /ident_node, started 2026-12-13T12:00:00Z"   # who, when
    sample_rate_hz: 20000.0
    loop_delay_samples: 2            # DAC + amplifier + ADC, assumed by the discrete design
    bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0, fitness: 0.012}
    linear: {num: [3.62e5], den: [1.0, 35.6, 3.62e5], f_n_hz: 95.76, zeta: 0.0296}
    inverse: {method: exact, epsilon_s: 1.0e-4, preview_samples: 2.5}
    notches: [{zeta_n: 0.03, f_n_hz: 95.76, zeta_d: 0.39, f_d_hz: 135.0, k: 1.9875}]
    pi: {kp: 0.73, ki: 280.0}                    # with the notch (paper Sect. 3.3.2)
    pi_without_notch: {kp: 0.73, ki: 20.0}
    pi_tuned: {kp: ..., ki: ...}                 # optional: auto-tuned to a phase margin
    pi_quiet: {kp: ..., ki: ..., crossover_hz: 5.0}   # optional: pi scaled to cross over at a few Hz
    anti_windup: {mode: conditional, kb: 0.0}
    limits: {u_min_v: 0.0, u_max_v: 10.0, slew_rate_v_per_s: 10000.0}
    frf: {f_hz: [...], re: [...], im: [...], coherence: [...]}   # optional: the measured response
                                     # (hysteresis output -> position, delay included), for ILC

:func:`load_model` validates everything and names the bad key; the same content maps onto
``piezo_msgs/PiezoModel`` (see ``piezo_ros.conversions``).
"""
import copy
import math
import os

import yaml

from .validation import PiezoValueError, read_yaml

__all__ = ["SCHEMA_VERSION", "default_model_dict", "validate_model", "load_model", "save_model",
           "DEFAULT_MODEL_PATH"]

SCHEMA_VERSION = 1
DEFAULT_MODEL_PATH = os.path.join(os.path.dirname(__file__), "profiles", "paper_model.yaml")

_REQUIRED = {
    "bouc_wen": ("alpha", "beta", "gamma", "d"),
    "linear": ("num", "den"),
    "pi": ("kp", "ki"),
    "pi_without_notch": ("kp", "ki"),
    "limits": ("u_min_v", "u_max_v", "slew_rate_v_per_s"),
}


def default_model_dict():
    """A deep copy of the paper's model (its stated values) as a model dict."""
    with open(DEFAULT_MODEL_PATH, encoding="utf-8") as f:
        return validate_model(yaml.safe_load(f), DEFAULT_MODEL_PATH)


def _num(path, v, low=-math.inf, high=math.inf, allow_inf=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PiezoValueError("model %s must be a number, got %r" % (path, v))
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise PiezoValueError("model %s must be finite, got %r" % (path, v))
    if not low <= v <= high:
        raise PiezoValueError("model %s must lie in [%g, %g], got %r" % (path, low, high, v))
    return v


def _list(path, v):
    if not isinstance(v, (list, tuple)) or not v:
        raise PiezoValueError("model %s must be a non-empty list of numbers, got %r" % (path, v))
    return [_num("%s[%d]" % (path, i), x) for i, x in enumerate(v)]


def validate_model(doc, where="model"):
    """Check a model dict; return a normalised deep copy.

    Raises
    ------
    PiezoValueError
        Naming the missing or bad key (``where`` says which file or message).
    """
    if not isinstance(doc, dict):
        raise PiezoValueError("%s: a model must be a mapping, got %s" % (where, type(doc).__name__))
    m = copy.deepcopy(doc)
    try:
        sv = m.get("schema_version")
        if sv != SCHEMA_VERSION:
            raise PiezoValueError("schema_version must be %d, got %r" % (SCHEMA_VERSION, sv))
        m["model_version"] = int(_num("model_version", m.get("model_version", 0), 0, 2**31 - 1))
        m["source"] = str(m.get("source", ""))
        m["sample_rate_hz"] = _num("sample_rate_hz", m.get("sample_rate_hz"), 100.0, 1e7)
        m["loop_delay_samples"] = int(_num("loop_delay_samples", m.get("loop_delay_samples", 0), 0, 32))
        for sec, keys in _REQUIRED.items():
            if not isinstance(m.get(sec), dict):
                raise PiezoValueError("missing section '%s'" % sec)
            for k in keys:
                if k not in m[sec]:
                    raise PiezoValueError("missing key '%s.%s'" % (sec, k))
        bw = m["bouc_wen"]
        bw["alpha"] = _num("bouc_wen.alpha", bw["alpha"], 1e-12)
        bw["beta"] = _num("bouc_wen.beta", bw["beta"], 0.0)
        bw["gamma"] = _num("bouc_wen.gamma", bw["gamma"])
        bw["d"] = _num("bouc_wen.d", bw["d"], 1e-12)
        if abs(bw["gamma"]) > bw["beta"]:
            raise PiezoValueError("bouc_wen needs |gamma| <= beta")
        if "fitness" in bw:
            bw["fitness"] = _num("bouc_wen.fitness", bw["fitness"], 0.0)
        lin = m["linear"]
        lin["num"] = _list("linear.num", lin["num"])
        lin["den"] = _list("linear.den", lin["den"])
        if len(lin["num"]) > len(lin["den"]):
            raise PiezoValueError("linear model must be proper (len(num) <= len(den))")
        for k in ("f_n_hz", "zeta"):
            if k in lin:
                lin[k] = _num("linear.%s" % k, lin[k], 0.0)
        inv = m.setdefault("inverse", {})
        inv["method"] = str(inv.get("method", "exact"))
        if inv["method"] not in ("exact", "epsilon"):
            raise PiezoValueError("inverse.method must be 'exact' or 'epsilon', got %r" % inv["method"])
        inv["epsilon_s"] = _num("inverse.epsilon_s", inv.get("epsilon_s", 1e-4), 1e-9, 1.0)
        inv["preview_samples"] = _num("inverse.preview_samples", inv.get("preview_samples", 0.0), 0.0, 64.0)
        notches = m.setdefault("notches", [])
        if not isinstance(notches, list):
            raise PiezoValueError("notches must be a list")
        for i, n in enumerate(notches):
            if not isinstance(n, dict):
                raise PiezoValueError("notches[%d] must be a mapping" % i)
            for k in ("zeta_n", "f_n_hz", "zeta_d", "f_d_hz"):
                if k not in n:
                    raise PiezoValueError("missing key 'notches[%d].%s'" % (i, k))
                n[k] = _num("notches[%d].%s" % (i, k), n[k], 0.0)
            if n.get("k") is None:
                n["k"] = (n["f_d_hz"] / n["f_n_hz"]) ** 2
            n["k"] = _num("notches[%d].k" % i, n["k"], 1e-12)
        for sec in ("pi", "pi_without_notch", "pi_tuned", "pi_quiet"):
            if sec not in m or m[sec] is None:
                m.pop(sec, None)
                continue
            for k in ("kp", "ki"):
                m[sec][k] = _num("%s.%s" % (sec, k), m[sec][k], 0.0)
        aw = m.setdefault("anti_windup", {})
        aw["mode"] = str(aw.get("mode", "conditional"))
        if aw["mode"] not in ("none", "conditional", "back_calculation"):
            raise PiezoValueError("anti_windup.mode must be none, conditional or back_calculation, got %r"
                                  % aw["mode"])
        aw["kb"] = _num("anti_windup.kb", aw.get("kb", 0.0), 0.0)
        lim = m["limits"]
        lim["u_min_v"] = _num("limits.u_min_v", lim["u_min_v"])
        lim["u_max_v"] = _num("limits.u_max_v", lim["u_max_v"])
        if not lim["u_min_v"] < lim["u_max_v"]:
            raise PiezoValueError("limits need u_min_v < u_max_v")
        lim["slew_rate_v_per_s"] = _num("limits.slew_rate_v_per_s", lim["slew_rate_v_per_s"], 1e-9, allow_inf=True)
        frf = m.get("frf")
        if frf is None or frf == {}:
            m.pop("frf", None)
        else:
            if not isinstance(frf, dict):
                raise PiezoValueError("frf must be a mapping {f_hz, re, im, coherence}")
            for k in ("f_hz", "re", "im", "coherence"):
                if k not in frf:
                    raise PiezoValueError("missing key 'frf.%s'" % k)
                frf[k] = _list("frf.%s" % k, frf[k])
            if len({len(frf[k]) for k in ("f_hz", "re", "im", "coherence")}) != 1:
                raise PiezoValueError("frf.f_hz, re, im and coherence must have one length")
    except PiezoValueError as exc:
        raise PiezoValueError("%s: %s" % (where, exc)) from None
    except (TypeError, KeyError) as exc:
        raise PiezoValueError("%s: malformed model (%s)" % (where, exc)) from None
    return m


def load_model(path):
    """Read and validate a model YAML file."""
    return validate_model(read_yaml(path, "model file"), path)


def save_model(model, path):
    """Validate and write a model YAML file (atomically: temp file + rename)."""
    m = validate_model(model, path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("# Identified piezo stage model (piezo_core.model_file, schema %d). Units in key names.\n"
                % SCHEMA_VERSION)
        yaml.safe_dump(m, f, sort_keys=False, default_flow_style=None)
    os.replace(tmp, path)
    return m
