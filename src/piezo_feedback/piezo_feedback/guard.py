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

From the faulty sample on the fault is latched (until the loop is reset; :meth:`SensorGuard.trip`
latches a stop from outside the same way): feedback and
feed-forward are ignored and the command ramps from its last value to ``safe_voltage_v`` at
``safe_slew_v_per_s`` (bounded, and inside the command range), then stays there.  Those samples
carry ``SENSOR_FAULT | SERVO_OFF`` and, while ramping, ``SAFE_RAMP``.  Digital piezo controllers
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
           "FAULT_STOP", "describe_fault"]

FAULT_NONE, FAULT_NONFINITE, FAULT_RANGE, FAULT_STUCK, FAULT_STOP = 0, 1, 2, 3, 4
FAULT_NAMES = {FAULT_NONE: "none", FAULT_NONFINITE: "nonfinite", FAULT_RANGE: "range", FAULT_STUCK: "stuck",
               FAULT_STOP: "stop"}
_FAULT_TEXT = {FAULT_NONFINITE: "measurement not finite (NaN/inf)",
               FAULT_RANGE: "measurement out of the sensor range",
               FAULT_STUCK: "measurement stuck (identical samples)"}

# parameter vector layout
GP_YMIN, GP_YMAX, GP_STUCK, GP_SAFE_V, GP_SAFE_DU, GP_XMIN, GP_XMAX = range(7)
GP_LEN = 7
# state vector layout: latched fault code, its sample index, run of identical samples, last sample
GS_FAULT, GS_AT, GS_COUNT, GS_YLAST = range(4)
GS_LEN = 4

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
    """

    y_min_um: float = -24.9
    y_max_um: float = 24.9
    stuck_samples: int = 200
    safe_voltage_v: float = 0.0
    safe_slew_v_per_s: float = 2000.0
    sample_rate_hz: float = 20000.0
    soft_min_um: float = -math.inf
    soft_max_um: float = math.inf

    def __post_init__(self):
        f = object.__setattr__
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
        return p


def describe_fault(code, at_sample):
    """Human-readable reason of a latched fault."""
    if code == FAULT_NONE:
        return "no fault"
    if code == FAULT_STOP:
        return "stopped at sample %d" % at_sample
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
        """Clear a latched fault and the stuck counter."""
        self.gs[:] = 0.0
        self.gs[GS_YLAST] = math.nan

    def trip(self, sample_index):
        """Latch a stop from outside (a node gone, shutdown): from the next sample the command ramps
        to the safe voltage exactly as after a sensor fault."""
        if self.fault == FAULT_NONE:
            self.gs[GS_FAULT] = FAULT_STOP
            self.gs[GS_AT] = sample_index

    fault = StateField("gs", GS_FAULT, "latched fault code (0: none)", int)
    fault_sample = StateField("gs", GS_AT, "sample at which the fault latched", int)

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
def guard_state_load(gs):
    """(fault, count, ylast) of a guard state vector (the fault's sample is written when it latches)."""
    return int(gs[GS_FAULT]), gs[GS_COUNT], gs[GS_YLAST]


@hot
def guard_state_store(gs, fault, count, ylast, fault_sample):
    """Write the scalar state back; ``fault_sample`` is where a fault latched (-1: keep)."""
    gs[GS_FAULT], gs[GS_COUNT], gs[GS_YLAST] = fault, count, ylast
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

    Flags: SERVO_OFF, SENSOR_FAULT unless the fault is a stop from outside, SAFE_RAMP while ramping."""
    f = flags.SERVO_OFF if fault == FAULT_STOP else _FAULT_FLAGS
    target = min(max(gp[GP_SAFE_V], u_min), u_max)
    du = gp[GP_SAFE_DU]
    d = target - u_prev
    if d > du:
        return u_prev + du, f | flags.SAFE_RAMP
    if d < -du:
        return u_prev - du, f | flags.SAFE_RAMP
    return target, f
