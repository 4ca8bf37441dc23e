"""The reference and feed-forward of one experiment, from its spec (ROS-free).

An experiment spec is a dict with ``experiment_id``, ``controller``, ``reference_json`` (a
JSON signal spec, or ``{"kind": "samples"}`` with the samples in ``samples``),
``total_samples``, ``sample_period_s``, ``block_size``, ``settle_samples``.  The reference
node, the feed-forward node and the loop node's in-process path all build their samples here,
so every path gives the same numbers.
"""
import json

import numpy as np

from piezo_core.controller_table import controller_kind
from piezo_core.learned import correction_from_spec
from piezo_core.signals import Recorded, make_signal
from piezo_core.validation import PiezoValueError

from .feedforward import FeedForward

__all__ = ["signal_from_spec", "reference_summary", "reference_blocks", "ExperimentFeedForward", "warm_up"]


def signal_from_spec(spec):
    """The Signal of an experiment spec (raises ValueError for a bad spec)."""
    try:
        d = json.loads(spec["reference_json"])
    except (ValueError, TypeError) as exc:
        raise PiezoValueError("reference_json is not valid JSON: %s" % exc) from None
    if not isinstance(d, dict):
        raise PiezoValueError("reference_json must be a JSON object, got %r" % (d,))
    fs = 1.0 / float(spec["sample_period_s"])
    if d.get("kind") == "samples":
        return Recorded(np.asarray(spec["samples"], dtype=float), fs)
    d.setdefault("sample_rate_hz", fs)
    return make_signal(d)


def reference_summary(spec, signal=None):
    """(kind, nominal frequencies in Hz, nominal amplitude in um) of an experiment's reference."""
    sig = signal if signal is not None else signal_from_spec(spec)
    kind = json.loads(spec["reference_json"]).get("kind", "")
    return str(kind), sig.frequencies, sig.nominal_amplitude


def reference_blocks(signal, block_size):
    """Yield (seq, first, pos, vel, acc, last) over the whole signal."""
    n = signal.n_samples
    for seq, first in enumerate(range(0, n, block_size)):
        m = min(block_size, n - first)
        pos, vel, acc = signal.evaluate(first, m)
        yield seq, first, pos, vel, acc, first + m >= n


class ExperimentFeedForward:
    """Reference and u_ff of one experiment, block by block, in order.

    ``correction`` (``piezo_core.learned.LearnedCorrection``) is the learned correction the spec
    names by ``correction_id`` (added to u_ff sample by sample, as
    ``LearnedCorrection.applied`` applies it to this experiment); a spec that names one needs it.
    """

    def __init__(self, spec, model, correction=None):
        self.spec = spec
        self.signal = signal_from_spec(spec)
        self.kind = controller_kind(spec["controller"])
        self.ff = FeedForward(model) if self.kind.feedforward else None
        self.model_version = int(model["model_version"])
        cid = spec.get("correction_id") or ""
        if cid and correction is None and spec.get("correction_v") is not None:
            correction = correction_from_spec(spec)          # announced with its samples
        if cid and (correction is None or correction.correction_id != cid):
            raise PiezoValueError("experiment %s names learned correction %r, which is not here"
                                  % (spec.get("experiment_id", "?"), cid))
        if correction is not None and not cid:
            raise PiezoValueError("a learned correction was given, but the experiment names none")
        if correction is not None:
            if self.ff is None:
                raise PiezoValueError("controller %r has no feed-forward to correct" % spec["controller"])
            # as this experiment applies it (a longer run of a periodic reference: continued periodically)
            correction = correction.applied(spec["reference_json"], spec["controller"], self.model_version,
                                            self.signal.n_samples)
        self.correction = correction

    def block(self, first, n, received_position=None):
        """(reference_um, u_ff_v) of samples first .. first+n-1.

        ``received_position``, when given, must equal the signal's samples (a reference block
        received from elsewhere is checked against the spec it claims to come from).
        """
        r = self.signal.evaluate(first, n)[0]
        if received_position is not None and not np.array_equal(r, received_position):
            raise PiezoValueError("reference block %d..%d differs from the experiment's signal" % (first, first + n))
        if self.kind.open_loop_voltage:
            return np.zeros(n), r                  # the "reference" is the voltage itself
        if self.ff is None:
            return r, np.zeros(n)
        r, uff = self.ff.compute(self.signal, first, n)
        if self.correction is not None:
            uff = uff + self.correction.samples_at(first, n)
        return r, uff


def warm_up(model, controller="composite"):
    """Run a few samples of feed-forward once, so the compiled kernels are loaded before the
    first experiment (a node calls this at start: its first experiment then runs at full speed)."""
    fs = float(model["sample_rate_hz"])
    spec = {"experiment_id": "warm-up", "controller": controller, "samples": np.zeros(0),
            "reference_json": json.dumps({"kind": "sine", "frequency_hz": 10.0, "amplitude": 1.0, "offset": 5.0,
                                          "duration_s": 64 / fs}),
            "sample_period_s": 1.0 / fs, "block_size": 64}
    exp = ExperimentFeedForward(spec, model)
    return exp.block(0, exp.signal.n_samples)
