"""Loop analysis of the feedback design (paper Figs. 9-11): margins, bandwidth, sensitivity.

Two views of the same design:

* **continuous**, as the paper states it: ``L(s) = C(s) N_f(s) G(s)`` with Eqs. 5, 8, 9;
* **discrete**, as implemented: ``L(z) = C(z) N_f(z) z^-d k_h G_zoh(z)`` at the sample rate, with
  the forward-Euler PI of :mod:`piezo_feedback.pi`, the pre-warped Tustin notch of
  :mod:`piezo_feedback.notch`, the loop delay d (samples) and the zero-order-hold equivalent of
  G (the measurement y_k is taken before u_k is applied, so G_zoh is strictly proper).

``k_h`` (``LoopDesign.plant_gain``, um/V) is the hysteresis between them: the PI's output is a
voltage, which reaches G (um in, um out: identified from the displacement H^-1 was asked for to
the position) through the stage's H, so H's slope is a gain of the loop too.  The paper's
analysis, G alone, leaves it out (``plant_gain`` 1, the default here).  :func:`model_design`
takes it from the model: H's mean static slope over the command range
(:func:`hysteresis_gain_um_per_v`; 1.34 um/V on the campaign's ``paper_stage`` model, whose
Bouc-Wen slope runs 1.20-1.34 along that sweep: the design value is the high end).  Measured on
the simulated ``paper_stage`` at rest, from the sensor noise that the loop shapes (30 s at 6 um):
composite's peak sensitivity is 2.24, where the loop with k_h predicts 2.30 and G alone 1.86;
composite_tuned (tuned for 45 deg on G alone, which with k_h is 19 deg) 4.05 against 4.39 and 2.64.

Margins are taken over every crossing on a dense logarithmic grid refined by bisection:
the phase margin is the smallest over all gain crossovers (a resonant loop crosses 0 dB
several times), the gain margin the smallest over all phase crossovers.  The closed-loop
bandwidth is the first frequency where ``|T| = |L / (1 + L)|`` falls 3 dB (10^(-3/20), as
python-control's ``bandwidth``) below its DC value.
Stability is checked from the closed-loop characteristic polynomial.
"""
import dataclasses
import math
from dataclasses import dataclass, asdict

import numpy as np
import scipy.signal

from piezo_core.validation import PiezoValueError, require_finite_array, require_int_in_range, require_positive

from .notch import notch_sos, notch_tf

DB3 = 10.0 ** (-3.0 / 20.0)

__all__ = ["LoopDesign", "LoopAnalysis", "analyse_loop", "open_loop_response", "frequency_grid",
           "first_mode_scaled", "with_mass_ratio", "model_design", "is_stable", "mass_tolerance",
           "describe_tolerance", "hysteresis_sweep_um", "hysteresis_gain_um_per_v",
           "plant_response", "process_sensitivity", "pi_tf", "zoh_tf"]


@dataclass(frozen=True)
class LoopDesign:
    """What defines the loop: plant G (num, den), notch sections, PI gains, rate, delay."""

    num: tuple
    den: tuple
    notches: tuple
    kp: float
    ki: float
    sample_rate_hz: float = 20000.0
    delay_samples: int = 0
    plant_gain: float = 1.0         # um/V in front of G: the hysteresis' small-signal slope (1: G alone)

    def __post_init__(self):
        object.__setattr__(self, "num", tuple(require_finite_array("G num", np.atleast_1d(self.num)).tolist()))
        object.__setattr__(self, "den", tuple(require_finite_array("G den", np.atleast_1d(self.den)).tolist()))
        object.__setattr__(self, "notches", tuple(self.notches))
        require_positive("sample_rate_hz", self.sample_rate_hz)
        object.__setattr__(self, "delay_samples", require_int_in_range("delay_samples", self.delay_samples, 0, 64))
        object.__setattr__(self, "plant_gain", require_positive("plant_gain [um/V]", self.plant_gain))
        if self.kp < 0 or self.ki < 0 or not math.isfinite(self.kp) or not math.isfinite(self.ki):
            raise PiezoValueError("PI gains must be finite and >= 0, got kp=%r ki=%r" % (self.kp, self.ki))


