"""The paper's identification procedure end to end, independent of how experiments are run.

1. Open-loop 1 Hz voltage sine -> record (V, y) -> Bouc-Wen by PSO (Sect. 3.1.1).
2. Band-limited white noise of displacement through the identified H^-1 (hysteresis
   compensated stage) -> record (w, y) -> H1 frequency response -> the known loop delay taken
   out -> Levy fit with Sanathanan-Koerner iterations, weighted by coherence (Sect. 3.2.1).
3. Notch from the identified resonance, the paper's PI, and a PI auto-tuned to a phase margin.

Experiments come from a :class:`ExperimentRunner`: in-process on the simulated stage
(:class:`SimulatedRunner`), or through the ROS graph (the identification node).
"""
import math
from dataclasses import dataclass, field

import numpy as np

from piezo_core.model_file import SCHEMA_VERSION, validate_model
from piezo_core.signals import BandLimitedNoise, Multisine, Sine
from piezo_core.sos import zoh_sos
from piezo_core.validation import PiezoValueError, require_in_range, require_positive
from piezo_feedforward.hysteresis import DirectInverseCompensator

from .bouc_wen_fit import fit_bouc_wen
from .design import design_notch, tune_pi
from .frf import estimate_frf
from .levy import levy_fit, second_order_parameters

__all__ = ["IdentificationSettings", "identify", "ExperimentRunner", "SimulatedRunner",
           "hysteresis_excitation", "frf_excitation", "save_report", "load_report"]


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
    f_d_hz: float = 135.0
    pi: tuple = (0.73, 280.0)               # paper, with notch
    pi_without_notch: tuple = (0.73, 20.0)  # paper, without notch
    target_phase_margin_deg: float = 45.0
    limits: dict = field(default_factory=lambda: {"u_min_v": 0.0, "u_max_v": 10.0, "slew_rate_v_per_s": 10000.0})

    def __post_init__(self):
        require_in_range("sine_frequency_hz", self.sine_frequency_hz, 0.01, 20.0)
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


def _fit_dynamics(runner, s, bw):
    fs = s.sample_rate_hz
    lead, noise = frf_excitation(s)
    w_lead = lead.evaluate()[0]
    w_noise = noise.evaluate()[0]
    v_all = DirectInverseCompensator(bw, v0_v=0.0).process(np.r_[w_lead, w_noise])
    y_all = runner.run_voltage(v_all)
    frf = estimate_frf(w_noise, y_all[w_lead.size:], fs, nperseg=s.nperseg)
    delay_s = (s.loop_delay_samples + 0.5) / fs      # pure delay + ZOH half sample
    data = frf.band(*s.fit_band_hz).remove_delay(delay_s)
    good = data.coherence >= s.fit_min_coherence
    if good.sum() < 5:
        raise PiezoValueError("only %d frequency points with coherence >= %g in %s Hz: the excitation is too weak"
                              % (good.sum(), s.fit_min_coherence, s.fit_band_hz))
    lf = levy_fit(data.f_hz[good], data.H[good], 0, 2, weights=data.coherence[good], sk_iterations=s.sk_iterations)
    return frf, data, lf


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
    _, _, lf0 = _fit_dynamics(runner, s, fit0.params)
    say("bouc_wen_excitation", 0.4, fit0.fitness)
    fit, v, y = _fit_hysteresis(runner, s, say, lf0, (0.42, 0.6))
    bw = fit.params
    comp, comp_records = _compensation_check(runner, s, bw)
    say("frf_excitation", 0.65, fit.fitness)
    frf, data, lf = _fit_dynamics(runner, s, bw)
    f_n, zeta = second_order_parameters(lf.den)
    say("design", 0.85, fit.fitness)
    notch = design_notch(f_n, zeta, s.zeta_d, s.f_d_hz)
    tuned = tune_pi(lf.num, lf.den, [notch], fs, s.loop_delay_samples, s.target_phase_margin_deg)
    model = {
        "schema_version": SCHEMA_VERSION,
        "model_version": int(model_version),
        "source": source,
        "sample_rate_hz": fs,
        "loop_delay_samples": int(s.loop_delay_samples),
        "bouc_wen": dict(bw.as_dict(), fitness=fit.fitness),
        "linear": {"num": lf.num.tolist(), "den": lf.den.tolist(), "f_n_hz": f_n, "zeta": zeta},
        "inverse": {"method": "exact", "epsilon_s": 1e-4, "preview_samples": s.loop_delay_samples + 0.5},
        "notches": [notch.as_dict()],
        "pi": {"kp": s.pi[0], "ki": s.pi[1]},
        "pi_without_notch": {"kp": s.pi_without_notch[0], "ki": s.pi_without_notch[1]},
        "pi_tuned": {"kp": tuned.kp, "ki": tuned.ki, "target_phase_margin_deg": s.target_phase_margin_deg},
        "anti_windup": {"mode": "conditional", "kb": 0.0},
        "limits": dict(s.limits),
    }
    model = validate_model(model, "identified model")
    report = {"bouc_wen_fit": fit, "bouc_wen_fit_static": fit0, "hysteresis_record": (v, y),
              "hysteresis_compensation": comp, "compensation_records": comp_records, "frf": frf,
              "frf_fit_data": data, "levy": lf, "tuned_pi": tuned, "settings": s}
    say("done", 1.0, fit.fitness)
    return model, report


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
