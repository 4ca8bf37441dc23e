"""The paper's identification procedure end to end, independent of how experiments are run.

1. Open-loop 1 Hz voltage sine -> record (V, y) -> Bouc-Wen by PSO (Sect. 3.1.1).
2. Band-limited white noise of displacement through the identified H^-1 (hysteresis
   compensated stage) -> record (w, y) -> H1 frequency response -> the known loop delay taken
   out -> Levy fit with Sanathanan-Koerner iterations, weighted by coherence (Sect. 3.2.1).
   **Model order from the measurement**: the resonances are the peaks of the measured magnitude
   of at least ``peak_prominence_db`` (6 dB) among the coherent points; each one is a mode, so the
   order is 2 x their number, and the fit band reaches 1.6 x the highest one (at least the
   paper's 200 Hz, at most 0.9 x the excitation band).  A higher order is kept only if it at
   least halves the weighted fit error of the order below it (the criterion), else the lower one.
3. One notch per lightly damped mode of the fit (zeta < ``notch_max_zeta``, at most
   ``max_notches``, the lowest first; the vendor boxes have two), each designed like the paper's
   (zeta_d, and f_d at the paper's ratio f_d / f_n = 135 / 95.76), the paper's PI, and a PI
   auto-tuned to a phase margin on the resulting model.
4. Checks that end up as warnings in the report: a Bouc-Wen parameter on its search bound, the
   model's prediction error on a held-out record (a voltage multisine it was not fitted to)
   above ``holdout_max_error`` (10 %) of the record's rms motion, and the paper's PI unstable on
   the model or keeping less than ``pi_warn_phase_margin_deg`` (30 deg) of phase margin or
   ``pi_warn_gain_margin_db`` (6 dB) of gain margin there.

Experiments come from a :class:`ExperimentRunner`: in-process on the simulated stage
(:class:`SimulatedRunner`), or through the ROS graph (the identification node).
"""
import math
from dataclasses import dataclass, field

import numpy as np

import scipy.signal

from piezo_core.bouc_wen import BoucWen, BoucWenParams
from piezo_core.model_file import SCHEMA_VERSION, validate_model
from piezo_core.signals import BandLimitedNoise, Multisine, Sine
from piezo_core.sos import zoh_sos
from piezo_core.validation import PiezoValueError, require_in_range, require_positive
from piezo_feedback.loop_analysis import LoopDesign, analyse_loop, hysteresis_gain_um_per_v, mass_tolerance
from piezo_feedforward.hysteresis import DirectInverseCompensator

from .bouc_wen_fit import DEFAULT_BOUNDS, fit_bouc_wen
from .design import design_notch, model_modes, quiet_pi, tune_pi
from .frf import estimate_frf
from .levy import levy_fit, second_order_parameters

__all__ = ["IdentificationSettings", "identify", "ExperimentRunner", "SimulatedRunner",
           "hysteresis_excitation", "frf_excitation", "holdout_excitation", "save_report", "load_report",
           "find_resonances", "model_modes", "predict_position", "fit_dynamics", "mode_shift_tolerance",
           "PAPER_NOTCH_RATIO"]

PAPER_NOTCH_RATIO = 135.0 / 95.758          # the paper's f_d / f_n (Sect. 3.3.1)


