"""Reference and excitation signals, evaluated by sample index.

Every signal knows its sample rate and length and returns any block of samples
``evaluate(first, n)`` -> ``(position, velocity, acceleration)``; smooth signals carry exact
derivatives (used by the exact-derivative form of G^-1), the others return ``None`` for them.
Units: um, um/s, um/s^2 for references; the same classes serve voltage excitations (V).
"""
import math

import numpy as np
import scipy.signal

from .validation import (PiezoValueError, require_finite, require_finite_array, require_in_range,
                         require_int_in_range, require_nonnegative, require_positive)

__all__ = ["smoothstep5", "Signal", "Sine", "Multisine", "Triangle", "Raster", "Step", "Chirp", "BandLimitedNoise",
           "Recorded", "make_signal", "period_samples", "SIGNAL_KINDS"]


class Signal:
    """Base class: a record of ``n_samples`` samples at ``sample_rate_hz``."""

    kind = "signal"
    has_derivatives = False

    def __init__(self, sample_rate_hz, duration_s):
        self.sample_rate_hz = require_in_range("sample_rate_hz [Hz]", sample_rate_hz, 1.0, 1e7)
        self.duration_s = require_positive("duration_s [s]", duration_s)
        self.n_samples = int(round(self.duration_s * self.sample_rate_hz))
        if self.n_samples < 1:
            raise PiezoValueError("duration %g s is shorter than one sample" % duration_s)

    def _indices(self, first, n):
        first = int(first)
        n = int(n)
        if first < 0 or n < 0:
            raise PiezoValueError("first (%d) and n (%d) must be >= 0" % (first, n))
        return np.arange(first, first + n, dtype=np.float64)

    def times(self, first=0, n=None):
        n = self.n_samples - first if n is None else n
        return self._indices(first, n) / self.sample_rate_hz

    def evaluate(self, first=0, n=None, shift_samples=0.0):
        """Samples ``first .. first+n-1`` (default: to the end) -> (pos, vel or None, acc or None).

        ``shift_samples`` evaluates the signal that many samples later (a preview; fractional
        shifts are exact for analytic signals, rounded for recorded ones).
        """
        n = self.n_samples - int(first) if n is None else int(n)
        return self._evaluate(self.times(first, n) + float(shift_samples) / self.sample_rate_hz)

    def _evaluate(self, t):
        raise NotImplementedError

    def oscillation_envelope(self, first=0, n=None):
        """The weight (0 .. 1) of the signal's oscillation at samples ``first .. first+n-1``: 1
        throughout for a signal without a lead-in (see :class:`Multisine` for one with)."""
        n = self.n_samples - int(first) if n is None else int(n)
        return np.ones(n)

    def describe(self):
        """A dict that :func:`make_signal` turns back into this signal."""
        raise NotImplementedError

    @property
    def frequencies(self):
        """The signal's nominal frequencies, Hz (empty for a step or a record)."""
        return [float(getattr(self, k)) for k in ("frequency_hz", "f0_hz", "f1_hz") if hasattr(self, k)]

    @property
    def nominal_amplitude(self):
        """Its nominal amplitude, um (largest component of a multisine; step height; half the range
        of a record)."""
        if hasattr(self, "amplitude"):
            return abs(float(self.amplitude))
        if hasattr(self, "samples"):
            return float(np.ptp(self.samples)) / 2 if self.samples.size else 0.0
        return 0.0


def smoothstep5(t, t0, t1):
    """Quintic smooth step from 0 (t <= t0) to 1 (t >= t1) and its first two derivatives (C2)."""
    if t1 <= t0:
        one = np.ones_like(t)
        return np.where(t >= t0, one, 0.0), np.zeros_like(t), np.zeros_like(t)
    L = t1 - t0
    x = np.clip((t - t0) / L, 0.0, 1.0)
    s = x ** 3 * (10 - 15 * x + 6 * x * x)
    ds = 30 * x * x * (1 - x) ** 2 / L
    dds = 60 * x * (1 - x) * (1 - 2 * x) / (L * L)
    return s, ds, dds


