"""The growth guard (piezo_feedback.growth): against a whole-record reference and a closed form, never
on stationary errors or transients, where it applies; in the runner on a loop that diverges slowly
(a stale model), in process and over the bridge to a live target."""
import json
import math
import threading
import time

import numpy as np
import pytest

from piezo_core import flags
from piezo_core.model_file import default_model_dict
from piezo_core.stage import load_stage_profile, write_derived_profile
from piezo_feedback.growth import FLOOR_FACTOR, FLOOR_UM, LEVELS, RISES, SCALE, WINDOWS, GrowthGuard
from piezo_feedback.guard import FAULT_STOP, GuardParams
from piezo_feedback.runner import ExperimentIO, ExperimentRequest, LoopRunner, RunOptions, SimulatedPlant
from piezo_core.validation import PiezoValueError

FS = 20000.0
W = 1000                                       # a 0.5 s span: windows of 50 ms


def _reference_trip(e, lag, window, factor, levels=LEVELS):
    """(sample, growth, rises, span_s) where the rule first holds on the whole record, written out
    plainly (per span, SCALE times the one below: a loop over its windows of d = e_k - e_(k-lag)),
    the earliest of the spans (the shortest on a tie), or None."""
    d = e[lag:] - e[:-lag]
    first = None
    for level in range(levels):
        w = window * SCALE ** level
        q = []
        for j in range(d.size // w):
            seg = d[j * w:(j + 1) * w]
            q.append(max(math.sqrt(sum(x * x for x in seg) / w), FLOOR_UM))
            if j < WINDOWS:
                continue
            last = q[j - WINDOWS:j + 1]
            rises = sum(1 for a, b in zip(last, last[1:]) if b > a)
            if rises >= RISES and q[j] / q[j - WINDOWS] >= factor and q[j] >= FLOOR_FACTOR * min(q):
                hit = (lag + (j + 1) * w - 1, q[j] / q[j - WINDOWS], rises, WINDOWS * w / FS)
                if first is None or hit[0] < first[0]:
                    first = hit
                break
    return first


def _feed(guard, e, sizes, flags_=None):
    f = np.zeros(e.size, dtype=np.uint32) if flags_ is None else flags_
    a = 0
    for n in sizes:
        guard.add(a, e[a:a + n], f[a:a + n])
        a += n
        if a >= e.size:
            break
    return guard


def _diverging(n, t0_s, rate_per_s, rng, f_hz=94.0, noise=0.011, tracking=0.5, f_ref=40.0):
    """Noise, a periodic tracking error of ``tracking`` um at the reference's harmonics, and from
    t0 an oscillation at f_hz growing at ``rate_per_s`` out of the noise."""
    t = np.arange(n) / FS
    e = noise * rng.standard_normal(n) + tracking * np.sin(2 * np.pi * f_ref * t) \
        + 0.3 * tracking * np.sin(2 * np.pi * 3 * f_ref * t + 0.4)
    grow = np.where(t >= t0_s, 0.005 * np.exp(rate_per_s * (t - t0_s)), 0.0)
    return e + grow * np.sin(2 * np.pi * f_hz * t)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_block_by_block_the_guard_trips_where_a_whole_record_reference_does(seed):
    """Whatever the block sizes (random, seeded), the trip sample and the numbers of its message are
    those of the plain whole-record rule; a growth too slow for the factor over 0.5 s trips over the
    next span, 2 s, where the reference says."""
    rng = np.random.default_rng(seed)
    e = _diverging(60000, 0.4 + 0.2 * seed, 1.6 + 0.2 * seed, rng)
    want = _reference_trip(e, 500, W, 2.0)
    assert want is not None
    for trial in range(3):
        sizes = rng.integers(1, 3000, size=200)
        g = _feed(GrowthGuard(500, W, 2.0, FS), e, sizes)
        assert g.trip_sample == want[0], (trial, g.trip_sample, want)
        assert "grew x%.1f over the last 0.5 s (rising in %d of 10 windows)" % (want[1], want[2]) in g.tripped
        assert "strongest near 9" in g.tripped                    # the 94 Hz oscillation, to the 5 Hz bin
        assert want[3] == 0.5
    slow = _diverging(120000, 0.5, 0.8, rng)                      # x1.5 per 0.5 s: below a factor of 2
    assert _reference_trip(slow, 500, W, 2.0, levels=1) is None   # over 0.5 s it is not caught
    want = _reference_trip(slow, 500, W, 2.0)
    assert want is not None and want[3] == 2.0                    # over 2 s (x5) it is
    g = _feed(GrowthGuard(500, W, 2.0, FS), slow, rng.integers(1, 3000, size=200))
    assert g.trip_sample == want[0], (g.trip_sample, want)
    assert "grew x%.1f over the last 2 s (rising in %d of 10 windows)" % (want[1], want[2]) in g.tripped
    g = _feed(GrowthGuard(500, W, 1.4, FS), slow, [1000] * 120)
    assert g.tripped and g.trip_sample == _reference_trip(slow, 500, W, 1.4)[0]


def test_an_exponential_oscillation_trips_at_the_window_a_closed_form_gives():
    """Noise-free e = a exp(lambda t) sin(2 pi f t) with whole cycles per window: the windows' rms of
    d grows by exp(lambda W / fs) exactly, so it trips at the first window j >= 10 with
    exp(lambda j W / fs) >= 4 (the floor is window 0) -- the growth over 10 windows being above 2."""
    lam = 3.0                                                      # 1/s: x4.48 per 0.5 s
    t = np.arange(80000) / FS
    e = np.exp(lam * t) * np.sin(2 * np.pi * 100.0 * t)            # 5 cycles per 50 ms window; d above 1 nm
    g = _feed(GrowthGuard(200, W, 2.0, FS), e, [777] * 200)        # lag: a 100 Hz period
    j = max(WINDOWS, math.ceil(math.log(FLOOR_FACTOR) / (lam * W / FS) - 1e-12))
    assert g.trip_sample == 200 + (j + 1) * W - 1
    assert "grew x%.1f" % math.exp(lam * WINDOWS * W / FS) in g.tripped
    assert "rising in 10 of 10 windows" in g.tripped and "strongest near 100 Hz" in g.tripped


def test_stationary_errors_of_any_size_transients_and_drift_never_trip():
    """A large periodic error (3 um at 150 Hz, lag 400), a fade-in, a step that rings down, a slow
    creep drift, a noiseless stage: twenty seconds each, no trip."""
    rng = np.random.default_rng(7)
    n = 400000
    t = np.arange(n) / FS
    noise = 0.011 * rng.standard_normal(n)
    fade = np.clip((t - 0.2) / 0.1, 0, 1)
    cases = {
        "large periodic": (400, noise + 3.0 * fade * np.sin(2 * np.pi * 150 * t) + 0.8 * np.sin(2 * np.pi * 450 * t)),
        "ringing step": (W, noise + np.where(t > 1.0, np.exp(-(t - 1.0) / 0.05) * np.sin(2 * np.pi * 90 * (t - 1.0)),
                                             0.0)),
        "creep": (500, noise + 0.2 * np.log1p(t / 0.1) + 0.5 * np.sin(2 * np.pi * 40 * t)),
        "noiseless": (500, 1e-4 * np.sin(2 * np.pi * 40 * t)),
    }
    for name, (lag, e) in cases.items():
        g = _feed(GrowthGuard(lag, W, 2.0, FS), e, [1000] * 400)
        assert not g.tripped and g.watching, name
        assert _reference_trip(e, lag, W, 2.0) is None, name


def test_servo_off_or_a_non_finite_error_ends_the_watch():
    rng = np.random.default_rng(4)
    e = _diverging(60000, 0.3, 3.0, rng)
    f = np.zeros(e.size, dtype=np.uint32)
    f[10000:] = flags.SERVO_OFF
    g = _feed(GrowthGuard(500, W, 2.0, FS), e, [1000] * 60, f)
    assert not g.tripped and not g.watching
    bad = e.copy()
    bad[12345] = math.nan
    g = _feed(GrowthGuard(500, W, 2.0, FS), bad, [1000] * 60)
    assert not g.tripped and not g.watching
    assert _feed(GrowthGuard(500, W, 2.0, FS), e, [1000] * 60).tripped


def test_where_the_guard_applies_and_its_settings_are_checked():
    from piezo_core.signals import make_signal

    def sig(**kw):
        return make_signal(dict(kw, sample_rate_hz=FS, duration_s=2.0))
    sine150 = sig(kind="sine", frequency_hz=150.0, amplitude=1.0)
    g = GrowthGuard.for_experiment(sine150, True, 2.0, 0.5)
    assert (g.lag, g.window, g.factor) == (400, 1000, 2.0)                 # 3 periods: a whole number of samples
    assert GrowthGuard.for_experiment(sig(kind="step", amplitude=1.0), True, 2.0, 0.5).lag == 1000
    assert GrowthGuard.for_experiment(sig(kind="multisine", frequencies_hz=[10.0, 20.0, 30.0],
                                          amplitudes=[0.1, 0.1, 0.1]), True, 2.0, 0.2).lag == 2000
    assert GrowthGuard.for_experiment(sine150, False, 2.0, 0.5) is None     # open loop
    assert GrowthGuard.for_experiment(sine150, True, 0.0, 0.5) is None      # off
    assert GrowthGuard.for_experiment(sig(kind="chirp", f0_hz=1.0, f1_hz=200.0, amplitude=1.0), True, 2.0,
                                      0.5) is None                          # grows by design
    assert GrowthGuard.for_experiment(sig(kind="sine", frequency_hz=1.0, amplitude=1.0), True, 2.0,
                                      0.5) is None                          # a period longer than a quarter
    assert GuardParams(growth_factor=0.0).growth_factor == 0.0
    for lag, window, factor in ((0, W, 2.0), (500, 0, 2.0), (500, W, 1.0), (500, W, math.nan)):
        with pytest.raises(PiezoValueError, match="growth guard needs"):
            GrowthGuard(lag, window, factor, FS)
    for bad, words in ((dict(growth_factor=1.0), "growth_factor must be > 1"),
                       (dict(growth_factor=math.nan), "growth_factor"),
                       (dict(growth_span_s=0.0), "growth_span"), (dict(growth_span_s=1e-4), "ten samples")):
        with pytest.raises(PiezoValueError, match=words):
            GuardParams(**bad)


# ---- in the runner: the paper's model on the payload stage with 8 g mounted: composite's loop, which
# holds to 7 g, diverges slowly (at 91 Hz, the moved first mode) ----
SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 1.8, "ramp_s": 0.2,
        "fade_s": 0.1}