@dataclass
class IdentificationSettings:
    """Everything the procedure needs; defaults are the documented campaign choices."""

    sample_rate_hz: float = 20000.0
    sine_frequency_hz: float = 1.0          # paper: 1 Hz
    sine_amplitude_v: float = 5.0
    sine_offset_v: float = 5.0              # V from 0 to 10 V, starting at rest at 0 V
    sine_cycles: int = 2
    check_offset_um: float = 6.0            # H^-1 check at 1 Hz (Fig. 5): around an offset
    check_amplitude_um: float = 4.5
    swarm_size: int = 40
    iterations: int = 80
    seed: int = 0
    noise_offset_um: float = 6.0
    noise_rms_um: float = 0.3               # small amplitude (paper: "small-amplitude")
    noise_band_hz: float = 500.0
    noise_duration_s: float = 16.0
    noise_settle_s: float = 0.5             # ramp to the offset and settle before the record
    fit_band_hz: tuple = (5.0, 200.0)
    fit_min_coherence: float = 0.8
    nperseg: int = 65536                    # Welch segments: 0.31 Hz resolution at 20 kHz (the
    # resonance is 5.7 Hz wide; coarser bins bias zeta up)
    sk_iterations: int = 10
    loop_delay_samples: int = 2             # known from the hardware (DAC + amplifier + ADC)
    zeta_d: float = 0.39                    # paper's chosen notch targets
    f_d_ratio: float = PAPER_NOTCH_RATIO    # f_d = this x the mode's f_n (paper: 135 Hz for 95.76 Hz)
    peak_prominence_db: float = 6.0         # a resonance: a peak this far above its surroundings
    max_modes: int = 3                      # model order at most 2 x this
    notch_max_zeta: float = 0.1             # a mode below this damping gets a notch
    max_notches: int = 2
    holdout_duration_s: float = 1.0         # held-out check record
    holdout_max_error: float = 0.10         # warn above this share of the record's rms motion
    pi: tuple = (0.73, 280.0)               # paper, with notch
    pi_without_notch: tuple = (0.73, 20.0)  # paper, without notch
    target_phase_margin_deg: float = 45.0
    min_gain_margin_db: float = 6.0         # composite_tuned keeps at least this too
    # composite_quiet, for learned references: the pi scaled to cross over here.  The sensor noise the
    # loop puts into the stage grows with the square root of its bandwidth; the drift it must still
    # hold (creep, seconds) is far slower: at 5 Hz a 1.5 s creep is held 47 times smaller.
    quiet_crossover_hz: float = 5.0
    # the paper's PI is warned about where its discrete loop (the hysteresis' gain in front of G)
    # keeps less than these: the textbook minimum (GM 2, PM 30 deg)
    pi_warn_phase_margin_deg: float = 30.0
    pi_warn_gain_margin_db: float = 6.0
    limits: dict = field(default_factory=lambda: {"u_min_v": 0.0, "u_max_v": 10.0, "slew_rate_v_per_s": 10000.0})

    def __post_init__(self):
        require_in_range("sine_frequency_hz", self.sine_frequency_hz, 0.01, 20.0)
        require_in_range("target_phase_margin_deg", self.target_phase_margin_deg, 1.0, 89.0)
        require_in_range("min_gain_margin_db", self.min_gain_margin_db, 0.0, 60.0)
        require_in_range("quiet_crossover_hz", self.quiet_crossover_hz, 0.1, 200.0)
        require_in_range("pi_warn_phase_margin_deg", self.pi_warn_phase_margin_deg, 0.0, 89.0)
        require_in_range("pi_warn_gain_margin_db", self.pi_warn_gain_margin_db, 0.0, 60.0)
        require_positive("sine_amplitude_v", self.sine_amplitude_v)
        require_positive("noise_rms_um", self.noise_rms_um)
        if self.noise_duration_s * self.sample_rate_hz < 2 * self.nperseg:
            raise PiezoValueError("noise_duration_s %.3g s gives fewer than two Welch segments of %d samples "
                                  "(needs >= %.3g s)" % (self.noise_duration_s, self.nperseg,
                                                         2 * self.nperseg / self.sample_rate_hz))
        if self.sine_offset_v - self.sine_amplitude_v < self.limits["u_min_v"] - 1e-12 or \
                self.sine_offset_v + self.sine_amplitude_v > self.limits["u_max_v"] + 1e-12:
            raise PiezoValueError("1 Hz excitation %g +- %g V leaves the voltage range [%g, %g] V"
                                  % (self.sine_offset_v, self.sine_amplitude_v, self.limits["u_min_v"],
                                     self.limits["u_max_v"]))


def hysteresis_excitation(s):
    """The 1 Hz voltage sine, starting at rest at its minimum (phase -90 deg)."""
    return Sine(s.sine_frequency_hz, s.sine_amplitude_v, s.sine_offset_v, phase_rad=-math.pi / 2,
                sample_rate_hz=s.sample_rate_hz, duration_s=s.sine_cycles / s.sine_frequency_hz)


