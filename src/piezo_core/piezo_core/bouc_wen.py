"""Bouc-Wen hysteresis model (paper Eq. 1, discrete form Eq. 3).

Continuous model::

    y  = d V - h
    dh = alpha dV - beta |dV| h - gamma dV |h|

The discrete form of Eq. 3 multiplies the rates by the sample interval, so only the voltage
increment ``dV_k = V_k - V_{k-1}`` enters and the model is rate independent::

    h_k = h_{k-1} + alpha dV_k - beta |dV_k| h_{k-1} - gamma dV_k |h_{k-1}|
    y_k = d V_k - h_k

Units: V in volts, y and h in micrometres, alpha and d in um/V, beta and gamma in 1/V.
"""
from dataclasses import dataclass

import numpy as np
from numba import prange

from .jit import cached, hot, kernel
from .validation import PiezoValueError, require_finite, require_finite_array, require_nonnegative, require_positive
from .block import StatefulBlock, StateField

__all__ = [
    "BoucWenParams",
    "BoucWen",
    "bouc_wen_h_next",
    "bouc_wen_response_many",
    "bouc_wen_fitness_many",
    "bouc_wen_projected_fit_many",
    "fitness_eq2",
]


@dataclass(frozen=True)
class BoucWenParams:
    """Parameters of the Bouc-Wen model.

    Parameters
    ----------
    alpha : float
        um/V, > 0.
    beta : float
        1/V, >= 0.
    gamma : float
        1/V, finite (|gamma| <= beta keeps the loop clockwise and bounded).
    d : float
        Piezoelectric coefficient, um/V, > 0.
    """

    alpha: float
    beta: float
    gamma: float
    d: float

    def __post_init__(self):
        object.__setattr__(self, "alpha", require_positive("Bouc-Wen alpha [um/V]", self.alpha))
        object.__setattr__(self, "beta", require_nonnegative("Bouc-Wen beta [1/V]", self.beta))
        object.__setattr__(self, "gamma", require_finite("Bouc-Wen gamma [1/V]", self.gamma))
        object.__setattr__(self, "d", require_positive("Bouc-Wen d [um/V]", self.d))
        if abs(self.gamma) > self.beta:
            raise PiezoValueError(
                "Bouc-Wen needs |gamma| <= beta for a bounded hysteresis, got beta=%g gamma=%g"
                % (self.beta, self.gamma))

    def as_array(self):
        """``np.array([alpha, beta, gamma, d])``."""
        return np.array([self.alpha, self.beta, self.gamma, self.d], dtype=np.float64)

    @classmethod
    def from_array(cls, theta):
        theta = np.asarray(theta, dtype=np.float64).ravel()
        if theta.size != 4:
            raise PiezoValueError("Bouc-Wen parameter vector needs 4 values (alpha, beta, gamma, d), got %d"
                                  % theta.size)
        return cls(*(float(t) for t in theta))

    def as_dict(self):
        return {"alpha": self.alpha, "beta": self.beta, "gamma": self.gamma, "d": self.d}

    @property
    def h_bound_um(self):
        """Bound on |h| reached from h = 0 (um): alpha / (beta + gamma), or inf."""
        s = self.beta + self.gamma
        return self.alpha / s if s > 0 else np.inf


@hot
def bouc_wen_h_next(h, dv, alpha, beta, gamma):
    """One step of Eq. 3: hysteretic term after a voltage increment ``dv`` (V)."""
    return h + alpha * dv - beta * abs(dv) * h - gamma * dv * abs(h)


@kernel
def _bw_process(v, alpha, beta, gamma, d, state, out):
    h = state[0]
    vp = state[1]
    for i in range(v.shape[0]):
        h = bouc_wen_h_next(h, v[i] - vp, alpha, beta, gamma)
        vp = v[i]
        out[i] = d * vp - h
    state[0] = h
    state[1] = vp


class BoucWen(StatefulBlock):
    """Stateful Bouc-Wen block: voltage (V) in, displacement (um) out.

    State is ``(h_um, v_prev_V)``; :meth:`get_state` / :meth:`set_state` read and restore it.
    Processing a record in chunks gives exactly what one call gives.
    """

    def __init__(self, params, h0_um=0.0, v0_v=0.0):
        if not isinstance(params, BoucWenParams):
            params = BoucWenParams(**params) if isinstance(params, dict) else BoucWenParams.from_array(params)
        self.params = params
        self._h0 = require_finite("h0 [um]", h0_um)
        self._v0 = require_finite("v0 [V]", v0_v)
        self._state = np.empty(2)
        self.reset()

    state_attr = "_state"
    h_um = StateField("_state", 0, "hysteresis state h, um")

    def reset(self):
        self._state[:] = (self._h0, self._v0)

    def step(self, v):
        return float(self.process(np.array([require_finite("V [V]", v)]))[0])

    def process(self, v):
        v = require_finite_array("voltage record [V]", v, min_length=0)
        out = np.empty_like(v)
        p = self.params
        _bw_process(v, p.alpha, p.beta, p.gamma, p.d, self._state, out)
        return out