@dataclass(frozen=True)
class LoopAnalysis:
    """Results in degrees, dB, Hz."""

    phase_margin_deg: float
    phase_crossover_hz: float       # gain-crossover frequency where the phase margin is taken
    gain_margin_db: float
    gain_margin_hz: float
    bandwidth_hz: float             # closed-loop -3 dB
    peak_sensitivity: float         # max |S|
    peak_sensitivity_db: float
    stable: bool

    def as_dict(self):
        return asdict(self)


def frequency_grid(f_min_hz=0.01, f_max_hz=None, n=20000, sample_rate_hz=20000.0):
    f_max_hz = 0.499 * sample_rate_hz if f_max_hz is None else f_max_hz
    return np.logspace(math.log10(f_min_hz), math.log10(f_max_hz), n)


def pi_tf(kp, ki):
    """Continuous PI (b, a): (kp s + ki) / s."""
    return np.array([kp, ki], dtype=float), np.array([1.0, 0.0])


def zoh_tf(num, den, sample_rate_hz):
    """ZOH equivalent (bz, az) of a continuous (num, den)."""
    bz, az, _ = scipy.signal.cont2discrete((np.asarray(num, float), np.asarray(den, float)),
                                           1.0 / sample_rate_hz, method="zoh")
    return np.atleast_1d(np.squeeze(bz)), np.atleast_1d(az)


def _cont_parts(design):
    parts = [(design.plant_gain * np.asarray(design.num, float), np.asarray(design.den, float)),
             pi_tf(design.kp, design.ki)]
    for n in design.notches:
        parts.append(notch_tf(n))
    return parts


def _disc_parts(design):
    fs = design.sample_rate_hz
    T = 1.0 / fs
    bz, az = zoh_tf(design.num, design.den, fs)
    parts = [(design.plant_gain * bz, az),
             (np.array([design.kp, design.ki * T - design.kp]), np.array([1.0, -1.0]))]  # kp + ki T/(z-1)
    for row in notch_sos(design.notches, fs):
        parts.append((row[:3], row[3:]))
    if design.delay_samples:
        parts.append((np.array([1.0]), np.r_[1.0, np.zeros(design.delay_samples)]))
    return parts


def _unit_circle(f_hz, fs):
    return np.exp(2j * math.pi * np.asarray(f_hz, dtype=float) / fs)


def open_loop_response(design, f_hz, discrete=False):
    """L at ``f_hz`` (complex)."""
    f = np.asarray(f_hz, dtype=float)
    if discrete:
        x = _unit_circle(f, design.sample_rate_hz)
    else:
        x = 1j * 2 * math.pi * f
    L = np.ones_like(x)
    for b, a in (_disc_parts(design) if discrete else _cont_parts(design)):
        L *= np.polyval(b, x) / np.polyval(a, x)
    return L


def plant_response(design, f_hz):
    """The plant of the loop as implemented at ``f_hz``: P = k_h G_zoh(z) z^-d (um/V; complex)."""
    z = _unit_circle(f_hz, design.sample_rate_hz)
    bz, az = zoh_tf(design.num, design.den, design.sample_rate_hz)
    return design.plant_gain * np.polyval(bz, z) / np.polyval(az, z) * z ** (-design.delay_samples)


def process_sensitivity(design, f_hz, plant=None):
    """P_S = P / (1 + C N P) of the loop as implemented at ``f_hz`` (um/V; complex): from a change
    of the feed-forward voltage to the position, with the feedback running.  ``plant`` replaces
    :func:`plant_response` (e.g. a measured response, um/V, at the same points).  Written as
    P (z - 1) / ((z - 1) + P N (kp (z - 1) + ki T)), the PI's integrator multiplied out: exact at
    DC, where it is 0."""
    fs = design.sample_rate_hz
    z = _unit_circle(f_hz, fs)
    P = plant_response(design, f_hz) if plant is None else np.asarray(plant, dtype=complex)
    N = np.ones_like(z)
    for row in notch_sos(design.notches, fs):
        N *= np.polyval(row[:3], z) / np.polyval(row[3:], z)
    num = design.kp * (z - 1.0) + design.ki / fs
    return P * (z - 1.0) / ((z - 1.0) + P * N * num)


