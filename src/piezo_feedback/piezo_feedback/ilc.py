"""Iterative learning control (ILC) for references that repeat: a feed-forward correction learned
trial to trial, ROS-free, for any stage behind a :class:`TrialRunner`.

Trial k runs the closed loop (e.g. ``composite``: H^-1 G^-1 feed-forward, notch + PI feedback)
with a learned correction u_k (V) added to the feed-forward; its error e_k = r - y teaches the next::

    u_{k+1} = Q (u_k + L e_k)

* **L**, the learning filter, inverts the identified *process sensitivity* -- how a change of the
  feed-forward moves the position with the feedback running -- ``P_S = P / (1 + P C)``:
  ``P = k_h G_zoh(z) z^-d`` (the model's mean static slope k_h of its hysteresis, um/V, times the
  zero-order-hold G and the loop delay d), ``C`` the controller's PI and notches as implemented.
  The inverse is regularised, ``L = gain conj(P_S) / (|P_S|^2 + beta^2)``, so that L stays bounded
  where P_S vanishes, towards DC (the PI's integrator removes a constant error itself).  Two
  bases (``regularization_basis``):

  - ``peak``, ``beta = regularization max|P_S|``: learning fades out below the loop's crossover,
    where the feedback holds the error down itself (composite: |L P_S| 0.46 at 10 Hz, 0.04 at 2
    Hz).  What is learned there would be a slow swing of the command that the stage barely feels
    (|P_S| = |P S| small) and that does not repeat past the trial: on a short run of a scan, the
    other basis learned swings of 0.4 V on composite, and the scan continued from it had twice
    the error.
  - ``plant``, ``beta(f) = regularization |P(f)|``: as ``P_S = P S``, ``|L P_S| = gain |S|^2 /
    (|S|^2 + regularization^2)``: L learns wherever the loop's sensitivity S leaves at least
    ``regularization`` (2 %) of an error.  For a loop that leaves the low frequencies to the
    learned feed-forward -- ``composite_quiet``, crossing over at 5 Hz, where the feedback follows
    the stage's creep with a lag of 1-2 nm: ``peak`` (its max |P_S| the plant's resonance peak,
    17x its DC gain) learned next to nothing below 2 Hz and left that lag.
  - ``auto`` (default): ``plant`` for the loops of the ``pi_quiet`` gains, ``peak`` otherwise.

  The whole trial is known, so L looks ahead: its phase cancels the loop delay (the preview the
  delay needs) and the lag of the loop.
* **Q** is a zero-phase low-pass, ``|Q| = 1 / (1 + (f / f_c)^(2 n))`` -- a Butterworth of order
  n run forward and backward.  Its cut-off f_c is the learning bandwidth.  With n = 8 it is
  flat where it learns: what Q leaves out of the update stays in the error (the fixed point keeps
  ``1 - Q`` of it), and at order 4 that was 4 % of a 150 Hz sine's error under a 225 Hz cut-off.
* For a periodic reference, L is corrected at its harmonics by what the trials measure
  (:class:`HarmonicEstimate`): the small-signal P_S can be off by 2x at a scan's amplitude near the
  loop's crossover, where the model's L would stall; until the estimate is confirmed, a harmonic
  whose error grew from one trial to the next learns at half the gain.
* For a periodic reference, it learns from the error averaged over the periods of the steady
  part, repeated under the reference's fade-in through the lead-in
  (:meth:`IterativeLearning.learning_error`): what repeats, not a start-up transient.

Both act in the frequency domain on the trial zero-padded by ``pad_samples`` (one real FFT of
length M >= N + pad; the padding keeps the look-ahead of the trial's end out of its start).

**Monotonic convergence** needs ``|Q (1 - L P_S)| < 1`` at every frequency for the *true* P_S.
On the identified model alone that holds by construction, so it is also evaluated on the stage's
measured frequency response that identification stores in the model (``model["frf"]``: the
response from the hysteresis output to the position, delay included): ``P_meas = k_h H_meas``.
The learning bandwidth is the highest f_c for which ``|Q (1 - L
P_S,meas)|`` stays below 1 at every coherent measured point and below ``1 - margin`` wherever the
model says learning acts (``|Q L P_S| >= 0.5``; below that, near DC where the regularisation
holds L back and above f_c, the factor is close to 1 by design).  f_c stays low enough that
Q has fallen to ``q_band_leak`` (5 %) at the top of the measured band (0.83 of it at order 8):
learning does not act where nothing was measured.  The report gives both curves.

At run time a trial whose error (rms over the metrics window) exceeds ``divergence_factor`` times
the lowest so far stops the learning; the best correction is kept (the lowest e_rms, or with the
``repeatable`` floor test below the lowest repeatable error).  Each trial of a periodic
reference also measures its floor (``TrialMetrics.floor_um``): the rms of the error that does not
repeat from period to period -- the loop's response to the sensor noise, which a correction
learned from what repeats cannot remove -- and its repeatable error (``repeatable_um``, the rms of
the period-averaged error, the part learning removes) beside what the noise leaves in that
average (``repeatable_noise_um``, the floor over sqrt(periods)).  With ``stop_at_floor`` learning
ends once two trials in a row come within that factor of their floor: nothing is left to learn
that the trials can see (``IlcResult.at_floor`` says so).  Two tests (``floor_test``): ``e_rms``
against the error that does not repeat -- the measurement can get no better -- and
``repeatable``, the repeatable error against its noise -- what repeats is gone.  A repeatable
error a fifth of the noise changes e_rms by 2 %, within 1.05 of the floor, but in the average over
10-40 periods it stands out 3-6x more; on a loop that feeds next to none of the sensor noise to the
stage (``composite_quiet``) it is most of the stage's own error.  ``auto`` tests the repeatable
error where L is regularised relative to the plant, and e_rms where relative to max |P_S|: L then
leaves the loop's low frequencies to the feedback -- a window's mean error among them: under
composite on ``paper_stage`` the repeatable error stayed at 1.1-2.1x its noise on four of five
references, and waiting for it to go ran all ten trials for nothing.  The learned command u_ff + u
never leaves the voltage range or the slew limit: it is clipped before it is stored (so nothing
winds up), and the clipped samples are marked (flag ``LEARNED_CLIPPED`` in telemetry).
"""
import json
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.fft

