"""Bouc-Wen identification by PSO (paper Sect. 3.1.1, Eqs. 2-3).

Minimises the fitness of Eq. 2 over (alpha, beta, gamma, d) subject to the discrete model of
Eq. 3, on a record of the stage driven open loop by a slow (1 Hz) voltage.  The PSO searches
(alpha, beta, g, d) with gamma = g beta, g in [-1, 1], so that every particle satisfies the
bounded-hysteresis condition |gamma| <= beta by construction.

``projection=True`` (default) makes the swarm Lamarckian: h is homogeneous of degree one in
alpha, so for a particle's (beta, gamma) the best (alpha, d) follow from a 2x2 least-squares
solve done in the same pass that evaluates Eq. 2 (:func:`bouc_wen_projected_fit_many`); the
particle moves there.  The swarm then only has to explore (beta, gamma), where the plain
4-D PSO crawls along the long alpha-d valley of this problem (see the benchmark rows against
pyswarms, which runs the plain 4-D search).
"""
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from piezo_core.bouc_wen import BoucWenParams, bouc_wen_fitness_many, bouc_wen_projected_fit_many
from piezo_core.validation import PiezoValueError, require_finite_array

from .pso import PSOResult, pso_minimize

__all__ = ["fit_bouc_wen", "BoucWenFit", "DEFAULT_BOUNDS", "check_hysteresis_record"]

# (alpha um/V, beta 1/V, g = gamma/beta, d um/V)
DEFAULT_BOUNDS = (np.array([0.05, 0.0, -1.0, 0.1]), np.array([3.0, 0.1, 1.0, 5.0]))


@dataclass
class BoucWenFit:
    params: BoucWenParams
    fitness: float          # Eq. 2, fraction
    pso: PSOResult


def check_hysteresis_record(v, y, min_samples=200):
    """Validate an identification record; return (v, y) as float arrays or raise saying why."""
    v = require_finite_array("excitation voltage [V]", v, min_length=min_samples)
    y = require_finite_array("measured displacement [um]", y, min_length=min_samples)
    if v.shape != y.shape:
        raise PiezoValueError("voltage (%d samples) and displacement (%d samples) differ in length"
                              % (v.size, y.size))
    if np.ptp(v) < 1e-6:
        raise PiezoValueError("excitation voltage is constant (peak-to-peak %.3g V): nothing to identify"
                              % np.ptp(v))
    if np.ptp(y) < 1e-9:
        raise PiezoValueError("measured displacement is constant: the stage did not move")
    return v, y


def _to_theta(z):
    z = np.atleast_2d(z)
    th = z.copy()
    th[:, 2] = z[:, 2] * z[:, 1]
    return th


def fit_bouc_wen(v, y, swarm_size=40, iterations=80, seed=0, bounds=DEFAULT_BOUNDS, stall_iterations=25,
                 variant="inertia", projection=True, dynamics_sos=None, delay_samples=0, polish=True, callback=None):
    """Identify Bouc-Wen parameters from an open-loop record.

    Parameters
    ----------
    v : array_like
        Commanded voltage, V (the record starts with the stage at rest at ``v[0]``).
    y : array_like
        Measured displacement, um.
    swarm_size, iterations, seed, stall_iterations, variant
        PSO settings (see :func:`piezo_ident.pso.pso_minimize`).
    projection : bool
        Lamarckian projection of (alpha, d) (see the module docstring).
    dynamics_sos, delay_samples
        Known linear dynamics (discrete sos, unit DC gain) and delay between the commanded
        voltage and the measurement, applied to the model output (needs ``projection``).
    polish : bool
        Finish with a Nelder-Mead search of (beta, gamma/beta) from the swarm's best (needs
        ``projection``); the PSO result stays in ``BoucWenFit.pso``.
    bounds : (lower, upper)
        Over (alpha, beta, gamma/beta, d).
    callback : callable, optional
        ``callback(iteration, best_fitness)`` for progress.

    Returns
    -------
    BoucWenFit

    Raises
    ------
    PiezoValueError
        For a broken record (NaN, constant input, too short, mismatched lengths).
    """
    v, y = check_hysteresis_record(v, y)

    lo, hi = np.asarray(bounds[0], dtype=float), np.asarray(bounds[1], dtype=float)

    def objective(Z):
        if not projection:
            return bouc_wen_fitness_many(_to_theta(Z), v, y)
        bg = np.column_stack([Z[:, 1], Z[:, 2] * Z[:, 1]])
        res = bouc_wen_projected_fit_many(bg, v, y, (lo[0], hi[0]), (lo[3], hi[3]),
                                          dynamics_sos=dynamics_sos, delay_samples=delay_samples)
        Zr = Z.copy()
        Zr[:, 0] = res[:, 0]
        Zr[:, 3] = res[:, 1]
        return res[:, 2], Zr

    cb = None if callback is None else (lambda it, x, f: callback(it, f))
    if not projection and (dynamics_sos is not None or delay_samples):
        raise PiezoValueError("known dynamics need projection=True")
    res = pso_minimize(objective, bounds[0], bounds[1], swarm_size=swarm_size, iterations=iterations, seed=seed,
                       stall_iterations=stall_iterations, variant=variant, callback=cb)
    z, fbest = res.x.copy(), float(res.fun)
    if projection and polish:
        # local polish of (beta, g) around the swarm's best: the projected problem is 2-D and smooth
        def f2(q):
            Z = np.array([[z[0], q[0], q[1], z[3]]])
            if np.any(Z[0] < lo) or np.any(Z[0] > hi):
                return np.inf
            fz, Zr = objective(Z)
            return float(fz[0])
        opt = scipy.optimize.minimize(f2, z[1:3], method="Nelder-Mead",
                                      options={"xatol": 1e-9, "fatol": 1e-12, "maxfev": 400})
        if opt.fun < fbest:
            fz, Zr = objective(np.array([[z[0], opt.x[0], opt.x[1], z[3]]]))
            z, fbest = Zr[0], float(fz[0])
    theta = _to_theta(z)[0]
    return BoucWenFit(params=BoucWenParams.from_array(theta), fitness=fbest, pso=res)
