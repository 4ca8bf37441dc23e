"""Levy's method: a rational transfer function fitted to frequency-response data.

Fit ``G(s) = B(s) / A(s)``, deg B = nb, deg A = na, A monic (leading coefficient 1), to
measurements ``H_k`` at ``s_k = j w_k`` by linearised complex least squares (Levy 1959)::

    minimise  sum_k  W_k |A(s_k) H_k - B(s_k)|^2

which is linear in the coefficients.  Levy's weighting by |A|^2 over-weights high
frequencies; Sanathanan-Koerner iterations (1963) divide by ``|A_prev(s_k)|^2`` to turn the
criterion into the true output error ``|H - B/A|^2`` at convergence.  Frequencies are scaled
by the band's top angular frequency for conditioning.  No Python library offers this
(python-control issue #550, scipy's missing invfreqs).
"""
import math
from dataclasses import dataclass

import numpy as np

from piezo_core.validation import PiezoValueError, require_finite_array, require_int_in_range

__all__ = ["levy_fit", "LevyFit", "second_order_parameters"]


@dataclass
class LevyFit:
    num: np.ndarray         # descending powers of s
    den: np.ndarray         # descending powers of s, monic
    rel_error: float        # ||H - G|| / ||H|| over the fitted points (weighted by W)
    max_error_db: float     # largest |20 log10 |G / H|| over the points
    iterations: int         # SK iterations performed

    def response(self, f_hz):
        s = 2j * math.pi * np.asarray(f_hz, dtype=float)
        return np.polyval(self.num, s) / np.polyval(self.den, s)


def second_order_parameters(den):
    """(f_n_hz, zeta) of the lowest-frequency complex pole pair of ``den``."""
    poles = np.roots(den)
    cplx = poles[np.abs(poles.imag) > 1e-12]
    p = cplx[np.argmin(np.abs(cplx))] if cplx.size else poles[np.argmin(np.abs(poles))]
    wn = abs(p)
    return wn / (2 * math.pi), float(-p.real / wn)


def levy_fit(f_hz, H, nb, na, weights=None, sk_iterations=0):
    """Fit B(s)/A(s) to the response ``H`` at ``f_hz``.

    Parameters
    ----------
    f_hz : array_like
        Frequencies, Hz (> 0).
    H : array_like (complex)
    nb, na : int
        Numerator and denominator degrees (nb <= na).
    weights : array_like, optional
        Non-negative weights per point (e.g. coherence).
    sk_iterations : int
        Sanathanan-Koerner iterations after the Levy solution (0: plain Levy).

    Returns
    -------
    LevyFit
    """
    f = require_finite_array("frequencies [Hz]", f_hz)
    H = np.asarray(H, dtype=complex)
    if H.shape != f.shape or not np.all(np.isfinite(H)):
        raise PiezoValueError("H must be finite and have one value per frequency")
    nb = require_int_in_range("numerator degree", nb, 0, 20)
    na = require_int_in_range("denominator degree", na, 1, 20)
    if nb > na:
        raise PiezoValueError("numerator degree %d exceeds denominator degree %d" % (nb, na))
    if np.any(f <= 0):
        raise PiezoValueError("frequencies must be > 0")
    n_unknown = nb + 1 + na
    if 2 * f.size < n_unknown:
        raise PiezoValueError("%d points cannot determine %d coefficients" % (f.size, n_unknown))
    W = np.ones_like(f) if weights is None else require_finite_array("weights", weights)
    if W.shape != f.shape or np.any(W < 0):
        raise PiezoValueError("weights must be >= 0, one per frequency")
    sk = require_int_in_range("sk_iterations", sk_iterations, 0, 100)
    w0 = 2 * math.pi * f.max()
    s = 2j * math.pi * f / w0                      # scaled frequency
    Sb = np.stack([s ** i for i in range(nb + 1)], axis=1)          # b_0 .. b_nb (ascending)
    Sa = np.stack([s ** i for i in range(na)], axis=1)              # a_0 .. a_{na-1}
    rhs_c = H * s ** na
    extra = np.ones_like(f)
    it = 0
    for it in range(sk + 1):
        sw = np.sqrt(W * extra)
        M = np.concatenate([Sb, -H[:, None] * Sa], axis=1) * sw[:, None]
        rhs = rhs_c * sw
        Mr = np.concatenate([M.real, M.imag], axis=0)
        rr = np.concatenate([rhs.real, rhs.imag])
        coef, *_ = np.linalg.lstsq(Mr, rr, rcond=None)
        b = coef[:nb + 1]
        a = np.r_[coef[nb + 1:], 1.0]
        A_prev = np.polyval(a[::-1], s)
        extra = 1.0 / np.maximum(np.abs(A_prev) ** 2, 1e-300)
    # unscale: s_scaled = s / w0  ->  coefficients of s^i get divided by w0^i
    b_asc = b / w0 ** np.arange(nb + 1)
    a_asc = a / w0 ** np.arange(na + 1)
    num = b_asc[::-1] / a_asc[-1]
    den = a_asc[::-1] / a_asc[-1]
    G = np.polyval(num, 2j * math.pi * f) / np.polyval(den, 2j * math.pi * f)
    rel = float(np.sqrt(np.sum(W * np.abs(H - G) ** 2) / np.sum(W * np.abs(H) ** 2)))
    with np.errstate(divide="ignore"):
        mdb = float(np.max(np.abs(20 * np.log10(np.abs(G) / np.abs(H)))))
    return LevyFit(num=num, den=den, rel_error=rel, max_error_db=mdb, iterations=it)
