"""Sensor guard and safe ramp: what the loop does when its measurement cannot be trusted (ROS-free).

Every sample, before the controller uses the measurement y_k, the guard checks it:

=================  =============================================  ==============================
fault              condition                                      detected
=================  =============================================  ==============================
``nonfinite``      y_k is NaN or inf (a converter/driver error)   at that sample (0 samples late)
``range``          y_k outside [y_min, y_max] (a railed ADC, a    at that sample (0 samples late)
                   broken bridge)
``stuck``          y_k bit-identical for ``stuck_samples``        ``stuck_samples - 1`` samples
                   samples in a row (a frozen converter, a lost   after the signal froze
                   signal); 0 disables the check, which relies
                   on sensor noise, as every real strain gauge
                   has
=================  =============================================  ==============================

In closed loop the guard also watches the loop itself:

=================  =============================================  ==============================
``following``      the rms tracking error r_k - y_k over the      when the exponentially
                   last ``following_error_window_s`` (an          weighted mean of (r - y)^2
                   exponential window) exceeds                    crosses the limit squared
                   ``following_error_um``: an unstable loop (a
                   limit cycle at the voltage limits), a stage
                   that no longer responds as its model says;
                   0 disables the check
``growth``         what does not repeat of the error grows        at the end of the window where
                   geometrically (``growth_factor`` over          the rule holds (one block
                   ``growth_span_s``): an unstable loop while     later in the loop)
                   its error is still far below the following-
                   error limit; :mod:`piezo_feedback.growth`,
                   watched block by block by the experiment
                   runner, which latches it with
                   :meth:`SensorGuard.trip`; 0 disables it
=================  =============================================  ==============================

From the faulty sample on the fault is latched (until the loop is reset; :meth:`SensorGuard.trip`
latches a stop from outside the same way): feedback and
feed-forward are ignored and the command ramps from its last value to ``safe_voltage_v`` at
``safe_slew_v_per_s`` (bounded, and inside the command range), then stays there.  Those samples
carry ``SENSOR_FAULT | SERVO_OFF`` (a following error: ``FOLLOWING_ERROR | SERVO_OFF``; a stop:
``SERVO_OFF``; growth: ``GROWING_ERROR | SERVO_OFF``) and, while ramping, ``SAFE_RAMP``.  Digital piezo controllers
behave so: high voltage goes to a safe level on a fatal error and never comes back by itself.
"""
import math
from collections import namedtuple
from dataclasses import dataclass

import numpy as np
from piezo_core import flags
from piezo_core.block import StateField
from piezo_core.jit import hot
from piezo_core.validation import (PiezoValueError, require_finite, require_int_in_range, require_positive)

__all__ = ["GuardParams", "SensorGuard", "GuardArrays", "guard_check", "guard_state_load", "guard_state_store",
           "safe_ramp", "soft_limit", "FAULT_NAMES", "FAULT_NONE", "FAULT_NONFINITE", "FAULT_RANGE", "FAULT_STUCK",
           "FAULT_STOP", "FAULT_FOLLOWING", "FAULT_GROWTH", "describe_fault", "following_check"]

FAULT_NONE, FAULT_NONFINITE, FAULT_RANGE, FAULT_STUCK, FAULT_STOP, FAULT_FOLLOWING, FAULT_GROWTH = range(7)
FAULT_NAMES = {FAULT_NONE: "none", FAULT_NONFINITE: "nonfinite", FAULT_RANGE: "range", FAULT_STUCK: "stuck",
               FAULT_STOP: "stop", FAULT_FOLLOWING: "following", FAULT_GROWTH: "growth"}
_FAULT_TEXT = {FAULT_NONFINITE: "measurement not finite (NaN/inf)",
               FAULT_RANGE: "measurement out of the sensor range",
               FAULT_STUCK: "measurement stuck (identical samples)"}

# parameter vector layout (GP_FE_LIM2: the following-error limit squared, 0 = off; GP_FE_A: the
# weight of a new sample in its exponential mean)
GP_YMIN, GP_YMAX, GP_STUCK, GP_SAFE_V, GP_SAFE_DU, GP_XMIN, GP_XMAX, GP_FE_LIM2, GP_FE_A = range(9)
GP_LEN = 9
# state vector layout: latched fault code, its sample index, run of identical samples, last sample,
# exponential mean of the squared following error
GS_FAULT, GS_AT, GS_COUNT, GS_YLAST, GS_FE = range(5)
GS_LEN = 5