from piezo_core.controller_table import controller_kind
from piezo_core.learned import LearnedCorrection, canonical_reference
from piezo_core.metrics import period_average, repeatable_error, scan_metrics, whole_periods
from piezo_core.model_file import validate_model
from piezo_core.signals import make_signal, period_samples
from piezo_core.validation import PiezoValueError, require_in_range, require_int_in_range, require_positive

from .controller_config import controller_config
from .loop_analysis import hysteresis_gain_um_per_v, model_design
from .loop_analysis import plant_response as loop_plant_response
from .loop_analysis import process_sensitivity as loop_process_sensitivity

__all__ = ["REGULARIZATION_BASES", "FLOOR_TESTS", "IlcSettings", "LearningFilter", "HarmonicEstimate",
           "ConvergenceReport", "TrialRequest", "TrialRecord",
           "TrialRunner", "TrialFault", "LoopTrialRunner", "IterativeLearning", "IlcResult", "TrialMetrics",
           "loop_design", "plant_response", "process_sensitivity", "measured_plant_response", "clip_learned_command",
           "coherent_band_top"]


REGULARIZATION_BASES = ("auto", "peak", "plant")
FLOOR_TESTS = ("auto", "e_rms", "repeatable")


@dataclass(frozen=True)
class IlcSettings:
    """How learning runs.  Defaults: the documented campaign choices."""

    trials: int = 10                  # learning trials after the first (plain) one
    gain: float = 1.0                 # learning gain in L (1: the full model inverse)
    regularization: float = 0.02      # beta = this * max |P_S| (peak), or this * |P(f)| (plant)
    regularization_basis: str = "auto"  # peak | plant | auto (plant for the pi_quiet loop, see the module)
    q_order: int = 8                  # Butterworth order of Q (run forward and backward): flat where
    #                                   it learns (|Q| > 0.995 below 0.72 f_c), 0.0015 at 1.5 f_c
    q_cutoff_hz: float = None         # None: the highest that keeps the convergence margin
    margin: float = 0.2               # demanded: max |Q (1 - L P_S,meas)| <= 1 - margin
    q_cutoff_max_hz: float = 2000.0   # never learn above this
    q_band_leak: float = 0.05         # |Q| at the top of the coherent measured band, at most (sets the
    #                                   highest cut-off the check tries: 0.83 of that band at order 8)
    divergence_factor: float = 1.5    # a trial with e_rms above this times the best stops learning
    pad_samples: int = 4096
    u_margin_v: float = 0.0           # the learned command stays this far inside the voltage range
    require_monotonic: bool = True    # refuse to learn when the measured-response check fails
    periodic_average: bool = True     # learn from the error averaged over the periods of a periodic
    #                                   reference's steady part (what does not repeat averages out)
    learn_lead_in: bool = False       # with periodic_average: the samples before settle_s learn their own
    #                                   error (True), or the steady part's average under the reference's
    #                                   fade-in (False: a lead-in transient is not learned)
    harmonic_update: bool = True      # periodic references (with periodic_average): correct L at the
    #                                   reference's harmonics by the P_S the trials measure (secant)
    harmonic_snr: float = 8.0         # a harmonic's estimate is updated only when its response change
    #                                   is this many times its noise
    harmonic_max_ratio: float = 4.0   # a trial pair is used where measured / model P_S is within
    #                                   [1/this, this] in magnitude; L is divided by at most this
    harmonic_forgetting: float = 0.5  # weight of the earlier trial pairs in the estimate
    harmonic_max_phase_deg: float = 60.0  # a trial pair more than this from the model in phase is not used
    saturation_patience: int = 2      # with the stage found saturated at a harmonic (the warning of
    #                                   HarmonicEstimate), learning stops after this many trials without a
    #                                   new best (0: never stops for it)
    stop_at_floor: float = 0.0        # periodic references: learning ends once two trials in a row are
    #                                   within this factor of their floor (floor_test; nothing left to
    #                                   learn; e.g. 1.05; 0: every trial runs)
    floor_test: str = "auto"          # e_rms (against the error that does not repeat) | repeatable (the
    #                                   period-averaged error against what the noise leaves in it) | auto
    #                                   (repeatable on the plant regularisation basis, else e_rms)

    def __post_init__(self):
        require_int_in_range("ILC trials", self.trials, 1, 1000)
        require_in_range("ILC gain", self.gain, -2.0, 2.0)
        require_in_range("ILC regularization", self.regularization, 1e-6, 1.0)
        if self.regularization_basis not in REGULARIZATION_BASES:
            raise PiezoValueError("ILC regularization_basis %r: one of %s" % (self.regularization_basis,
                                                                              ", ".join(REGULARIZATION_BASES)))
        require_int_in_range("ILC q_order", self.q_order, 1, 16)
        if self.q_cutoff_hz is not None:
            require_positive("ILC q_cutoff_hz [Hz]", self.q_cutoff_hz)
        require_in_range("ILC margin", self.margin, 0.0, 0.99)
        require_positive("ILC q_cutoff_max_hz [Hz]", self.q_cutoff_max_hz)
        require_in_range("ILC q_band_leak", self.q_band_leak, 1e-6, 0.5)
        require_in_range("ILC divergence_factor", self.divergence_factor, 1.0, 100.0)
        require_int_in_range("ILC pad_samples", self.pad_samples, 0, 1 << 22)
        require_in_range("ILC u_margin_v [V]", self.u_margin_v, 0.0, 100.0)
        require_in_range("ILC harmonic_snr", self.harmonic_snr, 1.0, 1e6)
        require_in_range("ILC harmonic_max_ratio", self.harmonic_max_ratio, 1.0, 100.0)
        require_in_range("ILC harmonic_forgetting", self.harmonic_forgetting, 0.0, 1.0)
        require_int_in_range("ILC saturation_patience", self.saturation_patience, 0, 1000)
        require_in_range("ILC harmonic_max_phase_deg [deg]", self.harmonic_max_phase_deg, 0.0, 180.0)
        if self.floor_test not in FLOOR_TESTS:
            raise PiezoValueError("ILC floor_test %r: one of %s" % (self.floor_test, ", ".join(FLOOR_TESTS)))
        if self.stop_at_floor != 0.0:
            require_in_range("ILC stop_at_floor (0, or a factor >= 1)", self.stop_at_floor, 1.0, 10.0)