def frf_excitation(s):
    """(lead-in, noise): a smooth ramp to the offset, then band-limited white noise around it."""
    lead = Multisine([1.0], [0.0], s.noise_offset_um, sample_rate_hz=s.sample_rate_hz,
                     duration_s=s.noise_settle_s, ramp_s=0.6 * s.noise_settle_s)
    noise = BandLimitedNoise(s.noise_rms_um, s.noise_band_hz, offset=s.noise_offset_um, seed=s.seed + 1,
                             sample_rate_hz=s.sample_rate_hz, duration_s=s.noise_duration_s)
    return lead, noise


class ExperimentRunner:
    """Interface: run open-loop voltage waveforms on the stage, from rest."""

    def run_voltage(self, v):
        """Apply voltage samples ``v`` (V), the stage starting at rest; return measured y (um)."""
        raise NotImplementedError


class SimulatedRunner(ExperimentRunner):
    """Runs experiments on an in-process simulated stage: open-loop ``samples`` experiments of the
    loop's own runner (``piezo_feedback.runner.LoopRunner``), exactly as the loop node runs them."""

    def __init__(self, stage="paper_stage", model_limits=None):
        from piezo_core.model_file import default_model_dict
        from piezo_feedback.runner import LoopRunner, SimulatedPlant
        plant = SimulatedPlant(stage)
        model = default_model_dict()
        model["sample_rate_hz"] = plant.stage.sample_rate_hz
        if model_limits is not None:
            model["limits"] = dict(model_limits)
        self.runner = LoopRunner(plant, validate_model(model))

    def run_voltage(self, v):
        from piezo_feedback.runner import ExperimentRequest
        res = self.runner.run(ExperimentRequest("open_loop", '{"kind": "samples"}', np.asarray(v, dtype=float)))
        if not res.success:
            raise RuntimeError("identification experiment failed: %s" % res.message)
        return res.position_um


def _fit_hysteresis(runner, s, say, dynamics=None, progress_span=(0.05, 0.3)):
    v = hysteresis_excitation(s).evaluate()[0]
    y = runner.run_voltage(v)
    kw = {}
    if dynamics is not None:
        dc = np.polyval(dynamics.num, 0.0) / np.polyval(dynamics.den, 0.0)   # static gain belongs to Bouc-Wen
        sos, extra = zoh_sos(np.asarray(dynamics.num) / dc, dynamics.den, s.sample_rate_hz)
        kw = dict(dynamics_sos=sos, delay_samples=s.loop_delay_samples + extra)
    a, b = progress_span
    fit = fit_bouc_wen(v, y, swarm_size=s.swarm_size, iterations=s.iterations, seed=s.seed,
                       callback=lambda it, f: say("pso", a + (b - a) * it / max(s.iterations, 1), f), **kw)
    return fit, v, y


def find_resonances(frf, f_min_hz, f_max_hz, min_coherence=0.8, prominence_db=6.0):
    """Frequencies (Hz, ascending) of the peaks of ``|H|`` of at least ``prominence_db`` among the points
    of ``[f_min_hz, f_max_hz]`` with coherence >= ``min_coherence``."""
    m = (frf.f_hz >= f_min_hz) & (frf.f_hz <= f_max_hz) & (frf.coherence >= min_coherence)
    if m.sum() < 3:
        return []
    mag = 20 * np.log10(np.maximum(np.abs(frf.H[m]), 1e-300))
    peaks, _ = scipy.signal.find_peaks(mag, prominence=prominence_db)
    return [float(frf.f_hz[m][i]) for i in peaks]


