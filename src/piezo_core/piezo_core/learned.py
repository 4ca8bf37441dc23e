"""A learned feed-forward correction: what iterative learning control hands to the feed-forward path.

One correction belongs to one experiment definition: the reference (its JSON spec, canonical),
the controller it was learned under and the model version.  Its ``samples`` (V) are added to
u_ff = H^-1 G^-1 (y_r) sample by sample; ``clipped`` marks the samples where the learned command
u_ff + correction was held at the voltage range or slew limit (flagged in telemetry).

The file (``.npz``, schema 1) holds the samples, the mask and a JSON header with everything
else; :func:`load_correction` validates it and names what is wrong.  The id is a content hash,
so a correction reused later is the same one, bit for bit.

**Longer runs of a periodic reference.**  Learning runs trials of a second or so; a scan runs for
minutes.  A correction learned for a periodic reference (sine, multisine, raster, triangle) also
applies to a run of the same reference that differs only in ``duration_s``
(:meth:`LearnedCorrection.applied`): a shorter one takes the first samples; a longer one takes
the table up to ``CONTINUATION_TAIL_S`` before its end, then repeats one period of it -- the mean
of its last ``CONTINUATION_PERIODS`` whole periods there (fewer if the run after the lead-in holds
fewer), the period being the reference's in whole samples (:func:`piezo_core.signals.period_samples`).
The last ``CONTINUATION_TAIL_S`` are left out because a learned table is least good at its end
(the preview of L and the zero-phase Q filter reach past it); the mean averages down the sensor
noise each trial's correction learns.  The experiment then runs exactly the learned trial up to
the switch (same reference, correction and noise stream), and the period after it, with constant
memory whatever the length (only the table and one period are held).
"""
import collections
import hashlib
import json
import math
import os
import threading
from dataclasses import dataclass, field

import numpy as np

from .validation import PiezoValueError

__all__ = ["LearnedCorrection", "AppliedCorrection", "load_correction", "canonical_reference", "CorrectionStore",
           "correction_from_spec", "CORRECTION_SCHEMA_VERSION", "CONTINUATION_TAIL_S", "CONTINUATION_PERIODS"]

CORRECTION_SCHEMA_VERSION = 1
CONTINUATION_TAIL_S = 0.05     # a longer run leaves out the table's last 50 ms (see the module docstring)
CONTINUATION_PERIODS = 8       # and repeats the mean of the 8 whole periods before them


def canonical_reference(reference_json):
    """The reference spec as canonical JSON (sorted keys, no spaces): equal specs, equal text."""
    try:
        d = json.loads(reference_json)
    except (TypeError, ValueError) as exc:
        raise PiezoValueError("reference_json is not valid JSON: %s" % exc) from None
    if not isinstance(d, dict) or "kind" not in d:
        raise PiezoValueError("reference_json must be a signal spec with a 'kind'")
    if d["kind"] == "samples":
        raise PiezoValueError("a learned correction needs a reference given by its spec, not by samples")
    return json.dumps(d, sort_keys=True, separators=(",", ":"))