def _characteristic_roots(design, discrete):
    parts = _disc_parts(design) if discrete else _cont_parts(design)
    num = np.array([1.0])
    den = np.array([1.0])
    for b, a in parts:
        num = np.polymul(num, b)
        den = np.polymul(den, a)
    return np.roots(np.polyadd(den, num))


def _refine(fun, f_lo, f_hi, iters=60):
    """Bisection on log f for a sign change of fun."""
    a, b = math.log(f_lo), math.log(f_hi)
    fa = fun(math.exp(a))
    for _ in range(iters):
        m = 0.5 * (a + b)
        fm = fun(math.exp(m))
        if (fm > 0) == (fa > 0):
            a, fa = m, fm
        else:
            b = m
    return math.exp(0.5 * (a + b))


def _wrap180(deg):
    return (deg + 180.0) % 360.0 - 180.0


def _crossing(f, vals, i):
    """Log-frequency of the zero of ``vals`` between grid points i and i+1 (linear interpolation)."""
    a, b = vals[i], vals[i + 1]
    t = a / (a - b) if a != b else 0.5
    return math.exp(math.log(f[i]) + t * (math.log(f[i + 1]) - math.log(f[i])))


def analyse_loop(design, discrete=False, f_hz=None, refine=True):
    """Margins, bandwidth, peak sensitivity and stability of ``design``.

    Parameters
    ----------
    design : LoopDesign
    discrete : bool
        False: continuous, as the paper states it.  True: as implemented at the sample rate.
    f_hz : array_like, optional
        Grid (default 0.01 Hz .. 0.499 fs, 20000 log points).
    refine : bool
        Polish every crossing by bisection (default).  False interpolates on the grid: about
        100 times faster, accurate to ~0.01 deg on a grid of 500 points per decade (used
        inside tuning searches).

    Returns
    -------
    LoopAnalysis
    """
    f = frequency_grid(sample_rate_hz=design.sample_rate_hz) if f_hz is None else np.asarray(f_hz, float)
    L_of = lambda x: complex(open_loop_response(design, np.array([x]), discrete)[0])  # noqa: E731
    L = open_loop_response(design, f, discrete)
    lg = np.log(np.abs(L))
    # gain crossovers -> phase margin (smallest)
    pm, pm_f = math.inf, math.nan
    for i in np.nonzero(np.sign(lg[:-1]) != np.sign(lg[1:]))[0]:
        fc = _refine(lambda x: math.log(abs(L_of(x))), f[i], f[i + 1]) if refine else _crossing(f, lg, i)
        m = _wrap180(math.degrees(np.angle(L_of(fc) if refine else
                                           open_loop_response(design, np.array([fc]), discrete)[0])) + 180.0)
        if m < pm:
            pm, pm_f = m, fc
    # phase crossovers (Im L = 0 with Re L < 0) -> gain margin (smallest)
    gm, gm_f = math.inf, math.nan
    im = L.imag
    for i in np.nonzero(np.sign(im[:-1]) != np.sign(im[1:]))[0]:
        if L.real[i] >= 0 and L.real[i + 1] >= 0:
            continue
        fc = _refine(lambda x: L_of(x).imag, f[i], f[i + 1]) if refine else _crossing(f, im, i)
        Lc = L_of(fc)
        if Lc.real < 0:
            g = -20 * math.log10(abs(Lc))
            if g < gm:
                gm, gm_f = g, fc
    T = L / (1 + L)
    S = 1 / (1 + L)
    t0 = abs(T[0])
    below = np.nonzero(np.abs(T) < t0 * DB3)[0]
    if below.size and below[0] > 0:
        i = below[0]
        if refine:
            bw = _refine(lambda x: abs(L_of(x) / (1 + L_of(x))) - t0 * DB3, f[i - 1], f[i])
        else:
            bw = _crossing(f, np.abs(T) - t0 * DB3, i - 1)
    else:
        bw = math.nan
    ms = float(np.max(np.abs(S)))
    roots = _characteristic_roots(design, discrete)
    stable = bool(np.all(np.abs(roots) < 1.0)) if discrete else bool(np.all(roots.real < 0.0))
    return LoopAnalysis(phase_margin_deg=float(pm), phase_crossover_hz=float(pm_f), gain_margin_db=float(gm),
                        gain_margin_hz=float(gm_f), bandwidth_hz=float(bw), peak_sensitivity=ms,
                        peak_sensitivity_db=20 * math.log10(ms), stable=stable)