def fit_dynamics(runner, s, bw):
    """The frequency response through H^-1 of ``bw`` (band-limited noise, ``s``'s excitation) and its
    Levy fit of the order the measurement asks for: (frf, fitted band, fit, order report)."""
    fs = s.sample_rate_hz
    lead, noise = frf_excitation(s)
    w_lead = lead.evaluate()[0]
    w_noise = noise.evaluate()[0]
    v_all = DirectInverseCompensator(bw, v0_v=0.0).process(np.r_[w_lead, w_noise])
    y_all = runner.run_voltage(v_all)
    frf = estimate_frf(w_noise, y_all[w_lead.size:], fs, nperseg=s.nperseg)
    delay_s = (s.loop_delay_samples + 0.5) / fs      # pure delay + ZOH half sample
    f_lo, f_hi = s.fit_band_hz
    top = 0.9 * s.noise_band_hz
    peaks = find_resonances(frf, f_lo, top, s.fit_min_coherence, s.peak_prominence_db)[:s.max_modes]
    if peaks:
        f_hi = min(top, max(f_hi, 1.6 * peaks[-1]))
    data = frf.band(f_lo, f_hi).remove_delay(delay_s)
    good = data.coherence >= s.fit_min_coherence
    if good.sum() < 5:
        raise PiezoValueError("only %d frequency points with coherence >= %g in %s Hz: the excitation is too weak"
                              % (good.sum(), s.fit_min_coherence, (f_lo, f_hi)))
    fits = []
    for n_modes in range(1, max(len(peaks), 1) + 1):
        lf = levy_fit(data.f_hz[good], data.H[good], 0, 2 * n_modes, weights=data.coherence[good],
                      sk_iterations=s.sk_iterations)
        if fits and not lf.rel_error <= 0.5 * fits[-1].rel_error:
            break                            # the criterion: a higher order must halve the fit error
        fits.append(lf)
    order = {"resonances_hz": peaks, "fit_band_hz": [f_lo, f_hi], "order": 2 * len(fits),
             "rel_error_by_order": {2 * (i + 1): float(f.rel_error) for i, f in enumerate(fits)},
             "criterion": "2 x the resonances found (peaks >= %g dB among coherent points); a higher order kept "
                          "only if it halves the weighted fit error" % s.peak_prominence_db}
    return frf, data, fits[-1], order


def holdout_excitation(s):
    """The held-out check record: a voltage multisine (2, 7, 23, 41, 67 Hz) over 1.5-8.5 V, from rest
    at 0 V -- frequencies and shape the fits never saw."""
    return Multisine([2.0, 7.0, 23.0, 41.0, 67.0], [1.6, 0.8, 0.5, 0.35, 0.25], 5.0, sample_rate_hz=s.sample_rate_hz,
                     duration_s=s.holdout_duration_s + 0.3, ramp_s=0.2, fade_s=0.1)


def predict_position(model, v):
    """The model's position for the voltage record ``v`` (from rest at v[0]): Bouc-Wen, then G
    (zero-order hold, steady state at the start) and the loop delay -- as the stage would measure."""
    bw = model["bouc_wen"]
    w = BoucWen(BoucWenParams(bw["alpha"], bw["beta"], bw["gamma"], bw["d"]), v0_v=float(v[0])).process(v)
    fs = model["sample_rate_hz"]
    sos, extra = zoh_sos(model["linear"]["num"], model["linear"]["den"], fs)
    zi = scipy.signal.sosfilt_zi(sos) * w[0]
    x = scipy.signal.sosfilt(sos, w, zi=zi)[0]
    d = int(model["loop_delay_samples"]) + extra
    return np.r_[np.full(d, x[0]), x[:x.size - d]] if d else x


def _bound_warnings(bw):
    lo, hi = DEFAULT_BOUNDS
    z = np.array([bw.alpha, bw.beta, bw.gamma / bw.beta if bw.beta > 0 else 0.0, bw.d])
    names = ("alpha", "beta", "gamma/beta", "d")
    out = []
    for i, nm in enumerate(names):
        tol = 1e-3 * (hi[i] - lo[i])
        for b, which in ((lo[i], "lower"), (hi[i], "upper")):
            if abs(z[i] - b) <= tol:
                out.append("Bouc-Wen %s = %.4g sits on its %s search bound %.4g: the hysteresis is probably not of "
                           "Bouc-Wen form (or the bounds are too narrow)" % (nm, z[i], which, b))
    return out


