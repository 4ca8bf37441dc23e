"""PI feedback controller of the paper (Eq. 9) with the command limits a real stage needs.

``C(s) = kp + ki / s`` is discretised with a forward-Euler integrator,
``C(z) = kp + ki T / (z - 1)``: the integral term of sample k holds the errors up to k - 1,
so the command of sample k needs no algebraic loop with the anti-windup.

Per sample (``e`` in um, all voltages in V)::

    u_unsat = u_ff + kp e + I
    u       = clip(clip(u_unsat, u_min, u_max), u_prev - S T, u_prev + S T)   # range, slew
    I      += T ki e                        if not winding up         (anti_windup "conditional")
    I      += T (ki e + kb (u - u_unsat))                            (anti_windup "back_calculation")

"Winding up" means the command is clipped and the error pushes it further into the clip.
:meth:`PIController.reset_bumpless` sets I so that the next command continues from the
present one (servo on, reset), whatever the error is at that moment.
"""
import math
from collections import namedtuple
from dataclasses import dataclass, asdict

import numpy as np
from piezo_core import flags
from piezo_core.jit import hot, kernel
from piezo_core.validation import (PiezoValueError, require_finite, require_finite_array, require_nonnegative,
                                   require_positive)
from piezo_core.block import StatefulBlock, StateField

__all__ = ["PIParams", "PIController", "PIArrays", "limit_command", "pi_integral_next", "pi_run",
           "pi_reset_bumpless", "pi_params_load", "pi_state_load", "pi_state_store", "ANTI_WINDUP_MODES",
           "FLAG_SATURATED", "FLAG_SLEW_LIMITED"]

ANTI_WINDUP_MODES = {"none": 0, "conditional": 1, "back_calculation": 2}
FLAG_SATURATED = flags.SATURATED
FLAG_SLEW_LIMITED = flags.SLEW_LIMITED

# parameter vector layout
PI_KP, PI_KI, PI_DT, PI_UMIN, PI_UMAX, PI_DUMAX, PI_AW, PI_KB = range(8)
PI_PLEN = 8
# state vector layout
PI_I, PI_UPREV = 0, 1
PI_SLEN = 2

# What the compiled loops take of a PI controller, as one argument: parameter vector and state.
PIArrays = namedtuple("PIArrays", ["params", "state"])


