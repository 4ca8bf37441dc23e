"""Model-based feed-forward u_ff = H^-1(G^-1(y_r)) (paper Eq. 7, Fig. 7) as one block.

The reference is known ahead, so the feed-forward may also look ahead: ``preview_samples``
evaluates the reference that many samples later, which cancels the loop's pure delay
(DAC + amplifier + ADC, ``loop_delay_samples``) and the half-sample lag of the zero-order
hold -- a delay G^-1 cannot invert.  The model file's ``inverse.preview_samples`` sets it.
"""

from piezo_core.bouc_wen import BoucWenParams
from piezo_core.model_file import validate_model
from piezo_core.signals import Signal
from piezo_core.validation import PiezoValueError, require_finite, require_in_range

from .hysteresis import DirectInverseCompensator
from .inverse_dynamics import InverseDynamics
from piezo_core.block import StatefulBlock

__all__ = ["FeedForward"]


class FeedForward(StatefulBlock):
    """H^-1 . G^-1 with the identified model.

    Parameters
    ----------
    model : dict
        A model dict (:mod:`piezo_core.model_file`).
    method : {"exact", "epsilon", None}
        G^-1 form; None takes the model's ``inverse.method``.  References without exact
        derivatives always use the epsilon form.
    preview_samples : float, optional
        Look-ahead in samples; None takes the model's ``inverse.preview_samples``.
    v0_v : float
        Voltage of the stage at rest when the feed-forward starts (the compensator's state).
    """

    def __init__(self, model, method=None, preview_samples=None, v0_v=0.0):
        self.model = validate_model(model)
        inv = self.model["inverse"]
        lin = self.model["linear"]
        fs = self.model["sample_rate_hz"]
        self.sample_rate_hz = fs
        self.method = inv["method"] if method is None else method
        self.preview_samples = inv["preview_samples"] if preview_samples is None else \
            require_in_range("preview_samples", preview_samples, 0.0, 64.0)
        self.bouc_wen = BoucWenParams(**{k: self.model["bouc_wen"][k] for k in ("alpha", "beta", "gamma", "d")})
        self.compensator = DirectInverseCompensator(self.bouc_wen, v0_v=require_finite("v0 [V]", v0_v))
        self._exact = InverseDynamics(lin["num"], lin["den"], "exact", sample_rate_hz=fs) \
            if self.method == "exact" and len(lin["num"]) == 1 and len(lin["den"]) <= 3 else None
        self._eps = InverseDynamics(lin["num"], lin["den"], "epsilon", inv["epsilon_s"], fs)
        if self.method == "exact" and self._exact is None:
            raise PiezoValueError("exact G^-1 needs a constant numerator and a second-order denominator")
        self.next_sample = 0

    @property
    def model_version(self):
        return int(self.model["model_version"])

    def reset(self):
        self.compensator.reset()
        self._eps.reset(0.0)
        self.next_sample = 0

    def get_state(self):
        return {"compensator": self.compensator.get_state(), "epsilon": self._eps.get_state(),
                "next_sample": self.next_sample}

    def set_state(self, state):
        self.compensator.set_state(state["compensator"])
        self._eps.set_state(state["epsilon"])
        self.next_sample = int(state["next_sample"])

    def compute(self, signal, first, n):
        """Reference and feed-forward for samples ``first .. first+n-1`` of ``signal``.

        Blocks must come in order (the compensator has state); returns ``(y_r_um, u_ff_v)``.
        """
        if not isinstance(signal, Signal):
            raise PiezoValueError("signal must be a piezo_core.signals.Signal")
        if int(first) != self.next_sample:
            raise PiezoValueError("feed-forward blocks must be contiguous: expected sample %d, got %d"
                                  % (self.next_sample, first))
        if abs(signal.sample_rate_hz - self.sample_rate_hz) > 1e-9:
            raise PiezoValueError("reference at %g Hz, model at %g Hz" % (signal.sample_rate_hz, self.sample_rate_hz))
        r, _, _ = signal.evaluate(first, n)
        pos, vel, acc = signal.evaluate(first, n, shift_samples=self.preview_samples)
        if self._exact is not None and vel is not None:
            w = self._exact.process(pos, vel, acc)
        else:
            w = self._eps.process(pos)
        u_ff = self.compensator.process(w)
        self.next_sample = int(first) + int(n)
        return r, u_ff

    def process(self, y_r, dy_r=None, ddy_r=None):
        """u_ff for raw samples (no preview): exact form when derivatives are given."""
        if self._exact is not None and dy_r is not None:
            w = self._exact.process(y_r, dy_r, ddy_r)
        else:
            w = self._eps.process(y_r)
        out = self.compensator.process(w)
        self.next_sample += len(out)
        return out