def _decimated_frf(frf, s, n=240):
    """The measured response (with its delay) on ~n log-spaced points of the coherent band, for the
    model file (the learning filter's convergence check uses it)."""
    m = (frf.f_hz >= 1.0) & (frf.f_hz <= 0.9 * s.noise_band_hz)
    f, H, c = frf.f_hz[m], frf.H[m], frf.coherence[m]
    idx = np.unique(np.round(np.geomspace(1, f.size, n)).astype(int) - 1)
    return {"f_hz": f[idx].tolist(), "re": H[idx].real.tolist(), "im": H[idx].imag.tolist(),
            "coherence": c[idx].tolist()}


def _compensation_check(runner, s, bw):
    """Paper Fig. 5: a 1 Hz displacement sine with H^-1, and with a plain gain (no compensation).

    The sine runs around an offset (after a smooth lead-in from rest): a unipolar amplifier
    cannot bring a stage with hysteresis back to 0 um.  Errors over the last ``sine_cycles``.
    """
    fs = s.sample_rate_hz
    n_cyc = int(round(s.sine_cycles * fs / s.sine_frequency_hz))
    ref = Sine(s.sine_frequency_hz, s.check_amplitude_um, s.check_offset_um, sample_rate_hz=fs,
               duration_s=(s.sine_cycles + 1.0) / s.sine_frequency_hz, ramp_s=0.6 / s.sine_frequency_hz,
               fade_s=0.3 / s.sine_frequency_hz)
    y_r = ref.evaluate()[0]
    y_with = runner.run_voltage(DirectInverseCompensator(bw, v0_v=0.0).process(y_r))
    y_without = runner.run_voltage(y_r / (bw.d - bw.alpha))
    w = slice(y_r.size - n_cyc, None)
    e_with, e_without = (y_with - y_r)[w], (y_without - y_r)[w]
    summary = {"e_pv_um_without": float(np.ptp(e_without)), "e_pv_um_with": float(np.ptp(e_with)),
               "e_rms_um_without": float(np.sqrt(np.mean(e_without ** 2))),
               "e_rms_um_with": float(np.sqrt(np.mean(e_with ** 2)))}
    return summary, (y_r[w], y_with[w], y_without[w])


