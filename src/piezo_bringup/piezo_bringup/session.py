"""The Python entry point: a session with the node graph, used as a context manager.

::

    from piezo_bringup.session import Session
    from piezo_core.signals import Sine

    with Session("sim") as s:                      # starts the graph (or Session(attach=True))
        s.identify()                               # the paper's identification, through the loop
        r = s.run(Sine(40.0, 2.0, 6.0, duration_s=1.8, ramp_s=0.2, fade_s=0.1), "composite", settle_s=0.8)
        print(r.metrics.e_rms_um, r.position_um[:5])

A session starts the ``sim``, ``multi``, ``bridge`` or ``hardware`` graph with the project's launcher (its loop
node brought up *active* through the lifecycle services) -- or attaches to a running one -- and
talks to it only through its actions, services and topics: experiments with the project's
``Signal`` objects (or sample arrays), identification, models loaded, saved and applied.  Every
call shows its progress (``progress=False`` for none) and an experiment returns an
:class:`ExperimentData` with numpy arrays of every signal, its metrics and the bag path
(``keep_samples=False``: the metrics only, for scans of any length).  :meth:`Session.status` and
:meth:`Session.lifecycle` say how the graph is and move its loop node through its lifecycle
(``piezo_ctl``, :mod:`piezo_bringup.ctl`, does all of it from the shell).  What a
session started it stops -- on leaving the ``with`` block, on an exception and on Ctrl-C (a
running goal is canceled first: the loop ramps to its safe voltage).
"""
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from piezo_ros.common import ACTION_EXPERIMENT, ACTION_IDENTIFY, ACTION_LEARN, nodes_up

__all__ = ["Session", "ExperimentData", "SessionError"]

STATUS_SETTLE_S = 1.0    # Session.status: the nodes seen up unchanged this long (discovery settled)


class SessionError(RuntimeError):
    """An experiment or identification the graph refused or could not finish; says why.  ``status``:
    the loop's verdict on an experiment (``fault``: its guard latched a fault -- :meth:`Session.reset`
    -- ``refused``, ``failed``, ...; "" where it gave none); ``reason``: the loop's own message."""

    def __init__(self, message, status="", reason=""):
        super().__init__(message)
        self.status = status
        self.reason = reason


@dataclass
class ExperimentData:
    """One experiment as the graph ran it (arrays per sample; um, V)."""

    experiment_id: str
    controller: str
    success: bool
    message: str
    sample_rate_hz: float
    reference_um: np.ndarray
    u_ff_v: np.ndarray
    u_fb_v: np.ndarray
    u_v: np.ndarray
    position_um: np.ndarray
    error_um: np.ndarray
    flags: np.ndarray
    metrics: object = None               # piezo_core.metrics.TrackingMetrics (success only)
    flags_seen: int = 0
    bag_path: str = ""
    frequencies_hz: list = field(default_factory=list)
    amplitude_um: float = 0.0
    true_position_um: np.ndarray = None  # a simulated stage's true position (None from hardware): evaluation only
    n_samples: int = 0                   # of the experiment (the arrays are empty when run with keep_samples=False)

    @property
    def time_s(self):
        return np.arange(self.position_um.size) / self.sample_rate_hz


class _Collector:
    """Telemetry blocks of the experiments a session runs, kept until they are taken."""

    FIELDS = ("reference_um", "u_ff_v", "u_fb_v", "u_v", "position_um", "error", "true_position_um")

    def __init__(self, node):
        from piezo_msgs.msg import TelemetryBlock
        from piezo_ros.common import BLOCK_QOS, TOPIC_TELEMETRY
        self.node = node
        self.lock = threading.Condition()
        self.wanted = {}               # experiment_id -> list of blocks
        self.sub = node.create_subscription(TelemetryBlock, TOPIC_TELEMETRY, self._on_block, BLOCK_QOS)

    def expect(self, exp_id):
        with self.lock:
            self.wanted[exp_id] = []

    def _on_block(self, msg):
        from piezo_ros.common import as_numpy
        with self.lock:
            blocks = self.wanted.get(msg.experiment_id)
            if blocks is None:
                return
            blocks.append((int(msg.first_sample), msg.sample_period_s, msg.last,
                           [as_numpy(getattr(msg, f)).copy() for f in self.FIELDS],
                           as_numpy(msg.flags, np.uint32).copy()))
            self.lock.notify_all()

    def take(self, exp_id, timeout_s):
        """The arrays of an experiment once its last block is in (or what came within ``timeout_s``)."""
        end = time.monotonic() + timeout_s
        with self.lock:
            while not any(b[2] for b in self.wanted.get(exp_id, ())) and time.monotonic() < end:
                self.lock.wait(0.05)
            blocks = sorted(self.wanted.pop(exp_id, []), key=lambda b: b[0])
        if not blocks:
            return None
        cols = [np.concatenate([b[3][i] for b in blocks]) for i in range(len(self.FIELDS))]
        if cols[-1].size != cols[4].size:        # no truth (hardware), or not in every block
            cols[-1] = None
        return 1.0 / blocks[0][1], cols, np.concatenate([b[4] for b in blocks])

    def publishers(self):
        return self.sub.get_publisher_count()


