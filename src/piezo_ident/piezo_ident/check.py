"""Check a model against the stage as it is now: has the first mode moved since identification?

A sample mounted on the platform, a holder swapped, a stage re-clamped: the first mode moves and the
notch and G^-1 of the model no longer sit on it.  The loop tolerates a little of that (see
``identification.mode_shift_tolerance`` of the model, ``piezo_feedback.loop_analysis.mass_tolerance``)
and goes unstable past it.  :func:`check_first_mode` measures the frequency response in **open
loop** -- safe whatever the loop would do -- with identification's own noise excitation through the
model's H^-1 (shorter by default: 4 s), fits it as identification does, and compares the first mode
with the model's: how far it moved, and whether each controller's loop still tolerates that.

Nothing here reads a stage profile: ``runner`` is any :class:`piezo_ident.identify.ExperimentRunner`
(the simulated stage, the loop node through a session, hardware).
"""
import math

from piezo_core.bouc_wen import BoucWenParams
from piezo_core.controller_table import CONTROLLERS
from piezo_core.validation import PiezoValueError
from piezo_feedback.loop_analysis import describe_tolerance, model_design

from .identify import IdentificationSettings, fit_dynamics, mode_shift_tolerance, model_modes

__all__ = ["check_first_mode", "check_settings", "identification_verdict", "DETUNED_PCT"]

DETUNED_PCT = 1.0          # a shift beyond this is worth a warning even inside the tolerance
SEED_OFFSET = 1000         # the check's noise is not identification's: an independent record
# the closed loops with the model's notches (their tolerance is the model's): pi_notch, composite, composite_tuned,
# composite_quiet
_CHECKED = [(k.name, k.gains) for k in CONTROLLERS.values() if k.feedback and k.notch]


def check_settings(model):
    """The check's default ``IdentificationSettings`` fields for ``model``: its rate and delay, a
    4 s record, noise of another seed than identification's."""
    return {"sample_rate_hz": float(model["sample_rate_hz"]), "loop_delay_samples": int(model["loop_delay_samples"]),
            "noise_duration_s": 4.0, "nperseg": 16384, "seed": IdentificationSettings().seed + SEED_OFFSET}


def _within(shift_pct, t):
    if "error" in t:
        return False
    if shift_pct < 0:
        lim = t.get("f_shift_down_pct")
        return lim is None or -shift_pct < lim
    lim = t.get("f_shift_up_pct")
    return lim is None or shift_pct < lim


def check_first_mode(runner, model, settings=None):
    """Measure the first mode now and compare it with ``model``'s.

    Returns a dict: ``f_model_hz``, ``f_measured_hz``, ``zeta_measured``, ``shift_pct`` (measured
    over model, - 1, in %), ``order`` of the fit, ``controllers`` ({name: {"tolerance": text,
    "within": bool}} for each closed loop with the notches: pi_notch, composite, composite_tuned,
    composite_quiet, where the model has its gains) and ``warnings``: the mode moved
    beyond what a controller's loop tolerates (do not close that loop: identify again), or by more
    than ``DETUNED_PCT`` inside it (the notch and G^-1 are detuned: tracking near the mode suffers).
    ``settings``: ``IdentificationSettings`` of the record (default :func:`check_settings`).
    ``basis`` is "check".
    Raises PiezoValueError if the measurement finds no resonance."""
    s = settings if settings is not None else IdentificationSettings(**check_settings(model))
    bw = model["bouc_wen"]
    _, _, lf, order = fit_dynamics(runner, s, BoucWenParams(bw["alpha"], bw["beta"], bw["gamma"], bw["d"]))
    measured = model_modes(lf.den)
    known = model_modes(model["linear"]["den"])
    if not measured or not known:
        raise PiezoValueError("no resonance in the %s: cannot compare first modes"
                              % ("measured response" if not measured else "model"))
    (f_now, z_now), (f_model, _) = measured[0], known[0]
    return _verdict(model, f_model, f_now, z_now, order["order"], "check")


def identification_verdict(model):
    """The verdict a model's own identification gives it: the first mode it measured is the one the
    model holds (shift 0), so each checked loop is within its tolerance unless that loop was found
    unstable on the model itself.  ``basis`` "identification" (a model check's is "check").  The
    ident node publishes it with every model it identifies, so that a loop requiring a measured model
    (``GuardParams.require_model_check``) closes on it.  Raises PiezoValueError if the model has no
    resonance."""
    modes = model_modes(model["linear"]["den"])
    if not modes:
        raise PiezoValueError("no resonance in the model: no first mode to give its verdict on")
    f, z = modes[0]
    return _verdict(model, f, f, z, len(model["linear"]["den"]) - 1, "identification")


def _verdict(model, f_model, f_now, z_now, order, basis):
    shift = 100.0 * (f_now / f_model - 1.0)
    if not math.isfinite(shift):
        raise PiezoValueError("the first-mode comparison is not finite (%r Hz measured)" % f_now)
    ident = model.get("identification", {})
    # a tolerance stored before identification had the hysteresis' gain in the loop (no
    # ``hysteresis_gain_um_per_v``) was computed on G alone, optimistic: computed again here
    stored = ident.get("mode_shift_tolerance", {}) if "hysteresis_gain_um_per_v" in ident else {}
    out = {"f_model_hz": f_model, "f_measured_hz": f_now, "zeta_measured": z_now, "shift_pct": shift,
           "order": int(order), "controllers": {}, "warnings": [], "basis": basis}
    beyond = []
    for ctrl, key in _CHECKED:
        if key not in model:
            continue
        t = stored.get(key) or mode_shift_tolerance(model_design(model, key))
        ok = _within(shift, t)
        out["controllers"][ctrl] = {"tolerance": describe_tolerance(t), "within": ok}
        if not ok:
            beyond.append("%s (%s)" % (ctrl, describe_tolerance(t)))
    moved = "the first mode moved %+.1f %% (%.2f -> %.2f Hz)" % (shift, f_model, f_now)
    if beyond:
        out["warnings"].append("%s, beyond what the loop of %s tolerates: do not close it on this model, identify "
                               "again" % (moved, ", ".join(beyond)))
    elif abs(shift) > DETUNED_PCT:
        out["warnings"].append("%s: every loop still tolerates it, but the notch and G^-1 are detuned and tracking "
                               "near the mode suffers: identify again, or learn the scan (ILC)" % moved)
    return out