def _lead_in(t, offset, osc, dosc, ddosc, ramp_s, fade_s):
    """``offset`` ramped in from 0 over ``ramp_s``, then the oscillation ``osc`` (with its derivatives)
    faded in over ``fade_s``: quintic smooth steps, so the product stays C2 with exact derivatives."""
    if ramp_s == 0.0 and fade_s == 0.0:
        return offset + osc, dosc, ddosc
    r, dr, ddr = smoothstep5(t, 0.0, ramp_s)
    e, de, dde = smoothstep5(t, ramp_s, ramp_s + fade_s)
    pos = offset * r + e * osc
    vel = offset * dr + de * osc + e * dosc
    acc = offset * ddr + dde * osc + 2 * de * dosc + e * ddosc
    return pos, vel, acc


class _LeadIn:
    """The lead-in of :func:`_lead_in` (``ramp_s``, ``fade_s`` set by :func:`_check_lead_in`)."""

    @property
    def lead_in_samples(self):
        """Samples of the lead-in (ramp + fade)."""
        return int(math.ceil((self.ramp_s + self.fade_s) * self.sample_rate_hz - 1e-9))

    def oscillation_envelope(self, first=0, n=None):
        """The fade-in of the oscillation: 0 during the offset ramp, the quintic step over ``fade_s``,
        then 1."""
        n = self.n_samples - int(first) if n is None else int(n)
        return smoothstep5(self.times(first, n), self.ramp_s, self.ramp_s + self.fade_s)[0]


def _check_lead_in(sig, ramp_s, fade_s):
    sig.ramp_s = require_nonnegative("ramp_s [s]", ramp_s)
    sig.fade_s = require_nonnegative("fade_s [s]", fade_s)
    if sig.ramp_s + sig.fade_s >= sig.duration_s:
        raise PiezoValueError("lead-in (%g s + %g s) must be shorter than the signal (%g s)"
                              % (sig.ramp_s, sig.fade_s, sig.duration_s))


class Multisine(_LeadIn, Signal):
    """``offset + sum_i a_i sin(2 pi f_i t + phi_i)``, exact derivatives.

    A lead-in starts it from rest: the offset ramps from 0 over ``ramp_s``, then the
    oscillation fades in over ``fade_s`` (both quintic smooth steps, so position, velocity and
    acceleration stay continuous and exact).  Defaults: no lead-in.
    """

    kind = "multisine"
    has_derivatives = True

    def __init__(self, frequencies_hz, amplitudes, offset=0.0, phases_rad=None, sample_rate_hz=20000.0,
                 duration_s=1.0, ramp_s=0.0, fade_s=0.0):
        super().__init__(sample_rate_hz, duration_s)
        _check_lead_in(self, ramp_s, fade_s)
        f = require_finite_array("frequencies_hz [Hz]", np.atleast_1d(frequencies_hz))
        a = require_finite_array("amplitudes", np.atleast_1d(amplitudes))
        if a.size == 1 and f.size > 1:
            a = np.full(f.size, a[0])
        if a.size != f.size:
            raise PiezoValueError("%d frequencies but %d amplitudes" % (f.size, a.size))
        nyq = self.sample_rate_hz / 2.0
        if np.any(f <= 0) or np.any(f >= nyq):
            raise PiezoValueError("frequencies must lie in (0, %g) Hz, got %s" % (nyq, f.tolist()))
        ph = np.zeros(f.size) if phases_rad is None else require_finite_array("phases_rad", np.atleast_1d(phases_rad))
        if ph.size != f.size:
            raise PiezoValueError("%d frequencies but %d phases" % (f.size, ph.size))
        self.frequencies_hz = f
        self.amplitudes = a
        self.phases_rad = ph
        self.offset = require_finite("offset", offset)

    def _evaluate(self, t):
        w = 2.0 * math.pi * self.frequencies_hz
        arg = np.outer(t, w) + self.phases_rad
        s = np.sin(arg)
        c = np.cos(arg)
        osc = s @ self.amplitudes
        dosc = c @ (self.amplitudes * w)
        ddosc = -(s @ (self.amplitudes * w * w))
        return _lead_in(t, self.offset, osc, dosc, ddosc, self.ramp_s, self.fade_s)

    @property
    def peak(self):
        return float(np.sum(np.abs(self.amplitudes)))

    @property
    def frequencies(self):
        return [float(f) for f in self.frequencies_hz]

    @property
    def nominal_amplitude(self):
        return float(np.max(np.abs(self.amplitudes)))

    def describe(self):
        return {"kind": self.kind, "frequencies_hz": self.frequencies_hz.tolist(),
                "amplitudes": self.amplitudes.tolist(), "offset": self.offset,
                "phases_rad": self.phases_rad.tolist(), "sample_rate_hz": self.sample_rate_hz,
                "duration_s": self.duration_s, "ramp_s": self.ramp_s, "fade_s": self.fade_s}


