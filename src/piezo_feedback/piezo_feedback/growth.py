"""The growth guard: an unstable loop caught while its error is still small (ROS-free).

An unstable closed loop grows geometrically out of the sensor noise, whatever the reference.  The
kernel's following-error check (:mod:`piezo_feedback.guard`) trips only once the rms error exceeds
its limit, which is sized for the worst *stable* loop (6 um by default); a loop that diverges
slowly runs for seconds below it and its metrics read like a result.  ``composite_tuned`` on a
stage whose first mode fell 4.7 % after identification (a 5 g payload) is such a loop: its error,
0.011 um at rest, doubles about every 0.45 s, at 91-95 Hz, on every reference.

What the growth guard watches is the part of the error that does not repeat::

    d_k = e_k - e_(k-P)

with P the reference's period (sine, multisine, raster, triangle: ``piezo_core.signals.period_samples``,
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

A loop that grows more slowly than ``factor`` per span is judged over longer spans too: the same
rule over ten windows of SCALE (4) times the length, and so on, LEVELS (4) spans in all (0.5, 2, 8
and 32 s by default), each window of a span the sum of SCALE of the one below (still constant
memory).  ``pi_notch`` with 7.5 g on a model identified bare (it holds 7.0 g) grows about
x1.45 per 0.5 s: over 2 s it trips at 2.7 s, at 0.13 um rms, where the following error took 8 s.
A span holding a window whose command clipped (range or slew) in more than SATURATED_SHARE (1 %)
of its samples is not judged: a loop bounded by its actuator does not grow out of the noise, and
a stage driven beyond what it can follow wanders (``pi_notch`` on ``realistic``'s 150 Hz sine, 36 %
clipped: its non-repeating error swings between 0.14 and 0.25 um at 80 Hz, once x2 over 0.5 s in a
60 s run); the following error guards that case.

Over the 384 bags of the full campaign of stop 28 (every stage, reference, controller and learning
trial) the rule with ``factor`` 2 and ``span`` 0.5 s trips exactly on the 7 runs of
``composite_tuned`` on that stale 5 g model, 0.56-1.17 s into them, and on 2 of the 5 runs of the
paper's no-notch PI (whose row runs with its guards off; the other 3 limit-cycle at the voltage
limits before); on nothing else (``bench/growth_over_bags.py`` replays a campaign's bags through
this class).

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
from piezo_core.signals import period_samples
from piezo_core.validation import PiezoValueError

__all__ = ["GrowthGuard", "WINDOWS", "RISES", "FLOOR_FACTOR", "FLOOR_UM", "LEVELS", "SCALE", "SATURATED_SHARE"]

WINDOWS = 10           # windows per span
RISES = 8              # rises (window to window) over the span that make growth
FLOOR_FACTOR = 4.0     # ... and the rms at least this many times the experiment's lowest window
FLOOR_UM = 1e-3        # windows below this rms count as this (a noiseless stage)
LEVELS = 4             # spans judged: span, SCALE x span, SCALE^2 x span, ... (0.5, 2, 8, 32 s by default)
SCALE = 4              # windows of a level: SCALE windows of the level below
# a window whose command clipped (range or slew) in more than this share of its samples is a
# saturated loop's (bounded by its actuator, not growing out of the noise): no span holding one is judged
SATURATED_SHARE = 0.01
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
        self._saturated = 0                   # its samples whose command was clipped (range or slew)
        self._last = np.zeros(self.window)    # d of the last full window (its spectrum, at a trip)
        self._fill = 0
        self._levels = [_Level(self.window * SCALE ** j) for j in range(LEVELS)]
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
            e, f = e[:stop[0]], f[:stop[0]]
            self.watching = False
        ext = np.concatenate([self._tail, e]) if self._tail.size else e
        start = first - self._tail.size        # sample index of ext[0]
        if ext.size > self.lag:
            d = ext[self.lag:] - ext[:-self.lag]          # of the last d.size samples of this block
            clipped = f[f.size - d.size:] & (F.SATURATED | F.SLEW_LIMITED)
            self._windows(start + self.lag, d, clipped if clipped.any() else None)
        self._tail = ext[-self.lag:].copy() if ext.size >= self.lag else ext.copy()

    def _windows(self, d_first, d, saturated):
        """d of samples ``d_first ..``; ``saturated``: their clipped flags (nonzero where clipped), or
        None where none is."""
        i = 0
        while i < d.size and not self.tripped:
            take = min(self.window - self._count, d.size - i)
            part = d[i:i + take]
            self._sum += float(np.dot(part, part))
            if saturated is not None:
                self._saturated += int(np.count_nonzero(saturated[i:i + take]))
            self._last[self._fill:self._fill + take] = part
            self._fill += take
            self._count += take
            i += take
            if self._count == self.window:
                self._close(d_first + i - 1)
                self._sum, self._count, self._fill, self._saturated = 0.0, 0, 0, 0

    def _close(self, sample):
        """A level-0 window ended at ``sample``: judge it, and every level whose window it completes."""
        total, saturated = self._sum, self._saturated > SATURATED_SHARE * self.window
        for level in self._levels:
            if level.add(total, saturated):
                self._judge(level, sample)
                if self.tripped:
                    return
            if not level.pending_full():
                return
            total, saturated = level.take_pending()

    def _judge(self, level, sample):
        h = level.rms
        if len(h) < WINDOWS + 1 or any(level.saturated):
            return
        q = h[-1]
        rises = sum(b > a for a, b in zip(h, h[1:]))
        growth = q / h[0]
        if rises >= RISES and growth >= self.factor and q >= FLOOR_FACTOR * level.floor:
            self.trip_sample = sample
            span = WINDOWS * level.window / self.fs
            self.tripped = ("growing error at sample %d: what does not repeat of the error grew x%.1f over the last "
                            "%.2g s (rising in %d of %d windows), to %.3g um rms, %.1f times its floor, strongest "
                            "near %.0f Hz: an unstable loop, or a command that drives a growing oscillation (is the "
                            "model still the stage's? check it, identify again)"
                            % (sample, growth, span, rises, WINDOWS, q, q / level.floor, self._peak_hz()))

    def _peak_hz(self):
        """The strongest frequency of the last window's d (zero-padded 4x, Hann)."""
        n = self.window
        spec = np.abs(np.fft.rfft(self._last * np.hanning(n), 4 * n))
        spec[0] = 0.0
        return float(np.argmax(spec)) * self.fs / (4 * n)


class _Level:
    """The windows of one span: the last WINDOWS + 1 rms values (and whether the command saturated in
    each) and the lowest so far, and what the level above is collecting from them."""

    def __init__(self, window):
        self.window = int(window)
        self.rms, self.saturated = [], []
        self.floor = math.inf
        self._up_sum, self._up_n, self._up_saturated = 0.0, 0, False

    def add(self, total, saturated):
        """A window of this level ended with ``total`` (its sum of d^2); True once there is history."""
        q = max(math.sqrt(total / self.window), FLOOR_UM)
        self.floor = min(self.floor, q)
        self.rms.append(q)
        self.saturated.append(bool(saturated))
        if len(self.rms) > WINDOWS + 1:
            del self.rms[0], self.saturated[0]
        self._up_sum += total
        self._up_n += 1
        self._up_saturated = self._up_saturated or bool(saturated)
        return len(self.rms) == WINDOWS + 1

    def pending_full(self):
        return self._up_n == SCALE

    def take_pending(self):
        """The window of the level above: (sum of d^2, saturated in any of its windows)."""
        out = (self._up_sum, self._up_saturated)
        self._up_sum, self._up_n, self._up_saturated = 0.0, 0, False
        return out