def identify(runner, settings=None, progress=None, model_version=1, source="identification"):
    """Run the whole identification; returns ``(model_dict, report_dict)``.

    Two passes: the static Bouc-Wen fit gives a first H^-1, the frequency response of the
    compensated stage a first G; the Bouc-Wen fit is then repeated with G and the loop delay
    applied to the model output (a static fit of a record with a known lag is biased), and the
    frequency response is measured again through the refined H^-1.
    ``progress(stage, fraction, best_fitness)`` is called as work proceeds.
    """
    s = settings or IdentificationSettings()
    fs = s.sample_rate_hz
    say = progress or (lambda *a: None)
    say("bouc_wen_excitation", 0.0, math.nan)
    fit0, _, _ = _fit_hysteresis(runner, s, say, None, (0.02, 0.2))
    say("frf_excitation", 0.25, fit0.fitness)
    _, _, lf0, _ = fit_dynamics(runner, s, fit0.params)
    say("bouc_wen_excitation", 0.4, fit0.fitness)
    fit, v, y = _fit_hysteresis(runner, s, say, lf0, (0.42, 0.6))
    bw = fit.params
    comp, comp_records = _compensation_check(runner, s, bw)
    say("frf_excitation", 0.65, fit.fitness)
    frf, data, lf, order = fit_dynamics(runner, s, bw)
    f_n, zeta = second_order_parameters(lf.den)
    say("design", 0.85, fit.fitness)
    modes = model_modes(lf.den)
    notches = [design_notch(fm, zm, s.zeta_d, s.f_d_ratio * fm)
               for fm, zm in modes if zm < s.notch_max_zeta][:s.max_notches]
    k_h = hysteresis_gain_um_per_v({"limits": dict(s.limits), "bouc_wen": bw.as_dict()})
    tuned = tune_pi(lf.num, lf.den, notches, fs, s.loop_delay_samples, s.target_phase_margin_deg,
                    min_gain_margin_db=s.min_gain_margin_db, plant_gain=k_h)
    try:
        quiet, quiet_why = quiet_pi(lf.num, lf.den, notches, s.pi[0], s.pi[1], s.quiet_crossover_hz, fs,
                                    s.loop_delay_samples, plant_gain=k_h), ""
    except PiezoValueError as exc:      # the model goes without it: composite_quiet is refused on it
        quiet, quiet_why = None, str(exc)
    model = {
        "schema_version": SCHEMA_VERSION,
        "model_version": int(model_version),
        "source": source,
        "sample_rate_hz": fs,
        "loop_delay_samples": int(s.loop_delay_samples),
        "bouc_wen": dict(bw.as_dict(), fitness=fit.fitness),
        "linear": {"num": lf.num.tolist(), "den": lf.den.tolist(), "f_n_hz": f_n, "zeta": zeta},
        "inverse": _inverse_settings(lf, s),
        "notches": [n.as_dict() for n in notches],
        "pi": {"kp": s.pi[0], "ki": s.pi[1]},
        "pi_without_notch": {"kp": s.pi_without_notch[0], "ki": s.pi_without_notch[1]},
        "pi_tuned": {"kp": tuned.kp, "ki": tuned.ki, "target_phase_margin_deg": s.target_phase_margin_deg},
        "anti_windup": {"mode": "conditional", "kb": 0.0},
        "limits": dict(s.limits),
        "frf": _decimated_frf(frf, s),
    }
    if quiet is not None:
        model["pi_quiet"] = {"kp": quiet.kp, "ki": quiet.ki, "crossover_hz": s.quiet_crossover_hz}
    model = validate_model(model, "identified model")
    say("holdout", 0.95, fit.fitness)
    v_h = holdout_excitation(s).evaluate()[0]
    y_h = runner.run_voltage(v_h)
    skip = int(round(0.3 * fs))
    err = (y_h - predict_position(model, v_h))[skip:]
    motion = y_h[skip:] - np.mean(y_h[skip:])
    holdout = {"rel_rms_error": float(np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(motion ** 2))),
               "e_rms_um": float(np.sqrt(np.mean(err ** 2))), "threshold": s.holdout_max_error}
    warnings = _bound_warnings(bw)
    if quiet is None:
        warnings.append("no composite_quiet on this model: %s" % quiet_why)
    if holdout["rel_rms_error"] > s.holdout_max_error:
        warnings.append("the model predicts a held-out record with %.1f %% rms error (threshold %.0f %%): it does "
                        "not describe this stage well" % (100 * holdout["rel_rms_error"], 100 * s.holdout_max_error))
    pi_check = _loop_check(lf, notches, s.pi, fs, s.loop_delay_samples, k_h)
    if not pi_check["stable"]:
        warnings.append("the paper's PI (kp %g, ki %g) with the designed notches is unstable on this model: use "
                        "composite_tuned" % s.pi)
    elif pi_check["phase_margin_deg"] < s.pi_warn_phase_margin_deg or \
            pi_check["gain_margin_db"] < s.pi_warn_gain_margin_db:
        warnings.append("the paper's PI (kp %g, ki %g) with the designed notches keeps %.1f deg of phase margin and "
                        "%.1f dB of gain margin on this model (warned below %g deg or %g dB): its loop rings and "
                        "tolerates little change; composite_tuned is tuned for at least %g deg and %g dB"
                        % (s.pi + (pi_check["phase_margin_deg"], pi_check["gain_margin_db"],
                                   s.pi_warn_phase_margin_deg, s.pi_warn_gain_margin_db, s.target_phase_margin_deg,
                                   s.min_gain_margin_db)))
    loops = {"pi": s.pi, "pi_tuned": (tuned.kp, tuned.ki)}
    if quiet is not None:
        loops["pi_quiet"] = (quiet.kp, quiet.ki)
    tolerance = {name: mode_shift_tolerance(LoopDesign(lf.num, lf.den, tuple(notches), gains[0], gains[1], fs,
                                                       s.loop_delay_samples, k_h))
                 for name, gains in loops.items()}
    model["identification"] = {"order": order["order"], "resonances_hz": order["resonances_hz"],
                               "fit_band_hz": order["fit_band_hz"], "rel_error_by_order": order["rel_error_by_order"],
                               "modes": [{"f_n_hz": f, "zeta": z} for f, z in modes],
                               "holdout_rel_rms_error": holdout["rel_rms_error"], "warnings": list(warnings),
                               "hysteresis_gain_um_per_v": k_h,
                               "mode_shift_tolerance": tolerance}
    report = {"bouc_wen_fit": fit, "bouc_wen_fit_static": fit0, "hysteresis_record": (v, y),
              "hysteresis_compensation": comp, "compensation_records": comp_records, "frf": frf,
              "frf_fit_data": data, "levy": lf, "tuned_pi": tuned, "quiet_pi": quiet, "settings": s, "order": order,
              "modes": modes, "holdout": holdout, "holdout_record": (v_h, y_h), "warnings": warnings,
              "paper_pi_check": pi_check}
    say("done", 1.0, fit.fitness)
    return model, report


