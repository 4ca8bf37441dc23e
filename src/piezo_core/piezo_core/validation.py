"""Validation helpers shared by every constructor of the project.

All errors raised here subclass :class:`ValueError`, so callers can catch the
standard exception, and every message names the offending quantity and its unit.
"""
import math

import numpy as np

__all__ = [
    "PiezoValueError",
    "require_finite",
    "require_positive",
    "require_nonnegative",
    "require_in_range",
    "require_finite_array",
    "require_int_in_range",
    "read_yaml",
]


class PiezoValueError(ValueError):
    """Invalid parameter or input of a piezo_* algorithm."""


def read_yaml(path, what):
    """The document of a YAML file; ``what`` names it in the error ("model file", ...)."""
    import yaml
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.safe_load(f)
    except OSError as exc:
        raise PiezoValueError("cannot read %s %s: %s" % (what, path, exc)) from None
    except yaml.YAMLError as exc:
        raise PiezoValueError("%s %s is not valid YAML: %s" % (what, path, exc)) from None


def require_finite(name, value):
    """Return ``float(value)``; raise if it is not a finite real number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PiezoValueError("%s must be a real number, got %r" % (name, value)) from None
    if not math.isfinite(v):
        raise PiezoValueError("%s must be finite, got %r" % (name, value))
    return v


def require_positive(name, value):
    """Return ``float(value)``; raise unless it is finite and > 0."""
    v = require_finite(name, value)
    if v <= 0.0:
        raise PiezoValueError("%s must be > 0, got %r" % (name, value))
    return v


def require_nonnegative(name, value):
    """Return ``float(value)``; raise unless it is finite and >= 0."""
    v = require_finite(name, value)
    if v < 0.0:
        raise PiezoValueError("%s must be >= 0, got %r" % (name, value))
    return v


def require_in_range(name, value, low, high):
    """Return ``float(value)``; raise unless ``low <= value <= high``."""
    v = require_finite(name, value)
    if not (low <= v <= high):
        raise PiezoValueError("%s must lie in [%g, %g], got %r" % (name, low, high, value))
    return v


def require_int_in_range(name, value, low, high):
    """Return ``int(value)``; raise unless it is an integer with ``low <= value <= high``."""
    if isinstance(value, bool):
        raise PiezoValueError("%s must be an integer, got %r" % (name, value))
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise PiezoValueError("%s must be an integer, got %r" % (name, value)) from None
    if not math.isfinite(f) or not f.is_integer():
        raise PiezoValueError("%s must be an integer, got %r" % (name, value))
    v = int(f)
    if not (low <= v <= high):
        raise PiezoValueError("%s must lie in [%d, %d], got %r" % (name, low, high, value))
    return v


def require_finite_array(name, values, ndim=1, min_length=1, dtype=np.float64):
    """Return ``values`` as a contiguous float64 array of ``ndim`` dimensions.

    Raises
    ------
    PiezoValueError
        If the shape is wrong, the array is shorter than ``min_length`` along its
        first axis, or any element is NaN or infinite (the first bad index is named).
    """
    try:
        a = np.ascontiguousarray(values, dtype=dtype)
    except (TypeError, ValueError):
        raise PiezoValueError("%s must be numeric, got %r" % (name, type(values).__name__)) from None
    if a.ndim != ndim:
        raise PiezoValueError("%s must be %d-dimensional, got shape %s" % (name, ndim, a.shape))
    if a.shape[0] < min_length:
        raise PiezoValueError("%s needs at least %d samples, got %d" % (name, min_length, a.shape[0]))
    bad = ~np.isfinite(a)
    if bad.any():
        idx = np.argwhere(bad)[0]
        raise PiezoValueError("%s holds a non-finite value (%r) at index %s"
                              % (name, a[tuple(idx)], tuple(int(i) for i in idx)))
    return a