# ---- frequency responses of the identified loop (piezo_feedback.loop_analysis) ---------------------
def loop_design(model, controller):
    """The :class:`~piezo_feedback.loop_analysis.LoopDesign` of ``controller``'s loop on ``model``
    (the hysteresis' gain in front of G), or None for a controller whose feedback is off."""
    m = validate_model(model)
    if not controller_config(m, controller).feedback:       # raises for an unknown controller or gains
        return None
    return model_design(m, controller_kind(controller).gains)


def plant_response(model, f_hz):
    """P(e^{jwT}) = k_h G_zoh z^-d of the identified model (um/V) at ``f_hz``."""
    return loop_plant_response(model_design(validate_model(model), "pi"), f_hz)


def measured_plant_response(model):
    """(f_hz, P_meas, coherence) from the model's measured frequency response (from the hysteresis'
    output to the position), times the hysteresis' gain k_h; None without one."""
    frf = model.get("frf")
    if not frf:
        return None
    f = np.asarray(frf["f_hz"], dtype=float)
    H = np.asarray(frf["re"], dtype=float) + 1j * np.asarray(frf["im"], dtype=float)
    coh = np.asarray(frf["coherence"], dtype=float)
    if not (f.shape == H.shape == coh.shape) or f.size == 0 or not np.all(np.isfinite(H)):
        raise PiezoValueError("model frf needs f_hz, re, im and coherence of one length, finite")
    return f, hysteresis_gain_um_per_v(model) * H, coh


def process_sensitivity(model, controller, f_hz, plant=None):
    """P_S = P / (1 + P C) at ``f_hz`` (um/V): from a feed-forward change to the position with the
    feedback of ``controller`` running (:func:`piezo_feedback.loop_analysis.process_sensitivity`;
    P itself where the feedback is off).  ``plant`` replaces the model's P (e.g. a measured one)."""
    design = loop_design(model, controller)
    if design is None:
        return plant_response(model, f_hz) if plant is None else np.asarray(plant)
    return loop_process_sensitivity(design, f_hz, plant)


def coherent_band_top(f_hz, coherence, min_coherence, run=5):
    """The top of the measured response's coherent band: the last coherent point (above 5 Hz)
    before the first incoherent one from which fewer than half of ``run`` points reach
    ``min_coherence`` -- the band the response was measured in, not a lucky coherent point above it
    (a single dip inside the band does not end it)."""
    f = np.asarray(f_hz, dtype=float)
    good = np.asarray(coherence, dtype=float) >= min_coherence
    idx = np.flatnonzero(f > 5.0)
    top = None
    for j, i in enumerate(idx):
        if good[i]:
            top = f[i]
        elif good[idx[j:j + run]].mean() < 0.5:
            break
    return float(top) if top is not None else float(f[good].max()) if good.any() else 0.0


def _q_magnitude(f, fc, order):
    return 1.0 / (1.0 + (np.asarray(f, dtype=float) / fc) ** (2 * order))


def band_reach(leak, order):
    """The cut-off, as a fraction of a frequency f, at which the zero-phase Q of ``order`` has fallen
    to ``leak`` at f: |Q| = 1 / (1 + (f / f_c)^(2 order)) = leak."""
    return (1.0 / leak - 1.0) ** (-1.0 / (2 * order))


def _learning_gain(PS, gain, beta):
    return gain * np.conj(PS) / (np.abs(PS) ** 2 + beta * beta)


@dataclass
class ConvergenceReport:
    """The monotonic-convergence check and the learning bandwidth it set."""

    q_cutoff_hz: float
    beta: float                        # the regularisation at 0 Hz, um/V (see regularization_basis)
    worst_model: float                 # max_f |Q (1 - L P_S)| on the identified model
    worst_measured: float              # the same on the measured response (nan without one)
    worst_measured_hz: float
    monotonic: bool                    # < 1 at every coherent measured point, <= 1 - margin where L acts
    margin: float                      # 1 - the worst where L acts (|Q L P_S| >= 0.5)
    basis: str                         # "measured" or "model"
    f_hz: np.ndarray = None            # curves for the report
    model_curve: np.ndarray = None
    measured_f_hz: np.ndarray = None
    measured_curve: np.ndarray = None
    regularization_basis: str = "peak"   # of beta: peak | plant (IlcSettings.regularization_basis)

    def as_dict(self):
        keys = ("q_cutoff_hz", "beta", "worst_model", "worst_measured", "worst_measured_hz", "monotonic", "margin",
                "basis", "regularization_basis")
        return {k: getattr(self, k) for k in keys}