def _first_pair(den):
    """(omega, zeta, other roots) of the lowest-frequency complex pole pair of ``den``."""
    roots = np.roots(np.asarray(den, float))
    cplx = [i for i, p in enumerate(roots) if p.imag > 1e-9 * max(1.0, abs(p))]
    if not cplx:
        raise PiezoValueError("the model has no resonance (no complex pole pair) to shift")
    i = min(cplx, key=lambda k: abs(roots[k]))
    p = roots[i]
    j = min((k for k in range(roots.size) if k != i), key=lambda k: abs(roots[k] - np.conj(p)))   # its conjugate
    omega = abs(p)
    return omega, -p.real / omega, np.delete(roots, [i, j])


def first_mode_scaled(num, den, mass_ratio):
    """G = num/den with its first (lowest-frequency) mode as if the moving mass were ``mass_ratio``
    times larger, stiffness and damping coefficient unchanged -- what a payload does: that pair's
    omega -> omega / sqrt(r), zeta -> zeta / sqrt(r); every other pole and the DC gain stay.
    Returns (num, den) as arrays."""
    r = require_positive("mass_ratio", mass_ratio)
    omega, zeta, rest = _first_pair(den)
    lead = float(np.asarray(den, float)[0])
    den_new = lead * np.polymul(np.real(np.poly(rest)) if rest.size else np.array([1.0]),
                                [1.0, 2.0 * zeta * omega / r, omega * omega / r])
    return np.asarray(num, float) / r, den_new


def with_mass_ratio(design, mass_ratio):
    """``design`` with its plant's first mode moved as :func:`first_mode_scaled` moves it."""
    n, d = first_mode_scaled(design.num, design.den, mass_ratio)
    return dataclasses.replace(design, num=n, den=d)


def hysteresis_sweep_um(model, sweep_samples=4000):
    """(voltage, H's output) of ``model``'s Bouc-Wen (Eq. 1) over a slow sweep of its command range,
    u_min -> u_max -> u_min -> u_max, from u_min (um; G not applied).  Needs the model's
    ``limits`` and ``bouc_wen`` only."""
    from piezo_core.bouc_wen import BoucWen, BoucWenParams
    lim, bw = model["limits"], model["bouc_wen"]
    up = np.linspace(lim["u_min_v"], lim["u_max_v"], sweep_samples)
    v = np.concatenate([up, up[::-1], up])
    return v, BoucWen(BoucWenParams(bw["alpha"], bw["beta"], bw["gamma"], bw["d"]), v0_v=v[0]).process(v)


def hysteresis_gain_um_per_v(model):
    """H's mean static slope over the command range, um/V: the travel the sweep of
    :func:`hysteresis_sweep_um` reaches over the voltage span -- the gain the hysteresis puts in the
    loop in front of G (``LoopDesign.plant_gain``)."""
    v, h = hysteresis_sweep_um(model)
    return float((h.max() - h.min()) / (v.max() - v.min()))