def _inverse_settings(lf, s):
    """G^-1 of the fit: the exact-derivative form for a second-order model (references carry two
    derivatives); for a higher order the epsilon form with eps = one sample, its low-pass lag
    (relative degree x eps) added to the preview so that it is cancelled too."""
    preview = s.loop_delay_samples + 0.5
    rel_degree = len(lf.den) - len(lf.num)
    if len(lf.num) == 1 and len(lf.den) <= 3:
        return {"method": "exact", "epsilon_s": 1e-4, "preview_samples": preview}
    return {"method": "epsilon", "epsilon_s": 1.0 / s.sample_rate_hz, "preview_samples": preview + rel_degree}


def _loop_check(lf, notches, pi, fs, delay, plant_gain):
    a = analyse_loop(LoopDesign(lf.num, lf.den, tuple(notches), pi[0], pi[1], fs, delay, plant_gain), discrete=True,
                     refine=False)
    return {"stable": a.stable, "phase_margin_deg": a.phase_margin_deg, "gain_margin_db": a.gain_margin_db}


def mode_shift_tolerance(design):
    """How far the first mode of ``design``'s plant may move (a payload mounted, a sample removed)
    before its loop goes unstable (loop_analysis.mass_tolerance), as stored in a model: a dict of
    plain floats (None: stable to the end of the scan), or ``{"error": why}``."""
    try:
        t = mass_tolerance(design)
    except PiezoValueError as exc:
        return {"error": str(exc)}
    return {k: (None if v is None else [float(x) for x in v] if isinstance(v, list) else float(v))
            for k, v in t.items()}


def save_report(report, path):
    """The identification's records and fits as one .npz (for plots and re-analysis)."""
    v, y = report["hysteresis_record"]
    y_r, y_with, y_without = report["compensation_records"]
    frf, data, lf = report["frf"], report["frf_fit_data"], report["levy"]
    fit, fit0 = report["bouc_wen_fit"], report["bouc_wen_fit_static"]
    comp = report["hysteresis_compensation"]
    np.savez_compressed(
        path, v=v, y=y, bouc_wen=fit.params.as_array(), bouc_wen_static=fit0.params.as_array(),
        fitness=fit.fitness, pso_history=fit.pso.history, y_r=y_r, y_with=y_with, y_without=y_without,
        **{"comp_" + k: float(v) for k, v in comp.items()},
        frf_f=frf.f_hz, frf_H=frf.H, frf_coh=frf.coherence, fit_f=data.f_hz, fit_H=data.H, levy_num=lf.num,
        levy_den=lf.den, levy_rel_error=lf.rel_error, tuned_pi=np.array([report["tuned_pi"].kp, report["tuned_pi"].ki]),
        sample_rate_hz=report["settings"].sample_rate_hz, loop_delay_samples=report["settings"].loop_delay_samples)


def load_report(path):
    """The dict of arrays :func:`save_report` wrote."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
