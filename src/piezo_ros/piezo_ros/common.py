"""Topic names, QoS profiles, array conversion and validated parameters for the piezo nodes."""
import array
import math
import time
from dataclasses import dataclass

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

__all__ = ["TOPIC_REFERENCE", "TOPIC_FEEDFORWARD", "TOPIC_TELEMETRY", "TOPIC_MODEL", "TOPIC_EXPERIMENT",
           "TOPIC_METRICS", "TOPIC_SAMPLES", "TOPIC_BLOCK_ACK", "ACK_QOS", "block_acker",
           "SAMPLE_TOPIC_RATE_HZ", "SAMPLE_QOS", "TOPIC_LOCKSTEP_MEASUREMENT",
           "TOPIC_LOCKSTEP_COMMAND", "ACTION_EXPERIMENT",
           "ACTION_IDENTIFY", "ACTION_LEARN", "ACTION_CHECK_MODEL", "TOPIC_MODEL_CHECK", "TOPIC_CORRECTION",
           "CORRECTION_QOS", "SERVICE_SERVO", "SERVICE_RESET",
           "BLOCK_QOS", "LATCHED_QOS", "SPEC_QOS", "to_array_d", "to_array_u32", "as_numpy", "Param", "ParameterSet",
           "STAGE_PARAMS", "stage_from_params", "MODEL_PARAMS", "model_from_params", "Outbox",
           "EarlyMessages", "TOPIC_DIAGNOSTICS", "normalize_namespace", "qualified", "bag_topic", "live_topic",
           "nodes_up", "diagnostic_name"]

# Names relative to the graph's namespace: one graph per axis (``--ros-args -r __ns:=/x``, the
# launcher's and the session's ``namespace``); in the root namespace they are /piezo/...  Bags keep
# them as /piezo/... whatever the namespace (:func:`bag_topic`).  /diagnostics stays global.
TOPIC_REFERENCE = "piezo/reference"
TOPIC_FEEDFORWARD = "piezo/feedforward"
TOPIC_TELEMETRY = "piezo/telemetry"
TOPIC_MODEL = "piezo/model"
TOPIC_EXPERIMENT = "piezo/experiment"
TOPIC_METRICS = "piezo/metrics"
TOPIC_SAMPLES = "piezo/samples"            # decimated per-sample scalars (LoopSample), for plotting
TOPIC_BLOCK_ACK = "piezo/block_ack"        # consumers' progress: flow control of simulations (piezo_ros.flow)
SAMPLE_TOPIC_RATE_HZ = 1000.0               # their default rate (loop node and recorder)
TOPIC_LOCKSTEP_MEASUREMENT = "piezo/lockstep/measurement"   # plant -> feedback, one sample each
TOPIC_LOCKSTEP_COMMAND = "piezo/lockstep/command"           # feedback -> plant, one sample each
ACTION_EXPERIMENT = "piezo/run_experiment"
ACTION_IDENTIFY = "piezo/identify"
ACTION_LEARN = "piezo/learn_reference"
ACTION_CHECK_MODEL = "piezo/check_model"
TOPIC_MODEL_CHECK = "piezo/model_check"          # ModelCheck, latched: the loop refuses what it found unstable
TOPIC_CORRECTION = "piezo/learned_correction"   # LearnedCorrection, latched: experiments name them by id
SERVICE_SERVO = "piezo/set_servo"
SERVICE_RESET = "piezo/reset"
TOPIC_DIAGNOSTICS = "/diagnostics"


def normalize_namespace(namespace):
    """``namespace`` as ROS writes it ("/", "/x", "/lab/x"); raises ValueError on a malformed one."""
    import re
    ns = "/" + (namespace or "").strip("/")
    if ns != "/" and not re.fullmatch(r"(/[A-Za-z_][A-Za-z0-9_]*)+", ns):
        raise ValueError("namespace %r: each part must start with a letter or _ and hold only letters, digits "
                         "and _" % namespace)
    return ns


def qualified(namespace, name):
    """The fully qualified name of the graph-relative ``name`` in ``namespace`` ("/x" + "piezo/reset"
    -> "/x/piezo/reset"); an absolute ``name`` is returned as it is."""
    if name.startswith("/"):
        return name
    ns = normalize_namespace(namespace)
    return (ns.rstrip("/") + "/" + name) if ns != "/" else "/" + name