class _Blocks(ExperimentIO):
    def __init__(self):
        self.recs = []

    def block(self, rec, seq, final):
        self.recs.append(rec)

    def cat(self, name):
        return np.concatenate([getattr(r, name) for r in self.recs])


def _payload(tmp_path_factory, grams):
    return write_derived_profile("payload", str(tmp_path_factory.mktemp("p") / ("payload_%gg.yaml" % grams)),
                                 "payload_%gg" % grams, {"payload": {"payload_kg": grams / 1000.0}})


@pytest.fixture(scope="module")
def stale(tmp_path_factory):
    return _payload(tmp_path_factory, 8)


def test_a_loop_that_diverges_slowly_is_tripped_while_its_error_is_small_and_latched(stale, tmp_path_factory):
    """composite's loop on the stale model grows; without the growth guard a 1.8 s run "succeeds"
    at 0.1-1 um, and only a run three times as long ends at the following-error limit (the loop is
    unstable: no false alarm).  The growth guard trips it within the first run, ramps the output to
    the safe voltage (flags GROWING_ERROR | SERVO_OFF from the next block on), latches the fault.
    With 7 g, within the loop's tolerance, the same run goes through."""
    st = load_stage_profile(stale)
    model = default_model_dict()
    req = ExperimentRequest("composite", json.dumps(SINE), settle_s=0.8)
    off = LoopRunner(SimulatedPlant(st), model, GuardParams.for_stage(st, growth_factor=0.0))
    quiet = off.run(req)
    assert quiet.success and 0.1 < quiet.metrics.e_rms_um < 1.0, (quiet.message, quiet.metrics)   # unnoticed
    long = off.run(ExperimentRequest("composite", json.dumps(dict(SINE, duration_s=6.0)), settle_s=0.8))
    assert long.status == "fault" and long.message.startswith("following error at sample"), long.message
    runner = LoopRunner(SimulatedPlant(st), model)
    io = _Blocks()
    res = runner.run(req, io, options=RunOptions(block_size=1000))
    assert res.status == "fault" and res.message.startswith("growing error at sample "), res.message
    assert "strongest near 9" in res.message and "servo off, output ramped to 0 V" in res.message   # 91 Hz
    k = int(res.message.split()[4].rstrip(":"))
    assert 0.3 * FS < k < 1.5 * FS
    e, f = io.cat("error_um"), io.cat("flags")
    assert float(np.sqrt(np.mean(e[k - 1000:k] ** 2))) < 0.2              # 30 times below the limit
    first_off = int(np.flatnonzero(f & flags.SERVO_OFF)[0])
    assert k < first_off <= k + 1000                                    # from the next block on
    assert np.all(f[first_off:] & (flags.GROWING_ERROR | flags.SERVO_OFF) == flags.GROWING_ERROR | flags.SERVO_OFF)
    assert not np.any(f[:first_off] & (flags.GROWING_ERROR | flags.SERVO_OFF))
    u = io.cat("u_v")
    assert u[-1] == 0.0 and np.all(np.abs(np.diff(u[first_off:])) <= 2000.0 / FS + 1e-12)
    again = runner.run(ExperimentRequest("composite", json.dumps(SINE), settle_s=0.8))
    assert again.status == "refused" and "fault latched (growing error at sample %d" % k in again.message
    assert "fault cleared (growing error" in runner.reset()[1]
    assert runner.set_servo(True)[0] and runner.run(ExperimentRequest("feedforward", json.dumps(SINE))).success
    st7 = load_stage_profile(_payload(tmp_path_factory, 7))
    assert LoopRunner(SimulatedPlant(st7), model).run(req).success


