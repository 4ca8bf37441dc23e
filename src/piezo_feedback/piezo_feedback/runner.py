"""The experiment runner: one experiment of the loop, request -> blocks -> records -> result (ROS-free).

:class:`LoopRunner` is what the loop node wraps (the control_toolbox ``Pid`` / ``PidROS`` split):
it holds the model, the guard settings, the servo switch and a latched fault, and runs one
experiment at a time on a :class:`Plant`::

    request (controller, reference)  --prepare-->  Experiment (spec, signal, controller, mode)
    feed-forward source  --blocks (r, u_ff)-->  plant  --records-->  TelemetrySink  --> io.block()
                                                                           |
                                                     ExperimentResult <----+  (metrics, flags, samples)

Two plants stand behind one interface (:meth:`Plant.run`):

* :class:`SimulatedPlant` -- the loop kernel on the in-process simulated stage, block by block,
  as fast as possible or paced by the wall clock (``RunOptions.realtime``);
* :class:`BridgePlant` -- a real-time target over the hardware bridge: it closes the loop,
  the plant streams reference and u_ff and relays the telemetry.

Feed-forward comes from a source with ``block(first, n, deadline) -> (r, u_ff, extra_flags)``:
:class:`InProcessFeedForward` (computed here) or :class:`BufferedFeedForward` (blocks received
from elsewhere, e.g. the feed-forward node; late ones are waited for in simulation, underruns in
real time).  Both give identical samples.

Every early end -- a sensor fault or a loop that diverges (the kernel's following-error check,
or the growth guard, :mod:`piezo_feedback.growth`, which watches the telemetry here: latched, servo
off until :meth:`LoopRunner.reset` and :meth:`LoopRunner.set_servo`), a cancel, a shutdown,
feed-forward that is late, wrong or gone -- ramps the output to the guard's safe voltage at its
bounded slew first; the blocks up to the end of the ramp are delivered.  Identification and
learning trials use the same runner (see ``piezo_ident.identify.SimulatedRunner``).
"""
import collections
import itertools
import json
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from piezo_core import flags as F
from piezo_core.learned import CorrectionStore, canonical_reference
from piezo_core.metrics import MetricsAccumulator
from piezo_core.stage import SimulatedStage, StageParams, noise_stream
from piezo_core.validation import PiezoValueError, require_finite
from piezo_feedforward.experiment import ExperimentFeedForward, reference_summary, signal_from_spec, warm_up

from .controller_config import controller_config
from .growth import GrowthGuard
from .guard import FAULT_GROWTH, FAULT_STOP, GuardParams
from .kernel import MODE_CLOSED, MODE_OPEN, ClosedLoop, LoopRecord
from .notch import notch_sos

__all__ = ["ExperimentRequest", "RunOptions", "Experiment", "ExperimentResult", "ExperimentIO", "Stop",
           "FeedForwardError", "InProcessFeedForward", "BufferedFeedForward", "TelemetrySink", "Plant",
           "PlantOutcome", "SimulatedPlant", "BridgePlant", "LoopRunner", "model_travel_um", "PROGRESS_EVERY_BLOCKS",
           "SATURATION_WARN", "TRAVEL_MARGIN"]

PROGRESS_EVERY_BLOCKS = 20          # progress is reported every this many blocks (and at the end)
SATURATION_WARN = 0.01              # a successful answer says so when more samples than this saturated
TRAVEL_MARGIN = 0.05                # the reachable travel is widened by this share of its span
RANGE_CHECK_BLOCK = 100000          # a reference's range is evaluated block by block (bounded memory)
RETURN_SAMPLES_MAX_S = 60.0         # the longest experiment whose samples a result may carry


def _requested_duration(reference_json, n_samples, fs):
    """The duration a request asks for, s, read before any sample is computed (inf if unreadable:
    the signal's own validation then says what is wrong)."""
    try:
        d = json.loads(reference_json)
    except (ValueError, TypeError):
        return 0.0
    if not isinstance(d, dict):
        return 0.0
    if d.get("kind") == "samples":
        return n_samples / fs
    try:
        return float(d.get("duration_s", 0.0))
    except (TypeError, ValueError):
        return 0.0


def _signal_range(sig):
    """(min, max) of a signal's samples, evaluated block by block."""
    lo, hi = np.inf, -np.inf
    for first in range(0, sig.n_samples, RANGE_CHECK_BLOCK):
        pos = sig.evaluate(first, min(RANGE_CHECK_BLOCK, sig.n_samples - first))[0]
        lo, hi = min(lo, float(pos.min())), max(hi, float(pos.max()))
    return lo, hi


def model_travel_um(model, margin=TRAVEL_MARGIN, sweep_samples=4000):
    """(low, high) positions, um, that ``model``'s command range reaches: its Bouc-Wen (Eq. 1) over
    a slow voltage sweep u_min -> u_max -> u_min -> u_max, times the linear model's DC gain, widened
    by ``margin`` of the span."""
    from .loop_analysis import hysteresis_sweep_um
    lin = model["linear"]
    _, w = hysteresis_sweep_um(model, sweep_samples)
    x = w * (lin["num"][-1] / lin["den"][-1])
    span = float(x.max() - x.min())
    return float(x.min()) - margin * span, float(x.max()) + margin * span