def bag_topic(name):
    """The name a graph-relative topic is recorded under in a bag: /piezo/..., whatever the namespace."""
    return name if name.startswith("/") else "/" + name


def live_topic(name):
    """The graph-relative name a bag's /piezo/... topic has live (:func:`bag_topic` inverted); any
    other name (/diagnostics) is global and stays as it is."""
    return name[1:] if name.startswith("/piezo/") else name


def nodes_up(node, namespace=None):
    """The names of the nodes up in ``namespace`` (default ``node``'s own), as ``node`` sees the
    graph; another axis's nodes of the same names are not."""
    ns = node.get_namespace() if namespace is None else normalize_namespace(namespace)
    return {n for n, s in node.get_node_names_and_namespaces() if s == ns}


def diagnostic_name(node, name):
    """A DiagnosticStatus name, prefixed by the node's namespace outside the root one ("x/piezo/loop"):
    every axis publishes on the one /diagnostics."""
    ns = node.get_namespace().strip("/")
    return "%s/%s" % (ns, name) if ns else name


# High-rate blocks must not be lost: reliable + KEEP_ALL on both ends (KEEP_LAST(100) lost half
# of a fast stream between two processes here); receivers prove completeness from seq numbers.
BLOCK_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
                       durability=DurabilityPolicy.VOLATILE)
# The identified model: latched, the last one reaches late joiners.
LATCHED_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Decimated per-sample data for plotting tools: the sensor-data profile (best effort, shallow).
SAMPLE_QOS = qos_profile_sensor_data
# Consumers' acknowledgements: reliable, a few kept (each supersedes the one before).
ACK_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=50,
                     durability=DurabilityPolicy.VOLATILE)
# Experiment announcements: latched too, a few kept.
SPEC_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=16,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Tracking metrics, one message per experiment: latched, a few kept.  The monitor publishes them
# once, at the experiment's end, and nothing makes its writer wait for a reader that is still being
# matched (a recorder or a client that joined with the experiment): volatile, such a reader could
# miss them; latched, they reach it once matched.
METRICS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=16,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Learned corrections: latched, the last few reach a loop node that starts later.
CORRECTION_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=8,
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


@dataclass(frozen=True)
class Param:
    """One node parameter, declared by name.

    Parameters
    ----------
    default : bool, int, float or str
        Also fixes the type.
    description : str
        With units.
    range : (low, high), optional
        For numbers, inclusive (rclpy enforces it; so does :class:`ParameterSet`).
    choices : tuple of str, optional
        The allowed values of a string.
    read_only : bool
        Takes effect only when the node starts: a later set is refused (never accepted and ignored).
    validator : callable, optional
        ``value -> error string or None``.
    """

    default: object
    description: str
    range: tuple = None
    choices: tuple = None
    read_only: bool = False
    validator: object = None

    def check(self, value):
        """An error string for ``value``, or None."""
        if isinstance(value, float) and not math.isfinite(value):
            return "must be finite, got %r" % value
        numeric = not isinstance(value, (bool, str))
        if self.range is not None and numeric and not self.range[0] <= value <= self.range[1]:
            return "must lie in [%s, %s], got %r" % (self.range[0], self.range[1], value)
        if self.choices is not None and value not in self.choices:
            return "must be one of %s, got %r" % (", ".join(self.choices), value)
        return self.validator(value) if self.validator is not None else None

    def descriptor(self):
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.choices is not None:
            d.additional_constraints = "one of: %s" % ", ".join(self.choices)
        if self.range is not None and isinstance(self.default, bool):
            pass
        elif self.range is not None and isinstance(self.default, int):
            d.integer_range = [IntegerRange(from_value=int(self.range[0]), to_value=int(self.range[1]), step=0)]
        elif self.range is not None and isinstance(self.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(self.range[0]),
                                                         to_value=float(self.range[1]), step=0.0)]
        return d


