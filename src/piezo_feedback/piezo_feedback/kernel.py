"""The sample-synchronous loop kernel: N samples of the closed (or open) loop in one call.

Per sample k, in the order of the paper's Fig. 2 and of a real digital controller::

    y_k  = stage measurement (strain gauge + ADC)
    guard: y_k NaN/inf, out of range or stuck -> latched fault: u ramps to the safe voltage
    e_k  = sat(y_r,k) - y_k       (sat: optional position soft limits; telemetry error = y_k - y_r,k)
    guard (closed loop): rms of y_r,k - y_k over its window above the limit -> latched fault, as above
    u_k  = limits(u_ff,k + PI(N_f(e_k)))            (closed loop)
    u_k  = limits(u_ff,k)                           (open loop: a voltage waveform to the stage)
    stage advances one sample with u_k

All state lives in arrays owned by the caller and is updated in place, so running a record
in chunks gives bit-for-bit what one call gives, and any state can be saved and restored.
Nothing allocates per sample (numba-compiled).  The combined executor node and the plant
target emulator both run :func:`run_loop`.
"""
from collections import namedtuple

import numpy as np
from piezo_core import flags
from piezo_core.jit import kernel
from piezo_core.sos import SosFilter, sos_step
from piezo_core.stage import (SimulatedStage, block_noise, stage_measure, stage_position, stage_state_load,
                              stage_state_store, stage_step)
from piezo_core.validation import PiezoValueError, require_finite_array

from .guard import (GuardParams, SensorGuard, following_check, guard_check, guard_state_load, guard_state_store,
                    safe_ramp, soft_limit)
from .notch import NotchFilter
from .pi import (PIController, PIParams, limit_command, pi_integral_next, pi_params_load, pi_state_load,
                 pi_state_store)
from piezo_core.block import StatefulBlock

__all__ = ["run_loop", "ClosedLoop", "LoopRecord", "LoopOutputs", "MODE_CLOSED", "MODE_OPEN", "FLAG_SERVO_OFF"]

MODE_CLOSED = 0
MODE_OPEN = 1
FLAG_SERVO_OFF = flags.SERVO_OFF

# The kernel's per-sample outputs: command u (V), measurement y (um), true position x (um), flags.
LoopOutputs = namedtuple("LoopOutputs", ["u", "y", "x", "flags"])


