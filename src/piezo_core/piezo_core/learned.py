"""A learned feed-forward correction: what iterative learning control hands to the feed-forward path.

One correction belongs to one experiment definition: the reference (its JSON spec, canonical),
the controller it was learned under and the model version.  Its ``samples`` (V) are added to
u_ff = H^-1 G^-1 (y_r) sample by sample; ``clipped`` marks the samples where the learned command
u_ff + correction was held at the voltage range or slew limit (flagged in telemetry).

The file (``.npz``, schema 1) holds the samples, the mask and a JSON header with everything
else; :func:`load_correction` validates it and names what is wrong.  The id is a content hash,
so a correction reused later is the same one, bit for bit.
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

__all__ = ["LearnedCorrection", "load_correction", "canonical_reference", "CorrectionStore", "correction_from_spec",
           "CORRECTION_SCHEMA_VERSION"]

CORRECTION_SCHEMA_VERSION = 1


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
        """Why this correction does not fit an experiment (a sentence), or None if it does."""
        try:
            ref = canonical_reference(reference_json)
        except PiezoValueError as exc:
            return str(exc)
        if ref != self.reference_json:
            return "correction %s was learned for another reference" % self.correction_id
        if controller != self.controller:
            return "correction %s was learned under controller %r, not %r" % (self.correction_id, self.controller,
                                                                              controller)
        if int(model_version) != self.model_version:
            return "correction %s was learned with model v%d, the loop runs v%d" % (self.correction_id,
                                                                                    self.model_version, model_version)
        if int(n_samples) != self.samples.size:
            return "correction %s has %d samples, the experiment %d" % (self.correction_id, self.samples.size,
                                                                        n_samples)
        return None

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
    ``correction_clipped``, as announced to the feed-forward node), or None; PiezoValueError if its
    samples do not hash to its id."""
    cid = spec.get("correction_id") or ""
    if not cid:
        return None
    v = spec.get("correction_v")
    if v is None or len(v) == 0:
        raise PiezoValueError("experiment %s names correction %s without its samples" % (spec.get("experiment_id"),
                                                                                         cid))
    c = LearnedCorrection(spec["reference_json"], spec["controller"], spec["model_version"],
                          1.0 / float(spec["sample_period_s"]), v, spec.get("correction_clipped"))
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