class Sine(Multisine):
    """``offset + amplitude sin(2 pi f t + phase)`` (with the optional lead-in of Multisine)."""

    kind = "sine"

    def __init__(self, frequency_hz, amplitude, offset=0.0, phase_rad=0.0, sample_rate_hz=20000.0,
                 duration_s=1.0, ramp_s=0.0, fade_s=0.0):
        super().__init__([frequency_hz], [amplitude], offset, [phase_rad], sample_rate_hz, duration_s,
                         ramp_s, fade_s)

    def describe(self):
        return {"kind": self.kind, "frequency_hz": float(self.frequencies_hz[0]),
                "amplitude": float(self.amplitudes[0]), "offset": self.offset,
                "phase_rad": float(self.phases_rad[0]), "sample_rate_hz": self.sample_rate_hz,
                "duration_s": self.duration_s, "ramp_s": self.ramp_s, "fade_s": self.fade_s}


class Triangle(Signal):
    """Symmetric triangle (raster scan line): ``offset +- amplitude`` at ``frequency_hz``.

    Its derivatives are not smooth, so none are given (G^-1 then uses its epsilon form).
    """

    kind = "triangle"

    def __init__(self, frequency_hz, amplitude, offset=0.0, sample_rate_hz=20000.0, duration_s=1.0):
        super().__init__(sample_rate_hz, duration_s)
        self.frequency_hz = require_in_range("frequency_hz [Hz]", frequency_hz, 1e-6, self.sample_rate_hz / 2)
        self.amplitude = require_finite("amplitude", amplitude)
        self.offset = require_finite("offset", offset)

    def _evaluate(self, t):
        ph = (t * self.frequency_hz) % 1.0
        tri = np.where(ph < 0.25, 4 * ph, np.where(ph < 0.75, 2 - 4 * ph, 4 * ph - 4))
        return self.offset + self.amplitude * tri, None, None

    def describe(self):
        return {"kind": self.kind, "frequency_hz": self.frequency_hz, "amplitude": self.amplitude,
                "offset": self.offset, "sample_rate_hz": self.sample_rate_hz, "duration_s": self.duration_s}


