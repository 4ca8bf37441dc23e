"""Second-order-section filtering shared by every linear block (notch, epsilon-inverse, ...).

Transposed direct form II, the same recursion and state layout as ``scipy.signal.sosfilt``
(rows ``(b0, b1, b2, 1, a1, a2)``, state ``zi`` of shape (n_sections, 2)), compiled so that
the loop kernel can call :func:`sos_step` without creating Python objects.
"""
import math
from collections import namedtuple

import numpy as np
import scipy.signal
from .jit import hot, kernel
from .validation import PiezoValueError, require_finite_array, require_positive
from .block import StatefulBlock

__all__ = ["sos_step", "sos_process", "sos_freqresp", "SosFilter", "SosArrays", "zoh_sos"]

# What the compiled loops take of a filter, as one argument: sections and state (in place).
SosArrays = namedtuple("SosArrays", ["sos", "zi"])


@hot
def sos_step(sos, zi, x):
    """One sample through cascaded sections (state ``zi`` updated in place)."""
    for i in range(sos.shape[0]):
        y = sos[i, 0] * x + zi[i, 0]
        zi[i, 0] = sos[i, 1] * x - sos[i, 4] * y + zi[i, 1]
        zi[i, 1] = sos[i, 2] * x - sos[i, 5] * y
        x = y
    return x


@kernel
def sos_process(sos, zi, x, out):
    """``out[k] = sos_step(sos, zi, x[k])`` for every k."""
    for k in range(x.shape[0]):
        out[k] = sos_step(sos, zi, x[k])


def sos_freqresp(sos, f_hz, sample_rate_hz):
    """Complex frequency response of ``sos`` at ``f_hz``."""
    z = np.exp(1j * 2 * math.pi * np.asarray(f_hz, dtype=float) / sample_rate_hz)
    h = np.ones_like(z)
    for row in np.atleast_2d(sos):
        if row.size == 0:
            continue
        h *= (row[0] * z ** 2 + row[1] * z + row[2]) / (row[3] * z ** 2 + row[4] * z + row[5])
    return h


class SosFilter(StatefulBlock):
    """Stateful block running normalised second-order sections.

    Parameters
    ----------
    sos : ndarray, shape (n, 6)
        Rows ``(b0, b1, b2, 1, a1, a2)``; zero rows allowed (identity).
    sample_rate_hz : float
    """

    def __init__(self, sos, sample_rate_hz=20000.0):
        self.sample_rate_hz = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
        sos = np.asarray(sos, dtype=np.float64)
        if sos.size == 0:
            sos = np.zeros((0, 6))
        if sos.ndim != 2 or sos.shape[1] != 6:
            raise PiezoValueError("sos must have shape (n, 6), got %s" % (sos.shape,))
        self.sos = require_finite_array("sos", sos, ndim=2, min_length=0).copy()
        if np.any(self.sos[:, 3] != 1.0):
            raise PiezoValueError("sos rows must be normalised (a0 = 1)")
        for r in self.sos:
            if np.any(np.abs(np.roots(r[3:])) >= 1.0):
                raise PiezoValueError("sos section %s is not stable" % (r.tolist(),))
        self.zi = np.zeros((self.sos.shape[0], 2))

    @property
    def arrays(self):
        """:class:`SosArrays` for the compiled loops (state shared, not copied)."""
        return SosArrays(self.sos, self.zi)

    @property
    def n_sections(self):
        return self.sos.shape[0]

    def reset(self, x0=0.0):
        """Zero state, or the steady state for a constant input ``x0``."""
        self.zi[:] = 0.0
        x0 = float(x0)
        if x0 != 0.0:
            for i, r in enumerate(self.sos):
                b0, b1, b2, _, a1, a2 = r
                y = (b0 + b1 + b2) / (1 + a1 + a2) * x0
                self.zi[i, 1] = b2 * x0 - a2 * y
                self.zi[i, 0] = y - b0 * x0
                x0 = y

    def get_state(self):
        return self.zi.copy()

    def set_state(self, zi):
        zi = np.asarray(zi, dtype=np.float64).reshape(self.zi.shape) if np.size(zi) == self.zi.size else None
        if zi is None:
            raise PiezoValueError("filter state must have shape %s" % (self.zi.shape,))
        self.zi[:] = require_finite_array("filter state", zi, ndim=2, min_length=0)

    def step(self, x):
        return float(sos_step(self.sos, self.zi, float(x)))

    def process(self, x):
        x = require_finite_array("filter input", x, min_length=0)
        out = np.empty_like(x)
        sos_process(self.sos, self.zi, x, out)
        return out

    def freqresp(self, f_hz):
        return sos_freqresp(self.sos, f_hz, self.sample_rate_hz)


def zoh_sos(num, den, sample_rate_hz):
    """Zero-order-hold equivalent of a continuous ``num/den`` as sos plus a pure delay.

    ``scipy.signal.tf2sos`` drops the leading zero coefficients of a ZOH numerator, i.e. the
    one-sample delay every strictly proper ZOH model has; here they are kept by shifting
    section numerators (b0, b1, 0) -> (0, b0, b1).  Returns ``(sos, extra_delay_samples)``:
    the delay that did not fit into a section.
    """
    fs = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
    bz, az, _ = scipy.signal.cont2discrete((np.atleast_1d(np.asarray(num, float)),
                                            np.atleast_1d(np.asarray(den, float))), 1.0 / fs, method="zoh")
    bz = np.atleast_1d(np.squeeze(bz))
    tiny = 1e-12 * np.max(np.abs(bz))
    lead = 0
    while lead < bz.size - 1 and abs(bz[lead]) <= tiny:
        lead += 1
    sos = scipy.signal.tf2sos(bz[lead:], az)
    for i in range(sos.shape[0]):
        while lead > 0 and sos[i, 2] == 0.0:
            sos[i, 1:3] = sos[i, 0:2].copy()
            sos[i, 0] = 0.0
            lead -= 1
    return sos, lead