# What the compiled loops take of a guard, as one argument: parameter vector and state.
GuardArrays = namedtuple("GuardArrays", ["params", "state"])

_FAULT_FLAGS = flags.SENSOR_FAULT | flags.SERVO_OFF


@dataclass(frozen=True)
class GuardParams:
    """Sensor checks and the safe state of the loop.

    Parameters
    ----------
    y_min_um, y_max_um : float
        Valid measurement range, um (a reading outside is a fault).
    stuck_samples : int
        Identical readings in a row that make a stuck sensor (0: no check; >= 2 otherwise).
    safe_voltage_v : float
        Where the command goes on a fault, V.
    safe_slew_v_per_s : float
        Slew rate of the ramp there, V/s.
    sample_rate_hz : float
    soft_min_um, soft_max_um : float
        Position soft limits: the reference the feedback tracks is clipped to them, those samples
        flagged SOFT_LIMIT (default +-inf: none).
    following_error_um : float
        Closed loop: the rms following error (reference - measurement) that trips the servo off, um
        (0: no check).  The default, 6 um, is 40 % of the paper stage's travel: the worst loop of
        the full campaign that is stable (``pi_notch`` on ``realistic``'s 150 Hz sine of 2 um,
        beyond its bandwidth) has 3.8 um rms, a limit cycle at the voltage limits over 20 um.
    following_error_window_s : float
        The time constant of the exponential window the rms is taken over, s (default 50 ms: on
        ``paper_stage`` a 10 um step under ``pi_notch`` peaks at 2.2 um rms, while the paper's
        no-notch PI trips 0.15 s into a 40 Hz sine, as its limit cycle builds up).
    growth_factor : float
        Closed loop: the growth over ``growth_span_s`` of the error's non-repeating part that, rising
        in 8 of 10 windows and 4 times above its floor, trips the servo off
        (:mod:`piezo_feedback.growth`; > 1, or 0: no check; default 2).
    growth_span_s : float
        The span that growth is judged over, s (default 0.5 s; its windows are a tenth of it).
    require_model_check : bool
        Close a loop only on a model that has been measured against the stage since it was applied:
        by its own identification, or by a model check (``piezo_ident.check``).  A model loaded from
        a file or sent by a client -- the paper's stated one at start, yesterday's identification --
        runs open loop only, until a check measures it (default False: every model runs).
    """

    y_min_um: float = -24.9
    y_max_um: float = 24.9
    stuck_samples: int = 200
    safe_voltage_v: float = 0.0
    safe_slew_v_per_s: float = 2000.0
    sample_rate_hz: float = 20000.0
    soft_min_um: float = -math.inf
    soft_max_um: float = math.inf
    following_error_um: float = 6.0
    following_error_window_s: float = 0.05
    growth_factor: float = 2.0
    growth_span_s: float = 0.5
    require_model_check: bool = False

    def __post_init__(self):
        f = object.__setattr__
        if not isinstance(self.require_model_check, (bool, np.bool_)):
            raise PiezoValueError("guard require_model_check must be true or false, got %r"
                                  % (self.require_model_check,))
        f(self, "require_model_check", bool(self.require_model_check))
        f(self, "y_min_um", require_finite("guard y_min [um]", self.y_min_um))
        f(self, "y_max_um", require_finite("guard y_max [um]", self.y_max_um))
        if not self.y_min_um < self.y_max_um:
            raise PiezoValueError("guard range needs y_min < y_max, got [%g, %g] um" % (self.y_min_um, self.y_max_um))
        f(self, "stuck_samples", require_int_in_range("guard stuck_samples", self.stuck_samples, 0, 10 ** 7))
        if self.stuck_samples == 1:
            raise PiezoValueError("guard stuck_samples must be 0 (off) or >= 2")
        f(self, "safe_voltage_v", require_finite("guard safe_voltage [V]", self.safe_voltage_v))
        f(self, "safe_slew_v_per_s", require_positive("guard safe_slew [V/s]", self.safe_slew_v_per_s))
        f(self, "sample_rate_hz", require_positive("guard sample_rate_hz [Hz]", self.sample_rate_hz))
        lo, hi = float(self.soft_min_um), float(self.soft_max_um)
        if math.isnan(lo) or math.isnan(hi) or not lo < hi:
            raise PiezoValueError("guard soft limits need soft_min < soft_max, got [%r, %r] um" % (lo, hi))
        f(self, "soft_min_um", lo)
        f(self, "soft_max_um", hi)
        fe = require_finite("guard following_error [um]", self.following_error_um)
        if fe < 0:
            raise PiezoValueError("guard following_error must be >= 0 um (0: off), got %r" % fe)
        f(self, "following_error_um", fe)
        w = require_positive("guard following_error_window [s]", self.following_error_window_s)
        if w * self.sample_rate_hz < 1.0:
            raise PiezoValueError("guard following_error_window %g s is shorter than one sample" % w)
        f(self, "following_error_window_s", w)
        g = require_finite("guard growth_factor", self.growth_factor)
        if not (g == 0.0 or g > 1.0):
            raise PiezoValueError("guard growth_factor must be > 1 (or 0: off), got %r" % g)
        f(self, "growth_factor", g)
        span = require_positive("guard growth_span [s]", self.growth_span_s)
        if span * self.sample_rate_hz < 10:
            raise PiezoValueError("guard growth_span %g s is shorter than ten samples" % span)
        f(self, "growth_span_s", span)

    @classmethod
    def for_stage(cls, stage_params, **changes):
        """Defaults for a simulated stage: its ADC range less 0.4 % (a railed converter is a
        fault), the stuck check only if its sensor is noisy."""
        lo, hi = stage_params.adc_range_um
        m = 0.002 * (hi - lo)
        d = dict(y_min_um=lo + m, y_max_um=hi - m, stuck_samples=200 if stage_params.noise_std_um > 0 else 0,
                 safe_voltage_v=stage_params.dac_range_v[0], sample_rate_hz=stage_params.sample_rate_hz)
        d.update(changes)
        return cls(**d)

    def param_vector(self):
        p = np.zeros(GP_LEN)
        p[GP_YMIN], p[GP_YMAX] = self.y_min_um, self.y_max_um
        p[GP_STUCK] = self.stuck_samples
        p[GP_SAFE_V] = self.safe_voltage_v
        p[GP_SAFE_DU] = self.safe_slew_v_per_s / self.sample_rate_hz
        p[GP_XMIN], p[GP_XMAX] = self.soft_min_um, self.soft_max_um
        p[GP_FE_LIM2] = self.following_error_um ** 2
        p[GP_FE_A] = 1.0 / (self.following_error_window_s * self.sample_rate_hz)
        return p