class Raster(_LeadIn, Signal):
    """Raster scan lines: a triangle ``offset +- amplitude`` at ``frequency_hz`` (one line up and one
    down per period) whose turnarounds are smoothed, with exact derivatives.

    How: the velocity is +v on the way up and -v on the way down; each turnaround reverses it
    over ``L = turnaround_fraction / (2 frequency_hz)`` seconds along a quintic smooth step,
    ``v (1 - 2 S(x))``, ``x`` going 0 -> 1 (velocity C2, acceleration continuous and bounded by
    ``1.875 * 2 v / L``).  The position is the closed-form integral; ``v = 2 amplitude /
    (T/2 - 5 L/16)`` keeps the peak-to-peak at ``2 amplitude``.  A fraction ``1 -
    turnaround_fraction`` of the time is at constant velocity: the "linear part" the scan uses
    (:meth:`linear_mask`).  Phase as :class:`Triangle`: rising through ``offset`` at t = 0, the top
    turnaround centred at a quarter period.  With the lead-in of :class:`Multisine`.
    """

    kind = "raster"
    has_derivatives = True

    def __init__(self, frequency_hz, amplitude, offset=0.0, turnaround_fraction=0.2, sample_rate_hz=20000.0,
                 duration_s=1.0, ramp_s=0.0, fade_s=0.0):
        super().__init__(sample_rate_hz, duration_s)
        _check_lead_in(self, ramp_s, fade_s)
        self.frequency_hz = require_in_range("frequency_hz [Hz]", frequency_hz, 1e-6, self.sample_rate_hz / 20)
        self.amplitude = require_finite("amplitude", amplitude)
        self.offset = require_finite("offset", offset)
        self.turnaround_fraction = require_in_range("turnaround_fraction", turnaround_fraction, 0.01, 0.99)
        T = 1.0 / self.frequency_hz
        self._L = self.turnaround_fraction * T / 2.0
        self._v = 2.0 * self.amplitude / (T / 2.0 - 5.0 * self._L / 16.0)

    @property
    def line_velocity(self):
        """Velocity on the linear part, um/s (positive going up)."""
        return self._v

    def _turn(self, tau):
        """Turnaround centred at tau = 0 from +v to -v: position relative to its apex, velocity,
        acceleration."""
        L, v = self._L, self._v
        x = np.clip((tau + L / 2.0) / L, 0.0, 1.0)
        S = x ** 3 * (10 - 15 * x + 6 * x * x)
        dS = 30 * x * x * (1 - x) ** 2 / L
        integral = x ** 4 * (2.5 - 3 * x + x * x)
        return v * (tau + L / 2.0) - 2 * v * L * integral - v * L * 11.0 / 32.0, v * (1 - 2 * S), -2 * v * dS

    def _evaluate(self, t):
        T = 1.0 / self.frequency_hz
        L, v, A = self._L, self._v, self.amplitude
        s = ((t * self.frequency_hz + 0.25) % 1.0) * T          # time since the bottom turnaround's centre
        edge = A - v * L * 11.0 / 32.0                          # |position - offset| where a line starts
        bottom = np.where(s < T / 2, s, s - T)                  # tau of the bottom turnaround
        pb, vb, ab = self._turn(bottom)
        pt, vt, at = self._turn(s - T / 2)
        seg = [s < L / 2, s < T / 2 - L / 2, s < T / 2 + L / 2, s < T - L / 2]   # bottom, up, top, down, bottom
        pos = np.select(seg, [-A - pb, -edge + v * (s - L / 2), A + pt, edge - v * (s - T / 2 - L / 2)], -A - pb)
        vel = np.select(seg, [-vb, v, vt, -v], -vb)
        acc = np.select(seg, [-ab, 0.0, at, 0.0], -ab)
        return _lead_in(t, self.offset, pos, vel, acc, self.ramp_s, self.fade_s)

    def linear_mask(self, first=0, n=None):
        """True where sample ``first + i`` lies on a line's constant-velocity part (after the lead-in)."""
        n = self.n_samples - int(first) if n is None else int(n)
        t = self.times(first, n)
        T = 1.0 / self.frequency_hz
        s = ((t * self.frequency_hz + 0.25) % 1.0) * T
        half = s % (T / 2)
        return (half >= self._L / 2) & (half < T / 2 - self._L / 2) & (t >= self.ramp_s + self.fade_s)

    @property
    def scan_range(self):
        return 2.0 * abs(self.amplitude)

    def describe(self):
        return {"kind": self.kind, "frequency_hz": self.frequency_hz, "amplitude": self.amplitude,
                "offset": self.offset, "turnaround_fraction": self.turnaround_fraction,
                "sample_rate_hz": self.sample_rate_hz, "duration_s": self.duration_s, "ramp_s": self.ramp_s,
                "fade_s": self.fade_s}


