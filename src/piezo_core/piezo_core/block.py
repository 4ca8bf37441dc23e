"""The one contract of every stateful block (ROS-free).

A stateful block -- Bouc-Wen, H^-1, G^-1, a filter, the PI controller, the simulated stage, the
composed feed-forward, the closed loop -- has one shape (scipy.signal's ``zi``/``zf`` idea, as
an object):

* the constructor validates and raises ``ValueError`` (``PiezoValueError``) saying what is wrong;
* ``reset()`` returns it to its initial state;
* ``process(x, *inputs) -> y`` runs a block of samples (``inputs``: further per-sample arrays of
  the same length, e.g. the PI's u_ff); ``step(x, *inputs) -> y`` one sample;
* ``get_state()`` / ``set_state(state)`` read and restore everything that changes;
* processing a record in chunks gives exactly -- bit for bit -- what one call gives.

``tests/test_stateful_blocks.py`` checks every block against this contract with one test.
"""
import abc

import numpy as np

from .validation import PiezoValueError, require_finite_array

__all__ = ["StatefulBlock", "StateField"]


class StatefulBlock(abc.ABC):
    """Base of the stateful blocks; see the module docstring for the contract.

    A block whose whole state is one float64 array names it in ``state_attr`` and inherits
    :meth:`get_state` / :meth:`set_state` (a copy out; shape and finiteness checked on the way in).
    """

    state_attr = None

    @abc.abstractmethod
    def reset(self):
        """Back to the initial state."""

    @abc.abstractmethod
    def process(self, x, *inputs):
        """Outputs for a block of samples (arrays in, array out)."""

    def get_state(self):
        """Everything that changes while processing (restorable with :meth:`set_state`)."""
        return getattr(self, self.state_attr).copy()

    def set_state(self, state):
        """Restore a state from :meth:`get_state` (raises ValueError for one of the wrong shape)."""
        cur = getattr(self, self.state_attr)
        new = require_finite_array("%s state" % type(self).__name__, state, min_length=0)
        if new.shape != cur.shape:
            raise PiezoValueError("%s state must have shape %s, got %s" % (type(self).__name__, cur.shape, new.shape))
        cur[...] = new

    def step(self, x, *inputs):
        """One sample: :meth:`process` of a one-sample block."""
        one = [np.array([v], dtype=float) if v is not None else None for v in (x,) + inputs]
        return float(self.process(*one)[0])


class StateField:
    """A read-only value of one entry of a block's state or parameter vector, by its named index:
    ``integral_v = StateField("ps", PI_I, "integral term, V")`` (each module keeps its layout)."""

    def __init__(self, vector, index, doc="", cast=float):
        self.vector, self.index, self.cast = vector, index, cast
        self.__doc__ = doc

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return self.cast(getattr(obj, self.vector)[self.index])
