"""Notch filter N_f of the paper (Eq. 8), its discretisation, and the block that runs it.

Design is apart from filtering, as in scipy.signal: :func:`notch_tf` gives the continuous
section, :func:`notch_sos` the discrete second-order sections (scipy's ``sos`` layout, so
``scipy.signal.sosfilt`` runs them too), and :class:`NotchFilter` runs them sample by sample
with its state in and out (``zi`` as in ``sosfilt``).

Discretisation: Tustin (bilinear) with the frequency pre-warped at the section's f_n.  The
notch exists to cancel the resonance at f_n, so that is the frequency whose response must be
exact; the bilinear map keeps the filter stable and of the same order, and at 20 kHz its
frequency warping elsewhere stays below 0.1 dB / 1 deg up to 1 kHz (tested).  Impulse or
step invariance would distort the numerator, pole-zero matching the high-frequency gain.
"""
import math
from dataclasses import dataclass, asdict

import numpy as np
from piezo_core.sos import SosFilter
from piezo_core.validation import PiezoValueError, require_in_range, require_positive

__all__ = ["NotchParams", "unit_dc_gain", "notch_tf", "notch_sos", "NotchFilter"]


def unit_dc_gain(f_n_hz, f_d_hz):
    """Gain k of Eq. 8 that gives unit DC gain: ``(f_d / f_n)^2``."""
    return (require_positive("f_d [Hz]", f_d_hz) / require_positive("f_n [Hz]", f_n_hz)) ** 2


@dataclass(frozen=True)
class NotchParams:
    """One section of Eq. 8.

    Parameters
    ----------
    zeta_n : float
        Damping of the plant's resonance to cancel (numerator).
    f_n_hz : float
        Frequency of the plant's resonance, Hz.
    zeta_d : float
        Desired damping (denominator).
    f_d_hz : float
        Desired natural frequency, Hz.
    k : float, optional
        Gain; default ``(f_d / f_n)^2`` (unit DC gain; the paper does not state k).
    """

    zeta_n: float
    f_n_hz: float
    zeta_d: float
    f_d_hz: float
    k: float = None

    def __post_init__(self):
        f = object.__setattr__
        f(self, "zeta_n", require_in_range("notch zeta_n", self.zeta_n, 0.0, 10.0))
        f(self, "f_n_hz", require_positive("notch f_n [Hz]", self.f_n_hz))
        f(self, "zeta_d", require_in_range("notch zeta_d", self.zeta_d, 1e-6, 10.0))
        f(self, "f_d_hz", require_positive("notch f_d [Hz]", self.f_d_hz))
        if self.k is None:
            f(self, "k", unit_dc_gain(self.f_n_hz, self.f_d_hz))
        else:
            f(self, "k", require_positive("notch k", self.k))

    def as_dict(self):
        return asdict(self)


def notch_tf(params):
    """Continuous section (b, a), descending powers of s, of Eq. 8."""
    p = params
    b = p.k * np.array([1.0, 4 * math.pi * p.zeta_n * p.f_n_hz, 4 * math.pi ** 2 * p.f_n_hz ** 2])
    a = np.array([1.0, 4 * math.pi * p.zeta_d * p.f_d_hz, 4 * math.pi ** 2 * p.f_d_hz ** 2])
    return b, a


def _bilinear_biquad(b, a, c):
    """Map b(s)/a(s) (2nd order, descending) with s = c (z - 1)/(z + 1); returns (bz, az) normalised."""
    def m(p):
        p2, p1, p0 = p
        return np.array([p2 * c * c + p1 * c + p0, 2 * (p0 - p2 * c * c), p2 * c * c - p1 * c + p0])
    bz, az = m(b), m(a)
    return bz / az[0], az / az[0]


def notch_sos(sections, sample_rate_hz):
    """Discrete second-order sections of cascaded notches.

    Parameters
    ----------
    sections : sequence of NotchParams (or dicts)
        Zero sections give an empty (0, 6) array: no notch.
    sample_rate_hz : float

    Returns
    -------
    ndarray, shape (n, 6)
        Rows ``(b0, b1, b2, 1, a1, a2)`` as in ``scipy.signal.sosfilt``.
    """
    fs = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
    sos = np.zeros((len(sections), 6))
    for i, s in enumerate(sections):
        if isinstance(s, dict):
            s = NotchParams(**s)
        if not s.f_n_hz < fs / 2 or not s.f_d_hz < fs / 2:
            raise PiezoValueError("notch frequencies (%g, %g Hz) must lie below Nyquist (%g Hz)"
                                  % (s.f_n_hz, s.f_d_hz, fs / 2))
        w0 = 2 * math.pi * s.f_n_hz
        c = w0 / math.tan(w0 / (2 * fs))
        b, a = notch_tf(s)
        bz, az = _bilinear_biquad(b, a, c)
        sos[i, :3] = bz
        sos[i, 3:] = az
    return sos


class NotchFilter(SosFilter):
    """Stateful cascade of notch sections (Eq. 8), discretised by :func:`notch_sos`.

    Parameters
    ----------
    sections : sequence of NotchParams (or dicts); empty for no notch
    sample_rate_hz : float
    """

    def __init__(self, sections, sample_rate_hz=20000.0):
        self.sections = tuple(s if isinstance(s, NotchParams) else NotchParams(**s) for s in sections)
        super().__init__(notch_sos(self.sections, sample_rate_hz), sample_rate_hz)