@dataclass(frozen=True)
class ExperimentRequest:
    """What a client asks for (the RunExperiment goal without ROS).

    Parameters
    ----------
    controller : str
        A name of ``piezo_core.controller_table.CONTROLLERS``.
    reference_json : str
        JSON signal spec (``piezo_core.signals.make_signal``), or ``{"kind": "samples"}`` with the
        reference (or, for ``open_loop``, the voltage) in ``samples``.
    samples : array_like
    settle_s : float
        Start of the metrics window, s.
    experiment_id, bag_path : str
        ``""``: an id is made up; no bag.
    correction_id : str
        A learned correction (``piezo_core.learned``) offered to the runner before
        (:meth:`LoopRunner.offer_correction`), added to the feed-forward; ``""``: none.
    return_samples : bool
        Keep the measured position for the result whatever the reference (learning trials); at
        most ``RETURN_SAMPLES_MAX_S`` long.
    ignore_model_check : bool
        Run even a controller the latest model check found unstable on this model
        (:meth:`LoopRunner.set_model_check`).
    """

    controller: str
    reference_json: str
    samples: object = ()
    settle_s: float = 0.0
    experiment_id: str = ""
    bag_path: str = ""
    correction_id: str = ""
    return_samples: bool = False
    ignore_model_check: bool = False


@dataclass(frozen=True)
class RunOptions:
    """How experiments run (the loop node's parameters).

    Parameters
    ----------
    block_size : int
        Samples per block (one telemetry message).
    max_experiment_s : float
        The longest experiment accepted, s (a longer one is refused before anything is computed).
    realtime : bool
        Simulation paced by the wall clock (a bridge target always is).
    feedforward_timeout_s : float
        Longest wait for a feed-forward block (simulation), longest run of underruns (real time), s.
    """

    block_size: int = 1000
    realtime: bool = False
    feedforward_timeout_s: float = 10.0
    max_experiment_s: float = 600.0

    def __post_init__(self):
        if not 1 <= int(self.block_size) <= 10 ** 7:
            raise PiezoValueError("block_size must be in [1, 1e7], got %r" % (self.block_size,))
        if not (require_finite("feedforward_timeout_s [s]", self.feedforward_timeout_s) > 0):
            raise PiezoValueError("feedforward_timeout_s must be > 0 s")
        if not (require_finite("max_experiment_s [s]", self.max_experiment_s) > 0):
            raise PiezoValueError("max_experiment_s must be > 0 s")


@dataclass
class Experiment:
    """A validated request: the spec every node sees, its signal and controller."""

    spec: dict
    signal: object
    config: object          # ControllerConfig
    model: dict
    correction: object = None   # piezo_core.learned.LearnedCorrection added to u_ff, or None

    @property
    def experiment_id(self):
        return self.spec["experiment_id"]

    @property
    def total(self):
        return self.spec["total_samples"]

    @property
    def block_size(self):
        return self.spec["block_size"]

    @property
    def sample_rate_hz(self):
        return 1.0 / self.spec["sample_period_s"]

    @property
    def mode(self):
        return MODE_CLOSED if self.config.feedback else MODE_OPEN

    @property
    def reference_kind(self):
        return str(json.loads(self.spec["reference_json"]).get("kind", ""))


@dataclass
class ExperimentResult:
    """How an experiment ended.

    ``status``: ``succeeded``; ``canceled`` (by the client); ``stopped`` (shutdown, feed-forward
    lost: ramped to safe); ``fault`` (a sensor or target fault: latched); ``refused`` (invalid, or
    not allowed now: nothing ran); ``failed`` (an error while running, e.g. a silent target).
    """

    status: str
    message: str
    experiment_id: str = ""
    controller: str = ""
    reference: str = ""
    frequencies_hz: list = field(default_factory=list)     # the reference's nominal frequencies
    amplitude_um: float = 0.0                               # and amplitude
    n_samples: int = 0
    samples_received: int = 0
    lost_blocks: int = 0
    flags_seen: int = 0
    metrics: object = None                  # piezo_core.metrics.TrackingMetrics (success only)
    position_um: np.ndarray = None          # the measured position, for ``samples`` references
    details: dict = field(default_factory=dict)

    @property
    def success(self):
        return self.status == "succeeded"


class ExperimentIO:
    """What the runner tells the world and asks it; the defaults do nothing (a plain script).

    The loop node overrides these to publish and to answer its action.
    """

    def announce(self, spec):
        """The experiment is about to start (its ExperimentSpec)."""

    def block(self, record, seq, final):
        """One block of telemetry (a :class:`LoopRecord`, every flag set), in order, seq from 0."""

    def progress(self, samples_done, samples_total, e_rms_so_far_um):
        """Every ``PROGRESS_EVERY_BLOCKS`` blocks and at the end."""

    def canceled(self):
        """True: the client asked to cancel."""
        return False

    def stopping(self):
        """Why the loop must stop now (a string, e.g. "loop shutting down"), or None."""
        return None

    def wait_ready(self):
        """Wait until the receivers of telemetry are there (raise TimeoutError if they do not come)."""


@dataclass(frozen=True)
class Stop:
    """Why an experiment ends early; ``canceled``: the client asked; ``fault``: the loop itself is
    the fault (the growth guard): latched as a guard's fault is."""

    reason: str
    canceled: bool = False
    fault: bool = False


def stop_check(io, growth=None):
    """A callable ``sample -> Stop or None`` from an :class:`ExperimentIO` and the experiment's
    :class:`GrowthGuard` (None: not watched)."""
    def check(sample):
        if growth is not None and growth.tripped:
            return Stop(growth.tripped, fault=True)
        if io.canceled():
            return Stop("canceled at sample %d" % sample, True)
        why = io.stopping()
        if why:
            text = why if isinstance(why, str) else "loop stopping"
            return Stop("%s: experiment stopped at sample %d" % (text, sample))
        return None
    return check


# ---- feed-forward sources -----------------------------------------------------------------------
class FeedForwardError(RuntimeError):
    """Feed-forward that is late, wrong or gone: the experiment stops (safely)."""


