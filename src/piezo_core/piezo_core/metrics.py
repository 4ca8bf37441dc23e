"""Tracking metrics of the paper (Sect. 4.1), scan metrics and step-response metrics.

``error(k) = x(k) - x_d(k)`` (measured minus desired), ``e_pv = max(error) - min(error)``,
``e_rms = sqrt(mean(error^2))``; also ``max |error|``.  All in um.  :func:`scan_metrics` adds them
as % of the scan range (peak-to-peak of the reference) and over a mask (a raster's linear part);
:func:`step_metrics` gives rise time (10-90 %), overshoot and settling times.
"""
import math
from dataclasses import dataclass, asdict

import numpy as np

from .validation import PiezoValueError, require_finite_array

__all__ = ["tracking_error", "e_pv", "e_rms", "e_max_abs", "TrackingMetrics", "compute_metrics",
           "steady_state_window", "MetricsAccumulator", "StepMetrics", "step_metrics", "scan_metrics",
           "whole_periods", "period_average", "repeatable_error"]


def tracking_error(x_um, x_d_um):
    """``x - x_d`` in um (paper's sign)."""
    x = require_finite_array("position x [um]", x_um)
    xd = require_finite_array("desired position x_d [um]", x_d_um)
    if x.shape != xd.shape:
        raise PiezoValueError("x (%d) and x_d (%d) differ in length" % (x.size, xd.size))
    return x - xd


def e_pv(error_um):
    """Peak-to-valley of the error, um."""
    e = require_finite_array("error [um]", error_um)
    return float(e.max() - e.min())


def e_rms(error_um):
    """Root mean square of the error, um."""
    e = require_finite_array("error [um]", error_um)
    return float(np.sqrt(np.mean(e * e)))


def e_max_abs(error_um):
    """Largest absolute error, um."""
    e = require_finite_array("error [um]", error_um)
    return float(np.max(np.abs(e)))


def steady_state_window(n_total, n_samples=None, settle_samples=0):
    """Slice of the evaluation window: the last ``n_samples`` samples after ``settle_samples``.

    Raises
    ------
    PiezoValueError
        If the window is empty or larger than what is left after settling.
    """
    n_total = int(n_total)
    settle = int(settle_samples)
    if settle < 0 or settle >= n_total:
        raise PiezoValueError("settle_samples=%d leaves no samples of %d" % (settle, n_total))
    avail = n_total - settle
    n = avail if n_samples is None else int(n_samples)
    if not 0 < n <= avail:
        raise PiezoValueError("window of %d samples does not fit %d samples after settling" % (n, avail))
    return slice(n_total - n, n_total)


@dataclass(frozen=True)
class TrackingMetrics:
    """Metrics of one window (um)."""

    e_pv_um: float
    e_rms_um: float
    e_max_abs_um: float
    first_sample: int
    n_samples: int

    def as_dict(self):
        return asdict(self)