def test_a_loop_that_diverges_more_slowly_is_caught_over_a_longer_span(tmp_path_factory):
    """With 7.6 g composite's loop grows too slowly for the factor over 0.5 s: the next span, 2 s,
    trips it 2-3 s into a 6 s run, still below 0.2 um rms; with 7 g (its tolerance) 6 s run through."""
    model = default_model_dict()
    req = ExperimentRequest("composite", json.dumps(dict(SINE, duration_s=6.0)), settle_s=0.8)
    st = load_stage_profile(_payload(tmp_path_factory, 7.6))
    res = LoopRunner(SimulatedPlant(st), model).run(req)
    assert res.status == "fault" and res.message.startswith("growing error at sample"), res.message
    assert "over the last 2 s" in res.message
    k = int(res.message.split("sample ")[1].split(":")[0])
    assert 2.0 * FS < k < 3.0 * FS
    assert float(res.message.split("um rms")[0].rsplit("to ", 1)[1]) < 0.2
    st7 = load_stage_profile(_payload(tmp_path_factory, 7))
    assert LoopRunner(SimulatedPlant(st7), model).run(req).success


def test_a_saturated_loop_is_not_judged():
    """A window whose command clipped in more than 1 % of its samples belongs to a loop bounded by its
    actuator: no span holding one is judged (a stage driven beyond what it can follow wanders, it does
    not grow out of the noise); the same record unflagged trips, and so it does with 1 % flagged."""
    rng = np.random.default_rng(5)
    e = _diverging(60000, 0.3, 3.0, rng)
    want = _reference_trip(e, 500, W, 2.0)
    f = np.zeros(e.size, dtype=np.uint32)
    f[::50] = flags.SATURATED                                      # 2 % of every window
    assert not _feed(GrowthGuard(500, W, 2.0, FS), e, [1000] * 60, f).tripped
    f[:] = 0
    f[::100] = flags.SLEW_LIMITED                                  # 1 %: not more than the share
    assert _feed(GrowthGuard(500, W, 2.0, FS), e, [1000] * 60, f).trip_sample == want[0]


