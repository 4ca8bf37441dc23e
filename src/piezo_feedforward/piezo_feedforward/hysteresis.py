"""Direct-inverse hysteresis compensator H^-1 (paper Eq. 4).

Eq. 4 drives the Bouc-Wen model's own h dynamics with the compensator output::

    V_k = (y_r,k + h_k) / d
    h_k = h_{k-1} + alpha dV_k - beta |dV_k| h_{k-1} - gamma dV_k |h_{k-1}|,   dV_k = V_k - V_{k-1}

V_k depends on h_k, which depends on V_k: an implicit loop.  It is resolved exactly, with no
iteration.  With ``r = y_r,k + h_{k-1} - d V_{k-1}`` (the residual of the previous voltage),
substituting h_k into the first line gives ``dV_k D = r`` where
``D = d - alpha + gamma |h_{k-1}| + beta sign(dV_k) h_{k-1}``.  Because D > 0 (below),
sign(dV_k) = sign(r), hence::

    dV_k = r / (d - alpha + gamma |h_{k-1}| + beta sign(r) h_{k-1})

and the Bouc-Wen model driven by V returns y_r to rounding error (about 1e-12 um; tested
against 1e-9 um).  D >= d - alpha - (beta - gamma) |h|, and |h| stays below its bound
alpha / (beta + gamma), so D > 0 whenever ``d > alpha + alpha (beta - gamma) / (beta + gamma)``;
the constructor checks it (the paper's values give D >= 1.12 um/V).
"""
import numpy as np
from piezo_core.bouc_wen import BoucWenParams, bouc_wen_h_next
from piezo_core.jit import hot, kernel
from piezo_core.validation import PiezoValueError, require_finite, require_finite_array
from piezo_core.block import StatefulBlock

__all__ = ["DirectInverseCompensator", "direct_inverse_step"]


@hot
def direct_inverse_step(theta, state, y_r):
    """One sample of H^-1: returns V (V); ``state = [h_um, v_prev_V]`` updated in place."""
    alpha, beta, gamma, d = theta[0], theta[1], theta[2], theta[3]
    h = state[0]
    vp = state[1]
    r = y_r + h - d * vp
    if r > 0.0:
        dv = r / (d - alpha + gamma * abs(h) + beta * h)
    elif r < 0.0:
        dv = r / (d - alpha + gamma * abs(h) - beta * h)
    else:
        dv = 0.0
    state[0] = bouc_wen_h_next(h, dv, alpha, beta, gamma)
    state[1] = vp + dv
    return vp + dv


@kernel
def _direct_inverse_process(theta, state, y, out):
    for k in range(y.shape[0]):
        out[k] = direct_inverse_step(theta, state, y[k])


class DirectInverseCompensator(StatefulBlock):
    """H^-1: desired displacement (um) in, voltage (V) out, using the Bouc-Wen model directly.

    Parameters
    ----------
    params : BoucWenParams
        The identified model.
    v0_v, h0_um : float
        State after :meth:`reset`: the stage at rest at ``v0_v`` with hysteresis ``h0_um``.
    """

    def __init__(self, params, v0_v=0.0, h0_um=0.0):
        if isinstance(params, dict):
            params = BoucWenParams(**params)
        if not isinstance(params, BoucWenParams):
            raise PiezoValueError("params must be BoucWenParams, got %r" % type(params).__name__)
        s = params.beta + params.gamma
        if s <= 0 and params.beta > 0:
            raise PiezoValueError("direct inverse needs beta + gamma > 0 (bounded h), got beta=%g gamma=%g"
                                  % (params.beta, params.gamma))
        dmin = params.alpha + (params.alpha * (params.beta - params.gamma) / s if s > 0 else 0.0)
        if params.d <= dmin:
            raise PiezoValueError(
                "direct inverse is ill-posed: needs d > alpha + alpha (beta - gamma)/(beta + gamma) = %.4g um/V,"
                " got d = %.4g um/V" % (dmin, params.d))
        self.params = params
        self.theta = params.as_array()
        self.v0_v = require_finite("v0 [V]", v0_v)
        self.h0_um = require_finite("h0 [um]", h0_um)
        self.state = np.zeros(2)
        self.reset()

    state_attr = "state"

    def reset(self):
        self.state[:] = (self.h0_um, self.v0_v)

    def step(self, y_r_um):
        return float(direct_inverse_step(self.theta, self.state, require_finite("y_r [um]", y_r_um)))

    def process(self, y_r_um):
        y = require_finite_array("desired displacement [um]", y_r_um, min_length=0)
        out = np.empty_like(y)
        _direct_inverse_process(self.theta, self.state, y, out)
        return out
