"""Tracking metrics of the paper (Sect. 4.1).

``error(k) = x(k) - x_d(k)`` (measured minus desired), ``e_pv = max(error) - min(error)``,
``e_rms = sqrt(mean(error^2))``; also ``max |error|``.  All in um.
"""
import math
from dataclasses import dataclass, asdict

import numpy as np

from .validation import PiezoValueError, require_finite_array

__all__ = ["tracking_error", "e_pv", "e_rms", "e_max_abs", "TrackingMetrics", "compute_metrics",
           "steady_state_window", "MetricsAccumulator"]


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