def test_the_growth_guard_stops_a_live_bridge_target(stale):
    """The same loop closed by the target emulator over the bridge (UDP on loopback, authenticated):
    the guard here watches its telemetry and tells it servo off; the target ramps to its safe
    voltage and the answer is a latched fault."""
    from conftest import BRIDGE_TEST_KEY
    from piezo_feedback.bridge import BridgeClient
    from piezo_feedback.runner import BridgePlant
    from piezo_plant_sim.target import TargetEmulator
    target = TargetEmulator(stale, port=0, key=BRIDGE_TEST_KEY)
    stop = threading.Event()
    th = threading.Thread(target=target.serve, args=(stop,), daemon=True)
    th.start()
    runner = LoopRunner(BridgePlant(BridgeClient(port=target.address[1], key=BRIDGE_TEST_KEY),
                                    load_stage_profile(stale)), default_model_dict())
    io = _Blocks()
    safe = load_stage_profile(stale).dac_range_v[0]
    try:
        res = runner.run(ExperimentRequest("composite", json.dumps(SINE), settle_s=0.8), io)
        deadline = time.monotonic() + 10.0
        while (target.running or target.u_last != safe) and time.monotonic() < deadline:
            time.sleep(0.01)
        ended = (target.running, target.u_last, target.loop.fault)
    finally:
        stop.set()
        th.join(2)
        runner.plant.close()
        target.close()
    assert res.status == "fault" and res.message.startswith("growing error at sample "), res.message
    assert "the target ramped its output to its own safe voltage" in res.message
    assert ended == (False, safe, FAULT_STOP), ended                   # told servo off: ramped, ended
    k = int(res.message.split()[4].rstrip(":"))
    f = io.cat("flags")
    assert f.size > k and not np.any(f & (flags.SERVO_OFF | flags.SENSOR_FAULT | flags.GROWING_ERROR))
    assert runner.fault_reason.startswith("growing error") and not runner.servo_on


def test_growth_found_in_the_last_block_is_still_a_latched_fault(stale):
    """One block of the whole experiment: the guard sees it only as it is delivered, after the last
    sample ran; the answer is still a fault, latched, and says the experiment had ended."""
    st = load_stage_profile(stale)
    runner = LoopRunner(SimulatedPlant(st), default_model_dict())
    res = runner.run(ExperimentRequest("composite", json.dumps(SINE), settle_s=0.8),
                     options=RunOptions(block_size=36000))
    assert res.status == "fault" and res.message.startswith("growing error at sample "), res.message
    assert res.message.endswith("servo off, the experiment had ended (36000 samples recorded)"), res.message
    assert runner.fault_reason.startswith("growing error") and not runner.servo_on