@dataclass(frozen=True)
class LearnedCorrection:
    """A correction table (V per sample) for one reference, controller and model version."""

    reference_json: str
    controller: str
    model_version: int
    sample_rate_hz: float
    samples: np.ndarray
    clipped: np.ndarray = None              # bool per sample (None: none clipped)
    trial: int = 0                          # the trial that produced it (its error is ``e_rms_um``)
    e_rms_um: float = math.nan
    info: dict = field(default_factory=dict)  # learning settings and convergence figures, free form

    def __post_init__(self):
        f = object.__setattr__
        f(self, "reference_json", canonical_reference(self.reference_json))
        s = np.array(self.samples, dtype=np.float64).ravel()
        if s.size == 0 or not np.all(np.isfinite(s)):
            raise PiezoValueError("a learned correction needs finite samples (got %d, finite: %s)"
                                  % (s.size, bool(np.all(np.isfinite(s)))))
        s.setflags(write=False)
        f(self, "samples", s)
        c = np.zeros(s.size, dtype=bool) if self.clipped is None else np.array(self.clipped, dtype=bool).ravel()
        if c.size != s.size:
            raise PiezoValueError("clipped mask has %d samples, the correction %d" % (c.size, s.size))
        c.setflags(write=False)
        f(self, "clipped", c)
        if not isinstance(self.controller, str) or not self.controller:
            raise PiezoValueError("a learned correction needs its controller's name")
        f(self, "model_version", int(self.model_version))
        fs = float(self.sample_rate_hz)
        if not math.isfinite(fs) or fs <= 0:
            raise PiezoValueError("sample_rate_hz must be positive, got %r" % self.sample_rate_hz)
        f(self, "sample_rate_hz", fs)
        f(self, "trial", int(self.trial))
        f(self, "e_rms_um", float(self.e_rms_um))
        f(self, "info", dict(self.info))

    @property
    def correction_id(self):
        """``lc-`` + 16 hex digits of a SHA-256 over the definition and the samples."""
        h = hashlib.sha256()
        h.update(json.dumps([self.reference_json, self.controller, self.model_version, self.sample_rate_hz]).encode())
        h.update(self.samples.tobytes())
        h.update(np.packbits(self.clipped).tobytes())
        return "lc-" + h.hexdigest()[:16]

    @property
    def n_clipped(self):
        return int(np.count_nonzero(self.clipped))

    def matches(self, reference_json, controller, model_version, n_samples):
        """Why this correction does not fit an experiment (a sentence), or None if it does (its own
        reference, or a run of it of another ``duration_s`` if it is periodic: :meth:`applied`)."""
        try:
            self.applied(reference_json, controller, model_version, n_samples)
        except PiezoValueError as exc:
            return str(exc)
        return None

    def applied(self, reference_json, controller, model_version, n_samples):
        """The correction as an experiment of ``n_samples`` of ``reference_json`` applies it
        (:class:`AppliedCorrection`); PiezoValueError saying why it does not fit."""
        ref = canonical_reference(reference_json)
        cid, n, N = self.correction_id, int(n_samples), self.samples.size
        if controller != self.controller:
            raise PiezoValueError("correction %s was learned under controller %r, not %r"
                                  % (cid, self.controller, controller))
        if int(model_version) != self.model_version:
            raise PiezoValueError("correction %s was learned with model v%d, the loop runs v%d"
                                  % (cid, self.model_version, model_version))
        if ref == self.reference_json:
            if n != N:
                raise PiezoValueError("correction %s has %d samples, the experiment %d" % (cid, N, n))
            return AppliedCorrection(self, n)
        from .signals import make_signal, period_samples
        learned, asked = json.loads(self.reference_json), json.loads(ref)
        learned.pop("duration_s", None)
        asked.pop("duration_s", None)
        sig = make_signal(json.loads(self.reference_json))
        period = period_samples(sig) if learned == asked else None
        if period is None:
            raise PiezoValueError("correction %s was learned for another reference (a periodic one's may differ in "
                                  "duration_s only)" % cid)
        if n <= N:
            return AppliedCorrection(self, n)
        switch = N - int(round(CONTINUATION_TAIL_S * self.sample_rate_hz))
        periods = min(CONTINUATION_PERIODS, (switch - getattr(sig, "lead_in_samples", 0)) // period)
        if periods < 1:
            raise PiezoValueError("correction %s was learned on %.3g s, too short to continue: a longer run repeats a "
                                  "period (%d samples) from the lead-in's end to %.3g s before the table's end"
                                  % (cid, N / self.sample_rate_hz, period, CONTINUATION_TAIL_S))
        return AppliedCorrection(self, n, switch, period, periods)

    def header(self):
        return {"schema_version": CORRECTION_SCHEMA_VERSION, "correction_id": self.correction_id,
                "reference_json": self.reference_json, "controller": self.controller,
                "model_version": self.model_version, "sample_rate_hz": self.sample_rate_hz, "trial": self.trial,
                "e_rms_um": self.e_rms_um, "n_samples": int(self.samples.size), "n_clipped": self.n_clipped,
                "info": self.info}

    def save(self, path):
        """Write the ``.npz`` file (atomically: temp file + rename); returns the path."""
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        tmp = path + ".tmp.npz"
        np.savez(tmp, samples=self.samples, clipped=self.clipped, header=np.array(json.dumps(self.header())))
        os.replace(tmp, path)
        return path


class AppliedCorrection:
    """A learned correction as one experiment of ``n_samples`` applies it: its table (or the first
    ``n_samples`` of it), or -- ``switch`` given -- the table up to sample ``switch``, then one
    period of ``period`` samples repeated: the mean of the ``periods`` whole periods before
    ``switch`` (clipped where any of them was).  :meth:`samples_at` / :meth:`clipped_at` give any
    block; only the table and the one period are held."""

    def __init__(self, correction, n_samples, switch=None, period=None, periods=0):
        self.correction, self.n_samples = correction, int(n_samples)
        self.switch, self.period, self.periods = switch, period, int(periods)
        self._period_v = self._period_c = None          # the repeated period (a longer run only)
        if switch is not None:
            seg = slice(switch - periods * period, switch)
            self._period_v = correction.samples[seg].reshape(periods, period).mean(axis=0)
            self._period_c = correction.clipped[seg].reshape(periods, period).any(axis=0)

    @property
    def correction_id(self):
        return self.correction.correction_id

    @property
    def n_clipped(self):
        """Clipped samples of the table and of the repeated period (any: flags to set)."""
        return self.correction.n_clipped + (int(np.count_nonzero(self._period_c)) if self.switch is not None else 0)

    def _take(self, table, period, first, n):
        first, n = int(first), int(n)
        if first < 0 or n < 0 or first + n > self.n_samples:
            raise PiezoValueError("samples %d..%d outside the experiment's %d" % (first, first + n, self.n_samples))
        end = first + n if self.switch is None else min(first + n, self.switch)
        head = table[first:end] if end > first else table[:0]
        if self.switch is None or first + n <= self.switch:
            return head
        k = np.arange(max(first, self.switch), first + n)
        return np.concatenate([head, period[(k - self.switch) % self.period]])

    def samples_at(self, first, n):
        """The correction (V) of samples ``first`` .. ``first + n - 1``."""
        return self._take(self.correction.samples, self._period_v, first, n)

    def clipped_at(self, first, n):
        return self._take(self.correction.clipped, self._period_c, first, n)

    def describe(self):
        """A sentence: how this experiment applies the correction."""
        fs, N = self.correction.sample_rate_hz, self.correction.samples.size
        if self.switch is None:
            return "correction %s as learned (%d of its %d samples)" % (self.correction_id, self.n_samples, N)
        return ("correction %s learned on %.4g s, continued to %.4g s: as learned to %.4g s, then the mean of its last "
                "%d periods of %d samples repeated" % (self.correction_id, N / fs, self.n_samples / fs,
                                                       self.switch / fs, self.periods, self.period))


def load_correction(path):
    """Read and validate a correction file written by :meth:`LearnedCorrection.save`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            samples, clipped = z["samples"], z["clipped"]
    except FileNotFoundError:
        raise PiezoValueError("correction file %s does not exist" % path) from None
    except (OSError, ValueError, KeyError) as exc:
        raise PiezoValueError("correction file %s is not readable: %s" % (path, exc)) from None
    if not isinstance(header, dict) or header.get("schema_version") != CORRECTION_SCHEMA_VERSION:
        raise PiezoValueError("correction file %s: schema_version must be %d, got %r"
                              % (path, CORRECTION_SCHEMA_VERSION, header.get("schema_version")
                                 if isinstance(header, dict) else header))
    try:
        c = LearnedCorrection(header["reference_json"], header["controller"], header["model_version"],
                              header["sample_rate_hz"], samples, clipped, header.get("trial", 0),
                              header.get("e_rms_um", math.nan), header.get("info", {}))
    except KeyError as exc:
        raise PiezoValueError("correction file %s lacks %s" % (path, exc)) from None
    except PiezoValueError as exc:
        raise PiezoValueError("correction file %s: %s" % (path, exc)) from None
    if header.get("correction_id") != c.correction_id:
        raise PiezoValueError("correction file %s: content does not match its id %r (altered or corrupt)"
                              % (path, header.get("correction_id")))
    return c


def correction_from_spec(spec):
    """The correction an experiment spec carries (``correction_id``, ``correction_v``,
    ``correction_clipped``, and ``correction_reference_json`` when it was learned on another run of the
    reference, as announced to the feed-forward node), or None; PiezoValueError if its samples do not
    hash to its id."""
    cid = spec.get("correction_id") or ""
    if not cid:
        return None
    v = spec.get("correction_v")
    if v is None or len(v) == 0:
        raise PiezoValueError("experiment %s names correction %s without its samples" % (spec.get("experiment_id"),
                                                                                         cid))
    c = LearnedCorrection(spec.get("correction_reference_json") or spec["reference_json"], spec["controller"],
                          spec["model_version"], 1.0 / float(spec["sample_period_s"]), v,
                          spec.get("correction_clipped"))
    if c.correction_id != cid:
        raise PiezoValueError("experiment %s: the correction's samples hash to %s, not %s"
                              % (spec.get("experiment_id"), c.correction_id, cid))
    return c


class CorrectionStore:
    """The corrections a node can apply, by id (thread-safe; the ``capacity`` most recent kept)."""

    def __init__(self, capacity=32):
        self.capacity = int(capacity)
        self._items = collections.OrderedDict()
        self._lock = threading.Lock()

    def put(self, correction):
        if not isinstance(correction, LearnedCorrection):
            raise PiezoValueError("a CorrectionStore holds LearnedCorrection objects, got %r"
                                  % type(correction).__name__)
        cid = correction.correction_id
        with self._lock:
            self._items[cid] = correction
            self._items.move_to_end(cid)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return cid

    def get(self, correction_id):
        with self._lock:
            return self._items.get(correction_id)

    def __contains__(self, correction_id):
        with self._lock:
            return correction_id in self._items

    def __len__(self):
        with self._lock:
            return len(self._items)

    def resolve(self, spec):
        """The correction an experiment spec names (None if it names none); PiezoValueError if it is
        unknown here or does not fit the spec."""
        cid = spec.get("correction_id") or ""
        if not cid:
            return None
        c = self.get(cid)
        if c is None:
            raise PiezoValueError("unknown learned correction %r (publish it before the experiment)" % cid)
        why = c.matches(spec["reference_json"], spec["controller"], spec["model_version"], spec["total_samples"])
        if why:
            raise PiezoValueError(why)
        return c