class LearningFilter:
    """L and Q of one trial length, and the check that sets Q's cut-off.

    Parameters
    ----------
    model : dict
        The identified model (with ``frf`` for the measured-response check).
    controller : str
        The controller the trials run (its feedback shapes P_S).
    n_samples : int
        Trial length.
    settings : IlcSettings
    """

    MIN_COHERENCE = 0.6

    def __init__(self, model, controller, n_samples, settings=IlcSettings()):
        self.model = validate_model(model)
        self.controller = controller
        self.settings = settings
        self.n = require_int_in_range("trial samples", n_samples, 16, 1 << 26)
        fs = self.model["sample_rate_hz"]
        self.fs = fs
        self.m = scipy.fft.next_fast_len(self.n + settings.pad_samples, real=True)
        self.f_hz = scipy.fft.rfftfreq(self.m, 1.0 / fs)
        PS = process_sensitivity(self.model, controller, self.f_hz)
        basis = settings.regularization_basis
        if basis == "auto":
            basis = "plant" if controller_kind(controller).gains == "pi_quiet" else "peak"
        self.regularization_basis = basis
        self._peak = float(np.max(np.abs(PS)))
        self.L = _learning_gain(PS, settings.gain, self._beta(self.f_hz))
        self._PS = PS
        self.report = self._check()
        self.Q = _q_magnitude(self.f_hz, self.report.q_cutoff_hz, settings.q_order)

    def _beta(self, f_hz):
        """The regularisation beta at ``f_hz`` (um/V), on :attr:`regularization_basis`."""
        if self.regularization_basis == "peak":
            return np.full(np.shape(f_hz), self.settings.regularization * self._peak)
        return self.settings.regularization * np.abs(plant_response(self.model, f_hz))

    @property
    def beta(self):
        """beta at 0 Hz (the same at every frequency on the ``peak`` basis)."""
        return float(self._beta(np.zeros(1))[0])

    def _measured(self):
        meas = measured_plant_response(self.model)
        if meas is None:
            return None
        f, P, coh = meas
        self.coherent_band_hz = coherent_band_top(f, coh, self.MIN_COHERENCE)
        keep = (coh >= self.MIN_COHERENCE) & (f > 0)
        if not keep.any():
            return None
        f, P = f[keep], P[keep]
        PSi = process_sensitivity(self.model, self.controller, f)
        return f, process_sensitivity(self.model, self.controller, f, plant=P), PSi, self._beta(f)

    def _evaluate(self, fc, meas):
        """(model curve, measured curve, active mask of the measured points) for cut-off ``fc``."""
        s = self.settings
        model_curve = _q_magnitude(self.f_hz, fc, s.q_order) * np.abs(1.0 - self.L * self._PS)
        if meas is None:
            return model_curve, None, None
        f, PSm, PSi, beta = meas
        q = _q_magnitude(f, fc, s.q_order)
        Li = _learning_gain(PSi, s.gain, beta)
        curve = q * np.abs(1.0 - Li * PSm)
        active = q * np.abs(Li * PSi) >= 0.5         # where the model says learning acts
        return model_curve, curve, active

    def _acceptable(self, curve, active):
        """Strictly below 1 everywhere, and within the margin where learning acts."""
        s = self.settings
        return bool(np.all(curve < 1.0)) and (not active.any() or float(np.max(curve[active])) <= 1.0 - s.margin)

    def _check(self):
        s = self.settings
        meas = self._measured()
        if s.q_cutoff_hz is not None:
            fc = float(s.q_cutoff_hz)
        else:
            f_top = s.q_cutoff_max_hz
            if meas is not None:
                f_top = min(f_top, self.coherent_band_hz * band_reach(s.q_band_leak, s.q_order))
            else:
                f_top = min(f_top, 2.0 * float(self.model["linear"].get("f_n_hz") or 100.0))
            fc = None
            for cand in np.logspace(math.log10(5.0), math.log10(max(f_top, 5.0)), 80)[::-1]:
                if meas is None:
                    fc = float(cand)           # on the model alone every cut-off converges
                    break
                _, curve, active = self._evaluate(cand, meas)
                if self._acceptable(curve, active):
                    fc = float(cand)
                    break
            if fc is None:
                fc = 5.0                       # nothing keeps the margin: the report says not monotonic
        model_curve, curve, active = self._evaluate(fc, meas)
        worst_model = float(np.max(model_curve[1:]))
        if curve is not None:
            i = int(np.argmax(curve))
            worst_m, worst_hz, basis = float(curve[i]), float(meas[0][i]), "measured"
            margin = 1.0 - float(np.max(curve[active])) if active.any() else 1.0 - worst_m
            ok = self._acceptable(curve, active)
        else:
            worst_m, worst_hz, basis = math.nan, math.nan, "model"
            margin, ok = 1.0 - worst_model, worst_model < 1.0
        return ConvergenceReport(q_cutoff_hz=fc, beta=self.beta, worst_model=worst_model, worst_measured=worst_m,
                                 worst_measured_hz=worst_hz, monotonic=bool(ok), margin=margin, basis=basis,
                                 f_hz=self.f_hz, model_curve=model_curve,
                                 measured_f_hz=None if meas is None else meas[0], measured_curve=curve,
                                 regularization_basis=self.regularization_basis)

    def apply(self, u, e, ratio=None):
        """Q (u + L e) for a trial: ``u`` the correction it ran with (V), ``e`` its error r - y (um).
        ``ratio`` (complex, on :attr:`f_hz`) divides L: measured / model P_S where that is known."""
        u = np.asarray(u, dtype=float)
        e = np.asarray(e, dtype=float)
        if u.shape != (self.n,) or e.shape != (self.n,):
            raise PiezoValueError("ILC update needs %d samples of u and e, got %s and %s"
                                  % (self.n, u.shape, e.shape))
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(e))):
            raise PiezoValueError("ILC update: u or e holds non-finite values")
        U = scipy.fft.rfft(u, self.m)
        E = scipy.fft.rfft(e, self.m)
        L = self.L if ratio is None else self.L / np.asarray(ratio)
        return scipy.fft.irfft(self.Q * (U + L * E), self.m)[:self.n]


def clip_learned_command(u_ff_v, correction_v, u_min_v, u_max_v, slew_v_per_sample):
    """(correction, clipped mask) so that u_ff + correction stays in [u_min, u_max] and moves at most
    ``slew_v_per_sample`` per sample (forward pass); the returned correction is the one applied."""
    total = np.asarray(u_ff_v, dtype=float) + np.asarray(correction_v, dtype=float)
    out = np.clip(total, u_min_v, u_max_v)
    clipped = out != total
    if math.isfinite(slew_v_per_sample):
        for i in range(1, out.size):
            lo, hi = out[i - 1] - slew_v_per_sample, out[i - 1] + slew_v_per_sample
            if out[i] > hi:
                out[i] = hi
                clipped[i] = True
            elif out[i] < lo:
                out[i] = lo
                clipped[i] = True
    return out - np.asarray(u_ff_v, dtype=float), clipped