def describe_fault(code, at_sample):
    """Human-readable reason of a latched fault."""
    if code == FAULT_NONE:
        return "no fault"
    if code == FAULT_STOP:
        return "stopped at sample %d" % at_sample
    if code == FAULT_GROWTH:
        return ("growing error at sample %d: what does not repeat of the error grew geometrically (an unstable "
                "loop)" % at_sample)
    if code == FAULT_FOLLOWING:
        return ("following error at sample %d: the rms tracking error exceeded the guard's limit (an unstable "
                "loop, or a stage that no longer responds as its model says)" % at_sample)
    return "sensor fault at sample %d: %s" % (at_sample, _FAULT_TEXT.get(int(code), "code %d" % code))


class SensorGuard:
    """Parameters and state of the guard of one loop (its kernel reads and writes them)."""

    def __init__(self, params):
        if not isinstance(params, GuardParams):
            raise PiezoValueError("SensorGuard needs GuardParams")
        self.params = params
        self.gp = params.param_vector()
        self.gs = np.zeros(GS_LEN)
        self.arrays = GuardArrays(self.gp, self.gs)       # for the compiled loops (shared, not copied)
        self.reset()

    def reset(self):
        """Clear a latched fault, the stuck counter and the following-error mean."""
        self.gs[:] = 0.0
        self.gs[GS_YLAST] = math.nan

    def trip(self, sample_index, code=FAULT_STOP):
        """Latch a stop from outside (a node gone, shutdown; ``code`` FAULT_GROWTH: the growth guard):
        from the next sample the command ramps to the safe voltage exactly as after a sensor fault."""
        if code not in (FAULT_STOP, FAULT_GROWTH):
            raise PiezoValueError("a trip from outside is FAULT_STOP or FAULT_GROWTH, got %r" % (code,))
        if self.fault == FAULT_NONE:
            self.gs[GS_FAULT] = code
            self.gs[GS_AT] = sample_index

    fault = StateField("gs", GS_FAULT, "latched fault code (0: none)", int)
    fault_sample = StateField("gs", GS_AT, "sample at which the fault latched", int)
    following_error_rms = property(lambda self: math.sqrt(self.gs[GS_FE]),
                                   doc="the rms following error over the window now, um (closed loop)")

    def describe(self):
        return describe_fault(self.fault, self.fault_sample)

    def get_state(self):
        return self.gs.copy()

    def set_state(self, state):
        state = np.asarray(state, dtype=float)
        if state.shape != self.gs.shape:
            raise PiezoValueError("guard state must have %d values" % self.gs.size)
        self.gs[:] = state


