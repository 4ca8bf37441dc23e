"""Frequency-response estimation from a broadband record (paper Sect. 3.2.1, Fig. 6).

H1 estimator: ``H(f) = S_uy(f) / S_uu(f)`` from Welch-averaged cross and auto spectra (Hann
window, 50 % overlap), with the magnitude-squared coherence ``|S_uy|^2 / (S_uu S_yy)`` that says
where the estimate can be trusted.  H1 is unbiased for noise on the output (the strain gauge),
which is this experiment's situation.
"""
import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from piezo_core.validation import PiezoValueError, require_finite_array, require_int_in_range, require_positive

__all__ = ["FrequencyResponse", "estimate_frf"]


@dataclass
class FrequencyResponse:
    f_hz: np.ndarray
    H: np.ndarray           # complex
    coherence: np.ndarray

    def band(self, f_min_hz, f_max_hz):
        m = (self.f_hz >= f_min_hz) & (self.f_hz <= f_max_hz)
        return FrequencyResponse(self.f_hz[m], self.H[m], self.coherence[m])

    def remove_delay(self, delay_s):
        """The response with a pure delay ``delay_s`` taken out (multiplied by e^{+j w delay})."""
        return FrequencyResponse(self.f_hz, self.H * np.exp(2j * math.pi * self.f_hz * delay_s), self.coherence)


def estimate_frf(u, y, sample_rate_hz, nperseg=8192):
    """H1 estimate of the response from ``u`` to ``y``.

    Parameters
    ----------
    u, y : array_like
        Input and output records of equal length (means are removed per segment).
    sample_rate_hz : float
    nperseg : int
        Welch segment length (resolution fs / nperseg; 8192 at 20 kHz: 2.4 Hz).

    Raises
    ------
    PiezoValueError
        For non-finite, mismatched, too short or constant records.
    """
    fs = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
    nper = require_int_in_range("nperseg", nperseg, 16, 2 ** 24)
    u = require_finite_array("FRF input", u, min_length=2 * nper)
    y = require_finite_array("FRF output", y, min_length=2 * nper)
    if u.shape != y.shape:
        raise PiezoValueError("FRF input (%d) and output (%d) differ in length" % (u.size, y.size))
    if np.std(u) == 0:
        raise PiezoValueError("FRF input is constant: no excitation")
    kw = dict(fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant")
    f, Puu = scipy.signal.welch(u, **kw)
    _, Pyy = scipy.signal.welch(y, **kw)
    _, Puy = scipy.signal.csd(u, y, **kw)
    with np.errstate(divide="ignore", invalid="ignore"):
        H = Puy / Puu
        coh = np.abs(Puy) ** 2 / (Puu * Pyy)
    keep = f > 0
    return FrequencyResponse(f[keep], H[keep], np.nan_to_num(coh[keep]))