def model_design(model, gains="pi", plant_gain=None):
    """The loop of a model dict (``piezo_core.model_file``) as it closes: its G behind the
    hysteresis' gain (``plant_gain``, default :func:`hysteresis_gain_um_per_v` of the model; 1.0 for G
    alone, as the paper analyses it), its notches and the PI gains under ``gains`` (``pi``:
    composite and pi_notch; ``pi_tuned``: composite_tuned; ``pi_quiet``: composite_quiet;
    ``pi_without_notch``: the paper's PI without the notch, which has none)."""
    from .notch import NotchParams
    lin = model["linear"]
    notches = () if gains == "pi_without_notch" else tuple(NotchParams(**n) for n in model["notches"])
    k = hysteresis_gain_um_per_v(model) if plant_gain is None else plant_gain
    return LoopDesign(lin["num"], lin["den"], notches, model[gains]["kp"], model[gains]["ki"],
                      float(model["sample_rate_hz"]), int(model["loop_delay_samples"]), k)


def is_stable(design):
    """Whether the loop as implemented (discrete, with its delay) is stable."""
    return bool(np.all(np.abs(_characteristic_roots(design, True)) < 1.0))


def mass_tolerance(design, max_ratio=4.0, grid=48, iters=40):
    """How far the first mode may move before ``design``'s loop (as implemented) goes unstable.

    The plant's first mode is shifted as a change of moving mass would shift it
    (:func:`first_mode_scaled`), the notches and PI kept.  Scanning the mass ratio r from 1 up to
    ``max_ratio`` and down to 1/``max_ratio`` (log grid, then bisection), the first r where the
    loop loses stability bounds each side.  Returns a dict: ``mass_ratio_max`` / ``mass_ratio_min``
    (None where the loop stays stable up to the scan's end), the first mode's frequency range
    ``f_low_hz`` .. ``f_high_hz`` and the same as % shifts, with ``f_identified_hz``.
    Raises PiezoValueError when the design is unstable as it stands."""
    require_positive("max_ratio", max_ratio)
    if max_ratio <= 1.0:
        raise PiezoValueError("max_ratio must exceed 1, got %r" % max_ratio)
    omega, _, _ = _first_pair(design.den)

    def stable(r):
        return is_stable(with_mass_ratio(design, r))

    if not stable(1.0):
        raise PiezoValueError("the loop is unstable on the model itself: no tolerance to report")

    def edge(hi_end):
        rs = np.exp(np.linspace(0.0, math.log(hi_end), grid + 1)[1:])
        prev = 1.0
        for r in rs:
            if not stable(r):
                a, b = math.log(prev), math.log(r)
                for _ in range(iters):
                    m = 0.5 * (a + b)
                    a, b = (m, b) if stable(math.exp(m)) else (a, m)
                return math.exp(a)
            prev = r
        return None

    r_up, r_down = edge(max_ratio), edge(1.0 / max_ratio)
    f0 = omega / (2.0 * math.pi)
    f_low = f0 / math.sqrt(r_up) if r_up else None
    f_high = f0 / math.sqrt(r_down) if r_down else None
    return {"f_identified_hz": f0, "mass_ratio_max": r_up, "mass_ratio_min": r_down,
            "f_low_hz": f_low, "f_high_hz": f_high,
            "f_shift_down_pct": 100.0 * (1.0 - f_low / f0) if f_low else None,
            "f_shift_up_pct": 100.0 * (f_high / f0 - 1.0) if f_high else None,
            "scanned_mass_ratio": [1.0 / max_ratio, max_ratio]}


def describe_tolerance(t):
    """'-6.7 % to +30.2 %' for what :func:`mass_tolerance` returns ('> +100 %': stable to the end of the scan)."""
    if not t:
        return "--"
    if "error" in t:
        return "unstable on the model"
    lo, hi = t["scanned_mass_ratio"]
    down = ("-%.1f %%" % t["f_shift_down_pct"] if t.get("f_shift_down_pct") is not None
            else "< -%.0f %%" % (100.0 * (1.0 - 1.0 / math.sqrt(hi))))
    up = ("+%.1f %%" % t["f_shift_up_pct"] if t.get("f_shift_up_pct") is not None
          else "> +%.0f %%" % (100.0 * (1.0 / math.sqrt(lo) - 1.0)))
    return "%s to %s" % (down, up)