@hot
def guard_check(gp, fault, count, ylast, y):
    """The fault code of measurement ``y`` (0: good) and the updated (count, ylast)."""
    if math.isnan(y) or math.isinf(y):
        return FAULT_NONFINITE, count, ylast
    if y < gp[GP_YMIN] or y > gp[GP_YMAX]:
        return FAULT_RANGE, count, ylast
    if y == ylast:
        count += 1
    else:
        count = 0
    n = gp[GP_STUCK]
    if n > 0.0 and count + 1 >= n:
        return FAULT_STUCK, count, y
    return FAULT_NONE, count, y


@hot
def following_check(gp, fe, e):
    """The following-error mean after error ``e`` (um) and its fault code (FAULT_FOLLOWING or 0)."""
    fe += gp[GP_FE_A] * (e * e - fe)
    if gp[GP_FE_LIM2] > 0.0 and fe > gp[GP_FE_LIM2]:
        return fe, FAULT_FOLLOWING
    return fe, FAULT_NONE


@hot
def guard_state_load(gs):
    """(fault, count, ylast, fe) of a guard state vector (the fault's sample is written when it latches)."""
    return int(gs[GS_FAULT]), gs[GS_COUNT], gs[GS_YLAST], gs[GS_FE]


@hot
def guard_state_store(gs, fault, count, ylast, fe, fault_sample):
    """Write the scalar state back; ``fault_sample`` is where a fault latched (-1: keep)."""
    gs[GS_FAULT], gs[GS_COUNT], gs[GS_YLAST], gs[GS_FE] = fault, count, ylast, fe
    if fault_sample >= 0:
        gs[GS_AT] = fault_sample


@hot
def soft_limit(gp, r):
    """The reference clipped to the position soft limits: (r, flags)."""
    if r > gp[GP_XMAX]:
        return gp[GP_XMAX], flags.SOFT_LIMIT
    if r < gp[GP_XMIN]:
        return gp[GP_XMIN], flags.SOFT_LIMIT
    return r, 0


@hot
def safe_ramp(gp, u_min, u_max, u_prev, fault):
    """One sample of the ramp to the safe voltage after latched ``fault``: (u, flags).

    Flags: SERVO_OFF; SENSOR_FAULT after a sensor fault, FOLLOWING_ERROR after a following error,
    GROWING_ERROR after growth (none more after a stop from outside); SAFE_RAMP while ramping."""
    if fault == FAULT_STOP:
        f = flags.SERVO_OFF
    elif fault == FAULT_FOLLOWING:
        f = flags.SERVO_OFF | flags.FOLLOWING_ERROR
    elif fault == FAULT_GROWTH:
        f = flags.SERVO_OFF | flags.GROWING_ERROR
    else:
        f = _FAULT_FLAGS
    target = min(max(gp[GP_SAFE_V], u_min), u_max)
    du = gp[GP_SAFE_DU]
    d = target - u_prev
    if d > du:
        return u_prev + du, f | flags.SAFE_RAMP
    if d < -du:
        return u_prev - du, f | flags.SAFE_RAMP
    return target, f