@dataclass(frozen=True)
class PIParams:
    """Gains, limits and anti-windup of the PI controller.

    Parameters
    ----------
    kp : float
        Proportional gain, V/um (>= 0).
    ki : float
        Integral gain, V/(um s) (>= 0).
    sample_rate_hz : float
    u_min_v, u_max_v : float
        Command range, V (the amplifier input range).
    slew_rate_v_per_s : float
        Command slew-rate limit, V/s (``inf``: none).
    anti_windup : {"conditional", "back_calculation", "none"}
    kb : float
        Back-calculation gain, 1/s (default ``ki / kp`` when kp > 0, a common choice).
    """

    kp: float
    ki: float
    sample_rate_hz: float = 20000.0
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    slew_rate_v_per_s: float = math.inf
    anti_windup: str = "conditional"
    kb: float = None

    def __post_init__(self):
        f = object.__setattr__
        f(self, "kp", require_nonnegative("PI kp [V/um]", self.kp))
        f(self, "ki", require_nonnegative("PI ki [V/(um s)]", self.ki))
        f(self, "sample_rate_hz", require_positive("PI sample_rate_hz [Hz]", self.sample_rate_hz))
        f(self, "u_min_v", require_finite("PI u_min [V]", self.u_min_v))
        f(self, "u_max_v", require_finite("PI u_max [V]", self.u_max_v))
        if not self.u_min_v < self.u_max_v:
            raise PiezoValueError("PI command range needs u_min < u_max, got [%g, %g] V"
                                  % (self.u_min_v, self.u_max_v))
        s = float(self.slew_rate_v_per_s)
        if math.isnan(s) or s <= 0:
            raise PiezoValueError("PI slew_rate must be > 0 V/s (inf for none), got %r" % self.slew_rate_v_per_s)
        f(self, "slew_rate_v_per_s", s)
        if self.anti_windup not in ANTI_WINDUP_MODES:
            raise PiezoValueError("PI anti_windup must be one of %s, got %r"
                                  % (", ".join(ANTI_WINDUP_MODES), self.anti_windup))
        if self.kb is None:
            f(self, "kb", self.ki / self.kp if self.kp > 0 else 0.0)
        else:
            f(self, "kb", require_nonnegative("PI kb [1/s]", self.kb))

    @property
    def dt_s(self):
        return 1.0 / self.sample_rate_hz

    def as_dict(self):
        return asdict(self)

    def wire_config(self):
        """The named PI values of the bridge protocol's CONFIG (``piezo_core.bridge_protocol.PI_FIELDS``)."""
        return {"kp": self.kp, "ki": self.ki, "dt_s": self.dt_s, "u_min_v": self.u_min_v, "u_max_v": self.u_max_v,
                "du_max_v": self.slew_rate_v_per_s * self.dt_s, "anti_windup": ANTI_WINDUP_MODES[self.anti_windup],
                "kb": self.kb}

    @classmethod
    def from_wire_config(cls, pi, sample_rate_hz):
        """Inverse of :meth:`wire_config` (raises PiezoValueError for values that make no PI)."""
        modes = {v: k for k, v in ANTI_WINDUP_MODES.items()}
        if pi["anti_windup"] not in modes:
            raise PiezoValueError("PI anti_windup code must be one of %s, got %r" % (sorted(modes), pi["anti_windup"]))
        if abs(pi["dt_s"] * sample_rate_hz - 1.0) > 1e-9:
            raise PiezoValueError("PI dt %g s does not match the sample rate %g Hz" % (pi["dt_s"], sample_rate_hz))
        du = float(pi["du_max_v"])
        return cls(kp=float(pi["kp"]), ki=float(pi["ki"]), sample_rate_hz=sample_rate_hz, u_min_v=float(pi["u_min_v"]),
                   u_max_v=float(pi["u_max_v"]), slew_rate_v_per_s=du * sample_rate_hz if np.isfinite(du) else math.inf,
                   anti_windup=modes[pi["anti_windup"]], kb=float(pi["kb"]))

    def param_vector(self):
        p = np.zeros(PI_PLEN)
        p[PI_KP], p[PI_KI], p[PI_DT] = self.kp, self.ki, self.dt_s
        p[PI_UMIN], p[PI_UMAX] = self.u_min_v, self.u_max_v
        p[PI_DUMAX] = self.slew_rate_v_per_s * self.dt_s
        p[PI_AW] = ANTI_WINDUP_MODES[self.anti_windup]
        p[PI_KB] = self.kb
        return p


@hot
def limit_command(u_min, u_max, du_max, u_prev, u_unsat):
    """Range, then slew limit (``du_max`` per sample); returns (u, flags)."""
    flags = 0
    u = u_unsat
    if u > u_max:
        u = u_max
        flags |= FLAG_SATURATED
    elif u < u_min:
        u = u_min
        flags |= FLAG_SATURATED
    if u > u_prev + du_max:
        u = u_prev + du_max
        flags |= FLAG_SLEW_LIMITED
    elif u < u_prev - du_max:
        u = u_prev - du_max
        flags |= FLAG_SLEW_LIMITED
    return u, flags


@hot
def pi_integral_next(integral, e, u, u_unsat, ki, kb, dt, aw):
    """Integral after a sample with error e, applied command u and unlimited command u_unsat."""
    if aw == 2:                                   # back-calculation
        return integral + dt * (ki * e + kb * (u - u_unsat))
    if aw == 1:                                   # conditional integration
        clip = u_unsat - u
        if (clip > 0.0 and e > 0.0) or (clip < 0.0 and e < 0.0):
            return integral
    return integral + dt * ki * e


@kernel
def pi_run(pp, ps, e, u_ff, out, flags):
    """PI over a block; state ``ps = [integral, u_prev]`` read once and written back once."""
    kp, ki, dt, kb, u_min, u_max, du, aw = pi_params_load(pp)
    integral, u_prev = pi_state_load(ps)
    for k in range(e.shape[0]):
        u_unsat = u_ff[k] + kp * e[k] + integral
        u, f = limit_command(u_min, u_max, du, u_prev, u_unsat)
        integral = pi_integral_next(integral, e[k], u, u_unsat, ki, kb, dt, aw)
        u_prev = u
        out[k] = u
        flags[k] = f
    pi_state_store(ps, integral, u_prev)