class Step(Signal):
    """``offset`` before ``t_step_s``, ``offset + amplitude`` from then on.

    ``ramp_s`` > 0 brings the offset in from 0 along a quintic smooth step first (it must end
    before the step).  ``transition_s`` > 0 makes the step itself a quintic smooth step of that
    duration starting at ``t_step_s`` (a trajectory a feed-forward can follow), with exact
    derivatives; 0 is the ideal step (no derivatives).
    """

    kind = "step"

    def __init__(self, amplitude, offset=0.0, t_step_s=0.0, sample_rate_hz=20000.0, duration_s=1.0, ramp_s=0.0,
                 transition_s=0.0):
        super().__init__(sample_rate_hz, duration_s)
        self.amplitude = require_finite("amplitude", amplitude)
        self.offset = require_finite("offset", offset)
        self.t_step_s = require_nonnegative("t_step_s [s]", t_step_s)
        self.ramp_s = require_nonnegative("ramp_s [s]", ramp_s)
        self.transition_s = require_nonnegative("transition_s [s]", transition_s)
        if self.ramp_s > 0 and self.ramp_s > self.t_step_s:
            raise PiezoValueError("the ramp (%g s) must end before the step (%g s)" % (self.ramp_s, self.t_step_s))

    @property
    def has_derivatives(self):
        return self.transition_s > 0

    @property
    def step_index(self):
        """The first sample of the step."""
        return int(math.ceil(self.t_step_s * self.sample_rate_hz - 1e-9))

    def _evaluate(self, t):
        if self.ramp_s > 0:
            b, db, ddb = (self.offset * x for x in smoothstep5(t, 0.0, self.ramp_s))
        else:
            b, db, ddb = np.full_like(t, self.offset), np.zeros_like(t), np.zeros_like(t)
        if self.transition_s == 0:
            return b + np.where(t >= self.t_step_s, self.amplitude, 0.0), None, None
        s, ds, dds = smoothstep5(t, self.t_step_s, self.t_step_s + self.transition_s)
        a = self.amplitude
        return b + a * s, db + a * ds, ddb + a * dds

    def describe(self):
        d = {"kind": self.kind, "amplitude": self.amplitude, "offset": self.offset,
             "t_step_s": self.t_step_s, "sample_rate_hz": self.sample_rate_hz, "duration_s": self.duration_s}
        if self.ramp_s:
            d["ramp_s"] = self.ramp_s
        if self.transition_s:
            d["transition_s"] = self.transition_s
        return d


class Chirp(Signal):
    """Linear chirp ``offset + amplitude sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))``, exact derivatives."""

    kind = "chirp"
    has_derivatives = True

    def __init__(self, f0_hz, f1_hz, amplitude, offset=0.0, sample_rate_hz=20000.0, duration_s=1.0):
        super().__init__(sample_rate_hz, duration_s)
        nyq = self.sample_rate_hz / 2
        self.f0_hz = require_in_range("f0_hz [Hz]", f0_hz, 0.0, nyq)
        self.f1_hz = require_in_range("f1_hz [Hz]", f1_hz, 0.0, nyq)
        self.amplitude = require_finite("amplitude", amplitude)
        self.offset = require_finite("offset", offset)

    def _evaluate(self, t):
        c = (self.f1_hz - self.f0_hz) / self.duration_s
        phi = 2 * math.pi * (self.f0_hz * t + 0.5 * c * t * t)
        dphi = 2 * math.pi * (self.f0_hz + c * t)
        ddphi = 2 * math.pi * c
        a = self.amplitude
        pos = self.offset + a * np.sin(phi)
        vel = a * np.cos(phi) * dphi
        acc = a * (-np.sin(phi) * dphi * dphi + np.cos(phi) * ddphi)
        return pos, vel, acc

    def describe(self):
        return {"kind": self.kind, "f0_hz": self.f0_hz, "f1_hz": self.f1_hz, "amplitude": self.amplitude,
                "offset": self.offset, "sample_rate_hz": self.sample_rate_hz, "duration_s": self.duration_s}


class Recorded(Signal):
    """A recorded reference (e.g. from a bag), no derivatives."""

    kind = "recorded"

    def __init__(self, samples, sample_rate_hz=20000.0):
        samples = require_finite_array("recorded samples", samples)
        super().__init__(sample_rate_hz, samples.size / float(sample_rate_hz))
        self.n_samples = samples.size
        self.samples = samples

    def evaluate(self, first=0, n=None, shift_samples=0.0):
        first = int(first)
        n = self.n_samples - first if n is None else int(n)
        if first < 0 or n < 0 or first + n > self.n_samples:
            raise PiezoValueError("samples %d..%d outside the record of %d" % (first, first + n, self.n_samples))
        idx = np.arange(first, first + n) + int(round(shift_samples))
        return self.samples[np.clip(idx, 0, self.n_samples - 1)], None, None

    def describe(self):
        return {"kind": self.kind, "n_samples": self.n_samples, "sample_rate_hz": self.sample_rate_hz}