class InProcessFeedForward:
    """Reference and u_ff computed here, block by block (``piezo_feedforward.experiment``)."""

    def __init__(self, experiment):
        self._ff = ExperimentFeedForward(experiment.spec, experiment.model, experiment.correction)

    def block(self, first, n, deadline=None):
        r, uff = self._ff.block(first, n)
        return r, uff, 0


class BufferedFeedForward:
    """Feed-forward blocks received from elsewhere (the feed-forward node), buffered ahead.

    :meth:`put` (any thread) stores a block; :meth:`source` gives the source of one experiment.
    ``publisher_alive()`` says whether anyone still publishes blocks (a source gone for 0.5 s
    ends the experiment); ``stopping()`` (a reason, or None) interrupts a wait.
    ``announced(experiment_id)`` and ``taken(experiment_id, seq, last)`` tell the producers how far
    the loop is (flow control, ``piezo_ros.flow``): they run at most a window of blocks ahead.
    """

    GONE_AFTER_S = 0.5

    def __init__(self, publisher_alive=lambda: True, stopping=lambda: None, clock=time.monotonic,
                 taken=lambda experiment_id, seq, last: None, announced=lambda experiment_id: None):
        self.publisher_alive = publisher_alive
        self.stopping = stopping
        self.clock = clock
        self.taken, self.announced = taken, announced
        self._blocks = {}
        self._cv = threading.Condition()

    def put(self, experiment_id, first, reference_um, u_ff_v, model_version):
        with self._cv:
            self._blocks.setdefault(experiment_id, {})[int(first)] = (np.asarray(reference_um, dtype=float),
                                                                      np.asarray(u_ff_v, dtype=float),
                                                                      int(model_version))
            self._cv.notify_all()

    def discard(self, experiment_id):
        with self._cv:
            self._blocks.pop(experiment_id, None)

    def take(self, experiment_id, first, n, model_version, deadline):
        """(r, u_ff) of the block at ``first``, or None at ``deadline``; raises FeedForwardError."""
        lost = None
        with self._cv:
            while True:
                blk = self._blocks.get(experiment_id, {}).pop(first, None)
                if blk is not None:
                    r, uff, version = blk
                    if r.size != n:
                        raise FeedForwardError("feed-forward block at %d has %d samples, expected %d"
                                               % (first, r.size, n))
                    if version != model_version:
                        raise FeedForwardError("feed-forward block at %d comes from model v%d, the experiment runs "
                                               "model v%d" % (first, version, model_version))
                    return r, uff
                why = self.stopping()
                if why:
                    raise FeedForwardError("%s: experiment stopped at sample %d"
                                           % (why if isinstance(why, str) else "stopping", first))
                now = self.clock()
                if not self.publisher_alive():
                    lost = lost or now
                    if now - lost > self.GONE_AFTER_S:
                        raise FeedForwardError("feed-forward publisher gone (none for %.3g s) at sample %d"
                                               % (self.GONE_AFTER_S, first))
                else:
                    lost = None
                left = deadline - now
                if left <= 0:
                    return None
                self._cv.wait(min(left, 0.1))

    def source(self, experiment, options):
        self.announced(experiment.experiment_id)
        return _BufferedSource(self, experiment, options)


