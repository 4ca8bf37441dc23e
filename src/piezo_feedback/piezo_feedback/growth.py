"""The growth guard: an unstable loop caught while its error is still small (ROS-free).

An unstable closed loop grows geometrically out of the sensor noise, whatever the reference.  The
kernel's following-error check (:mod:`piezo_feedback.guard`) trips only once the rms error exceeds
its limit, which is sized for the worst *stable* loop (6 um by default); a loop that diverges
slowly runs for seconds below it and its metrics read like a result.  ``composite_tuned`` on a
stage whose first mode fell 4.7 % after identification (a 5 g payload) is such a loop: its error,
0.011 um at rest, doubles about every 0.45 s, at 91-95 Hz, on every reference.

What the growth guard watches is the part of the error that does not repeat::

    d_k = e_k - e_(k-P)

with P the reference's period (sine, multisine, raster, triangle: ``piezo_feedback.ilc.period_samples``,
or the nearest whole number of samples to the fundamental's period) or one window (a step: the
reference is constant once it has settled).  A stable loop's d is stationary once the lead-in has
passed -- sensor noise, and what of the error does not repeat -- whatever the size of its tracking
error; an unstable loop's grows.  The rms of d is taken over consecutive windows of a tenth of the
span; the guard trips at the end of a window when, over the last ``span`` (ten windows),

* the rms rose from one window to the next in at least 8 of the 10,
* it grew by at least ``factor``,
* and it is at least 4 times the lowest window of the experiment so far (the floor: the stage at
  rest before the lead-in; windows below 1 nm count as 1 nm, for a noiseless simulation).

A step, a fade-in or a change of the reference raises d once and then lets it decay: it is one
rise, not eight.  Chirps and recorded references are not watched: their error may grow by design.
Over the 384 bags of the full campaign of stop 28 (every stage, reference, controller and learning
trial) the rule with ``factor`` 2 and ``span`` 0.5 s trips exactly on the 7 runs of
``composite_tuned`` on that stale 5 g model, 0.56-1.17 s into them, and on the paper's no-notch PI
(whose row runs with its guards off); on nothing else (``bench/growth_over_bags.py`` replays a
campaign's bags through this class).

A learned correction that has learnt a growing transient (learning a stale model's lead-in
ringing, ``learn_lead_in``) drives such an oscillation too: its trial trips, and learning stops
with the best correction before it.

A trip is a fault of the loop, latched like a following error: the output ramps to the safe
voltage (samples flagged ``GROWING_ERROR | SERVO_OFF``; over a bridge, the target told servo off
ramps to its own), servo off until reset.
"""
import math

import numpy as np
from piezo_core import flags as F
from piezo_core.validation import PiezoValueError

from .ilc import period_samples

__all__ = ["GrowthGuard", "WINDOWS", "RISES", "FLOOR_FACTOR", "FLOOR_UM"]

WINDOWS = 10           # windows per span
RISES = 8              # rises (window to window) over the span that make growth
FLOOR_FACTOR = 4.0     # ... and the rms at least this many times the experiment's lowest window
FLOOR_UM = 1e-3        # windows below this rms count as this (a noiseless stage)
PERIODIC = ("sine", "multisine", "raster", "triangle")