class Session:
    """A session with the node graph; see the module docstring.

    Parameters
    ----------
    graph : {"sim", "multi", "bridge", "hardware"}
        The graph to start (``piezo_bringup.launcher.GRAPHS``): ``bridge`` closes the loop on the
        target emulator, ``hardware`` on your own target (``params={"loop_node": {"bridge_host": ...,
        "bridge_port": ..., "bridge_key_file": ...}}``); identification, the model check and learning
        run through either in real time; ``hardware`` closes loops only on a model measured against
        the stage (``require_model_check``).
    attach : bool
        Do not start anything: use the graph that is running (same ROS_DOMAIN_ID).
    params : dict, optional
        Parameter overrides, node -> {name: value}, for the nodes started.
    params_file : str, optional
        Parameter YAML of the nodes (default: piezo_bringup's graph.yaml).
    log_dir : str, optional
        Where the nodes' logs go (default: a fresh temporary folder).
    progress : bool or callable
        Show progress on stderr; or a callable that takes each progress line.
    namespace : str, optional
        The graph's namespace ("/x"): one graph per axis of a multi-axis stage, each with its own
        session (default: the root namespace).
    """

    def __init__(self, graph="sim", attach=False, params=None, params_file=None, log_dir=None, progress=True,
                 namespace=None):
        from piezo_ros.common import normalize_namespace
        from .launcher import GRAPHS
        if graph not in GRAPHS:
            raise ValueError("unknown graph %r (known: %s)" % (graph, ", ".join(GRAPHS)))
        self.namespace = normalize_namespace(namespace)
        self.graph, self.attach, self.params, self.params_file = graph, bool(attach), dict(params or {}), params_file
        self.log_dir = log_dir
        self.progress = progress
        self.launcher = None
        self._spun = None
        self._owns_rclpy = False
        self._count = 0
        self._callers = {}
        self._services = {}            # service clients by name (on the session's node)
        self.model = None              # the latest model on /piezo/model

    # ---- start and stop ---------------------------------------------------------------------------
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def start(self, timeout_s=60.0, telemetry=True):
        """Start the graph (unless attached) and the session's own node; returns self.  Waits until
        the loop node's telemetry reaches the session (what :meth:`run` needs); with ``telemetry``
        False only until the loop node is up, in whatever lifecycle state (enough for :meth:`status`,
        :meth:`lifecycle`, parameters and models: a loop node not configured publishes nothing)."""
        import tempfile
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        from piezo_ros.client import SpunNode
        from .launcher import GRAPHS, TELEMETRY_LISTENERS, Launcher
        try:
            if not rclpy.ok():
                # without rclpy's SIGINT handler: Ctrl-C is Python's KeyboardInterrupt, so the session
                # can still cancel the running goal (rclpy's handler would shut the context down first)
                rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
                self._owns_rclpy = True
            if not self.attach:
                log_dir = self.log_dir or tempfile.mkdtemp(prefix="piezo-session-")
                self.launcher = Launcher(self.params_file, log_dir, self.namespace)
                listeners = sum(n in GRAPHS[self.graph] for n in TELEMETRY_LISTENERS)
                over = {k: dict(v) for k, v in self.params.items()}
                # the loop waits for this session's telemetry subscription too
                over.setdefault("loop_node", {}).setdefault("min_telemetry_subscribers", listeners + 1)
                self._say("starting the %s graph%s (logs in %s)" % (
                    self.graph, "" if self.namespace == "/" else " in " + self.namespace, log_dir))
                self.launcher.start_graph(self.graph, over)
                self.launcher.wait_ready(timeout_s)
            self._spun = SpunNode("piezo_session", self.namespace)
            node = self._spun.node
            self._collector = _Collector(node)
            self._watch_model(node)
            end = time.monotonic() + timeout_s
            while (self._collector.publishers() < 1 if telemetry       # matched with the loop's telemetry
                   else "loop_node" not in nodes_up(node)):
                if time.monotonic() > end:
                    raise TimeoutError("no loop node %s in %s (is the graph running on ROS_DOMAIN_ID %s, in that "
                                       "namespace? launch_graph prints its domain; export ROS_DOMAIN_ID to it "
                                       "before attaching, since tools/with-env.sh gives each command a free one "
                                       "otherwise)" % ("publishes telemetry" if telemetry else "is up",
                                                       self.namespace, os.environ.get("ROS_DOMAIN_ID", "0")))
                time.sleep(0.02)
            # the nodes started (each seen up by the launcher); attached: those this node has discovered
            if self.launcher:
                self._say("graph ready: %s" % ", ".join(sorted(self.launcher.procs)))
            else:                       # what this node has discovered so far may be part of the graph only
                self._say("attached to the graph in %s" % self.namespace)
        except BaseException:
            self.close()
            raise
        return self

    def close(self):
        """Stop what the session started; returns the exit codes of the processes it started."""
        for c in self._callers.values():
            c.close()
        self._callers = {}
        self._services = {}            # destroyed with the session's node
        codes = {}
        if self.launcher is not None:
            codes = self.launcher.stop(check=False)
            self.launcher = None
            bad = {k: v for k, v in codes.items() if v != 0}
            if bad:
                self._say("WARNING: nodes exited uncleanly: %s" % bad)
        if self._spun is not None:
            self._spun.close()
            self._spun = None
        if self._owns_rclpy:
            import rclpy
            rclpy.try_shutdown()
            self._owns_rclpy = False
        return codes

    # ---- experiments ------------------------------------------------------------------------------
    def run(self, reference, controller="composite", settle_s=0.0, bag=None, experiment_id=None, timeout_s=600.0,
            quiet=False, correction_id="", ignore_model_check=False, keep_samples=True):
        """Run one experiment; returns :class:`ExperimentData` (raises SessionError if it fails).

        ``keep_samples`` False: the metrics only (the loop's), the arrays empty -- a scan of hours
        then costs this process no memory (the session holds every sample of an experiment it keeps;
        a bag records them all either way).

        ``reference``: a ``piezo_core.signals.Signal`` (the samples it describes), a JSON signal
        spec as a dict, or an array of samples (um; V for ``open_loop``).  ``bag``: a folder to
        record the experiment into (the recorder of the graph writes it; the call returns once it
        is closed).  ``quiet``: no progress lines for this call.  ``correction_id``: a learned
        correction (see :meth:`learn`) added to the feed-forward.  A controller whose loop the
        latest :meth:`check_model` of the graph's model found beyond its tolerance is refused by
        the loop (SessionError, status ``refused``) unless ``ignore_model_check``.
        """
        say = (lambda text: None) if quiet else self._say
        from piezo_msgs.action import RunExperiment
        from piezo_ros.common import to_array_d
        ref_json, samples = _reference(reference)
        exp_id = experiment_id or "session-%d-%d" % (os.getpid(), self._next())
        bag_path = os.path.abspath(bag) if bag else ""
        goal = RunExperiment.Goal(experiment_id=exp_id, controller=controller, reference_json=ref_json,
                                  samples=to_array_d(samples), settle_s=float(settle_s), bag_path=bag_path,
                                  correction_id=correction_id, ignore_model_check=bool(ignore_model_check))
        if keep_samples:
            self._collector.expect(exp_id)
        res = self._call(RunExperiment, ACTION_EXPERIMENT, goal, timeout_s,
                         self._experiment_progress(exp_id, say))
        got = self._collector.take(exp_id, 30.0 if res.success else 2.0) if keep_samples else None
        if not res.success:
            raise SessionError("experiment %s (%s) %s: %s" % (exp_id, controller, res.status or "failed", res.message),
                               res.status, res.message)
        if keep_samples:
            if got is None:
                raise SessionError("experiment %s: no telemetry reached this session" % exp_id)
            fs, (r, uff, ufb, u, y, e, x), flags = got
            if y.size != res.n_samples:
                raise SessionError("experiment %s: %d of %d samples of telemetry arrived"
                                   % (exp_id, y.size, res.n_samples))
        else:
            fs = float(self.model["sample_rate_hz"]) if self.model else 20000.0
            r = uff = ufb = u = y = e = np.zeros(0)
            x, flags = None, np.zeros(0, dtype=np.uint32)
        from piezo_core.metrics import TrackingMetrics
        m = res.metrics
        met = TrackingMetrics(m.e_pv_um, m.e_rms_um, m.e_max_abs_um, int(m.first_sample), int(m.n_samples))
        say("%s %-16s e_pv %.4f um  e_rms %.4f um (%d samples)" % (exp_id, controller, met.e_pv_um, met.e_rms_um,
                                                                   int(res.n_samples)))
        if bag_path:
            self._wait_bag(bag_path)
            say("recorded: %s" % bag_path)
        return ExperimentData(exp_id, controller, True, res.message, fs, r, uff, ufb, u, y, e, flags, met,
                              int(res.flags_seen), bag_path, list(m.frequencies_hz), float(m.amplitude_um), x,
                              int(res.n_samples))

    def reset(self, servo_on=True, timeout_s=30.0):
        """Reset the loop (``/piezo/reset``: a latched fault cleared) and, with ``servo_on``, switch its
        servo back on (``/piezo/set_servo``, bumpless) -- what a lab does once it has understood a
        fault (the loop never does it by itself).  Returns the loop's answers; raises SessionError
        if it refuses (an experiment running, the node not active)."""
        from piezo_msgs.srv import ResetLoop, SetServo
        from piezo_ros.common import SERVICE_RESET, SERVICE_SERVO
        res = self._service(ResetLoop, SERVICE_RESET, ResetLoop.Request(clear_fault=True), timeout_s)
        text = [res.message]
        if res.success and servo_on:
            res = self._service(SetServo, SERVICE_SERVO, SetServo.Request(enable=True), timeout_s)
            text.append(res.message)
        if not res.success:
            raise SessionError("loop reset refused: %s" % res.message)
        self._say("; ".join(text))
        return "; ".join(text)

    def set_servo(self, enable, timeout_s=30.0):
        """Switch the loop's servo on (bumpless, refused while a fault is latched) or off; returns the
        loop's answer, raises SessionError if refused."""
        from piezo_msgs.srv import SetServo
        from piezo_ros.common import SERVICE_SERVO
        res = self._service(SetServo, SERVICE_SERVO, SetServo.Request(enable=bool(enable)), timeout_s)
        if not res.success:
            raise SessionError("servo %s refused: %s" % ("on" if enable else "off", res.message))
        return res.message

    # ---- the graph's state (what ros2 node list, ros2 lifecycle and the diagnostics show) ------------
    def status(self, timeout_s=5.0):
        """What the graph says of itself: a dict of its ``namespace``, the ``nodes`` up in it, the
        ``model_version`` it runs (None before a model has reached the session), the loop node's
        lifecycle ``loop_state``, and ``diagnostics``: the latest /diagnostics status of each of the
        namespace's publishers (the loop's ``piezo/loop``: state, latched fault, model check; the
        monitor's ``piezo/telemetry`` and ``piezo/graph``), each a dict of ``name``, ``level`` ("OK",
        "WARN", "ERROR", "STALE"), ``message`` and ``values``; waits up to ``timeout_s`` for the loop's
        and, when a monitor is up, the monitor's (each publishes once per ``diagnostics_period_s``),
        and until the nodes seen up have not changed for ``STATUS_SETTLE_S`` (a session that has just
        joined discovers the graph over a second or so)."""
        from diagnostic_msgs.msg import DiagnosticArray
        from piezo_ros.common import TOPIC_DIAGNOSTICS, diagnostic_name
        from piezo_ros.lifecycle import LifecycleClient
        node = self._spun.node
        levels = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
        prefix = diagnostic_name(node, "piezo/")
        seen, lock = {}, threading.Lock()

        def on_diag(msg):
            with lock:
                for st in msg.status:
                    if st.name.startswith(prefix) and "/" not in st.name[len(prefix):]:
                        level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)  # a byte
                        seen[st.name] = {"name": st.name, "level": levels.get(level, str(level)),
                                         "message": st.message, "values": {kv.key: kv.value for kv in st.values}}
        sub = node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, on_diag, 50)
        try:
            from piezo_ros.client import DeferredInterrupt
            start = time.monotonic()
            end, settled, before = start + timeout_s, start, None
            with DeferredInterrupt() as interrupt:
                while time.monotonic() < end:
                    interrupt.check()
                    up = nodes_up(node)
                    if up != before:              # a fresh node discovers the graph over a second or so
                        before, settled = up, time.monotonic()
                    wanted = ({prefix + "loop"} if "loop_node" in up else set()) | (
                        {prefix + "telemetry", prefix + "graph"} if "monitor_node" in up else set())
                    with lock:
                        if wanted and wanted <= set(seen) and time.monotonic() - settled >= STATUS_SETTLE_S:
                            break
                    time.sleep(0.05)
            up = sorted(nodes_up(node) - {node.get_name()})     # not the session's own
            state = None
            if "loop_node" in up:
                with LifecycleClient(node, "loop_node", spin=False) as lc:
                    state = lc.state(max(end - time.monotonic(), 2.0))
        finally:
            node.destroy_subscription(sub)
        with lock:
            diags = [seen[k] for k in sorted(seen)]
        # the loop's own word on the model its next experiment runs, else the newest on piezo/model
        version = next((d["values"].get("model_version") for d in diags if d["name"] == prefix + "loop"), None)
        if version is None or not version.isdigit():
            version = None if self.model is None else self.model["model_version"]
        return {"namespace": self.namespace, "nodes": up, "loop_state": state,
                "model_version": None if version is None else int(version), "diagnostics": diags}

    def lifecycle(self, transition=None, node="loop_node", timeout_s=30.0):
        """The lifecycle state of the graph's managed ``node`` after ``transition`` ("configure",
        "activate", "deactivate", "cleanup", "shutdown"; None: only its state), as ``ros2 lifecycle
        get`` / ``set`` do.  Raises SessionError if the node refuses it (its log says why: a bridge
        with no key, an experiment running, ...)."""
        from piezo_ros.lifecycle import LifecycleClient
        with LifecycleClient(self._spun.node, node, spin=False) as lc:
            try:
                if transition is not None:
                    lc.change(transition, timeout_s)
                return lc.state(timeout_s)
            except RuntimeError as exc:
                raise SessionError(str(exc), status="refused") from None
            except TimeoutError as exc:
                raise SessionError(str(exc)) from None

    # ---- node parameters (what ros2 param get / set do) --------------------------------------------
    def get_parameters(self, node, *names, timeout_s=10.0):
        """Values of ``names`` of the graph's ``node`` (e.g. ``"loop_node"``), as a dict; raises
        SessionError naming the ones the node does not have."""
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters, ListParameters
        from rclpy.parameter import parameter_value_to_python
        if not names:
            raise ValueError("name at least one parameter")
        res = self._service(GetParameters, "%s/get_parameters" % node, GetParameters.Request(names=list(names)),
                            timeout_s)
        if len(res.values) != len(names):        # rclpy answers nothing at all if one is not declared
            known = set(self._service(ListParameters, "%s/list_parameters" % node, ListParameters.Request(),
                                      timeout_s).result.names)
            unknown = [n for n in names if n not in known] or list(names)
        else:
            unknown = [n for n, v in zip(names, res.values) if v.type == ParameterType.PARAMETER_NOT_SET]
        if unknown:
            raise SessionError("%s has no parameter %s" % (node, ", ".join(unknown)), status="refused")
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def set_parameters(self, node, timeout_s=10.0, **values):
        """Set parameters of the graph's ``node`` as ``ros2 param set`` does (e.g.
        ``set_parameters("loop_node", growth_factor=3.0)``: guard settings apply from the next
        experiment); an int given for a float parameter is taken as a float.  Returns the values now
        set; raises SessionError with the node's reasons if it refuses any (a read-only one, out of
        its range, a guard setting that does not hold; each parameter is set on its own, as ros2
        param set does, so the ones accepted stay)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        if not values:
            raise ValueError("give at least one parameter")
        current = self.get_parameters(node, *values, timeout_s=timeout_s)
        msgs = []
        for name, v in values.items():
            if isinstance(current[name], float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            msgs.append(Parameter(name, value=v).to_parameter_msg())
        res = self._service(SetParameters, "%s/set_parameters" % node, SetParameters.Request(parameters=msgs),
                            timeout_s)
        refused = ["%s: %s" % (n, r.reason or "refused") for n, r in zip(values, res.results) if not r.successful]
        if refused:
            raise SessionError("%s refused %s" % (node, "; ".join(refused)), status="refused",
                               reason="; ".join(refused))
        return self.get_parameters(node, *values, timeout_s=timeout_s)

    def identify(self, model_path=None, timeout_s=900.0, **settings):
        """The identification through the loop (Identify action of the ident node); returns the
        model dict, which the graph applies from its next experiment on.  ``settings``: fields of
        the Identify goal (``iterations``, ``swarm_size``, ``seed``, ...)."""
        from piezo_core.model_file import load_model
        from piezo_msgs.action import Identify
        goal = Identify.Goal(model_path=os.path.abspath(model_path) if model_path else "", **settings)
        last = [-1.0]

        def fb(msg):
            f = msg.feedback
            if f.progress - last[0] >= 0.1 or f.progress >= 1.0:
                last[0] = f.progress
                self._say("identification: %-20s %3.0f %%" % (f.stage, 100 * f.progress))
        res = self._call(Identify, ACTION_IDENTIFY, goal, timeout_s, fb)
        if not res.success:
            raise SessionError("identification failed: %s" % res.message)
        model = load_model(res.model_path)
        self._say("identified model v%d -> %s" % (model["model_version"], res.model_path))
        self._wait_model(model["model_version"])
        return model

    def check_model(self, timeout_s=600.0, **settings):
        """Has the stage's first mode moved since the model the graph runs was identified?  The
        ident node's CheckModel action: one open-loop noise experiment through the loop node (safe
        whatever the loop would do), fitted as identification fits.  Returns
        :func:`piezo_ident.check.check_first_mode`'s dict plus ``model_version`` (shift in %, which
        controllers' loops still tolerate it, warnings, each also printed).  From then on, the loop
        refuses on that model the controllers whose loop does not (until another model is applied;
        ``ignore_model_check`` of :meth:`run` and :meth:`learn` overrides); a loop node with
        ``require_model_check`` closes loops on a model only once it has such a verdict (from this
        check, or from the model's identification through the graph: ``basis``).  ``settings``: fields
        of the goal (``noise_duration_s``, default 4 s; ``seed``; ``nperseg``)."""
        from piezo_msgs.action import CheckModel
        from piezo_ros.common import ACTION_CHECK_MODEL
        from piezo_ros.conversions import msg_to_check

        known = ("noise_duration_s", "seed", "nperseg")
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError("check_model: unknown setting(s) %s (known: %s)" % (", ".join(unknown), ", ".join(known)))

        def fb(msg):
            self._say("model check: %s" % msg.feedback.stage)
        res = self._call(CheckModel, ACTION_CHECK_MODEL, CheckModel.Goal(**settings), timeout_s, fb)
        if not res.success:
            raise SessionError("model check failed: %s" % res.message)
        chk = msg_to_check(res.check)
        self._say("model check of model v%d: first mode %.2f Hz, model %.2f Hz (%+.2f %%)"
                  % (chk["model_version"], chk["f_measured_hz"], chk["f_model_hz"], chk["shift_pct"]))
        for w in chk["warnings"]:
            self._say("model check: " + w)
        return chk

    def learn(self, reference, controller="composite", trials=0, settle_s=0.0, bag_prefix=None, correction_path="",
              gain=0.0, q_cutoff_hz=0.0, timeout_s=1800.0, quiet=False, ignore_model_check=False):
        """Iterative learning for ``reference`` (a Signal or a spec dict) through the learning node
        (LearnReference action): trial 0 with ``controller`` alone, then ``trials`` learning trials
        (0: the node's default), each a recorded experiment when ``bag_prefix`` is given
        (``<bag_prefix>_trial<k>``).  Returns the action's result (per-trial e_rms and, for a periodic
        reference, floor -- the error that does not repeat, below which no learning goes; the best
        correction's id and file, the learning bandwidth and convergence margin, and for a periodic
        reference the harmonics where the trials measured the loop with measured / model P_S;
        ``at_floor`` says why learning ended before its last trial at its floor, the node's
        ``stop_at_floor``); the best correction is published, so later experiments can name it
        (:meth:`run` ``correction_id``).  The loop refuses the trials of a controller the latest
        model check found beyond its loop's tolerance (learning fails), unless ``ignore_model_check``."""
        from piezo_msgs.action import LearnReference
        say = (lambda text: None) if quiet else self._say
        ref_json, samples = _reference(reference)
        if samples.size:
            raise ValueError("learning needs a reference given by its spec (a Signal or a dict), not samples")
        goal = LearnReference.Goal(reference_json=ref_json, controller=controller, trials=int(trials),
                                   settle_s=float(settle_s),
                                   bag_prefix=os.path.abspath(bag_prefix) if bag_prefix else "",
                                   correction_path=os.path.abspath(correction_path) if correction_path else "",
                                   gain=float(gain), q_cutoff_hz=float(q_cutoff_hz),
                                   ignore_model_check=bool(ignore_model_check))

        def fb(msg):
            f = msg.feedback
            say("learning trial %2d: e_rms %.4f um (%.3f %% of the range)%s, best trial %d%s"
                % (f.trial, f.e_rms_um, f.e_rms_pct, ", %.2f x its floor, repeatable %.4f um (%.2f x its noise)"
                   % (f.e_rms_um / f.floor_um, f.repeatable_um, f.repeatable_um / f.repeatable_noise_um)
                   if f.floor_um > 0 and f.repeatable_noise_um > 0 else "", f.best_trial,
                   ", %d samples clipped" % f.n_clipped if f.n_clipped else ""))
        res = self._call(LearnReference, ACTION_LEARN, goal, timeout_s, fb)
        if not res.success:
            raise SessionError("learning failed: %s" % res.message)
        for w in res.warnings:
            self._say("learning: warning: %s" % w)
        if res.at_floor:
            say("learning ended %s" % res.at_floor)
        if bag_prefix:
            for k in res.trial:
                self._wait_bag("%s_trial%02d" % (os.path.abspath(bag_prefix), k))
        return res

    # ---- models -----------------------------------------------------------------------------------
    @staticmethod
    def load_model(path):
        """A model YAML (validated)."""
        from piezo_core.model_file import load_model
        return load_model(path)

    @staticmethod
    def save_model(model, path):
        from piezo_core.model_file import save_model
        save_model(model, path)
        return path

    def apply_model(self, model, timeout_s=10.0, renumber=False):
        """Publish ``model`` on /piezo/model (latched): the loop and feed-forward nodes apply it from
        their next experiment on.  Its ``model_version`` must exceed the one in use; ``renumber``:
        raise it to the next version if it does not (a saved model applied to a new graph).
        Returns the model as applied.  Nothing has measured it against the stage yet: a loop node with
        ``require_model_check`` runs it open loop only until :meth:`check_model` has."""
        from piezo_core.model_file import validate_model
        from piezo_ros.conversions import model_to_msg
        m = validate_model(model)
        if self.model is None:        # a session that has just joined: the graph's latched model comes first
            self._wait_model(0, min(timeout_s, 5.0))
        if renumber and self.model is not None and m["model_version"] <= self.model["model_version"]:
            m = dict(m, model_version=self.model["model_version"] + 1)
        if self.model is not None and m["model_version"] <= self.model["model_version"]:
            raise ValueError("model_version %d does not exceed the graph's model v%d"
                             % (m["model_version"], self.model["model_version"]))
        from rclpy.duration import Duration
        self._model_pub.publish(model_to_msg(m, self._spun.node.get_clock().now().to_msg()))
        # received by every matched node (the loop, the feed-forward node) before the next goal
        if not self._model_pub.wait_for_all_acked(Duration(seconds=timeout_s)):
            raise SessionError("model v%d not acknowledged by the graph within %.0f s"
                               % (m["model_version"], timeout_s))
        self._wait_model(m["model_version"], timeout_s)
        return m

    # ---- internals --------------------------------------------------------------------------------
    def _watch_model(self, node):
        from piezo_msgs.msg import PiezoModel
        from piezo_ros.common import LATCHED_QOS, TOPIC_MODEL
        from piezo_ros.conversions import msg_to_model

        def on_model(msg):
            try:
                m = msg_to_model(msg)
            except ValueError:
                return
            if self.model is None or m["model_version"] >= self.model["model_version"]:
                self.model = m
        self._model_sub = node.create_subscription(PiezoModel, TOPIC_MODEL, on_model, LATCHED_QOS)
        self._model_pub = node.create_publisher(PiezoModel, TOPIC_MODEL, LATCHED_QOS)

    def _wait_model(self, version, timeout_s=10.0):
        from piezo_ros.client import DeferredInterrupt
        end = time.monotonic() + timeout_s
        with DeferredInterrupt() as interrupt:            # as in _call: a Ctrl-C is raised here, never lost
            while (self.model is None or self.model["model_version"] < version) and time.monotonic() < end:
                interrupt.check()
                time.sleep(0.02)

    def _call(self, action_type, name, goal, timeout_s, feedback):
        from piezo_ros.client import ActionCaller, DeferredInterrupt
        caller = self._callers.get(name)
        if caller is None:
            caller = self._callers[name] = ActionCaller(action_type, name, "piezo_session", self.namespace)
        try:
            with DeferredInterrupt() as interrupt:      # Ctrl-C raised in the wait loop, never lost
                return caller.call(goal, timeout_s, feedback, check=interrupt.check)
        except KeyboardInterrupt:
            self._say("interrupted: canceling the running goal")
            caller.cancel()
            raise

    def _service(self, srv_type, name, request, timeout_s):
        from piezo_ros.client import DeferredInterrupt, call_service
        if name not in self._services:
            self._services[name] = self._spun.node.create_client(srv_type, name)
        with DeferredInterrupt():                   # a Ctrl-C during the call is raised after its answer
            try:
                return call_service(self._services[name], request, timeout_s)
            except TimeoutError as exc:
                raise SessionError("%s: %s" % (name, exc)) from None

    def _experiment_progress(self, exp_id, say):
        last = [-1.0]

        def fb(msg):
            f = msg.feedback
            frac = f.samples_done / max(f.samples_total, 1)
            if frac - last[0] >= 0.25 or frac >= 1.0:
                last[0] = frac
                say("%s: %3.0f %%  e_rms so far %.4f um" % (exp_id, 100 * frac, f.e_rms_so_far_um))
        return fb

    def _wait_bag(self, path, timeout_s=30.0):
        """Until the recorder has closed the experiment's bag (its metadata.yaml is written)."""
        from piezo_ros.client import DeferredInterrupt
        end = time.monotonic() + timeout_s
        with DeferredInterrupt() as interrupt:
            while not os.path.exists(os.path.join(path, "metadata.yaml")):
                interrupt.check()
                if time.monotonic() > end:
                    raise SessionError("bag %s not closed by the recorder within %.0f s (is a recorder_node "
                                       "running?)" % (path, timeout_s))
                time.sleep(0.05)

    def _next(self):
        self._count += 1
        return self._count

    def _say(self, text):
        if callable(self.progress):
            self.progress(text)
        elif self.progress:
            print("session: %s" % text, file=sys.stderr, flush=True)


def _reference(reference):
    """(reference_json, samples) of a Signal, a spec dict or an array of samples."""
    from piezo_core.signals import Recorded, Signal
    if isinstance(reference, Recorded):
        return json.dumps({"kind": "samples"}), np.asarray(reference.samples, dtype=float)
    if isinstance(reference, Signal):
        return json.dumps(reference.describe()), np.zeros(0)
    if isinstance(reference, dict):
        return json.dumps(reference), np.zeros(0)
    arr = np.asarray(reference, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError("reference must be a Signal, a signal spec dict or a 1-D array of samples")
    return json.dumps({"kind": "samples"}), arr
