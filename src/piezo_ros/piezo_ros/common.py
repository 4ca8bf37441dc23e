"""Topic names, QoS profiles, array conversion and validated parameters for the piezo nodes."""
import array
import math
import time

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ["TOPIC_REFERENCE", "TOPIC_FEEDFORWARD", "TOPIC_TELEMETRY", "TOPIC_MODEL", "TOPIC_EXPERIMENT",
           "TOPIC_METRICS", "TOPIC_LOCKSTEP_MEASUREMENT", "TOPIC_LOCKSTEP_COMMAND", "ACTION_EXPERIMENT", "ACTION_IDENTIFY", "SERVICE_SERVO", "SERVICE_RESET",
           "BLOCK_QOS", "LATCHED_QOS", "SPEC_QOS", "to_array_d", "to_array_u32", "as_numpy", "ParameterSet",
           "EarlyMessages"]

TOPIC_REFERENCE = "/piezo/reference"
TOPIC_FEEDFORWARD = "/piezo/feedforward"
TOPIC_TELEMETRY = "/piezo/telemetry"
TOPIC_MODEL = "/piezo/model"
TOPIC_EXPERIMENT = "/piezo/experiment"
TOPIC_METRICS = "/piezo/metrics"
TOPIC_LOCKSTEP_MEASUREMENT = "/piezo/lockstep/measurement"   # plant -> feedback, one sample each
TOPIC_LOCKSTEP_COMMAND = "/piezo/lockstep/command"           # feedback -> plant, one sample each
ACTION_EXPERIMENT = "/piezo/run_experiment"
ACTION_IDENTIFY = "/piezo/identify"
SERVICE_SERVO = "/piezo/set_servo"
SERVICE_RESET = "/piezo/reset"

# High-rate blocks must not be lost: reliable + KEEP_ALL on both ends (KEEP_LAST(100) lost half
# of a fast stream between two processes here); receivers prove completeness from seq numbers.
BLOCK_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
                       durability=DurabilityPolicy.VOLATILE)
# The identified model: latched, the last one reaches late joiners.
LATCHED_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Experiment announcements: latched too, a few kept.
SPEC_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=16,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def to_array_d(x):
    """A float64 ``array.array`` for a message's float64[] field (no per-element Python work)."""
    a = array.array("d")
    a.frombytes(np.ascontiguousarray(x, dtype=np.float64).tobytes())
    return a


def to_array_u32(x):
    a = array.array("I")
    a.frombytes(np.ascontiguousarray(x, dtype=np.uint32).tobytes())
    return a


def as_numpy(field, dtype=np.float64):
    """A message's array field as a numpy array (zero copy where the field is an array.array)."""
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=dtype) if len(field) else np.zeros(0, dtype=dtype)
    return np.asarray(field, dtype=dtype)


class ParameterSet:
    """Declares a node's parameters with descriptions and ranges, validates every later set.

    ``spec`` maps name -> (default, description, range or None, validator or None); a range
    is (low, high) for numbers.  rclpy enforces the descriptor's range; the validator is called
    with the new value and returns an error string (or None).  ``values`` holds the current ones.
    """

    def __init__(self, node, spec, on_change=None):
        self.node = node
        self.spec = spec
        self.on_change = on_change
        self.values = {}
        for name, (default, text, rng, _validator) in spec.items():
            d = ParameterDescriptor(description=text)
            if rng is not None and isinstance(default, bool):
                pass
            elif rng is not None and isinstance(default, int):
                d.integer_range = [IntegerRange(from_value=int(rng[0]), to_value=int(rng[1]), step=0)]
            elif rng is not None and isinstance(default, float):
                d.floating_point_range = [FloatingPointRange(from_value=float(rng[0]), to_value=float(rng[1]),
                                                             step=0.0)]
            p = node.declare_parameter(name, default, d)
            self.values[name] = p.value
            err = self._check(name, p.value)
            if err:
                raise ValueError("parameter %s: %s" % (name, err))
        node.add_on_set_parameters_callback(self._on_set)

    def _check(self, name, value):
        default, _text, rng, validator = self.spec[name]
        if isinstance(value, float) and not math.isfinite(value):
            return "must be finite, got %r" % value
        if rng is not None and not isinstance(value, (bool, str)) and not rng[0] <= value <= rng[1]:
            return "must lie in [%s, %s], got %r" % (rng[0], rng[1], value)
        if validator is not None:
            return validator(value)
        return None

    def _on_set(self, params):
        for p in params:
            if p.name not in self.spec:
                continue
            err = self._check(p.name, p.value)
            if err:
                return SetParametersResult(successful=False, reason="%s %s" % (p.name, err))
        for p in params:
            if p.name in self.spec:
                self.values[p.name] = p.value
        if self.on_change:
            self.on_change([p.name for p in params if p.name in self.spec])
        return SetParametersResult(successful=True)

    def __getitem__(self, name):
        return self.values[name]


class EarlyMessages:
    """Messages of experiments whose announcement has not arrived yet, held until it does.

    Callbacks of different topics -- and messages from different publishers -- arrive in any
    order, so a block can come before the ExperimentSpec that gives it meaning; dropping it would
    leave a hole (or stall a lockstep for good).  At most ``per_experiment`` messages of at most
    ``experiments`` experiments are held (the oldest experiment goes first).
    """

    def __init__(self, per_experiment=100000, experiments=8):
        self.per_experiment = int(per_experiment)
        self.experiments = int(experiments)
        self._held = {}
        self._since = {}           # experiment_id -> monotonic time its first message was held

    def hold(self, experiment_id, item):
        """Keep ``item``; False if the bound for this experiment is reached (the item is dropped)."""
        q = self._held.setdefault(experiment_id, [])
        self._since.setdefault(experiment_id, time.monotonic())
        if len(q) >= self.per_experiment:
            return False
        q.append(item)
        while len(self._held) > self.experiments:
            self.discard(next(iter(self._held)))
        return True

    def release(self, experiment_id):
        """The held items of an experiment, in arrival order (and forget them)."""
        self._since.pop(experiment_id, None)
        return self._held.pop(experiment_id, [])

    def discard(self, experiment_id):
        self._since.pop(experiment_id, None)
        self._held.pop(experiment_id, None)

    def waiting_longer_than(self, seconds):
        """Experiments whose first held message is older than ``seconds``."""
        now = time.monotonic()
        return [k for k, t in self._since.items() if now - t > seconds]