@hot
def pi_params_load(pp):
    """(kp, ki, dt, kb, u_min, u_max, du_max per sample, anti-windup code) of a parameter vector."""
    return pp[PI_KP], pp[PI_KI], pp[PI_DT], pp[PI_KB], pp[PI_UMIN], pp[PI_UMAX], pp[PI_DUMAX], int(pp[PI_AW])


@hot
def pi_state_load(ps):
    """(integral, u_prev) of a state vector."""
    return ps[PI_I], ps[PI_UPREV]


@hot
def pi_state_store(ps, integral, u_prev):
    ps[PI_I] = integral
    ps[PI_UPREV] = u_prev


def pi_reset_bumpless(pp, ps, u_now, e, u_ff):
    """Set the integral so that the next command equals ``u_now`` for error ``e``."""
    ps[PI_I] = u_now - u_ff - pp[PI_KP] * e
    ps[PI_UPREV] = u_now


class PIController(StatefulBlock):
    """Stateful PI block: error (um) in, command (V) out, limited and anti-windup protected.

    ``step(e, u_ff=0)`` returns the command u = limit(u_ff + PI(e)); the feedback part is
    ``u - u_ff``.  State: ``(integral_V, u_prev_V)``.
    """

    def __init__(self, params, u0_v=None):
        if isinstance(params, dict):
            params = PIParams(**params)
        if not isinstance(params, PIParams):
            raise PiezoValueError("params must be PIParams, got %r" % type(params).__name__)
        self.params = params
        self.pp = params.param_vector()
        self.ps = np.zeros(PI_SLEN)
        self.arrays = PIArrays(self.pp, self.ps)       # for the compiled loops (shared, not copied)
        self.u0_v = params.u_min_v if u0_v is None else require_finite("u0 [V]", u0_v)
        self.last_flags = 0
        self.reset()

    def reset(self):
        """Integral zero, previous command ``u0_v``."""
        self.ps[PI_I] = 0.0
        self.ps[PI_UPREV] = self.u0_v

    def reset_bumpless(self, u_now_v, e_um=0.0, u_ff_v=0.0):
        pi_reset_bumpless(self.pp, self.ps, require_finite("u_now [V]", u_now_v), require_finite("e [um]", e_um),
                          require_finite("u_ff [V]", u_ff_v))

    def limit_open_loop(self, u_ff_v):
        """Open loop (no feedback): the command limits applied to ``u_ff_v`` alone; returns (u, flags)."""
        u, f = limit_command(self.pp[PI_UMIN], self.pp[PI_UMAX], self.pp[PI_DUMAX], self.ps[PI_UPREV],
                             require_finite("u_ff [V]", u_ff_v))
        self.ps[PI_UPREV] = u
        return float(u), int(f)

    state_attr = "ps"
    integral_v = StateField("ps", PI_I, "integral term, V")
    last_command_v = StateField("ps", PI_UPREV, "the last command, V")

    def step(self, e, u_ff=0.0):
        out, _ = self.process(np.array([require_finite("e [um]", e)]), np.array([require_finite("u_ff [V]", u_ff)]),
                              return_flags=True)
        return float(out[0])

    def process(self, e, u_ff=None, return_flags=False):
        e = require_finite_array("error [um]", e, min_length=0)
        uff = np.zeros_like(e) if u_ff is None else require_finite_array("u_ff [V]", u_ff, min_length=0)
        if uff.shape != e.shape:
            raise PiezoValueError("e (%d) and u_ff (%d) differ in length" % (e.size, uff.size))
        out = np.empty_like(e)
        flags = np.zeros(e.shape, dtype=np.uint32)
        pi_run(self.pp, self.ps, e, uff, out, flags)
        self.last_flags = int(flags[-1]) if flags.size else 0
        return (out, flags) if return_flags else out