class ParameterSet:
    """Declares a node's parameters (name -> :class:`Param`) and validates every later set.

    Start-up values are checked at once (a bad one raises ValueError: the node exits with the
    reason); a later set that fails a check, or touches a read-only parameter, is refused with
    the reason.  ``validate(values)``, if given, checks the values a set would leave together
    (an error string refuses it); ``on_change(names)`` is called after an accepted set.
    ``values`` holds the current values.
    """

    def __init__(self, node, spec, on_change=None, validate=None):
        bad = [k for k, v in spec.items() if not isinstance(v, Param)]
        if bad:
            raise TypeError("parameters %s must be declared with Param" % ", ".join(bad))
        self.node = node
        self.spec = spec
        self.on_change = on_change
        self.validate = validate
        self.values = {}
        for name, prm in spec.items():
            p = node.declare_parameter(name, prm.default, prm.descriptor())
            self.values[name] = p.value
            err = prm.check(p.value)
            if err:
                raise ValueError("parameter %s: %s" % (name, err))
        err = validate(dict(self.values)) if validate else None
        if err:
            raise ValueError("parameters: %s" % err)
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params):
        for p in params:
            prm = self.spec.get(p.name)
            if prm is None:
                continue
            if prm.read_only:
                return SetParametersResult(successful=False, reason="%s is read-only: it takes effect only at "
                                                                    "start" % p.name)
            err = prm.check(p.value)
            if err:
                return SetParametersResult(successful=False, reason="%s %s" % (p.name, err))
        proposed = dict(self.values, **{p.name: p.value for p in params if p.name in self.spec})
        err = self.validate(proposed) if self.validate else None
        if err:
            return SetParametersResult(successful=False, reason=err)
        self.values = proposed
        if self.on_change:
            self.on_change([p.name for p in params if p.name in self.spec])
        return SetParametersResult(successful=True)

    def __getitem__(self, name):
        return self.values[name]


# the simulated stage of a node (loop, plant, target emulator): read at start
STAGE_PARAMS = {
    "stage_profile": Param("paper_stage", "simulated stage profile name or YAML path", read_only=True),
    "stage_seed": Param(-1, "sensor-noise seed of the stage (-1 = the profile's)", (-1, 2 ** 31 - 1), read_only=True),
}


# the model a node starts with (a later one arrives on /piezo/model)
MODEL_PARAMS = {
    "model_file": Param("", "model YAML used until a model arrives on /piezo/model ('' = the paper's stated model)",
                        read_only=True),
}


def model_from_params(params):
    """The model dict of a ParameterSet holding :data:`MODEL_PARAMS` (the paper's if none is named)."""
    from piezo_core.model_file import default_model_dict, load_model
    path = params["model_file"]
    return load_model(path) if path else default_model_dict()


def stage_from_params(params):
    """``piezo_core.stage.StageParams`` from a ParameterSet holding :data:`STAGE_PARAMS`."""
    from piezo_core.stage import load_stage_profile
    seed = params["stage_seed"]
    return load_stage_profile(params["stage_profile"], **({"seed": seed} if seed >= 0 else {}))


class Outbox:
    """Messages held until ``publisher`` has a matched subscriber (a message sent before would be lost
    to it), then published in order; :meth:`flush` again from a timer."""

    def __init__(self, publisher):
        self.publisher = publisher
        self._held = []

    def send(self, msg):
        self._held.append(msg)
        self.flush()

    def flush(self):
        if self._held and self.publisher.get_subscription_count() > 0:
            for m in self._held:
                self.publisher.publish(m)
            self._held = []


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


def block_acker(node, topic):
    """A :class:`piezo_ros.flow.Acker` publishing ``node``'s BlockAcks for the blocks of ``topic``
    on TOPIC_BLOCK_ACK (one publisher per node, whatever the topics)."""
    from piezo_msgs.msg import BlockAck
    from .flow import Acker
    pub = getattr(node, "_piezo_block_ack_pub", None)
    if pub is None:
        pub = node.create_publisher(BlockAck, TOPIC_BLOCK_ACK, ACK_QOS)
        node._piezo_block_ack_pub = pub        # kept on the node: it lives and dies with it
    name = node.get_name()

    def publish(experiment_id, seq):
        msg = BlockAck(consumer=name, topic=topic, experiment_id=experiment_id, seq=int(seq))
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
    return Acker(publish)