@cached
def _bw_many(theta, v, v0, out):
    P = theta.shape[0]
    N = v.shape[0]
    h = np.zeros(P)
    vp = v0
    for k in range(N):
        dv = v[k] - vp
        vp = v[k]
        for p in range(P):
            h[p] = bouc_wen_h_next(h[p], dv, theta[p, 0], theta[p, 1], theta[p, 2])
            out[p, k] = theta[p, 3] * vp - h[p]


def _check_record(v, y_exp, v0_v):
    """(v, y_exp, v0) of an identification record, checked for Eq. 2."""
    v = require_finite_array("voltage record [V]", v)
    y_exp = require_finite_array("measured displacement [um]", y_exp)
    if y_exp.shape != v.shape:
        raise PiezoValueError("voltage (%d samples) and displacement (%d samples) differ in length"
                              % (v.shape[0], y_exp.shape[0]))
    if not np.any(y_exp != 0.0):
        raise PiezoValueError("measured displacement is all zero: Eq. 2 is undefined")
    return v, y_exp, float(v[0]) if v0_v is None else require_finite("v0 [V]", v0_v)


@hot
def _sum_squares(x):
    acc = 0.0
    for k in range(x.shape[0]):
        acc += x[k] * x[k]
    return acc


@cached(parallel=True)
def _bw_fitness_many(theta, v, v0, y_exp, out):
    P = theta.shape[0]
    N = v.shape[0]
    den = _sum_squares(y_exp)
    for p in prange(P):
        a, b, g, d = theta[p, 0], theta[p, 1], theta[p, 2], theta[p, 3]
        h = 0.0
        vp = v0
        num = 0.0
        for k in range(N):
            h = bouc_wen_h_next(h, v[k] - vp, a, b, g)
            vp = v[k]
            r = y_exp[k] - (d * vp - h)
            num += r * r
        out[p] = np.sqrt(num / den)


@cached(parallel=True)
def _bw_projected_many(beta_gamma, v, v0, y_exp, alpha_lim, d_lim, sos, delay, out):
    P = beta_gamma.shape[0]
    N = v.shape[0]
    ns = sos.shape[0]
    yy = _sum_squares(y_exp)
    for p in prange(P):
        b = beta_gamma[p, 0]
        g = beta_gamma[p, 1]
        h = 0.0
        vp = v0
        zv = np.zeros((ns, 2))
        zh = np.zeros((ns, 2))
        rv = np.full(delay + 1, v0)
        rh = np.zeros(delay + 1)
        # regressors start from the steady state of the filter for the rest voltage
        for i in range(ns):
            b0, b1, b2, a1, a2 = sos[i, 0], sos[i, 1], sos[i, 2], sos[i, 4], sos[i, 5]
            x0 = v0
            for j in range(i):
                x0 *= (sos[j, 0] + sos[j, 1] + sos[j, 2]) / (1 + sos[j, 4] + sos[j, 5])
            yv = (b0 + b1 + b2) / (1 + a1 + a2) * x0
            zv[i, 1] = b2 * x0 - a2 * yv
            zv[i, 0] = yv - b0 * x0
        head = 0
        svv = 0.0
        svh = 0.0
        shh = 0.0
        svy = 0.0
        shy = 0.0
        for k in range(N):
            h = bouc_wen_h_next(h, v[k] - vp, 1.0, b, g)
            vp = v[k]
            # pure delay (ring), then the cascade (transposed direct form II)
            if delay > 0:
                xv = rv[head]
                xh = rh[head]
                rv[head] = vp
                rh[head] = h
                head = head + 1 if head + 1 < delay else 0
            else:
                xv = vp
                xh = h
            for i in range(ns):
                yv = sos[i, 0] * xv + zv[i, 0]
                zv[i, 0] = sos[i, 1] * xv - sos[i, 4] * yv + zv[i, 1]
                zv[i, 1] = sos[i, 2] * xv - sos[i, 5] * yv
                xv = yv
                yh = sos[i, 0] * xh + zh[i, 0]
                zh[i, 0] = sos[i, 1] * xh - sos[i, 4] * yh + zh[i, 1]
                zh[i, 1] = sos[i, 2] * xh - sos[i, 5] * yh
                xh = yh
            svv += xv * xv
            svh += xv * xh
            shh += xh * xh
            svy += xv * y_exp[k]
            shy += xh * y_exp[k]
        # y ~ d V' - alpha h1': normal equations [svv -svh; -svh shh] [d; alpha] = [svy; -shy]
        det = svv * shh - svh * svh
        if det > 1e-300 * svv * shh:
            d = (svy * shh - svh * shy) / det
            a = (svh * svy - svv * shy) / det
        else:
            d = svy / svv
            a = alpha_lim[0]
        a = min(max(a, alpha_lim[0]), alpha_lim[1])
        d = min(max(d, d_lim[0]), d_lim[1])
        r2 = yy - 2 * d * svy + 2 * a * shy + d * d * svv - 2 * d * a * svh + a * a * shh
        out[p, 0] = a
        out[p, 1] = d
        out[p, 2] = np.sqrt(max(r2, 0.0) / yy)


