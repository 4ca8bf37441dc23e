"""Controller design from the identified model (paper Sect. 3.3).

* Notch (Eq. 8): zeta_n and f_n from the identified model's resonance, as the paper does;
  zeta_d and f_d are chosen values (paper: 0.39 and 135 Hz); k gives unit DC gain unless set.
* PI (Eq. 9): the paper's hand-tuned gains are reported as they are; going beyond the paper,
  :func:`tune_pi` finds gains for a target phase margin on the *discrete* loop as implemented
  (forward-Euler PI, Tustin notch, ZOH plant, loop delay, and the hysteresis' gain in front of G:
  ``plant_gain``, see :mod:`piezo_feedback.loop_analysis`).  Among all (kp, ki) reaching the
  target it takes the largest integral gain (the best low-frequency disturbance rejection)
  that also keeps a gain margin of at least ``min_gain_margin_db``.
* :func:`quiet_pi`: a PI for references learned trial to trial (``composite_quiet``), whose
  feed-forward already makes the motion: the loop only has to hold slow drift (creep), so it
  crosses over at a few Hz, and the sensor noise it puts into the stage -- which grows with the
  square root of the loop's bandwidth -- all but vanishes.
"""
import math
from dataclasses import dataclass

import numpy as np

from piezo_core.validation import PiezoValueError, require_in_range, require_positive
from piezo_feedback.loop_analysis import LoopAnalysis, LoopDesign, analyse_loop, frequency_grid, open_loop_response
from piezo_feedback.notch import NotchParams

__all__ = ["design_notch", "tune_pi", "TunedPI", "quiet_pi", "model_modes", "KI_FLOOR"]

# The smallest integral gain the tuning tries (1/s).  Stability is judged from the roots of the
# discrete loop's characteristic polynomial, which np.roots finds to about 1e-9 near z = 1 (the
# plant's, the notch's and the integrator's poles all sit there at 20 kHz); the integrator's closed-
# loop pole lies about ki T / (1 + kp G(0)) inside the unit circle, so with ki = 1e-6 (8e-12 inside)
# the verdict was a coin toss, and on a model whose every kp happened to come out "unstable" the
# tuning found no gains at all (rate_dependent with a 0.5 nm sensor).  At 1/s the pole is 1e-5
# inside, four orders above that error, and far below any useful gain (the paper's is 280/s).
KI_FLOOR = 1.0


def model_modes(den):
    """[(f_n_hz, zeta)] of the complex pole pairs of ``den``, ascending in frequency."""
    poles = np.roots(den)
    out = sorted({(round(abs(p) / (2 * math.pi), 9), round(float(-p.real / abs(p)), 12))
                  for p in poles if p.imag > 1e-9 * abs(p)})
    return [(float(f), float(z)) for f, z in out]


def design_notch(f_n_hz, zeta_n, zeta_d=0.39, f_d_hz=135.0, k=None):
    """Notch section cancelling the identified resonance (f_n, zeta_n) with the chosen (zeta_d, f_d)."""
    return NotchParams(zeta_n=float(zeta_n), f_n_hz=float(f_n_hz), zeta_d=float(zeta_d), f_d_hz=float(f_d_hz), k=k)


@dataclass
class TunedPI:
    kp: float
    ki: float
    analysis: LoopAnalysis      # discrete, as implemented


