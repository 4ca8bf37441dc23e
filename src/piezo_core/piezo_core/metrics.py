"""Tracking metrics of the paper (Sect. 4.1).

``error(k) = x(k) - x_d(k)`` (measured minus desired), ``e_pv = max(error) - min(error)``,
``e_rms = sqrt(mean(error^2))``; also ``max |error|``.  All in um.
"""
from dataclasses import dataclass, asdict

import numpy as np

from .validation import PiezoValueError, require_finite_array

__all__ = ["tracking_error", "e_pv", "e_rms", "e_max_abs", "TrackingMetrics", "compute_metrics",
           "steady_state_window"]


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


def compute_metrics(error_um, n_samples=None, settle_samples=0):
    """Metrics of ``error_um`` over the steady-state window (see :func:`steady_state_window`)."""
    e = require_finite_array("error [um]", error_um)
    w = steady_state_window(e.size, n_samples, settle_samples)
    ew = e[w]
    return TrackingMetrics(e_pv(ew), e_rms(ew), e_max_abs(ew), int(w.start), int(ew.size))