def bouc_wen_projected_fit_many(beta_gamma, v, y_exp, alpha_bounds=(1e-6, 1e6), d_bounds=(1e-6, 1e6), v0_v=None,
                                dynamics_sos=None, delay_samples=0):
    """Best (alpha, d) and its Eq. 2 fitness for each (beta, gamma), in one pass per set.

    The hysteretic term is homogeneous of degree one in alpha (h = alpha h1(beta, gamma)), so
    for given (beta, gamma) the model ``y = d V - alpha h1`` is linear in (d, alpha): a 2x2
    least-squares solve from sums accumulated while h1 is simulated.  (alpha, d) are clipped
    to their bounds.  With ``dynamics_sos`` (discrete, unit DC gain) and ``delay_samples``
    the model is ``y = z^-delay L(z) (d V - alpha h1)`` -- still linear in (d, alpha) -- which
    removes the bias a known linear lag of the record would put into a static fit.

    Returns
    -------
    ndarray, shape (P, 3)
        Columns alpha [um/V], d [um/V], fitness (fraction).
    """
    bg = np.ascontiguousarray(beta_gamma, dtype=np.float64)
    if bg.ndim != 2 or bg.shape[1] != 2 or not np.all(np.isfinite(bg)):
        raise PiezoValueError("beta_gamma must be a finite (P, 2) array")
    v, y_exp, v0 = _check_record(v, y_exp, v0_v)
    sos = np.zeros((0, 6)) if dynamics_sos is None else np.ascontiguousarray(dynamics_sos, dtype=np.float64)
    if sos.ndim != 2 or (sos.size and sos.shape[1] != 6) or not np.all(np.isfinite(sos)):
        raise PiezoValueError("dynamics_sos must be a finite (n, 6) array")
    sos = sos.reshape(-1, 6)
    delay = int(delay_samples)
    if delay < 0:
        raise PiezoValueError("delay_samples must be >= 0")
    out = np.empty((bg.shape[0], 3))
    _bw_projected_many(bg, v, v0, y_exp, np.asarray(alpha_bounds, dtype=np.float64),
                       np.asarray(d_bounds, dtype=np.float64), sos, delay, out)
    return out


def _check_theta(theta):
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    if theta.ndim == 1:
        theta = theta[None, :]
    if theta.ndim != 2 or theta.shape[1] != 4:
        raise PiezoValueError("parameter sets must have shape (P, 4) = (alpha, beta, gamma, d), got %s"
                              % (theta.shape,))
    if not np.all(np.isfinite(theta)):
        raise PiezoValueError("parameter sets hold non-finite values")
    return theta


def bouc_wen_response_many(theta, v, v0_v=None):
    """Bouc-Wen output for many parameter sets over one voltage record.

    Parameters
    ----------
    theta : array_like, shape (P, 4)
        Rows ``(alpha [um/V], beta [1/V], gamma [1/V], d [um/V])``.
    v : array_like, shape (N,)
        Voltage record, V.
    v0_v : float, optional
        Voltage before the first sample (default ``v[0]``: the record starts at rest), V.

    Returns
    -------
    ndarray, shape (P, N)
        Displacements, um; every row starts from h = 0.
    """
    theta = _check_theta(theta)
    v = require_finite_array("voltage record [V]", v)
    v0 = float(v[0]) if v0_v is None else require_finite("v0 [V]", v0_v)
    out = np.empty((theta.shape[0], v.shape[0]))
    _bw_many(theta, v, v0, out)
    return out


def bouc_wen_fitness_many(theta, v, y_exp, v0_v=None):
    """Paper Eq. 2 for many parameter sets at once (no (P, N) array is formed).

    ``f = sqrt(sum (Y_exp - Y_BW)^2 / sum Y_exp^2)``, as a fraction (0.02 = 2 %).

    Parameters
    ----------
    theta : array_like, shape (P, 4)
    v : array_like, shape (N,)
        Voltage record, V.
    y_exp : array_like, shape (N,)
        Measured displacement, um.
    v0_v : float, optional
        Voltage before the first sample (default ``v[0]``), V.

    Returns
    -------
    ndarray, shape (P,)
    """
    theta = _check_theta(theta)
    v, y_exp, v0 = _check_record(v, y_exp, v0_v)
    out = np.empty(theta.shape[0])
    _bw_fitness_many(theta, v, v0, y_exp, out)
    return out


def fitness_eq2(y_exp, y_model):
    """Paper Eq. 2 between a measured and a modelled record, as a fraction."""
    y_exp = require_finite_array("measured displacement [um]", y_exp)
    y_model = require_finite_array("model displacement [um]", y_model)
    if y_exp.shape != y_model.shape:
        raise PiezoValueError("records differ in length: %d vs %d" % (y_exp.size, y_model.size))
    den = float(np.dot(y_exp, y_exp))
    if den == 0.0:
        raise PiezoValueError("measured displacement is all zero: Eq. 2 is undefined")
    r = y_exp - y_model
    return float(np.sqrt(np.dot(r, r) / den))