class MetricsAccumulator:
    """The metrics of an error delivered block by block, in constant memory.

    Samples before ``start`` are ignored; the rest come in increasing order (gaps allowed: a lost
    block).  e_pv and max |error| are exact; the mean square is summed per chunk of ``CHUNK``
    samples counted from ``start`` (each chunk correctly rounded, ``math.fsum``), so the result
    does not depend on how the samples were split into blocks: :func:`compute_metrics` of the
    whole array gives the same bits.
    """

    CHUNK = 4096

    def __init__(self, start=0):
        self.start = int(start)
        self.n = 0
        self.lo, self.hi, self.max_abs = math.inf, -math.inf, 0.0
        self._sum_sq = 0.0
        self._tail = []             # pieces of the chunk being filled
        self._next = None           # the sample index that continues the tail

    def add(self, first, error_um):
        """Samples ``first``, ``first + 1``, ... of the error, um."""
        e = np.asarray(error_um, dtype=float).ravel()
        first = int(first)
        if first < self.start:
            e = e[self.start - first:]
            first = self.start
        if e.size == 0:
            return
        if self._next is not None and first < self._next:
            raise PiezoValueError("error samples from %d after samples up to %d: out of order" % (first, self._next))
        if not np.all(np.isfinite(e)):
            raise PiezoValueError("error [um] holds non-finite values")
        self.lo, self.hi = min(self.lo, float(e.min())), max(self.hi, float(e.max()))
        self.max_abs = max(self.max_abs, float(np.max(np.abs(e))))
        self.n += e.size
        if self._next is not None and first != self._next:
            self._flush()                           # a gap ends the chunk
        pos = first
        while e.size:
            end = self.start + ((pos - self.start) // self.CHUNK + 1) * self.CHUNK
            take = min(e.size, end - pos)
            self._tail.append(e[:take])
            pos += take
            e = e[take:]
            if pos == end:
                self._flush()
        self._next = pos

    def _flush(self):
        if self._tail:
            sq = np.concatenate(self._tail) if len(self._tail) > 1 else self._tail[0]
            self._sum_sq += math.fsum((sq * sq).tolist())
            self._tail = []

    def mean_square(self):
        tail = math.fsum((x * x for t in self._tail for x in t.tolist()))
        return (self._sum_sq + tail) / self.n if self.n else math.nan

    def result(self):
        """:class:`TrackingMetrics` of what was added (PiezoValueError if nothing was)."""
        if self.n == 0:
            raise PiezoValueError("no error samples from sample %d on" % self.start)
        return TrackingMetrics(self.hi - self.lo, math.sqrt(self.mean_square()), self.max_abs, self.start, self.n)


def compute_metrics(error_um, n_samples=None, settle_samples=0):
    """Metrics of ``error_um`` over the steady-state window (see :func:`steady_state_window`),
    computed as :class:`MetricsAccumulator` does (the same bits as block by block)."""
    e = require_finite_array("error [um]", error_um)
    w = steady_state_window(e.size, n_samples, settle_samples)
    acc = MetricsAccumulator(w.start)
    acc.add(w.start, e[w])
    return acc.result()


def scan_metrics(error_um, reference_um, mask=None):
    """e_pv, e_rms (um and % of the scan range ``ptp(reference)``) of ``error_um``, and the same over
    the samples where ``mask`` is true (a raster's linear part) under ``"linear"``, with the
    fraction of samples it keeps."""
    e = require_finite_array("error [um]", error_um)
    r = require_finite_array("reference [um]", reference_um)
    if e.shape != r.shape:
        raise PiezoValueError("error (%d) and reference (%d) differ in length" % (e.size, r.size))
    rng = float(np.ptp(r))
    if not rng > 0:
        raise PiezoValueError("the reference does not move: no scan range for percentages")

    def part(x):
        m = compute_metrics(x)
        return {"e_pv_um": m.e_pv_um, "e_rms_um": m.e_rms_um, "e_max_abs_um": m.e_max_abs_um,
                "e_pv_pct": 100.0 * m.e_pv_um / rng, "e_rms_pct": 100.0 * m.e_rms_um / rng}
    out = dict(part(e), range_um=rng, n_samples=int(e.size))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != e.shape:
            raise PiezoValueError("mask (%d) and error (%d) differ in length" % (mask.size, e.size))
        if not mask.any():
            raise PiezoValueError("the mask keeps no sample")
        out["linear"] = dict(part(e[mask]), fraction=float(mask.mean()))
    return out


def whole_periods(n_samples, start, period):
    """``(first, count)``: the first multiple of ``period`` at or after ``start`` (periods counted
    from sample 0), and how many whole periods of a record of ``n_samples`` fit from there."""
    P = int(period)
    if P < 1:
        raise PiezoValueError("period must be >= 1 sample, got %r" % period)
    first = -(-int(start) // P) * P
    return first, max(0, (int(n_samples) - first) // P)


def period_average(x, start, period):
    """``(segments, first)``: the whole periods of ``x`` from :func:`whole_periods`, one per row --
    or ``(None, first)`` if fewer than two fit.  Their mean over the rows is what repeats; the rest
    is what does not."""
    x = np.asarray(x, dtype=float)
    P = int(period)
    first, n_per = whole_periods(x.size, start, P)
    if n_per < 2:
        return None, first
    return x[first:first + n_per * P].reshape(n_per, P), first


def repeatable_error(error_um, start, period, mask=None):
    """The error that repeats from period to period of a periodic reference -- what learning can
    remove and the sensor noise does not hide: e_rms of the period-averaged error from ``start``
    (over the phases where the periodic ``mask`` is true, e.g. a raster's linear part);
    ``nonrep_um``, the rms of the part that does not repeat (each period's deviation from the
    average, unbiased): the floor of e_rms for any correction learned from period to period, since
    a feed-forward change cannot remove what differs between periods (the loop's response to the
    sensor noise); and ``noise_um``, what that part leaves in the average (``nonrep_um`` over
    sqrt(number of periods)).  None if fewer than two periods fit."""
    e = require_finite_array("error [um]", error_um)
    seg, first = period_average(e, start, period)
    if seg is None:
        return None
    mean = seg.mean(axis=0)
    resid = seg - mean
    if mask is not None:
        m = np.asarray(mask, dtype=bool)[first:first + int(period)]
        if not m.any():
            raise PiezoValueError("the mask keeps no phase of the period")
        mean, resid = mean[m], resid[:, m]
    n_per = seg.shape[0]
    nonrep = float(np.sqrt(np.mean(resid ** 2) * n_per / (n_per - 1)))
    return {"e_rms_um": float(np.sqrt(np.mean(mean ** 2))), "nonrep_um": nonrep,
            "noise_um": nonrep / math.sqrt(n_per), "periods": int(n_per), "period_samples": int(period)}


@dataclass(frozen=True)
class StepMetrics:
    """Step response from y0 to y1: rise time 10-90 % (s), overshoot (% of the step), settling times
    (s after the step, None if the record ends outside the band) into +-1 % of the step and into
    +-``abs_band_um``; steady-state error over the last tenth (um)."""

    rise_time_s: float
    overshoot_pct: float
    settling_time_1pct_s: float
    settling_time_abs_s: float
    abs_band_um: float
    steady_state_error_um: float

    def as_dict(self):
        return asdict(self)


def _crossing(t, y, level, start):
    """First time from index ``start`` on where y reaches ``level`` (linear interpolation)."""
    idx = np.nonzero(y[start:] >= level)[0]
    if idx.size == 0:
        return math.nan
    i = start + int(idx[0])
    if i == 0 or y[i] == level:
        return float(t[i])
    return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))


def _settling(t, dev, band, t_step):
    """Time after ``t_step`` from which ``|dev|`` stays within ``band`` (interpolated at the last exit)."""
    out = np.nonzero(np.abs(dev) > band)[0]
    if out.size == 0:
        return 0.0
    i = int(out[-1])
    if i == dev.size - 1:
        return None
    a, b = abs(dev[i]), abs(dev[i + 1])
    frac = (a - band) / (a - b) if a != b else 0.0
    return float(t[i] + frac * (t[i + 1] - t[i]) - t_step)


def step_metrics(y_um, sample_rate_hz, step_index, y0_um, y1_um, abs_band_um=0.1, smooth_samples=0):
    """:class:`StepMetrics` of the measured ``y_um`` for a step from ``y0_um`` to ``y1_um`` applied at
    sample ``step_index`` (sample i is at time i / sample_rate_hz).  A downward step is measured on
    the mirrored record.  Crossings are interpolated linearly between samples.

    ``smooth_samples`` > 1 first averages the record over that many samples, centred (a sensor's
    noise would otherwise leave a +-1 % band of a small step again and again: with 10 nm rms noise
    a 2 um step's band is only 2 sigma wide).  The average stretches a rise as short as its window
    by about 10 %.
    """
    y = require_finite_array("position y [um]", y_um)
    k = int(smooth_samples)
    if k > 1:
        pad = np.r_[np.full(k // 2, y[0]), y, np.full(k - 1 - k // 2, y[-1])]
        y = np.convolve(pad, np.ones(k) / k, mode="valid")
    fs = float(sample_rate_hz)
    k0 = int(step_index)
    if not 0 <= k0 < y.size - 2:
        raise PiezoValueError("step index %d outside the record of %d samples" % (k0, y.size))
    height = float(y1_um) - float(y0_um)
    if not height != 0 or not math.isfinite(height):
        raise PiezoValueError("step from %r to %r um has no height" % (y0_um, y1_um))
    sgn = 1.0 if height > 0 else -1.0
    t = np.arange(y.size) / fs
    z = sgn * (y - float(y0_um)) / abs(height)          # normalised: 0 -> 1
    t10 = _crossing(t, z, 0.1, k0)
    t90 = _crossing(t, z, 0.9, k0)
    dev = y[k0:] - float(y1_um)
    tail = dev[-max(1, dev.size // 10):]
    return StepMetrics(rise_time_s=t90 - t10, overshoot_pct=max(0.0, 100.0 * (float(z[k0:].max()) - 1.0)),
                       settling_time_1pct_s=_settling(t[k0:], dev, 0.01 * abs(height), t[k0]),
                       settling_time_abs_s=_settling(t[k0:], dev, float(abs_band_um), t[k0]),
                       abs_band_um=float(abs_band_um), steady_state_error_um=float(np.mean(tail)))