@kernel
def run_loop(mode, r, uff, notch, pi, guard, stage, noise, out):
    """Run ``r.shape[0]`` samples: r (um), uff (V) in; :class:`LoopOutputs` ``out`` filled.

    The blocks come as named bundles of their arrays: ``notch`` (``piezo_core.sos.SosArrays``),
    ``pi`` (``piezo_feedback.pi.PIArrays``), ``guard`` (``piezo_feedback.guard.GuardArrays``: once
    it latches a fault, the command ramps to the safe voltage whatever the mode) and ``stage``
    (``piezo_core.stage.StageArrays``); each module alone knows its vectors' layout.

    Scalar state (PI integral and last command, stage hysteresis, amplifier voltage, creep,
    delay-line head, sample index, guard counters and following-error mean) lives in locals and
    is written back once per call; vector state (notch ``zi``, stage linear state and delay line) is updated in place.
    ``noise`` is scratch of r's length (the block's sensor noise is drawn before the sample
    loop).  Nothing is allocated.
    """
    sos, z = notch.sos, notch.zi
    sp, A, B, C, xt = stage.p, stage.A, stage.B, stage.C, stage.xt
    gp, gs = guard.params, guard.state
    x, ring, hs, k, h, vp, c, head = stage_state_load(stage)
    kp, ki, dt, kb, u_min, u_max, du, aw = pi_params_load(pi.params)
    integral, u_prev = pi_state_load(pi.state)
    fault, count, ylast, fe = guard_state_load(gs)
    fault_at = -1
    u_out, y_out, x_out, flags_out = out.u, out.y, out.x, out.flags
    n = r.shape[0]
    block_noise(sp, k, noise, n)
    xpos = stage_position(C, x)
    for i in range(n):
        y = stage_measure(sp, xpos, noise[i], k)
        if fault == 0:
            fault, count, ylast = guard_check(gp, fault, count, ylast, y)
            if fault != 0:
                fault_at = k
        if fault != 0:
            u, f = safe_ramp(gp, u_min, u_max, u_prev, fault)
        elif mode == MODE_CLOSED:
            ri, fs = soft_limit(gp, r[i])
            d = ri - y
            fe, fault = following_check(gp, fe, d)
            if fault != 0:                          # the loop itself is the fault: ramp from this sample
                fault_at = k
                u, f = safe_ramp(gp, u_min, u_max, u_prev, fault)
            else:
                e = sos_step(sos, z, d)
                u_unsat = uff[i] + kp * e + integral
                u, f = limit_command(u_min, u_max, du, u_prev, u_unsat)
                f |= fs
                integral = pi_integral_next(integral, e, u, u_unsat, ki, kb, dt, aw)
        else:
            u, f = limit_command(u_min, u_max, du, u_prev, uff[i])
            f |= FLAG_SERVO_OFF
            fe = 0.0                                # no servo, nothing followed: the window starts again
        u_prev = u
        u_out[i] = u
        y_out[i] = y
        x_out[i] = xpos
        flags_out[i] = f
        h, vp, c, head = stage_step(sp, A, B, x, xt, ring, hs, h, vp, c, head, u)
        k += 1
        xpos = stage_position(C, x)
    pi_state_store(pi.state, integral, u_prev)
    guard_state_store(gs, fault, count, ylast, fe, fault_at)
    stage_state_store(stage.s, k, h, vp, c, head)


class LoopRecord:
    """Arrays of one run: reference, u_ff, u_fb, u (V), y measured, x true, error = y - r (um), flags."""

    __slots__ = ("reference_um", "u_ff_v", "u_fb_v", "u_v", "position_um", "true_position_um", "error_um",
                 "flags", "first_sample")

    def __init__(self, first_sample, r, uff, u, y, x, flags):
        self.first_sample = int(first_sample)
        self.reference_um = r
        self.u_ff_v = uff
        self.u_v = u
        self.u_fb_v = u - uff
        self.position_um = y
        self.true_position_um = x
        self.error_um = y - r
        self.flags = flags

    def __len__(self):
        return self.reference_um.shape[0]

    @staticmethod
    def concatenate(records):
        records = list(records)
        if not records:
            raise PiezoValueError("no records to concatenate")

        def cat(name):
            parts = [getattr(r, name) for r in records]
            return None if any(p is None for p in parts) else np.concatenate(parts)
        return LoopRecord(records[0].first_sample, cat("reference_um"), cat("u_ff_v"), cat("u_v"),
                          cat("position_um"), cat("true_position_um"), cat("flags"))