class GrowthGuard:
    """Watches one experiment's error, block by block, in constant memory.

    Parameters
    ----------
    lag : int
        Samples between the two errors compared (the reference's period, or a window).
    window : int
        Samples per window (a tenth of the span).
    factor : float
        Growth over the span that trips (with the rises and the floor, see the module).
    sample_rate_hz : float
    """

    def __init__(self, lag, window, factor, sample_rate_hz):
        self.lag, self.window, self.factor = int(lag), int(window), float(factor)
        self.fs = float(sample_rate_hz)
        if self.lag < 1 or self.window < 1 or not self.factor > 1.0:
            raise PiezoValueError("growth guard needs lag >= 1, window >= 1 and factor > 1, got %r, %r, %r"
                                  % (lag, window, factor))
        self._tail = np.zeros(0)              # the last `lag` errors before the next block
        self._sum, self._count = 0.0, 0       # of d^2 in the window being filled
        self._last = np.zeros(self.window)    # d of the last full window (its spectrum, at a trip)
        self._fill = 0
        self._rms = []                        # the last WINDOWS + 1 window rms values
        self._floor = math.inf
        self.watching = True
        self.tripped = ""                     # why it tripped ("" until it does)
        self.trip_sample = -1

    @classmethod
    def for_experiment(cls, signal, closed_loop, factor, span_s):
        """The guard of an experiment, or None where it does not apply: open loop, ``factor`` 0, a
        chirp or a recorded reference, a period longer than a quarter of the experiment."""
        if not closed_loop or factor <= 0:
            return None
        fs = signal.sample_rate_hz
        window = max(int(round(span_s * fs / WINDOWS)), 1)
        kind = getattr(signal, "kind", "")
        if kind in PERIODIC:
            lag = period_samples(signal)
            if lag is None and signal.frequencies:
                lag = int(round(fs / min(signal.frequencies)))
        elif kind == "step":
            lag = window
        else:
            return None
        if not lag or lag > signal.n_samples // 4:
            return None
        return cls(lag, window, factor, fs)

    def add(self, first, error_um, flags):
        """The errors of samples ``first ..`` (contiguous with the last call) and their flags; after a
        trip :attr:`tripped` says why."""
        if not self.watching or self.tripped:
            return
        e = np.asarray(error_um, dtype=float)
        f = np.asarray(flags)
        stop = np.flatnonzero((f & F.SERVO_OFF) | ~np.isfinite(e))
        if stop.size:                          # the loop is open (a fault, a stop) or the error is not finite
            e = e[:stop[0]]
            self.watching = False
        ext = np.concatenate([self._tail, e]) if self._tail.size else e
        start = first - self._tail.size        # sample index of ext[0]
        if ext.size > self.lag:
            d = ext[self.lag:] - ext[:-self.lag]
            self._windows(start + self.lag, d)
        self._tail = ext[-self.lag:].copy() if ext.size >= self.lag else ext.copy()

    def _windows(self, d_first, d):
        i = 0
        while i < d.size and not self.tripped:
            take = min(self.window - self._count, d.size - i)
            part = d[i:i + take]
            self._sum += float(np.dot(part, part))
            self._last[self._fill:self._fill + take] = part
            self._fill += take
            self._count += take
            i += take
            if self._count == self.window:
                self._close(d_first + i - 1)
                self._sum, self._count, self._fill = 0.0, 0, 0

    def _close(self, sample):
        q = max(math.sqrt(self._sum / self.window), FLOOR_UM)
        self._floor = min(self._floor, q)
        self._rms.append(q)
        if len(self._rms) > WINDOWS + 1:
            del self._rms[0]
        if len(self._rms) < WINDOWS + 1:
            return
        rises = sum(b > a for a, b in zip(self._rms, self._rms[1:]))
        growth = q / self._rms[0]
        if rises >= RISES and growth >= self.factor and q >= FLOOR_FACTOR * self._floor:
            self.trip_sample = sample
            span = WINDOWS * self.window / self.fs
            self.tripped = ("growing error at sample %d: what does not repeat of the error grew x%.1f over the last "
                            "%.2g s (rising in %d of %d windows), to %.3g um rms, %.1f times its floor, strongest "
                            "near %.0f Hz: an unstable loop, or a command that drives a growing oscillation (is the "
                            "model still the stage's? check it, identify again)"
                            % (sample, growth, span, rises, WINDOWS, q, q / self._floor, self._peak_hz()))

    def _peak_hz(self):
        """The strongest frequency of the last window's d (zero-padded 4x, Hann)."""
        n = self.window
        spec = np.abs(np.fft.rfft(self._last * np.hanning(n), 4 * n))
        spec[0] = 0.0
        return float(np.argmax(spec)) * self.fs / (4 * n)