def tune_pi(num, den, notches, sample_rate_hz=20000.0, delay_samples=0, target_pm_deg=45.0,
            min_gain_margin_db=6.0, kp_range=(0.02, 5.0), n_kp=28, plant_gain=1.0):
    """PI gains reaching ``target_pm_deg`` on the discrete loop with the largest ki.  ``plant_gain``
    (um/V) is the hysteresis' gain in front of G (``loop_analysis.hysteresis_gain_um_per_v``; 1: G
    alone).

    Raises
    ------
    PiezoValueError
        If no gains in ``kp_range`` reach the target with the required gain margin.
    """
    target = require_in_range("target phase margin [deg]", target_pm_deg, 1.0, 89.0)
    gm_min = require_in_range("minimum gain margin [dB]", min_gain_margin_db, 0.0, 60.0)
    fs = require_positive("sample_rate_hz", sample_rate_hz)
    grid = frequency_grid(0.05, 0.45 * fs, 3000, fs)

    def analyse(kp, ki, f=grid, refine=False):
        return analyse_loop(LoopDesign(num, den, tuple(notches), kp, ki, fs, delay_samples, plant_gain),
                            discrete=True, f_hz=f,
                            refine=refine)

    def ok(a):
        return a.stable and a.phase_margin_deg >= target and a.gain_margin_db >= gm_min

    best = None
    for kp in np.geomspace(kp_range[0], kp_range[1], n_kp):
        if not ok(analyse(kp, KI_FLOOR)):
            continue
        lo, hi = KI_FLOOR, 10.0 * KI_FLOOR
        while hi < 1e7 and ok(analyse(kp, hi)):
            lo, hi = hi, hi * 4
        for _ in range(40):                  # bisection on the boundary PM = target
            mid = np.sqrt(lo * hi)
            if ok(analyse(kp, mid)):
                lo = mid
            else:
                hi = mid
            if hi / lo < 1 + 1e-5:
                break
        if best is None or lo > best[1]:
            best = (kp, lo)
    if best is None:
        raise PiezoValueError("no PI gains with kp in [%g, %g] reach a %g deg phase margin with %g dB gain margin"
                              % (kp_range[0], kp_range[1], target, gm_min))
    kp, ki = best
    # the search interpolated on a coarse grid; settle the boundary on the refined analysis, with
    # both margins (a loop whose gain margin binds first -- a second mode's -- ended 10 % past it
    # when this looked at the phase margin alone: 5.2 dB)
    fine = frequency_grid(sample_rate_hz=fs)
    lo, hi = ki * 0.9, ki * 1.1
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if ok(analyse(kp, mid, fine, True)):
            lo = mid
        else:
            hi = mid
    return TunedPI(kp=float(kp), ki=float(lo), analysis=analyse(kp, lo, fine, True))


def quiet_pi(num, den, notches, kp, ki, crossover_hz, sample_rate_hz=20000.0, delay_samples=0, plant_gain=1.0):
    """The PI (kp, ki) scaled by one factor so that the discrete loop's gain crosses 1 at
    ``crossover_hz``: the PI's zero (ki / kp) stays where it was, and at a few Hz, far below it,
    the controller is all but an integrator.  Scaling both gains scales the open loop by the same
    factor at every frequency, so the factor is 1 / |L(crossover_hz)| of the loop with (kp, ki).

    Returns a :class:`TunedPI` (its analysis discrete, as implemented).

    Raises
    ------
    PiezoValueError
        For a crossover outside 0.1-200 Hz or at least a fifth of the first resonance of G, or if the
        scaled loop is unstable or crosses over anywhere else (a resonance the notches leave).
    """
    fc = require_in_range("quiet crossover [Hz]", crossover_hz, 0.1, 200.0)
    fs = require_positive("sample_rate_hz", sample_rate_hz)
    if kp < 0 or ki <= 0:
        raise PiezoValueError("quiet_pi scales a PI with ki > 0 and kp >= 0, got kp=%r ki=%r" % (kp, ki))
    modes = model_modes(np.asarray(den, float))
    if modes and fc >= 0.2 * modes[0][0]:
        raise PiezoValueError("a quiet crossover of %g Hz is not far below the first resonance (%.1f Hz): it needs "
                              "less than a fifth of it" % (fc, modes[0][0]))
    base = LoopDesign(num, den, tuple(notches), kp, ki, fs, delay_samples, plant_gain)
    c = 1.0 / abs(complex(open_loop_response(base, np.array([fc]), discrete=True)[0]))
    design = LoopDesign(num, den, tuple(notches), kp * c, ki * c, fs, delay_samples, plant_gain)
    a = analyse_loop(design, discrete=True)
    if not a.stable or abs(a.phase_crossover_hz / fc - 1.0) > 1e-3:
        raise PiezoValueError("the PI scaled to cross over at %g Hz (x%.3g) is %s" % (
            fc, c, "unstable" if not a.stable else "crossing over at %.4g Hz as well" % a.phase_crossover_hz))
    return TunedPI(kp=float(kp * c), ki=float(ki * c), analysis=a)