class BandLimitedNoise(Recorded):
    """Band-limited white Gaussian noise (seeded): white noise through an 8th-order Butterworth
    band-pass ``[f_low_hz, f_high_hz]`` (low-pass when ``f_low_hz`` is 0), scaled to ``rms``."""

    kind = "white_noise"

    def __init__(self, rms, f_high_hz, f_low_hz=0.0, offset=0.0, seed=0, sample_rate_hz=20000.0,
                 duration_s=1.0):
        fs = require_in_range("sample_rate_hz [Hz]", sample_rate_hz, 1.0, 1e7)
        self.rms = require_positive("noise rms", rms)
        self.f_high_hz = require_in_range("f_high_hz [Hz]", f_high_hz, 1e-3, fs / 2 * 0.999)
        self.f_low_hz = require_in_range("f_low_hz [Hz]", f_low_hz, 0.0, self.f_high_hz * 0.999)
        self.offset = require_finite("offset", offset)
        self.seed = require_int_in_range("seed", seed, 0, 2**63 - 1)
        n = int(round(require_positive("duration_s [s]", duration_s) * fs))
        if n < 16:
            raise PiezoValueError("band-limited noise needs at least 16 samples, got %d" % n)
        rng = np.random.default_rng(self.seed)
        white = rng.standard_normal(n + 4096)
        if self.f_low_hz > 0:
            sos = scipy.signal.butter(4, [self.f_low_hz, self.f_high_hz], btype="bandpass", fs=fs, output="sos")
        else:
            sos = scipy.signal.butter(8, self.f_high_hz, btype="lowpass", fs=fs, output="sos")
        x = scipy.signal.sosfilt(sos, white)[4096:]  # drop the filter's start-up transient
        x = x - x.mean()
        x *= self.rms / np.sqrt(np.mean(x * x))
        super().__init__(self.offset + x, fs)
        self.duration_s = require_positive("duration_s [s]", duration_s)

    def describe(self):
        return {"kind": self.kind, "rms": self.rms, "f_high_hz": self.f_high_hz, "f_low_hz": self.f_low_hz,
                "offset": self.offset, "seed": self.seed, "sample_rate_hz": self.sample_rate_hz,
                "duration_s": self.duration_s}


def period_samples(signal, max_multiple=50):
    """The period of a periodic reference in whole samples (the smallest whole multiple of its
    fundamental's period that is an integer number of samples), or None: sines and multisines whose
    frequencies share a fundamental, rasters and triangles."""
    fs = signal.sample_rate_hz
    kind = getattr(signal, "kind", "")
    if kind not in ("sine", "multisine", "raster", "triangle"):
        return None
    freqs = signal.frequencies
    if not freqs:
        return None
    f0 = freqs[0]
    for f in freqs[1:]:                              # the fundamental: the largest f0 dividing every f
        f0 = math.gcd(int(round(f0 * 1000)), int(round(f * 1000))) / 1000.0
    if f0 <= 0:
        return None
    for m in range(1, max_multiple + 1):
        p = m * fs / f0
        if abs(p - round(p)) < 1e-9 * p:
            return int(round(p))
    return None


SIGNAL_KINDS = {c.kind: c for c in (Sine, Multisine, Triangle, Raster, Step, Chirp, BandLimitedNoise)}


def make_signal(spec):
    """Build a signal from a dict such as ``Signal.describe()`` returns.

    Raises
    ------
    PiezoValueError
        For an unknown ``kind`` or bad parameters.
    """
    if not isinstance(spec, dict) or "kind" not in spec:
        raise PiezoValueError("signal spec must be a dict with a 'kind', got %r" % (spec,))
    spec = dict(spec)
    kind = spec.pop("kind")
    cls = SIGNAL_KINDS.get(kind)
    if cls is None:
        raise PiezoValueError("unknown signal kind %r (known: %s)" % (kind, ", ".join(sorted(SIGNAL_KINDS))))
    try:
        return cls(**spec)
    except TypeError as exc:
        raise PiezoValueError("bad parameters for a %s signal: %s" % (kind, exc)) from None
