"""Inverse non-hysteretic dynamics G^-1 (paper Eqs. 6-7), in its two forms.

For ``G(s) = b0 / (a2 s^2 + a1 s + a0)`` (Eq. 5), ``G^-1(s) = (a2 s^2 + a1 s + a0) / b0`` has more
zeros than poles.  The paper gives two ways to realise it:

* **exact derivatives** -- for a reference that is known and smooth (sine, multisine, chirp),
  ``w = (a2 y_r'' + a1 y_r' + a0 y_r) / b0`` from the reference's analytic derivatives: no
  filtering error at all.
* **epsilon form** -- a proper approximation for any reference.  The paper writes
  ``s -> s / (eps s + 1)`` and ``s^2 -> s^2 / (eps s^2 + 1)``; the second substitution has
  undamped poles at ``1 / sqrt(eps)`` rad/s (it would ring forever), so this implementation
  applies the first substitution consistently, ``s^2 -> s^2 / (eps s + 1)^2``, i.e.
  ``G^-1_eps(s) = den(s) / (num(s) (eps s + 1)^m)`` with m the relative degree.  It is
  discretised by the bilinear transform at the sample rate and run as second-order sections.
  The price is a low-pass lag of about ``m eps`` seconds; keep eps a few samples or less.

Higher-order models (the Levy fit may return any order) work in the epsilon form as long as
num(s) is minimum phase; the exact form needs a constant numerator and references with as
many derivatives as the denominator's order (up to 2 here).
"""
import numpy as np
import scipy.signal

from piezo_core.sos import SosFilter
from piezo_core.validation import PiezoValueError, require_finite_array, require_positive
from piezo_core.block import StatefulBlock

__all__ = ["InverseDynamics", "inverse_dynamics_epsilon_sos", "METHODS"]

METHODS = ("exact", "epsilon")


def _check_tf(num, den):
    num = np.atleast_1d(np.trim_zeros(require_finite_array("G numerator", np.atleast_1d(num)), "f"))
    den = np.atleast_1d(np.trim_zeros(require_finite_array("G denominator", np.atleast_1d(den)), "f"))
    if num.size == 0 or den.size == 0:
        raise PiezoValueError("G needs a non-zero numerator and denominator")
    if num.size > den.size:
        raise PiezoValueError("G must be proper (deg num <= deg den), got %d > %d" % (num.size - 1, den.size - 1))
    if num.size > 1 and np.any(np.real(np.roots(num)) >= 0):
        raise PiezoValueError("G has zeros in the closed right half plane: its inverse is unstable")
    if np.any(np.real(np.roots(den)) >= 0):
        raise PiezoValueError("G has poles in the closed right half plane")
    return num, den


def inverse_dynamics_epsilon_sos(num, den, epsilon_s, sample_rate_hz):
    """Second-order sections of ``den(s) / (num(s) (eps s + 1)^m)`` (bilinear at ``sample_rate_hz``)."""
    num, den = _check_tf(num, den)
    eps = require_positive("epsilon [s]", epsilon_s)
    fs = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
    m = den.size - num.size
    a = num.copy()
    for _ in range(m):
        a = np.polymul(a, [eps, 1.0])
    bz, az = scipy.signal.bilinear(den, a, fs=fs)
    sos = scipy.signal.tf2sos(bz, az)
    # tf2sos puts the whole gain in the first section; rows are normalised (a0 = 1)
    return sos


class InverseDynamics(StatefulBlock):
    """G^-1 block: desired position y_r (um) in, desired hysteresis output w (um) out.

    Parameters
    ----------
    num, den : array_like
        Identified G(s), descending powers of s.
    method : {"exact", "epsilon"}
    epsilon_s : float
        Time constant of the epsilon form, s (default two samples).
    sample_rate_hz : float
    """

    def __init__(self, num, den, method="exact", epsilon_s=None, sample_rate_hz=20000.0):
        self.num, self.den = _check_tf(num, den)
        if method not in METHODS:
            raise PiezoValueError("G^-1 method must be one of %s, got %r" % (METHODS, method))
        self.method = method
        self.sample_rate_hz = require_positive("sample_rate_hz [Hz]", sample_rate_hz)
        self.epsilon_s = 2.0 / self.sample_rate_hz if epsilon_s is None else require_positive("epsilon [s]", epsilon_s)
        if method == "exact":
            if self.num.size != 1 or self.den.size > 3:
                raise PiezoValueError("exact-derivative G^-1 needs G = b0 / (second-order polynomial), got "
                                      "num degree %d, den degree %d; use method='epsilon'"
                                      % (self.num.size - 1, self.den.size - 1))
            self._coef = np.concatenate([np.zeros(3 - self.den.size), self.den]) / self.num[0]
            self._filter = None
        else:
            self._filter = SosFilter(inverse_dynamics_epsilon_sos(self.num, self.den, self.epsilon_s,
                                                                  self.sample_rate_hz), self.sample_rate_hz)

    @property
    def dc_gain(self):
        return float(self.den[-1] / self.num[-1])

    def reset(self, y0_um=0.0):
        """Exact form: stateless.  Epsilon form: steady state for a constant input ``y0_um``."""
        if self._filter is not None:
            self._filter.reset(y0_um)

    def get_state(self):
        return None if self._filter is None else self._filter.get_state()

    def set_state(self, state):
        if self._filter is not None:
            self._filter.set_state(state)

    def step(self, y_r, dy_r=None, ddy_r=None):
        out = self.process(np.array([y_r], dtype=float),
                           None if dy_r is None else np.array([dy_r], dtype=float),
                           None if ddy_r is None else np.array([ddy_r], dtype=float))
        return float(out[0])

    def process(self, y_r, dy_r=None, ddy_r=None):
        """w for a block.  The exact form needs the derivatives (um/s, um/s^2) the G order asks for."""
        y = require_finite_array("y_r [um]", y_r, min_length=0)
        if self.method == "epsilon":
            return self._filter.process(y)
        a2, a1, a0 = self._coef
        out = a0 * y
        for name, c, deriv in (("dy_r/dt [um/s]", a1, dy_r), ("d2y_r/dt2 [um/s^2]", a2, ddy_r)):
            if c == 0.0:
                continue
            if deriv is None:
                raise PiezoValueError("exact-derivative G^-1 needs %s; this reference carries none "
                                      "(use method='epsilon')" % name)
            dv = require_finite_array(name, deriv, min_length=0)
            if dv.shape != y.shape:
                raise PiezoValueError("%s has %d samples, y_r has %d" % (name, dv.size, y.size))
            out = out + c * dv
        return out
