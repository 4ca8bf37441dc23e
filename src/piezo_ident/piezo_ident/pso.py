"""Particle swarm optimisation written for the Bouc-Wen identification (paper Sect. 3.1.1).

Global-best PSO with a linearly decreasing inertia weight (0.9 -> 0.4, Shi and Eberhart) or
Clerc's constriction factor.  The objective evaluates the whole swarm at once (an array of
shape (P, D) -> (P,)), so one call per iteration runs the vectorised Bouc-Wen model over the
record for every particle.  Bounds keep every particle feasible: a position that would leave
the box is put back on the bound and that velocity component is reversed and damped.
Seeded; stops on the iteration budget, on a stall of the best value, or on a tolerance.
"""
from dataclasses import dataclass, field

import numpy as np

from piezo_core.validation import PiezoValueError, require_finite_array, require_int_in_range, require_nonnegative

__all__ = ["pso_minimize", "PSOResult"]


@dataclass
class PSOResult:
    """Outcome of :func:`pso_minimize`."""

    x: np.ndarray              # best position
    fun: float                 # best objective value
    nit: int                   # iterations run
    nfev: int                  # objective evaluations (particles x iterations, incl. the initial swarm)
    message: str
    history: np.ndarray = field(repr=False)   # best value after each iteration (nit + 1 entries)


def pso_minimize(fun, lower, upper, swarm_size=40, iterations=100, seed=0, variant="inertia",
                 c1=2.0, c2=2.0, w_start=0.9, w_end=0.4, stall_iterations=30, tol=0.0, x0=None,
                 callback=None):
    """Minimise ``fun`` over the box ``[lower, upper]``.

    Parameters
    ----------
    fun : callable
        ``fun(X) -> f`` with X of shape (P, D); must return P values (inf/NaN are treated as
        infeasible).  It may also return ``(f, X_repaired)``: positions improved by a local
        step (Lamarckian learning), which replace the particles' positions.
    lower, upper : array_like, shape (D,)
    swarm_size : int
    iterations : int
        Budget of iterations (the initial swarm is evaluated once more).
    seed : int
        Seed of numpy's default generator: the result is reproducible.
    variant : {"inertia", "constriction"}
        Inertia weight decreasing from ``w_start`` to ``w_end``, or Clerc's constriction
        (chi = 0.7298 with c1 = c2 = 2.05).
    stall_iterations : int
        Stop when the best value has not improved by more than ``tol`` (relative) for that many
        iterations (0 disables).
    tol : float
        Stop when the best value is <= tol (absolute), and the relative improvement of the
        stall rule.
    x0 : array_like, shape (D,), optional
        A particle placed at this position (e.g. the previous model).
    callback : callable, optional
        ``callback(iteration, best_x, best_f)``; returning True stops the search.

    Returns
    -------
    PSOResult
    """
    lo = require_finite_array("PSO lower bounds", lower)
    hi = require_finite_array("PSO upper bounds", upper)
    if lo.shape != hi.shape or np.any(hi <= lo):
        raise PiezoValueError("PSO bounds need lower < upper, same length")
    P = require_int_in_range("swarm_size", swarm_size, 2, 100000)
    iters = require_int_in_range("iterations", iterations, 0, 10 ** 7)
    stall = require_int_in_range("stall_iterations", stall_iterations, 0, 10 ** 7)
    tol = require_nonnegative("tol", tol)
    if variant not in ("inertia", "constriction"):
        raise PiezoValueError("variant must be 'inertia' or 'constriction', got %r" % (variant,))
    D = lo.size
    rng = np.random.default_rng(seed)
    span = hi - lo
    vmax = 0.2 * span
    X = lo + rng.random((P, D)) * span
    if x0 is not None:
        X[0] = np.clip(require_finite_array("x0", x0), lo, hi)
    V = (rng.random((P, D)) - 0.5) * vmax

    def evaluate(Xs):
        out = fun(Xs)
        if isinstance(out, tuple):
            out, Xr = out
            Xs = np.clip(np.asarray(Xr, dtype=np.float64).reshape(Xs.shape), lo, hi)
        f = np.asarray(out, dtype=np.float64).reshape(-1)
        if f.shape[0] != Xs.shape[0]:
            raise PiezoValueError("objective returned %d values for %d particles" % (f.shape[0], Xs.shape[0]))
        return np.where(np.isfinite(f), f, np.inf), Xs

    f, X = evaluate(X)
    nfev = P
    pbest, pbest_f = X.copy(), f.copy()
    g = int(np.argmin(pbest_f))
    gbest, gbest_f = pbest[g].copy(), float(pbest_f[g])
    history = [gbest_f]
    if variant == "constriction":
        c1 = c2 = 2.05
        phi = c1 + c2
        chi = 2.0 / abs(2.0 - phi - np.sqrt(phi * phi - 4.0 * phi))
    last_improve, ref_f = 0, gbest_f
    message = "iteration budget used"
    it = 0
    for it in range(1, iters + 1):
        r1 = rng.random((P, D))
        r2 = rng.random((P, D))
        if variant == "inertia":
            w = w_start + (w_end - w_start) * (it - 1) / max(iters - 1, 1)
            V = w * V + c1 * r1 * (pbest - X) + c2 * r2 * (gbest - X)
        else:
            V = chi * (V + c1 * r1 * (pbest - X) + c2 * r2 * (gbest - X))
        V = np.clip(V, -vmax, vmax)
        X = X + V
        below, above = X < lo, X > hi
        X = np.where(below, lo, np.where(above, hi, X))
        V = np.where(below | above, -0.5 * V, V)
        f, X = evaluate(X)
        nfev += P
        better = f < pbest_f
        pbest[better] = X[better]
        pbest_f[better] = f[better]
        g = int(np.argmin(pbest_f))
        if pbest_f[g] < gbest_f:
            gbest, gbest_f = pbest[g].copy(), float(pbest_f[g])
        history.append(gbest_f)
        if gbest_f < ref_f - tol * abs(ref_f):
            ref_f, last_improve = gbest_f, it
        if callback is not None and callback(it, gbest.copy(), gbest_f):
            message = "stopped by callback"
            break
        if tol > 0 and gbest_f <= tol:
            message = "tolerance reached"
            break
        if stall and it - last_improve >= stall:
            message = "stalled for %d iterations" % stall
            break
    return PSOResult(x=gbest, fun=gbest_f, nit=it, nfev=nfev, message=message, history=np.array(history))
