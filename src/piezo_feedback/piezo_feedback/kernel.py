"""The sample-synchronous loop kernel: N samples of the closed (or open) loop in one call.

Per sample k, in the order of the paper's Fig. 2 and of a real digital controller::

    y_k  = stage measurement (strain gauge + ADC)
    e_k  = y_r,k - y_k                              (control error; telemetry stores x - x_d = -e_k)
    u_k  = limits(u_ff,k + PI(N_f(e_k)))            (closed loop)
    u_k  = limits(u_ff,k)                           (open loop: a voltage waveform to the stage)
    stage advances one sample with u_k

All state lives in arrays owned by the caller and is updated in place, so running a record
in chunks gives bit-for-bit what one call gives, and any state can be saved and restored.
Nothing allocates per sample (numba-compiled).  The combined executor node and the plant
target emulator both run :func:`run_loop`.
"""
import numpy as np
from piezo_core import flags
from piezo_core.jit import kernel
from piezo_core.sos import SosFilter, sos_step
from piezo_core.stage import (SimulatedStage, block_noise, stage_measure, stage_position, stage_state_load,
                              stage_state_store, stage_step)
from piezo_core.validation import PiezoValueError, require_finite_array

from .notch import NotchFilter
from .pi import (PI_DT, PI_I, PI_KB, PI_KI, PI_KP, PI_AW, PI_DUMAX, PI_UMAX, PI_UMIN, PI_UPREV, PIController,
                 PIParams, limit_command, pi_integral_next, pi_reset_bumpless)

__all__ = ["run_loop", "ClosedLoop", "LoopRecord", "MODE_CLOSED", "MODE_OPEN", "FLAG_SERVO_OFF"]

MODE_CLOSED = 0
MODE_OPEN = 1
FLAG_SERVO_OFF = flags.SERVO_OFF


@kernel
def run_loop(mode, r, uff, sos, zi, pp, ps, sp, A, B, C, ss, xt, noise, u_out, y_out, x_out, flags_out):
    """Run ``r.shape[0]`` samples: r (um), uff (V) in; u (V), y (um), true x (um), flags out.

    Scalar state (PI integral and last command, stage hysteresis, amplifier voltage, creep,
    delay-line head, sample index) lives in locals and is written back once per call; vector
    state (notch ``zi``, stage linear state and delay line inside ``ss``) is updated in place.
    ``xt`` is scratch of the stage state's length, ``noise`` scratch of r's length (the block's
    sensor noise is drawn before the sample loop).  Nothing is allocated.
    """
    x, ring, k, h, vp, c, head = stage_state_load(sp, ss, A.shape[0])
    z = zi
    kp, ki, dt, kb = pp[PI_KP], pp[PI_KI], pp[PI_DT], pp[PI_KB]
    u_min, u_max, du = pp[PI_UMIN], pp[PI_UMAX], pp[PI_DUMAX]
    aw = int(pp[PI_AW])
    integral, u_prev = ps[PI_I], ps[PI_UPREV]
    n = r.shape[0]
    block_noise(sp, k, noise, n)
    xpos = stage_position(C, x)
    for i in range(n):
        y = stage_measure(sp, xpos, noise[i])
        if mode == MODE_CLOSED:
            e = sos_step(sos, z, r[i] - y)
            u_unsat = uff[i] + kp * e + integral
            u, f = limit_command(u_min, u_max, du, u_prev, u_unsat)
            integral = pi_integral_next(integral, e, u, u_unsat, ki, kb, dt, aw)
        else:
            u, f = limit_command(u_min, u_max, du, u_prev, uff[i])
            f |= FLAG_SERVO_OFF
        u_prev = u
        u_out[i] = u
        y_out[i] = y
        x_out[i] = xpos
        flags_out[i] = f
        h, vp, c, head = stage_step(sp, A, B, x, xt, ring, h, vp, c, head, u)
        k += 1
        xpos = stage_position(C, x)
    ps[PI_I] = integral
    ps[PI_UPREV] = u_prev
    stage_state_store(ss, k, h, vp, c, head)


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
        cat = lambda name: np.concatenate([getattr(r, name) for r in records])  # noqa: E731
        return LoopRecord(records[0].first_sample, cat("reference_um"), cat("u_ff_v"), cat("u_v"),
                          cat("position_um"), cat("true_position_um"), cat("flags"))


class ClosedLoop:
    """The loop of Fig. 2 around a simulated stage: notch + PI + limits + stage.

    Parameters
    ----------
    notch : NotchFilter (or any SosFilter, e.g. coefficients received by a target)
        Cascade in the error path (zero sections: no notch).
    pi : PIController
    stage : SimulatedStage
    """

    def __init__(self, notch, pi, stage):
        if not isinstance(notch, SosFilter) or not isinstance(pi, PIController) or not isinstance(stage, SimulatedStage):
            raise PiezoValueError("ClosedLoop needs a NotchFilter (SosFilter), a PIController and a SimulatedStage")
        if abs(notch.sample_rate_hz - stage.params.sample_rate_hz) > 1e-9 or \
                abs(pi.params.sample_rate_hz - stage.params.sample_rate_hz) > 1e-9:
            raise PiezoValueError("notch, PI and stage must share one sample rate")
        self.notch = notch
        self.pi = pi
        self.stage = stage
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
        pi_reset_bumpless(self.pi.pp, self.pi.ps, float(self.stage.s[2]), 0.0, 0.0)

    def servo_on_bumpless(self, u_ff_v=0.0):
        """Take over from the present command without a jump (integral absorbs the difference)."""
        self.notch.reset()
        pi_reset_bumpless(self.pi.pp, self.pi.ps, float(self.pi.ps[PI_UPREV]), 0.0, float(u_ff_v))

    def get_state(self):
        return {"notch": self.notch.get_state(), "pi": self.pi.get_state(), "stage": self.stage.get_state()}

    def set_state(self, state):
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
        u = np.empty(n)
        y = np.empty(n)
        x = np.empty(n)
        flags = np.zeros(n, dtype=np.uint32)
        st = self.stage
        run_loop(mode, r, uff, self.notch.sos, self.notch.zi, self.pi.pp, self.pi.ps,
                 st.p, st.A, st.B, st.C, st.s, st.xt, np.empty(n), u, y, x, flags)
        return LoopRecord(first, r, uff, u, y, x, flags)

    @classmethod
    def from_design(cls, notch_sections, pi_params, stage="paper_stage"):
        """Build from notch sections (list of NotchParams), PIParams and a stage (or profile name)."""
        st = stage if isinstance(stage, SimulatedStage) else SimulatedStage(stage)
        fs = st.params.sample_rate_hz
        if not isinstance(pi_params, PIParams):
            pi_params = PIParams(**dict(pi_params, sample_rate_hz=fs))
        return cls(NotchFilter(list(notch_sections), fs), PIController(pi_params), st)