class HarmonicEstimate:
    """The process sensitivity a periodic reference's trials measure at its harmonics.

    The identified P_S is a small-signal response: at a scan's amplitude the hysteresis' incremental
    slope differs, and a model's gain can be wrong; above the loop's crossover P_S follows the
    plant's gain, and where the loop's is twice the model's (``paper_stage`` with G's gain halved in
    the model: P_S x1.70 at 42 deg at 150 Hz in closed form, x1.50 at 33 deg measured; tested) the
    model-based L stalls (``|1 - L P_S|`` ~ 1).  Two trials that ran with different corrections
    measure it: over the steady part, averaged period by period, the
    change of the position over the change of the feed-forward at harmonic h,
    ``P_h = dY_h / dU_h`` (a secant of the loop at this reference).  Estimates accumulate over trial
    pairs by least squares with a forgetting factor, a harmonic only where its response change -- the
    measured one and the one the model predicts for dU_h -- is ``snr`` times its noise (estimated
    from what does not repeat from period to period).

    A trial pair whose ratio to the model lies outside ``[1/max_ratio, max_ratio]`` in magnitude, or
    more than ``max_phase_deg`` from it in phase, at a harmonic is not used there (a stage that
    stops responding is saturated, not weak; near saturation the pairs' phase is measured: 50-100
    deg on ``payload`` at 150 Hz, where turning L by it made the next trial diverge).  And a pair is
    used only when the pair before it measured the same ratio within 25 %: a secant that does not
    repeat is not the loop (on a slew-limited 15 g payload at 150 Hz, 1.18 at 40 deg, then 153 deg
    off); so the estimate acts from the third trial on.  :meth:`ratio` gives
    measured / model P_S on a frequency grid: at the estimated harmonics, linear in between,
    tapering to 1 over one fundamental outside them; its magnitude is kept within ``[1, max_ratio]``
    -- the estimate slows learning where the stage responds more than the model says, and turns
    its phase, but never speeds it up.  The learning filter divides L by it (the secant method,
    per harmonic).  Without an estimate the ratio is 1 (L as identified).

    And a harmonic whose error grew from one trial to the next, by more than ``snr`` times its
    noise, where the learned change moved the stage as expected (never found unresponsive: a
    saturated harmonic is the warning's), has its learning gain halved (``backoff``, down to
    ``1 / max_ratio`` of L): where ``|1 - L P_S| > 1`` -- an L too large, as near the crossover
    before the secant is confirmed -- the error then shrinks instead of growing for the trials
    the estimate needs.  :meth:`ratio` includes it; :meth:`harmonic_ratios` is the estimate alone.
    """

    AGREE = 0.25                       # a pair is used when within this of the last one (relative)
    BACKOFF = 0.5                      # a harmonic's learning gain is multiplied by this where its error grew

    def __init__(self, model, controller, period, settle, n_samples, f_max_hz, snr=8.0, max_ratio=4.0,
                 forgetting=0.5, max_phase_deg=60.0):
        fs = model["sample_rate_hz"]
        self.P = int(period)
        self.settle = int(settle)
        self.first, self.n_per = whole_periods(n_samples, self.settle, self.P)
        if self.n_per < 2:
            raise PiezoValueError("harmonic estimate needs >= 2 periods after the settling time, have %d" % self.n_per)
        self.f1 = fs / self.P
        self.h = np.arange(1, max(1, min(int(f_max_hz // self.f1), self.P // 2 - 1)) + 1)
        self.f_hz = self.h * self.f1
        self.model_ps = process_sensitivity(model, controller, self.f_hz)
        self.snr, self.max_ratio, self.forgetting = float(snr), float(max_ratio), float(forgetting)
        self.max_phase_deg = float(max_phase_deg)
        self.S = np.zeros(self.h.size, dtype=complex)
        self.D = np.zeros(self.h.size)
        self.unresponsive = np.zeros(self.h.size, dtype=int)   # pairs where the stage moved < 1/max_ratio
        self._last = np.full(self.h.size, np.nan + 0j)         # the last usable pair's ratio, per harmonic
        self.backoff = np.ones(self.h.size)                     # learning gain kept, per harmonic
        self.pairs = 0

    def harmonics(self, x):
        """(complex amplitudes at the harmonics of the steady part's period average, their noise std)."""
        seg, _ = period_average(x, self.settle, self.P)
        mean = seg.mean(axis=0)
        X = scipy.fft.rfft(mean)[self.h] * (2.0 / self.P)
        sigma = float(np.std(seg - mean)) * 2.0 / math.sqrt(self.P * self.n_per)
        return X, sigma

    def update(self, before, after):
        """Add the trial pair (:class:`TrialRecord` before, after); returns how many harmonics it updated."""
        y0, s0 = self.harmonics(before.position_um)
        y1, s1 = self.harmonics(after.position_um)
        u0, _ = self.harmonics(before.u_ff_v)
        u1, _ = self.harmonics(after.u_ff_v)
        dy, du = y1 - y0, u1 - u0
        noise = self.snr * math.hypot(s0, s1)
        expected = np.abs(self.model_ps * du) >= noise
        with np.errstate(divide="ignore", invalid="ignore"):
            r = dy / (du * self.model_ps)
        pair, turn = np.abs(r), np.degrees(np.abs(np.angle(r)))
        self.unresponsive += expected & ~(pair >= 1.0 / self.max_ratio)   # the model said it would move
        # where the learned change moved the stage (and always had: not saturated) and the error grew,
        # L is too large: halve it there
        e0, n0 = self.harmonics(before.reference_um - before.position_um)
        e1, n1 = self.harmonics(after.reference_um - after.position_um)
        grew = expected & (self.unresponsive == 0) & (np.abs(e1) - np.abs(e0) > self.snr * math.hypot(n0, n1))
        self.backoff = np.where(grew, np.maximum(self.backoff * self.BACKOFF, 1.0 / self.max_ratio), self.backoff)
        cand = expected & (np.abs(dy) >= noise) & (pair >= 1.0 / self.max_ratio) & (pair <= self.max_ratio) & \
            (turn <= self.max_phase_deg)
        with np.errstate(invalid="ignore"):
            ok = cand & (np.abs(r - self._last) <= self.AGREE * np.abs(self._last))    # confirmed by the pair before
        self._last = np.where(cand, r, self._last)
        self.S = self.forgetting * self.S + np.where(ok, np.conj(du) * dy, 0.0)
        self.D = self.forgetting * self.D + np.where(ok, np.abs(du) ** 2, 0.0)
        self.pairs += 1
        return int(ok.sum())

    @property
    def known(self):
        return self.D > 0

    def measured(self):
        """(f_hz, measured P_S) at the harmonics with an estimate."""
        k = self.known
        return self.f_hz[k], self.S[k] / self.D[k]

    def _clamp(self, r):
        mag = np.clip(np.abs(r), 1.0, self.max_ratio)
        return mag * np.exp(1j * np.angle(r))

    def harmonic_ratios(self):
        f, ps = self.measured()
        return f, self._clamp(ps / self.model_ps[self.known])

    def ratio(self, f_grid):
        """What L is divided by on ``f_grid``: measured / model P_S over the backoff at the harmonics
        where either is known, as described above (1 where nothing is)."""
        f_grid = np.asarray(f_grid, dtype=float)
        out = np.ones(f_grid.shape, dtype=complex)
        r = np.ones(self.h.size, dtype=complex)
        k, b = self.known, self.backoff < 1.0
        r[k] = self.harmonic_ratios()[1]
        r[b] = self._clamp(r[b] / self.backoff[b])
        f, r = self.f_hz[k | b], r[k | b]
        if f.size == 0:
            return out
        xs = np.r_[max(f[0] - self.f1, 0.0), f, f[-1] + self.f1]
        rs = np.r_[1.0 + 0j, r, 1.0 + 0j]
        inside = (f_grid >= xs[0]) & (f_grid <= xs[-1])
        fi = f_grid[inside]
        out[inside] = np.interp(fi, xs, rs.real) + 1j * np.interp(fi, xs, rs.imag)
        return self._clamp(out)

    def unresponsive_hz(self):
        """Harmonics where, in at least half of the trial pairs (and two), the stage moved less than
        1/max_ratio of what the model predicts for the change of the correction: saturated there."""
        k = (self.unresponsive >= 2) & (2 * self.unresponsive >= max(self.pairs, 1))
        return self.f_hz[k].tolist()

    def warnings(self):
        f = self.unresponsive_hz()
        if not f:
            return []
        return ["at %s Hz the stage moved less than 1/%g of what the model predicts for the learned change, in most "
                "trial pairs: it is saturated there (voltage range or amplifier slew) -- the reference is probably "
                "beyond what this stage can do" % (", ".join("%.0f" % x for x in f), self.max_ratio)]

    def as_dict(self):
        f, r = self.harmonic_ratios()
        b = self.backoff < 1.0
        return {"pairs": self.pairs, "f_hz": f.tolist(), "ratio_abs": np.abs(r).tolist(),
                "ratio_deg": np.degrees(np.angle(r)).tolist(), "unresponsive_hz": self.unresponsive_hz(),
                "backoff_f_hz": self.f_hz[b].tolist(), "backoff": self.backoff[b].tolist()}


# ---- trials -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrialRequest:
    reference_json: str
    controller: str
    correction: LearnedCorrection = None
    settle_s: float = 0.0
    experiment_id: str = ""
    bag_path: str = ""


@dataclass
class TrialRecord:
    """What one trial measured, sample by sample (u_ff_v includes the correction applied)."""

    reference_um: np.ndarray
    position_um: np.ndarray
    u_ff_v: np.ndarray
    u_v: np.ndarray
    flags: np.ndarray
    experiment_id: str = ""
    message: str = ""


class TrialRunner:
    """Interface: run one closed-loop trial of a reference, with an optional learned correction
    added to the feed-forward, the stage starting at rest; return its :class:`TrialRecord`.

    Implementations: :class:`LoopTrialRunner` (in process, any :class:`piezo_feedback.runner.Plant`)
    and ``piezo_ident.learning_node.GraphTrialRunner`` (through the loop node of a running graph).  Any
    other stage works through a class with these two members.
    """

    model = None                 # the identified model the loop runs (dict)

    def run_trial(self, request):
        """Raise RuntimeError when the trial does not succeed (the message says why); :class:`TrialFault`
        when the loop's guard ended it."""
        raise NotImplementedError


class TrialFault(RuntimeError):
    """A trial the loop's guard ended: a latched fault (a following-error trip, a sensor fault), the
    servo off and the output at the safe voltage until the loop is reset.  A :class:`TrialRunner`
    raises it (not a plain RuntimeError) for such a trial, so that learning stops and keeps the best
    correction."""


class LoopTrialRunner(TrialRunner):
    """Trials on a :class:`piezo_feedback.runner.LoopRunner` (the loop node's runner, without ROS)."""

    def __init__(self, loop_runner, options=None):
        from .runner import RunOptions
        self.runner = loop_runner
        self.options = options or RunOptions()

    @property
    def model(self):
        return self.runner.model

    def run_trial(self, request):
        from .runner import ExperimentIO, ExperimentRequest
        blocks = []

        class Collect(ExperimentIO):
            def block(self, record, seq, final):
                blocks.append(record)

        cid = ""
        if request.correction is not None:
            self.runner.offer_correction(request.correction)
            cid = request.correction.correction_id
        res = self.runner.run(ExperimentRequest(request.controller, request.reference_json, settle_s=request.settle_s,
                                                experiment_id=request.experiment_id, bag_path=request.bag_path,
                                                correction_id=cid), io=Collect(), options=self.options)
        if not res.success:
            raise (TrialFault if res.status == "fault" else RuntimeError)(
                "trial %s %s: %s" % (res.experiment_id, res.status, res.message))
        n = res.n_samples
        cat = {k: np.concatenate([getattr(b, k) for b in blocks])[:n]
               for k in ("reference_um", "position_um", "u_ff_v", "u_v", "flags")}
        return TrialRecord(experiment_id=res.experiment_id, message=res.message, **cat)


@dataclass
class TrialMetrics:
    trial: int
    e_pv_um: float
    e_rms_um: float
    e_rms_pct: float
    e_pv_pct: float
    linear: dict                       # over a raster's linear part (None for other references)
    n_clipped: int
    experiment_id: str = ""
    floor_um: float = math.nan         # periodic references: the rms of the window's error that does not
    #                                    repeat from period to period, below which no learning goes
    repeatable_um: float = math.nan    # the rms of the window's period-averaged error (what learning removes)
    repeatable_noise_um: float = math.nan   # what the part that does not repeat leaves in that average

    @property
    def at_floor_ratio(self):
        """e_rms over the floor (NaN where there is no floor)."""
        return self.e_rms_um / self.floor_um if self.floor_um > 0 else math.nan

    @property
    def repeatable_ratio(self):
        """The repeatable error over its noise (NaN where there is none): near 1, nothing left to learn
        that the trial shows (``stop_at_floor``)."""
        return self.repeatable_um / self.repeatable_noise_um if self.repeatable_noise_um > 0 else math.nan

    def as_dict(self):
        return dict(self.__dict__)


@dataclass
class IlcResult:
    trials: list                       # TrialMetrics, trial 0 without correction
    best: LearnedCorrection            # the correction of the best trial (None: trial 0 was best)
    best_trial: int
    stopped: str                       # why learning stopped early ("" if it ran every trial)
    report: ConvergenceReport
    corrections: list = field(default_factory=list)   # the correction each trial ran with (None first)
    harmonic: dict = None              # HarmonicEstimate.as_dict() at the end (None: not periodic / off)
    warnings: list = field(default_factory=list)      # e.g. a stage that does not respond (saturated)
    at_floor: str = ""                 # why learning ended at its floor before the last trial ("" if not)


class IterativeLearning:
    """Learn a correction for one reference under one controller.

    Parameters
    ----------
    model : dict
    controller : str
        e.g. ``composite``.
    reference_json : str
        A signal spec (the reference of every trial).
    settle_s : float
        Start of the metrics window of each trial (learning uses the whole trial).
    settings : IlcSettings
    """

    def __init__(self, model, controller, reference_json, settle_s=0.0, settings=IlcSettings()):
        self.model = validate_model(model)
        self.controller = controller
        self.reference_json = canonical_reference(reference_json)
        d = json.loads(self.reference_json)
        d.setdefault("sample_rate_hz", self.model["sample_rate_hz"])
        self.signal = make_signal(d)
        self.settle_s = float(settle_s)
        self.settle = int(round(self.settle_s * self.model["sample_rate_hz"]))
        if not 0 <= self.settle < self.signal.n_samples:
            raise PiezoValueError("settle_s %g s leaves no samples of the reference" % settle_s)
        self.settings = settings
        self.filter = LearningFilter(self.model, controller, self.signal.n_samples, settings)
        cfg = controller_config(self.model, controller)
        lim = self.model["limits"]
        self._limits = (lim["u_min_v"] + settings.u_margin_v, lim["u_max_v"] - settings.u_margin_v,
                        cfg.pi.slew_rate_v_per_s / self.model["sample_rate_hz"])
        self._mask = self.signal.linear_mask()[self.settle:] if hasattr(self.signal, "linear_mask") else None
        self._period = period_samples(self.signal)          # of the reference, for the floor
        self.period = self._period if settings.periodic_average else None
        self.harmonic = self._harmonic_estimate()
        self.best_trial = 0                 # of the run under way: its best trial so far (ranked by score)

    def _harmonic_estimate(self):
        """A fresh :class:`HarmonicEstimate` for this reference (None: not periodic, too short, or off)."""
        s = self.settings
        if self.period is None or not s.harmonic_update or \
                whole_periods(self.signal.n_samples, self.settle, self.period)[1] < 2:
            return None
        return HarmonicEstimate(self.model, self.controller, self.period, self.settle, self.signal.n_samples,
                                min(self.model["sample_rate_hz"] / 2, 2.0 * self.report.q_cutoff_hz),
                                s.harmonic_snr, s.harmonic_max_ratio, s.harmonic_forgetting, s.harmonic_max_phase_deg)

    @property
    def report(self):
        return self.filter.report

    @property
    def floor_test(self):
        """What ``stop_at_floor`` tests (``IlcSettings.floor_test``, ``auto`` resolved)."""
        t = self.settings.floor_test
        if t == "auto":
            return "repeatable" if self.filter.regularization_basis == "plant" else "e_rms"
        return t

    def score(self, met):
        """What ranks the trials for the best correction: e_rms, or with the ``repeatable`` floor test the
        repeatable error -- the part a correction changes; trials that close to their floor differ in
        e_rms by the noise (on the quiet loop the lowest e_rms was the third of six trials, its
        repeatable error 1.3x the sixth's)."""
        if self.floor_test == "repeatable" and math.isfinite(met.repeatable_um):
            return met.repeatable_um
        return met.e_rms_um

    def _at_floor(self, met):
        ratio = met.repeatable_ratio if self.floor_test == "repeatable" else met.at_floor_ratio
        return ratio <= self.settings.stop_at_floor

    def metrics(self, trial, record, n_clipped):
        e_all = record.position_um - record.reference_um
        w = slice(self.settle, None)
        m = scan_metrics(e_all[w], record.reference_um[w], self._mask)
        rep = repeatable_error(e_all, self.settle, self._period) if self._period else None
        return TrialMetrics(trial, m["e_pv_um"], m["e_rms_um"], m["e_rms_pct"], m["e_pv_pct"], m.get("linear"),
                            n_clipped, record.experiment_id, floor_um=rep["nonrep_um"] if rep else math.nan,
                            repeatable_um=rep["e_rms_um"] if rep else math.nan,
                            repeatable_noise_um=rep["noise_um"] if rep else math.nan)

    def learning_error(self, e):
        """The error L learns from.

        With ``periodic_average`` and a periodic reference: the error of the steady part (from
        ``settle_s``) averaged over whole periods, phase by phase (a trial's noise and anything else
        that does not repeat averages out), repeated over the whole trial under the reference's
        fade-in (``oscillation_envelope``: 0 during its offset ramp, 1 from the end of its fade).
        So the lead-in and the settling part learn what the steady state repeats, not their own
        transient: that transient does not repeat from trial to trial once the correction changes,
        and where the model is stale near a mode (a payload mounted after identification) L
        amplifies it -- learning it made 4-7 g payloads diverge.  ``learn_lead_in`` learns the
        samples before ``settle_s`` from their own error instead.  Otherwise the error as it is.
        """
        e = np.array(e, dtype=float)
        P = self.period
        if P is None:
            return e
        seg, _ = period_average(e, self.settle, P)      # whole periods, counted from sample 0
        if seg is None:
            return e
        mean = seg.mean(axis=0)
        if self.settings.learn_lead_in:
            idx = np.arange(self.settle, e.size)
            e[self.settle:] = mean[idx % P]
            return e
        return self.signal.oscillation_envelope() * mean[np.arange(e.size) % P]

    def next_correction(self, correction_v, record, trial):
        """The correction learned from a trial that ran with ``correction_v`` (clipped, as applied)."""
        ratio = self.harmonic.ratio(self.filter.f_hz) if self.harmonic is not None else None
        raw = self.filter.apply(correction_v, self.learning_error(record.reference_um - record.position_um), ratio)
        u_model = record.u_ff_v - correction_v                   # the model's feed-forward alone
        lo, hi, du = self._limits
        corr, clipped = clip_learned_command(u_model, raw, lo, hi, du)
        return LearnedCorrection(self.reference_json, self.controller, self.model["model_version"],
                                 self.model["sample_rate_hz"], corr, clipped, trial=trial,
                                 info={"q_cutoff_hz": self.report.q_cutoff_hz, "gain": self.settings.gain,
                                       "regularization": self.settings.regularization,
                                       "regularization_basis": self.report.regularization_basis,
                                       "margin": self.report.margin, "basis": self.report.basis,
                                       "harmonic_estimate": self.harmonic.as_dict() if self.harmonic else None})

    def run(self, runner, trials=None, progress=None, bag_path=None, id_prefix="ilc"):
        """Trial 0 without correction, then up to ``trials`` learning trials; returns :class:`IlcResult`.

        ``progress(trial_metrics)`` after each trial (:attr:`best_trial` then the best so far, ranked
        by :meth:`score`); ``bag_path(trial)`` gives each trial's bag ("" none).
        Learning ends early when a trial diverges, trips the loop's guard (:class:`TrialFault`) or
        the stage is found saturated (``stopped``), or when it has reached its floor (``at_floor``,
        with ``stop_at_floor``).
        Raises PiezoValueError before any trial if the convergence check fails and the settings
        require it.
        """
        s = self.settings
        if s.require_monotonic and not self.report.monotonic:
            raise PiezoValueError(
                "ILC refused: |Q (1 - L P_S)| reaches %.3g at %.4g Hz on the %s response (>= 1: learning would not "
                "converge monotonically); the model does not describe this loop well enough"
                % (self.report.worst_measured if self.report.basis == "measured" else self.report.worst_model,
                   self.report.worst_measured_hz, self.report.basis))
        trials = s.trials if trials is None else int(trials)
        n = self.signal.n_samples
        corr = None
        history, used = [], []
        prev = None
        self.harmonic = self._harmonic_estimate()          # what earlier runs measured does not carry over
        best = (math.inf, None, 0, math.inf)               # (score, correction, trial, e_rms)
        self.best_trial = 0
        lowest = math.inf
        stopped = at_floor = ""
        for k in range(trials + 1):
            req = TrialRequest(self.reference_json, self.controller, corr, self.settle_s,
                               experiment_id="%s-trial%02d" % (id_prefix, k) if id_prefix else "",
                               bag_path=bag_path(k) if bag_path else "")
            try:
                rec = runner.run_trial(req)
            except TrialFault as exc:
                if k == 0:                     # the loop trips without any correction: nothing to learn
                    raise
                stopped = ("trial %d tripped the loop's guard (%s): learning stopped, the best correction (trial %d) "
                           "kept; the fault stays latched until the loop is reset" % (k, exc, best[2]))
                break
            if rec.position_um.size != n:
                raise RuntimeError("trial %d returned %d samples, expected %d" % (k, rec.position_um.size, n))
            met = self.metrics(k, rec, corr.n_clipped if corr is not None else 0)
            history.append(met)
            used.append(corr)
            score = self.score(met)
            if score < best[0]:
                best = (score, corr, k, met.e_rms_um)
            self.best_trial = best[2]
            if progress:
                progress(met)
            lowest = min(lowest, met.e_rms_um)
            if met.e_rms_um > s.divergence_factor * lowest:
                stopped = ("trial %d: e_rms %.4g um is more than %g x the lowest so far (%.4g um): learning stopped, "
                           "the best correction (trial %d) kept" % (k, met.e_rms_um, s.divergence_factor, lowest,
                                                                    best[2]))
                break
            if k == trials:
                break
            if s.stop_at_floor and k >= 1 and all(self._at_floor(t) for t in history[-2:]):
                if self.floor_test == "repeatable":
                    at_floor = ("trial %d: at its floor -- the repeatable error within %g x what the noise leaves in "
                                "the period average in trials %d and %d (%.4g um, %.2f x; e_rms %.2f x the error that "
                                "does not repeat, %.4g um): nothing left to learn, the best correction kept"
                                % (k, s.stop_at_floor, k - 1, k, met.repeatable_um, met.repeatable_ratio,
                                   met.at_floor_ratio, met.floor_um))
                else:
                    at_floor = ("trial %d: at its floor -- e_rms within %g x the error that does not repeat from "
                                "period to period in trials %d and %d (%.4g um, %.2f x): nothing left to learn, the "
                                "best correction kept"
                                % (k, s.stop_at_floor, k - 1, k, met.floor_um, met.at_floor_ratio))
                break
            if self.harmonic is not None and prev is not None:
                self.harmonic.update(prev, rec)
                sat = self.harmonic.unresponsive_hz()
                if sat and s.saturation_patience and k - best[2] >= s.saturation_patience:
                    stopped = ("trial %d: the stage is saturated at %s Hz and %d trials brought no better one than "
                               "trial %d (e_rms %.4g um): learning stopped, the best correction kept"
                               % (k, ", ".join("%.0f" % f for f in sat), k - best[2], best[2], best[3]))
                    break
            prev = rec
            base = np.zeros(n) if corr is None else np.asarray(corr.samples)
            corr = self.next_correction(base, rec, k + 1)
        b = best[1]
        if b is not None:
            b = LearnedCorrection(b.reference_json, b.controller, b.model_version, b.sample_rate_hz, b.samples,
                                  b.clipped, trial=best[2], e_rms_um=best[3], info=b.info)
        return IlcResult(trials=history, best=b, best_trial=best[2], stopped=stopped, report=self.report,
                         corrections=used, harmonic=self.harmonic.as_dict() if self.harmonic else None,
                         warnings=self.harmonic.warnings() if self.harmonic else [], at_floor=at_floor)