class ClosedLoop(StatefulBlock):
    """The loop of Fig. 2 around a simulated stage: notch + PI + limits + stage.

    Parameters
    ----------
    notch : NotchFilter (or any SosFilter, e.g. coefficients received by a target)
        Cascade in the error path (zero sections: no notch).
    pi : PIController
    stage : SimulatedStage
    guard : GuardParams, optional
        Sensor checks and safe state (default :meth:`GuardParams.for_stage`).
    """

    def __init__(self, notch, pi, stage, guard=None):
        if not (isinstance(notch, SosFilter) and isinstance(pi, PIController) and isinstance(stage, SimulatedStage)):
            raise PiezoValueError("ClosedLoop needs a NotchFilter (SosFilter), a PIController and a SimulatedStage")
        if abs(notch.sample_rate_hz - stage.params.sample_rate_hz) > 1e-9 or \
                abs(pi.params.sample_rate_hz - stage.params.sample_rate_hz) > 1e-9:
            raise PiezoValueError("notch, PI and stage must share one sample rate")
        self.notch = notch
        self.pi = pi
        self.stage = stage
        g = GuardParams.for_stage(stage.params) if guard is None else guard
        if not isinstance(g, GuardParams):
            raise PiezoValueError("guard must be GuardParams")
        if abs(g.sample_rate_hz - stage.params.sample_rate_hz) > 1e-9:
            raise PiezoValueError("guard and stage must share one sample rate")
        if not pi.params.u_min_v <= g.safe_voltage_v <= pi.params.u_max_v:
            raise PiezoValueError("safe voltage %g V is outside the command range [%g, %g] V"
                                  % (g.safe_voltage_v, pi.params.u_min_v, pi.params.u_max_v))
        self.guard = SensorGuard(g)
        self.reset()

    @property
    def sample_index(self):
        return self.stage.sample_index

    def reset(self, v0_v=None):
        """Stage at rest at ``v0_v`` (default its own), filters zero, PI bumpless at that voltage."""
        if v0_v is not None:
            self.stage.v0_v = v0_v
        self.stage.reset()
        self.notch.reset()
        self.pi.reset()
        self.guard.reset()
        self.pi.reset_bumpless(self.stage.amplifier_voltage_v)

    def servo_on_bumpless(self, u_ff_v=0.0):
        """Take over from the present command without a jump (integral absorbs the difference)."""
        self.notch.reset()
        self.pi.reset_bumpless(self.pi.last_command_v, 0.0, u_ff_v)

    def get_state(self):
        return {"notch": self.notch.get_state(), "pi": self.pi.get_state(), "stage": self.stage.get_state(),
                "guard": self.guard.get_state()}

    @property
    def fault(self):
        """Latched sensor fault code (0: none); :attr:`guard` describes it."""
        return self.guard.fault

    def set_state(self, state):
        if "guard" in state:
            self.guard.set_state(state["guard"])
        self.notch.set_state(state["notch"])
        self.pi.set_state(state["pi"])
        self.stage.set_state(state["stage"])

    def run(self, reference_um, u_ff_v=None, mode=MODE_CLOSED):
        """Run one chunk; returns a :class:`LoopRecord`.

        ``mode`` is MODE_CLOSED (feedback on) or MODE_OPEN (u = limits(u_ff), no feedback).
        """
        r = require_finite_array("reference [um]", reference_um, min_length=0)
        uff = np.zeros_like(r) if u_ff_v is None else require_finite_array("u_ff [V]", u_ff_v, min_length=0)
        if uff.shape != r.shape:
            raise PiezoValueError("reference (%d) and u_ff (%d) differ in length" % (r.size, uff.size))
        if mode not in (MODE_CLOSED, MODE_OPEN):
            raise PiezoValueError("mode must be MODE_CLOSED or MODE_OPEN, got %r" % (mode,))
        n = r.shape[0]
        first = self.sample_index
        out = LoopOutputs(np.empty(n), np.empty(n), np.empty(n), np.zeros(n, dtype=np.uint32))
        run_loop(mode, r, uff, self.notch.arrays, self.pi.arrays,
                 self.guard.arrays, self.stage.arrays, np.empty(n), out)
        return LoopRecord(first, r, uff, out.u, out.y, out.x, out.flags)

    def process(self, reference_um, u_ff_v=None):
        """Closed loop over a block: the measured position (um); :meth:`run` gives every signal."""
        return self.run(reference_um, u_ff_v).position_um

    @classmethod
    def from_design(cls, notch_sections, pi_params, stage="paper_stage", guard=None):
        """Build from notch sections (list of NotchParams), PIParams, a stage (or profile name) and
        optionally GuardParams."""
        st = stage if isinstance(stage, SimulatedStage) else SimulatedStage(stage)
        fs = st.params.sample_rate_hz
        if not isinstance(pi_params, PIParams):
            pi_params = PIParams(**dict(pi_params, sample_rate_hz=fs))
        return cls(NotchFilter(list(notch_sections), fs), PIController(pi_params), st, guard)