class _BufferedSource:
    def __init__(self, buffer, experiment, options):
        self.buffer, self.exp, self.options = buffer, experiment, options
        self.starved = None          # first sample of a run of underruns (real time)

    def block(self, first, n, deadline):
        exp, timeout = self.exp, self.options.feedforward_timeout_s
        got = self.buffer.take(exp.experiment_id, first, n, exp.spec["model_version"], deadline)
        # the loop is past this block (taken, or underrun in real time): the producers may go on
        self.buffer.taken(exp.experiment_id, first // exp.block_size, first + n >= exp.total)
        if got is not None:
            self.starved = None
            return got[0], got[1], 0
        if not self.options.realtime:
            raise FeedForwardError("no feed-forward block for samples %d.. within %.3g s" % (first, timeout))
        # an underrun: u_ff held at 0 V, flagged, never silently filled; the reference is known
        self.starved = first if self.starved is None else self.starved
        if (first + n - self.starved) * exp.spec["sample_period_s"] > timeout:     # not a hiccup: gone
            raise FeedForwardError("no feed-forward for %.3g s (samples %d..%d underran)"
                                   % (timeout, self.starved, first + n - 1))
        return exp.signal.evaluate(first, n)[0], np.zeros(n), F.FF_UNDERRUN


# ---- telemetry ---------------------------------------------------------------------------------
class TelemetrySink:
    """Collects a plant's records into blocks of ``block_size``, hands them to ``io`` in order, and
    keeps what the result needs in constant memory (the metrics accumulated, flags, counts), and
    the position of ``samples`` runs (identification's records, as long as the goal's samples);
    ``growth`` (a :class:`GrowthGuard`, or None) sees every error delivered."""

    def __init__(self, experiment, io, growth=None):
        self.exp, self.io, self.growth = experiment, io, growth
        total = experiment.total
        self.metrics = MetricsAccumulator(experiment.spec["settle_samples"])
        self.nonfinite_at = None   # the first sample whose error is not finite (no metrics from there on)
        keep = experiment.reference_kind == "samples" or experiment.spec.get("return_samples")
        self.position = np.empty(total) if keep else None
        self.flags_seen = 0
        self.done = 0              # samples delivered (a ramp may run past the end)
        self.seq = 0
        self._sum_sq = 0.0         # of the error delivered so far (progress)
        self.saturated = 0         # samples of the experiment whose command was clipped at the range
        self._pending = []
        c = experiment.correction
        if c is not None:
            c = c.applied(experiment.spec["reference_json"], experiment.spec["controller"],
                          experiment.spec["model_version"], total)
        self.applied = c           # the learned correction as this experiment applies it, or None
        self._clipped = c if c is not None and c.n_clipped else None   # flagged LEARNED_CLIPPED

    @property
    def samples_in_experiment(self):
        return min(self.done, self.exp.total)

    def add(self, record, extra_flags=0, final=False):
        """A record of any length (``extra_flags`` apply to all its samples); delivered at once if it
        fills a block or is ``final``."""
        if extra_flags:
            record.flags |= np.uint32(extra_flags)
        self._pending.append(record)
        if final or sum(len(r) for r in self._pending) >= self.exp.block_size:
            self._deliver(final)

    def finish(self):
        """Deliver what is left as the final block (after an error, whatever arrived)."""
        if self._pending:
            self._deliver(True)

    def _deliver(self, final):
        recs, self._pending = self._pending, []
        rec = recs[0] if len(recs) == 1 else LoopRecord.concatenate(recs)
        a, n, total = rec.first_sample, len(rec), self.exp.total
        m = max(0, min(n, total - a))
        e = rec.error_um[:m]
        if self.growth is not None:
            self.growth.add(a, e, rec.flags[:m])
        if self.nonfinite_at is None:
            bad = np.flatnonzero(~np.isfinite(e))
            if bad.size:                             # a sensor fault: the experiment ends without metrics
                self.nonfinite_at = a + int(bad[0])
                e = e[:bad[0]]
            self.metrics.add(a, e)
            self._sum_sq += float(np.dot(e, e))
        if self.position is not None:
            self.position[a:a + m] = rec.position_um[:m]
        if self._clipped is not None and m:
            rec.flags[:m] |= np.where(self._clipped.clipped_at(a, m), np.uint32(F.LEARNED_CLIPPED), np.uint32(0))
        if n:
            self.flags_seen |= int(np.bitwise_or.reduce(rec.flags))
            self.saturated += int(np.count_nonzero(rec.flags[:m] & F.SATURATED))
        self.io.block(rec, self.seq, final)
        self.done = a + n
        self.seq += 1
        if self.seq % PROGRESS_EVERY_BLOCKS == 1 or final or self.done >= total:
            k = self.samples_in_experiment
            self.io.progress(k, total, float(np.sqrt(self._sum_sq / k)) if k else 0.0)


# ---- plants ------------------------------------------------------------------------------------
@dataclass
class PlantOutcome:
    """What a plant says at the end of a run: a latched ``fault`` (sensor, target), a ``stop``
    (ramped to safe), or neither (complete); ``lost_blocks`` and ``details`` for the result."""

    fault: str = ""
    stop: Stop = None
    lost_blocks: int = 0
    details: dict = field(default_factory=dict)
    message: str = ""


class Plant:
    """Interface of what the loop drives: the simulated stage or a real-time target.

    ``stage`` is the :class:`StageParams` the plant is declared with (sample rate and amplifier
    input range; for a bridge, of the target's stage).
    """

    kind = "plant"
    stage = None

    def warm_up(self, model, guard):
        """Load compiled code now, so that the first experiment runs at full speed."""

    def configure(self, experiment):
        """Get ready for ``experiment`` before it is announced (a bridge downloads its controller)."""

    def safe_stop_text(self, guard, samples):
        """How the output reached its safe state after a fault or a stop (for the answer)."""
        raise NotImplementedError

    def run(self, experiment, source, sink, stop, guard, options):
        """Run ``experiment``; feed-forward from ``source``; records to ``sink``; ``stop(sample)``
        returns a :class:`Stop` to end early.  Returns a :class:`PlantOutcome`; raises
        TimeoutError / RuntimeError when the plant itself fails."""
        raise NotImplementedError

    def close(self):
        """Release what the plant holds (sockets)."""


class SimulatedPlant(Plant):
    """The loop kernel on an in-process simulated stage, fresh at rest for every experiment.

    An experiment with a learned correction draws its sensor noise from a stream of its own
    (:func:`piezo_core.stage.noise_stream`: the stage's seed offset by a hash of the correction's
    id): a learning trial never sees the noise of the trial its correction was learned from, as on a
    real sensor.  Everything else runs on the profile's stream, so the same experiment gives the same
    samples in every graph, and on the bridge's target emulator (:class:`BridgePlant` tells it the
    stream).
    """

    kind = "sim"

    def __init__(self, stage="paper_stage", clock=time.monotonic, sleep=time.sleep):
        self.stage = stage.params if isinstance(stage, SimulatedStage) else (
            stage if isinstance(stage, StageParams) else SimulatedStage(stage).params)
        self.clock, self.sleep = clock, sleep

    def safe_stop_text(self, guard, samples):
        return "output ramped to %g V at %g V/s (%d samples recorded)" % (
            guard.safe_voltage_v, guard.safe_slew_v_per_s, samples)

    def loop(self, config, guard, correction_id=""):
        stage = SimulatedStage(self.stage)
        stage.set_noise_stream(noise_stream(correction_id))
        return ClosedLoop.from_design(config.notches, config.pi, stage, guard)

    def warm_up(self, model, guard):
        r, uff = warm_up(model)
        loop = self.loop(controller_config(model, "composite"), guard)
        for mode in (MODE_CLOSED, MODE_OPEN):
            loop.run(r, uff, mode)

    def run(self, experiment, source, sink, stop, guard, options):
        loop = self.loop(experiment.config, guard, experiment.spec.get("correction_id", ""))
        total, bs, fs = experiment.total, experiment.block_size, experiment.sample_rate_hz
        realtime, timeout = options.realtime, options.feedforward_timeout_s
        t0 = self.clock()
        why = None           # a Stop: the output first ramps to the safe voltage
        first, r_hold, ramped = 0, 0.0, False
        while first < total or (loop.fault and not ramped):
            n = min(bs, total - first) if first < total else bs       # past the end only to finish a ramp
            why = why or stop(first)
            extra = 0
            if why is None:
                deadline = t0 + first / fs if realtime else self.clock() + timeout
                try:
                    r, uff, extra = source.block(first, n, deadline)
                except FeedForwardError as exc:                      # late, wrong or gone
                    why = Stop(str(exc))
            if why is not None:                          # from now on: ramp to the safe voltage, then hold
                loop.guard.trip(loop.sample_index, FAULT_GROWTH if why.fault else FAULT_STOP)
                r, uff = np.full(n, r_hold), np.zeros(n)
            rec = loop.run(r, uff, experiment.mode)
            r_hold = float(r[-1])
            if realtime and self.clock() - (t0 + (first + n) / fs) > bs / fs:
                extra |= F.OVERRUN                       # more than one block behind the wall clock
            # a fault or a stop ends the experiment once the output is at the safe voltage
            ramped = loop.fault != 0 and not (int(rec.flags[-1]) & F.SAFE_RAMP)
            first += n
            sink.add(rec, extra, final=ramped or first >= total)
            if ramped:
                break
            if realtime:
                lag = t0 + first / fs - self.clock()
                if lag > 0:
                    self.sleep(lag)
        fault = loop.guard.describe() if loop.fault and why is None else ""
        return PlantOutcome(fault=fault, stop=why)


class _StreamWindow:
    """Reference and feed-forward samples streamed to the target, kept until its telemetry of them
    is back (a bridge's lookahead: bounded)."""

    def __init__(self):
        self._pieces = collections.deque()      # (first, r, uff), contiguous, in order

    def put(self, first, r, uff):
        self._pieces.append((first, np.asarray(r, dtype=float), np.asarray(uff, dtype=float)))

    def take(self, first, n):
        """Samples first .. first + n - 1 (streamed before); everything before them is forgotten."""
        while self._pieces and self._pieces[0][0] + self._pieces[0][1].size <= first:
            self._pieces.popleft()
        rs, us = [], []
        for a, r, uff in self._pieces:
            if a >= first + n:
                break
            lo, hi = max(first - a, 0), min(first + n - a, r.size)
            rs.append(r[lo:hi])
            us.append(uff[lo:hi])
        r = np.concatenate(rs) if len(rs) != 1 else rs[0]
        if r.size != n:
            raise RuntimeError("bridge: telemetry for samples %d..%d that were not streamed" % (first, first + n - 1))
        return r, (np.concatenate(us) if len(us) != 1 else us[0])


class _Courier:
    """Hands records to a sink from a thread of its own, in order: the real-time client loop only
    queues them.  :meth:`close` waits until everything queued is delivered (and re-raises what the
    sink raised)."""

    def __init__(self, sink):
        import queue
        self.sink, self.q, self.error = sink, queue.SimpleQueue(), None
        self.thread = threading.Thread(target=self._deliver, name="bridge-courier", daemon=True)
        self.thread.start()

    def put(self, record, final):
        if self.error is not None:
            raise RuntimeError("bridge: delivering telemetry failed: %s" % self.error)
        self.q.put((record, final))

    def _deliver(self):
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.error is None:
                try:
                    self.sink.add(item[0], final=item[1])
                except Exception as exc:          # told to the client loop and at close
                    self.error = exc

    def close(self):
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            raise RuntimeError("bridge: delivering telemetry failed: %s" % self.error) from self.error


class BridgePlant(Plant):
    """A real-time target over the hardware bridge (``piezo_feedback.bridge.BridgeClient``): it
    closes the loop with the downloaded notch/PI and limits; this side streams and relays.

    ``stage`` declares the target's sample rate and amplifier input range.  The target keeps its
    own guard (never configured from here); a stop tells it servo off: it ramps to its safe
    voltage and ends the experiment.
    """

    kind = "bridge"

    def __init__(self, client, stage="paper_stage"):
        self.client = client
        self.stage = stage if isinstance(stage, StageParams) else SimulatedStage(stage).params

    def safe_stop_text(self, guard, samples):
        return "the target ramped its output to its own safe voltage (%d samples recorded)" % samples

    def configure(self, experiment):
        fs = experiment.sample_rate_hz
        self.client.configure(fs, notch_sos(experiment.config.notches, fs), experiment.config.pi.wire_config())

    def run(self, experiment, source, sink, stop, guard, options):
        total = experiment.total
        window = _StreamWindow()           # what was streamed and has not come back yet (the lookahead)
        why = []

        chunk = max(int(options.block_size), 1)
        ahead = []                         # the feed-forward, computed a block at a time, sent a frame at a time

        def stream(first, n):               # asked for in order
            a, r, uff = ahead[0] if ahead else (first, np.zeros(0), np.zeros(0))
            if first + n > a + r.size:      # the rest of the block, and the next one
                end = a + r.size
                r2, u2, _ = source.block(end, min(max(chunk, n), total - end), None)
                a, r, uff = first, np.concatenate([r[first - a:], r2]), np.concatenate([uff[first - a:], u2])
                ahead[:] = [(a, r, uff)]
            r, uff = r[first - a:first - a + n], uff[first - a:first - a + n]
            window.put(first, r, uff)
            return r, uff

        def should_stop():
            if not why:
                s = stop(sink.done)
                if s is not None:
                    why.append(s)
            return bool(why)

        courier = _Courier(sink)           # publishing never holds up the client's real-time loop

        def on_samples(first, u, y, f):
            r, uff = window.take(first, u.size)
            courier.put(LoopRecord(first, r, uff, u, y, None, f), first + u.size >= total)

        try:
            stats = self.client.run_stream(total, stream, experiment.mode, on_samples, should_stop=should_stop,
                                           noise_stream=noise_stream(experiment.spec.get("correction_id", "")))
        except RuntimeError:
            if not why:
                raise
            stats = None
        finally:
            courier.close()
            sink.finish()                  # what arrived is delivered (and recorded), whatever happened
        if stats is None:
            return PlantOutcome(stop=why[0])
        details = {"frames_received": stats.frames_received, "lost_frames": stats.lost_frames,
                   "late_samples": stats.late_samples, "dropped_frames": stats.dropped_frames,
                   "auth_rejected": stats.auth_rejected, "target_dropped": stats.target_dropped}
        msg = ("bridge: %d telemetry frames, %d lost, %d late samples, %d dropped here, %d dropped by the target"
               % (stats.frames_received, stats.lost_frames, stats.late_samples, stats.dropped_frames,
                  stats.target_dropped))
        return PlantOutcome(fault=stats.fault, lost_blocks=stats.lost_frames, details=details, message=msg)

    def close(self):
        self.client.close()


# ---- the runner ----------------------------------------------------------------------------------
class LoopRunner:
    """The loop without ROS: model, guard, servo, latched fault; one experiment at a time.

    Parameters
    ----------
    plant : Plant
    model : dict
        A validated model (``piezo_core.model_file``); its command range must lie inside the
        plant's amplifier input range.
    guard : GuardParams, optional
        Sensor guard and safe state (default :meth:`GuardParams.for_stage` of the plant's stage).
    """

    USED_IDS_KEPT = 100000     # a reused id among this many is refused (18 MB of 40-character ids, measured)

    def __init__(self, plant, model, guard=None):
        if not isinstance(plant, Plant):
            raise PiezoValueError("plant must be a Plant (SimulatedPlant, BridgePlant), got %r" % type(plant).__name__)
        self.plant = plant
        self.guard = guard if guard is not None else GuardParams.for_stage(plant.stage)
        self.model = self.check_model(model)
        self.servo_on = True
        self.fault_reason = ""               # latched: nothing runs until reset()
        self.busy = threading.Lock()         # held while an experiment runs
        self._pending = None                 # a model handed over by another thread
        self._pending_lock = threading.Lock()
        self._counter = itertools.count(1)
        self._used_ids = collections.OrderedDict()   # experiment ids run so far (the newest USED_IDS_KEPT)
        self.corrections = CorrectionStore()   # learned corrections experiments may name
        self.model_check = None              # the latest model check's verdict (set_model_check)

    @property
    def sample_rate_hz(self):
        return self.plant.stage.sample_rate_hz

    # ---- model and settings --------------------------------------------------------------------
    def check_model(self, model):
        """``model``, if it runs on this plant; else PiezoValueError saying why."""
        st = self.plant.stage
        if abs(st.sample_rate_hz - model["sample_rate_hz"]) > 1e-9:
            raise PiezoValueError("stage runs at %g Hz, model v%d at %g Hz"
                                  % (st.sample_rate_hz, model["model_version"], model["sample_rate_hz"]))
        lim, (lo, hi) = model["limits"], st.dac_range_v
        if lim["u_min_v"] < lo or lim["u_max_v"] > hi:
            raise PiezoValueError("model v%d commands [%g, %g] V, beyond the amplifier input range [%g, %g] V of "
                                  "stage %s" % (model["model_version"], lim["u_min_v"], lim["u_max_v"], lo, hi,
                                                st.name))
        return model

    def offer_model(self, model):
        """Hand over a new model from any thread: checked now, applied from the next experiment.
        Returns True if it differs from the model the next experiment runs (the one offered, else the
        one in use) and is not older than it (a lower ``model_version``: several latched publishers
        reach a late joiner in any order); raises PiezoValueError if it does not fit."""
        m = self.check_model(model)
        with self._pending_lock:
            nxt = self._pending if self._pending is not None else self.model
            if m == nxt or m["model_version"] < nxt["model_version"]:
                return False
            self._pending = m
        return True

    def _apply_pending_model(self):
        with self._pending_lock:
            if self._pending is not None:
                self.model, self._pending = self._pending, None

    def offer_correction(self, correction):
        """Make a learned correction available to experiments (by its id); returns the id."""
        return self.corrections.put(correction)

    def set_model_check(self, check):
        """The verdict of a model check (``piezo_ident.check.check_first_mode``'s dict with the
        ``model_version`` it checked; any thread): while that model runs, a controller whose loop it
        found beyond its tolerance is refused (unless the request ignores the check).  A new model
        ends the verdict."""
        self.model_check = check

    def refused_by_model_check(self):
        """The controllers the latest model check refuses on the model in use (sorted)."""
        return sorted(c for c in (self.model_check or {}).get("controllers", {}) if self.model_check_refusal(c))

    def next_model(self):
        """The model the next experiment runs: the one offered, else the one in use."""
        with self._pending_lock:
            return self._pending if self._pending is not None else self.model

    def model_check_refusal(self, controller):
        """Why ``controller`` is refused on the model the next experiment runs ("" if it is not)."""
        if self.model_unchecked():
            return ""
        chk = self.model_check
        c = chk["controllers"].get(controller)
        if c is None or c["within"]:
            return ""
        return ("the model check measured the first mode at %.2f Hz, %+.1f %% from model v%d's %.2f Hz, beyond what "
                "%s's loop tolerates (%s): identify again, or use a controller whose loop tolerates it"
                % (chk["f_measured_hz"], chk["shift_pct"], chk["model_version"], chk["f_model_hz"], controller,
                   c["tolerance"]))

    def model_unchecked(self):
        """The model the next experiment runs has no verdict of its own: neither its identification nor
        a model check has measured it against the stage."""
        chk = self.model_check
        return chk is None or chk["model_version"] != self.next_model()["model_version"]

    def unchecked_model_refusal(self, feedback):
        """Why a loop (``feedback``) is refused on the next experiment's model: the guard requires a
        model measured against the stage (``GuardParams.require_model_check``) and it is not ("" if it
        may run)."""
        if not (feedback and self.guard.require_model_check and self.model_unchecked()):
            return ""
        return ("model v%d has not been measured against the stage since it was applied, and this loop closes only "
                "on one that has (require_model_check): run the model check (Session.check_model, the ident node's "
                "CheckModel action, in open loop) or identify the stage again" % self.next_model()["model_version"])

    def set_guard(self, guard):
        """New guard settings (from the next experiment on)."""
        if not isinstance(guard, GuardParams):
            raise PiezoValueError("guard must be GuardParams")
        self.guard = guard

    def warm_up(self):
        self.plant.warm_up(self.model, self.guard)

    # ---- servo and fault ------------------------------------------------------------------------
    def set_servo(self, enable):
        """(success, message); on is refused while a fault is latched."""
        if enable and self.fault_reason:
            return False, "fault latched (%s): call reset first" % self.fault_reason
        self.servo_on = bool(enable)
        return True, "servo %s" % ("on (bumpless from the next experiment)" if self.servo_on else "off")

    def reset(self, clear_fault=True):
        """(success, message): clears a latched fault if ``clear_fault`` (the servo stays off);
        refused while running."""
        if self.busy.locked():
            return False, "an experiment is running: reset refused"
        if self.fault_reason and not clear_fault:
            return True, "loop reset: stage at rest, filters and integrator zero; fault still latched (%s)" % (
                self.fault_reason)
        cleared, self.fault_reason = self.fault_reason, ""
        return True, "loop reset: stage at rest, filters and integrator zero" + (
            "; fault cleared (%s); servo stays off until set_servo" % cleared if cleared else "")

    def latch_fault(self, reason):
        """Servo off and the fault latched: digital piezo controllers never switch back on by themselves."""
        self.fault_reason = reason
        self.servo_on = False

    # ---- experiments ------------------------------------------------------------------------------
    def prepare(self, request, options=RunOptions()):
        """The :class:`Experiment` of ``request``; raises PiezoValueError saying what is wrong."""
        fs = self.sample_rate_hz
        samples = np.asarray(request.samples, dtype=float).ravel()
        if not np.all(np.isfinite(samples)):
            raise PiezoValueError("goal samples hold non-finite values")
        spec = {"experiment_id": request.experiment_id or "exp-%d-%d" % (int(time.time()), next(self._counter)),
                "controller": request.controller, "reference_json": request.reference_json, "samples": samples,
                "sample_period_s": 1.0 / fs, "block_size": int(options.block_size), "bag_path": request.bag_path,
                "model_version": int(self.model["model_version"]), "correction_id": str(request.correction_id or "")}
        config = controller_config(self.model, request.controller)
        longest = float(options.max_experiment_s)
        duration = _requested_duration(request.reference_json, samples.size, fs)
        if duration > longest:
            raise PiezoValueError("the reference lasts %.4g s, longer than the longest experiment, %.4g s "
                                  "(parameter max_experiment_s)" % (duration, longest))
        sig = signal_from_spec(dict(spec))
        spec["total_samples"] = sig.n_samples
        if sig.n_samples > longest * fs:
            raise PiezoValueError("the reference has %d samples, more than the longest experiment, %.4g s at %g Hz "
                                  "(parameter max_experiment_s)" % (sig.n_samples, longest, fs))
        lo, hi = _signal_range(sig)
        if config.open_loop_voltage:           # the "reference" is the voltage itself
            u_lo, u_hi = config.pi.u_min_v, config.pi.u_max_v
            if lo < u_lo or hi > u_hi:
                raise PiezoValueError("the voltage record spans [%.4g, %.4g] V, beyond the command range [%.4g, "
                                      "%.4g] V" % (lo, hi, u_lo, u_hi))
        else:
            s_lo, s_hi = self.guard.soft_min_um, self.guard.soft_max_um
            if lo < s_lo or hi > s_hi:
                raise PiezoValueError("reference spans [%.4g, %.4g] um, beyond the position soft limits [%.4g, "
                                      "%.4g] um" % (lo, hi, s_lo, s_hi))
            r_lo, r_hi = self.reachable_um()
            if lo < r_lo or hi > r_hi:
                raise PiezoValueError("reference spans [%.4g, %.4g] um, beyond what the stage can reach with [%.4g, "
                                      "%.4g] V: [%.4g, %.4g] um (model v%d's travel, %g %% margin)"
                                      % (lo, hi, config.pi.u_min_v, config.pi.u_max_v, r_lo, r_hi,
                                         self.model["model_version"], 100 * TRAVEL_MARGIN))
        settle = float(request.settle_s)
        if not np.isfinite(settle) or settle < 0:
            raise PiezoValueError("settle_s must be finite and >= 0, got %r" % request.settle_s)
        spec["settle_samples"] = int(round(settle * fs))
        if spec["settle_samples"] >= sig.n_samples:
            raise PiezoValueError("settle_s %.3g s leaves no samples of a %.3g s experiment"
                                  % (settle, sig.n_samples / fs))
        if request.return_samples:
            if sig.n_samples > RETURN_SAMPLES_MAX_S * fs:
                raise PiezoValueError("return_samples: the reference lasts %.4g s, longer than the %.4g s a result may "
                                      "carry" % (sig.n_samples / fs, RETURN_SAMPLES_MAX_S))
            spec["return_samples"] = True
        correction = self.corrections.resolve(spec)
        if correction is not None:
            if not config.feedforward:
                raise PiezoValueError("controller %r has no feed-forward to add a learned correction to"
                                      % request.controller)
            spec["correction_v"], spec["correction_clipped"] = correction.samples, correction.clipped
            if correction.reference_json != canonical_reference(spec["reference_json"]):
                spec["correction_reference_json"] = correction.reference_json     # continued (a longer run)
        return Experiment(spec, sig, config, self.model, correction)

    def reachable_um(self):
        """Positions the model's command range can move the stage to, um, widened by TRAVEL_MARGIN of
        the span: the static Bouc-Wen loop (Eq. 1) swept over [u_min, u_max] times G's DC gain."""
        key = (self.model["model_version"], id(self.model))
        if getattr(self, "_travel_key", None) != key:
            self._travel_key, self._travel = key, model_travel_um(self.model)
        return self._travel

    def run(self, request, io=None, source=None, options=RunOptions()):
        """Run one experiment; returns an :class:`ExperimentResult` (never raises for a bad request
        or a failing plant: the result says why).

        ``source`` is a :class:`BufferedFeedForward` to take the feed-forward from, or None (computed
        in process).  While another experiment runs, the answer is ``refused``.
        """
        io = io or ExperimentIO()
        if not self.busy.acquire(blocking=False):
            return ExperimentResult("refused", "an experiment is running")
        try:
            self._apply_pending_model()
            try:
                exp = self.prepare(request, options)
                if self.fault_reason:
                    raise PiezoValueError("fault latched (%s): call reset, then set_servo" % self.fault_reason)
                if exp.config.feedback and not self.servo_on:
                    raise PiezoValueError("servo is off: controller %r needs feedback" % request.controller)
                why = self.model_check_refusal(request.controller) or self.unchecked_model_refusal(
                    exp.config.feedback)
                if why and not request.ignore_model_check:
                    raise PiezoValueError("%s (ignore_model_check runs it anyway)" % why)
                if source is not None and self.plant.kind == "bridge":
                    raise PiezoValueError("a bridge streams the feed-forward computed in process")
                if exp.experiment_id in self._used_ids:
                    raise PiezoValueError("experiment id %r was used before by this loop: an id names one "
                                          "experiment's telemetry, metrics and bag, so give each its own"
                                          % exp.experiment_id)
            except Exception as exc:            # whatever is behind it, the answer says what is wrong
                return ExperimentResult("refused", str(exc) or "%s (no message)" % type(exc).__name__,
                                        experiment_id=request.experiment_id, controller=request.controller)
            self._used_ids[exp.experiment_id] = True
            while len(self._used_ids) > self.USED_IDS_KEPT:
                self._used_ids.popitem(last=False)
            return self._run(exp, io, source, options)
        finally:
            self.busy.release()

    def _run(self, exp, io, source, options):
        kind, freqs, amplitude = reference_summary(exp.spec, exp.signal)
        base = dict(experiment_id=exp.experiment_id, controller=exp.config.name, reference=kind,
                    frequencies_hz=freqs, amplitude_um=amplitude, n_samples=exp.total)
        src = InProcessFeedForward(exp) if source is None else source.source(exp, options)
        guard = self.guard                        # the settings of this experiment, whatever changes meanwhile
        growth = GrowthGuard.for_experiment(exp.signal, exp.mode == MODE_CLOSED, guard.growth_factor,
                                            guard.growth_span_s)
        sink = TelemetrySink(exp, io, growth)
        try:
            io.wait_ready()
            self.plant.configure(exp)
            io.announce(exp.spec)
            out = self.plant.run(exp, src, sink, stop_check(io, growth), guard, options)
        except (TimeoutError, RuntimeError, ValueError) as exc:
            return ExperimentResult("failed", str(exc), samples_received=sink.samples_in_experiment,
                                    flags_seen=sink.flags_seen, **base)
        finally:
            if source is not None:
                source.discard(exp.experiment_id)
        common = dict(base, samples_received=sink.samples_in_experiment, flags_seen=sink.flags_seen,
                      lost_blocks=out.lost_blocks, details=out.details)
        how = self.plant.safe_stop_text(guard, sink.done)
        if not out.fault and growth is not None and growth.tripped:      # latched until reset, as a fault is
            if out.stop is None or not out.stop.fault:                   # it tripped in the last block
                how = "the experiment had ended (%d samples recorded)" % sink.done
            self.latch_fault(growth.tripped)
            return ExperimentResult("fault", "%s; servo off, %s" % (growth.tripped, how), **common)
        if out.fault:                                # latched until reset
            self.latch_fault(out.fault)
            return ExperimentResult("fault", "%s; servo off, %s" % (out.fault, how), **common)
        if out.stop is not None:
            return ExperimentResult("canceled" if out.stop.canceled else "stopped", "%s; %s" % (out.stop.reason, how),
                                    **common)
        if sink.nonfinite_at is not None:
            return ExperimentResult("failed", "the error is not finite from sample %d on: no metrics"
                                    % sink.nonfinite_at, **common)
        met = sink.metrics.result()
        text = "ok (%s)" % out.message if out.message else "ok"
        if sink.applied is not None and sink.applied.switch is not None:
            text += "; " + sink.applied.describe()           # a correction continued periodically
        share = sink.saturated / max(exp.total, 1)
        if share > SATURATION_WARN:
            text += "; but the command saturated in %.1f %% of the samples: the stage could not follow this " \
                    "reference" % (100 * share)
        return ExperimentResult("succeeded", text, metrics=met, position_um=sink.position, **common)
