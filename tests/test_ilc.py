"""Iterative learning control: the update against a slow reference, convergence check, clipping,
divergence detection, the correction file, and learning on stages the model does not describe."""
import json
import math

import numpy as np
import pytest
import scipy.signal

from piezo_core import flags as F
from piezo_core.learned import CorrectionStore, LearnedCorrection, load_correction
from piezo_core.model_file import default_model_dict
from piezo_core.stage import load_stage_profile
from piezo_feedback.ilc import (IlcSettings, IterativeLearning, LearningFilter, LoopTrialRunner, band_reach,
                                clip_learned_command)
from piezo_feedback.loop_analysis import hysteresis_gain_um_per_v
from piezo_feedback.notch import notch_sos
from piezo_feedback.runner import ExperimentIO, ExperimentRequest, LoopRunner, SimulatedPlant

FS = 20000.0
SINE = json.dumps({"kind": "sine", "frequency_hz": 40, "amplitude": 2, "offset": 6, "duration_s": 0.5,
                   "ramp_s": 0.1, "fade_s": 0.05})


def _model():
    m = default_model_dict()
    m["model_version"] = 1
    return m


def _slow_process_sensitivity(model, f, plant=False):
    """P / (1 + P C) from scipy's freqz of each part (not the module's formula); with ``plant``, also P."""
    fs = model["sample_rate_hz"]
    w = 2 * math.pi * f / fs
    bz, az, _ = scipy.signal.cont2discrete((model["linear"]["num"], model["linear"]["den"]), 1 / fs, method="zoh")
    _, G = scipy.signal.freqz(np.squeeze(bz), az, worN=w)
    P = hysteresis_gain_um_per_v(model) * G * np.exp(-1j * w * model["loop_delay_samples"])
    kp, ki = model["pi"]["kp"], model["pi"]["ki"]
    with np.errstate(divide="ignore", invalid="ignore"):
        _, C = scipy.signal.freqz([kp, ki / fs - kp], [1.0, -1.0], worN=w)
        _, N = scipy.signal.sosfreqz(notch_sos(model["notches"], fs), worN=w)
        PS = P / (1 + P * C * N)
    PS[f == 0] = 0.0
    return (PS, P) if plant else PS


@pytest.mark.parametrize("g_dc, basis", [(1.0, "auto"), (0.8, "peak"), (0.8, "plant")])
def test_learning_update_matches_a_slow_reference_implementation(g_dc, basis):
    """P = k_h G z^-d: the hysteresis' gain once, G's own DC gain once (0.8 as identified on the
    play-hysteresis stages; the learning filter once took it twice); the regularisation on either
    basis (auto: composite's loop holds its low frequencies itself, peak)."""
    model = _model()
    model["linear"]["num"] = [g_dc * x for x in model["linear"]["num"]]
    n, pad = 700, 300
    s = IlcSettings(pad_samples=pad, q_cutoff_hz=300.0, gain=0.8, regularization=0.05, q_order=8,
                    regularization_basis=basis)
    filt = LearningFilter(model, "composite", n, s)
    M = filt.m
    assert M >= n + pad
    rng = np.random.default_rng(7)
    u = rng.normal(0, 0.1, n)
    e = rng.normal(0, 0.02, n)
    f = np.arange(M // 2 + 1) * FS / M
    PS, P = _slow_process_sensitivity(model, f, plant=True)
    if basis == "plant":
        beta = 0.05 * np.abs(P)                         # relative to the plant: |L P_S| = 0.8 |S|^2 / (|S|^2 + 0.05^2)
        S2 = np.abs(PS[1:] / P[1:]) ** 2
        assert np.allclose(np.abs(filt.L * filt._PS)[1:], 0.8 * S2 / (S2 + 0.05 ** 2), rtol=1e-9, atol=1e-12)
        assert filt.L[0] == 0.0
    else:
        beta = 0.05 * np.max(np.abs(PS))
    L = 0.8 * np.conj(PS) / (np.abs(PS) ** 2 + beta ** 2)
    assert filt.beta == pytest.approx(beta if np.isscalar(beta) else beta[0], rel=1e-9)
    assert filt.report.regularization_basis == ("peak" if basis == "auto" else basis)
    Q = 1 / (1 + (f / 300.0) ** 16)
    ratio = 1.0 + 0.5 * np.exp(1j * f / 97.0)          # measured / model P_S, as the harmonic estimate gives
    L_corr = L / ratio
    # explicit DFT sums of the zero-padded records, then the explicit inverse real DFT
    k = np.arange(M // 2 + 1)[:, None]
    idx = np.arange(n)[None, :]
    kernel = np.exp(-2j * math.pi * k * idx / M)
    Y = Q * (kernel @ u + L * (kernel @ e))
    out = np.empty(n)
    for j in range(n):
        acc = Y[0].real + (Y[M // 2].real * (-1) ** j if M % 2 == 0 else 0.0)
        top = M // 2 if M % 2 == 0 else M // 2 + 1
        ph = np.exp(2j * math.pi * np.arange(1, top) * j / M)
        acc += 2 * np.sum((Y[1:top] * ph).real)
        out[j] = acc / M
    got = filt.apply(u, e)
    assert np.max(np.abs(got - out)) <= 1e-12 * max(1.0, np.max(np.abs(out)))
    Y = Q * (kernel @ u + L_corr * (kernel @ e))               # the same with L divided by a ratio
    out2 = np.array([(Y[0].real + (Y[M // 2].real * (-1) ** j if M % 2 == 0 else 0.0)
                      + 2 * np.sum((Y[1:(M // 2 if M % 2 == 0 else M // 2 + 1)]
                                    * np.exp(2j * math.pi * np.arange(1, M // 2 if M % 2 == 0 else M // 2 + 1)
                                             * j / M)).real)) / M for j in range(n)])
    got2 = filt.apply(u, e, ratio)
    assert np.max(np.abs(got2 - out2)) <= 1e-12 * max(1.0, np.max(np.abs(out2)))


def test_convergence_check_on_a_measured_response_and_wrong_models():
    model = _model()
    # a "measured" response: the model's own G with its delay and the ZOH half sample, as
    # identification stores it (here computed, to know the answer)
    f = np.linspace(1, 900, 400)
    num, den = model["linear"]["num"], model["linear"]["den"]
    H = np.polyval(num, 2j * np.pi * f) / np.polyval(den, 2j * np.pi * f) * np.exp(-2j * np.pi * f * 2.5 / FS)
    model["frf"] = {"f_hz": f.tolist(), "re": H.real.tolist(), "im": H.imag.tolist(), "coherence": [1.0] * f.size}
    good = LearningFilter(model, "composite", 4000).report
    assert good.basis == "measured" and good.monotonic and good.margin >= 0.2
    assert 50 < good.q_cutoff_hz <= band_reach(0.05, 8) * 900.0 * (1 + 1e-9)
    # a model whose delay is wrong by 10 samples: learning at the same bandwidth would diverge
    wrong = dict(model, loop_delay_samples=12)
    r = LearningFilter(wrong, "composite", 4000, IlcSettings(q_cutoff_hz=good.q_cutoff_hz)).report
    assert not r.monotonic and r.worst_measured > 1.0
    # the automatic choice backs off to a bandwidth where the wrong delay does not matter
    auto = LearningFilter(wrong, "composite", 4000).report
    assert auto.q_cutoff_hz < good.q_cutoff_hz / 2 or not auto.monotonic
    # the wrong sign of the gain is never monotonic
    flipped = LearningFilter(model, "composite", 4000, IlcSettings(gain=-1.0)).report
    assert not flipped.monotonic
    with pytest.raises(ValueError, match="ILC refused"):
        IterativeLearning(model, "composite", SINE, settings=IlcSettings(gain=-1.0)).run(None)


def test_clip_learned_command_range_and_slew():
    rng = np.random.default_rng(3)
    uff = 5 + 4 * np.sin(np.linspace(0, 20, 3000))
    corr = rng.normal(0, 2.0, 3000)
    out, mask = clip_learned_command(uff, corr, 0.5, 9.5, 0.3)
    total = uff + out
    assert np.all(total >= 0.5 - 1e-12) and np.all(total <= 9.5 + 1e-12)
    assert np.all(np.abs(np.diff(total)) <= 0.3 + 1e-12)
    untouched = ~mask
    assert np.allclose(out[untouched], corr[untouched], rtol=0, atol=1e-12) and mask.any()
    # the slow way: sample by sample
    prev = None
    for i in range(3000):
        want = min(max(uff[i] + corr[i], 0.5), 9.5)
        if prev is not None:
            want = min(max(want, prev - 0.3), prev + 0.3)
        assert total[i] == pytest.approx(want, abs=1e-12)
        prev = total[i]


def test_correction_file_roundtrip_refusals_and_store(tmp_path):
    c = LearnedCorrection(SINE, "composite", 3, FS, np.linspace(0, 1, 100), np.arange(100) % 7 == 0, trial=4,
                          e_rms_um=0.012, info={"q_cutoff_hz": 200.0})
    p = c.save(str(tmp_path / "c.npz"))
    back = load_correction(p)
    assert back.correction_id == c.correction_id and np.array_equal(back.samples, c.samples)
    assert back.n_clipped == c.n_clipped and back.trial == 4 and back.info == {"q_cutoff_hz": 200.0}
    # the same reference written differently is the same reference
    assert c.matches(json.dumps(json.loads(SINE), indent=2), "composite", 3, 100) is None
    assert "another reference" in c.matches(SINE.replace("40", "41"), "composite", 3, 100)
    assert "model v3" in c.matches(SINE, "composite", 4, 100)
    assert "controller" in c.matches(SINE, "pi_notch", 3, 100)
    assert "samples" in c.matches(SINE, "composite", 3, 99)
    with pytest.raises(ValueError, match="finite"):
        LearnedCorrection(SINE, "composite", 3, FS, [0.0, math.nan])
    with pytest.raises(ValueError, match="not by samples"):
        LearnedCorrection('{"kind": "samples"}', "composite", 3, FS, [0.0])
    # a file altered after writing is refused
    with np.load(p) as z:
        d = {k: z[k] for k in z.files}
    d["samples"] = d["samples"] + 1e-9
    np.savez(str(tmp_path / "bad.npz"), **d)
    with pytest.raises(ValueError, match="does not match its id"):
        load_correction(str(tmp_path / "bad.npz"))
    with pytest.raises(ValueError, match="does not exist"):
        load_correction(str(tmp_path / "none.npz"))
    store = CorrectionStore(capacity=2)
    ids = [store.put(LearnedCorrection(SINE, "composite", 3, FS, np.full(10, float(i)))) for i in range(3)]
    assert ids[0] not in store and ids[1] in store and ids[2] in store and len(store) == 2


def test_experiments_apply_the_correction_and_flag_clipped_samples():
    model = _model()
    runner = LoopRunner(SimulatedPlant("paper_stage"), model)
    n = 10000
    corr = LearnedCorrection(SINE, "composite", 1, FS, 0.01 * np.sin(np.arange(n) / 50), np.arange(n) % 1000 == 3)
    blocks = []

    class IO(ExperimentIO):
        def block(self, record, seq, final):
            blocks.append(record)
    with pytest.raises(ValueError, match="unknown learned correction"):
        runner.prepare(ExperimentRequest("composite", SINE, correction_id=corr.correction_id))
    runner.offer_correction(corr)
    odd = LearnedCorrection(SINE, "pi_notch", 1, FS, np.zeros(n))
    runner.offer_correction(odd)
    with pytest.raises(ValueError, match="no feed-forward"):
        runner.prepare(ExperimentRequest("pi_notch", SINE, correction_id=odd.correction_id))
    with pytest.raises(ValueError, match="under controller"):
        runner.prepare(ExperimentRequest("composite_tuned" if "pi_tuned" in model else "feedforward", SINE,
                                         correction_id=corr.correction_id))
    plain = []

    class IO2(ExperimentIO):
        def block(self, record, seq, final):
            plain.append(record)
    assert runner.run(ExperimentRequest("composite", SINE), io=IO2()).success
    res = runner.run(ExperimentRequest("composite", SINE, correction_id=corr.correction_id), io=IO())
    assert res.success, res.message
    uff = np.concatenate([b.u_ff_v for b in blocks])
    uff0 = np.concatenate([b.u_ff_v for b in plain])
    assert np.array_equal(uff, uff0 + corr.samples)
    fl = np.concatenate([b.flags for b in blocks])
    assert np.array_equal((fl & F.LEARNED_CLIPPED) != 0, corr.clipped)


def test_learning_divergence_is_stopped_and_the_best_correction_kept():
    model = _model()
    runner = LoopTrialRunner(LoopRunner(SimulatedPlant("play_hysteresis"), model))
    ilc = IterativeLearning(model, "composite", SINE, settle_s=0.25,
                            settings=IlcSettings(gain=-1.0, require_monotonic=False, trials=8, q_cutoff_hz=150.0))
    res = ilc.run(runner)
    assert "learning stopped" in res.stopped
    errs = [t.e_rms_um for t in res.trials]
    assert len(errs) < 9 and errs[-1] > 1.5 * min(errs)
    assert res.best_trial == int(np.argmin(errs))
    if res.best_trial == 0:
        assert res.best is None
    else:
        assert res.best.trial == res.best_trial and res.best.e_rms_um == min(errs)


def test_a_trial_the_loop_guard_trips_stops_learning_and_keeps_the_best_correction(tmp_path):
    """40 g mounted on the stage after trial 1 (the model is the bare stage's): composite's loop goes
    unstable, the guard trips trial 2 (a latched fault: TrialFault), learning stops there with the
    best correction of the trials before; the loop stays latched until reset."""
    from piezo_core.stage import write_derived_profile
    from piezo_feedback.ilc import TrialFault, TrialRunner
    model = _model()
    heavy = write_derived_profile("payload", str(tmp_path / "payload_40g.yaml"), "payload_40g",
                                  {"payload": {"payload_kg": 0.040}})
    loop = LoopRunner(SimulatedPlant("paper_stage"), model)
    inner = LoopTrialRunner(loop)

    class MountedAfterTrial1(TrialRunner):
        model = inner.model
        n = 0

        def run_trial(self, request):
            if self.n == 2:
                loop.plant = SimulatedPlant(heavy)
            self.n += 1
            return inner.run_trial(request)
    res = IterativeLearning(model, "composite", SINE, settle_s=0.25, settings=IlcSettings(trials=5)).run(
        MountedAfterTrial1())
    assert [t.trial for t in res.trials] == [0, 1] and "trial 2 tripped the loop's guard" in res.stopped
    assert "fault stays latched" in res.stopped and loop.fault_reason
    errs = [t.e_rms_um for t in res.trials]
    assert res.best_trial == int(np.argmin(errs)) == 1 and res.best.trial == 1 and res.best.e_rms_um == errs[1]
    with pytest.raises(TrialFault):               # trial 0 itself trips: nothing to learn, raised
        IterativeLearning(model, "composite", SINE, settle_s=0.25, settings=IlcSettings(trials=2)).run(
            LoopTrialRunner(LoopRunner(SimulatedPlant(heavy), model)))


@pytest.mark.parametrize("stage, reference", [
    ("play_hysteresis", SINE),
    ("rate_dependent", json.dumps({"kind": "raster", "frequency_hz": 50, "amplitude": 2, "offset": 6,
                                   "duration_s": 0.5, "ramp_s": 0.1, "fade_s": 0.05})),
])
def test_learning_reaches_the_noise_floor_on_stages_the_model_does_not_describe(stage, reference):
    model = _model()
    noise = load_stage_profile(stage).noise_std_um
    runner = LoopTrialRunner(LoopRunner(SimulatedPlant(stage), model))
    res = IterativeLearning(model, "composite", reference, settle_s=0.25, settings=IlcSettings(trials=6)).run(runner)
    assert not res.stopped
    errs = [t.e_rms_um for t in res.trials]
    assert errs[-1] <= 2 * noise and errs[-1] < errs[0] / 1.2
    assert all(b <= a * 1.05 for a, b in zip(errs[2:], errs[3:])), errs     # non-increasing within noise
    assert res.best is not None and res.best.e_rms_um == min(errs)
    if "raster" in reference:
        assert res.trials[-1].linear["fraction"] == pytest.approx(0.8, abs=0.01)


@pytest.mark.parametrize("basis, test", [("auto", "e_rms"), ("plant", "repeatable"), ("peak", "repeatable")])
def test_learning_measures_its_floor_and_ends_there(basis, test):
    """Each trial of a periodic reference measures its floor, the error that does not repeat from
    period to period, and its repeatable error, the period average's, beside what the floor leaves
    in that average (repeatable_error of the trial's own samples); with ``stop_at_floor`` learning
    ends once two trials in a row are within that factor of their floor -- e_rms against the floor
    (composite's default, on the peak basis) or the repeatable error against its noise (the plant
    basis' default) -- the same trials as without, up to there, and not stopped (nothing went
    wrong); without a period there is no floor and no end.  Relative to max |P_S| (peak), L leaves
    composite's low frequencies to the feedback and the repeatable error stays above its noise:
    the repeatable test waits out every trial."""
    from piezo_core.metrics import repeatable_error
    from piezo_core.signals import period_samples
    model = _model()
    noise = load_stage_profile("rate_dependent").noise_std_um
    records = []

    class Keep(LoopTrialRunner):
        def run_trial(self, request):
            records.append(super().run_trial(request))
            return records[-1]
    settings = dict(trials=6, regularization_basis=basis, floor_test="auto" if basis == "auto" else test)
    learn = IterativeLearning(model, "composite", SINE, settle_s=0.25, settings=IlcSettings(**settings))
    assert learn.floor_test == test
    full = learn.run(Keep(LoopRunner(SimulatedPlant("rate_dependent"), model)))
    P = period_samples(learn.signal)
    for t, rec in zip(full.trials, records):
        want = repeatable_error(rec.position_um - rec.reference_um, 5000, P)
        assert t.floor_um == pytest.approx(want["nonrep_um"], rel=1e-12)
        assert t.repeatable_um == pytest.approx(want["e_rms_um"], rel=1e-12)
        assert t.repeatable_noise_um == pytest.approx(want["noise_um"], rel=1e-12)
        assert 0.8 * noise < t.floor_um < 1.5 * noise
        assert t.repeatable_ratio == pytest.approx(want["e_rms_um"] / want["noise_um"], rel=1e-12)
    assert full.trials[0].at_floor_ratio > 1.2 and max(t.at_floor_ratio for t in full.trials[1:]) < 1.05
    ratios = [t.at_floor_ratio if test == "e_rms" else t.repeatable_ratio for t in full.trials]
    assert full.trials[0].repeatable_ratio > 2                     # composite far above it
    if basis == "peak":                                            # what repeats stays above its noise
        assert min(ratios[1:]) > 1.1, ratios
    else:
        assert min(ratios[1:]) < 1.05, ratios                      # learning at it
    assert full.at_floor == ""                                       # not asked to end there
    ilc = IterativeLearning(model, "composite", SINE, settle_s=0.25,
                            settings=IlcSettings(stop_at_floor=1.05, **settings))
    seen = []                                                      # the best so far, as progress sees it
    end = ilc.run(LoopTrialRunner(LoopRunner(SimulatedPlant("rate_dependent"), model)),
                  progress=lambda met: seen.append(ilc.best_trial))
    k = next((i for i in range(1, 7) if ratios[i - 1] <= 1.05 and ratios[i] <= 1.05), 6)
    assert (k < 6) == (basis != "peak") and len(end.trials) == k + 1 and not end.stopped
    assert [t.e_rms_um for t in end.trials] == [t.e_rms_um for t in full.trials[:k + 1]]
    if k < 6:
        assert "at its floor" in end.at_floor and "trials %d and %d" % (k - 1, k) in end.at_floor
        assert ("repeatable error within" in end.at_floor) == (test == "repeatable")
    else:
        assert end.at_floor == ""
    # the best: the lowest e_rms, or with the repeatable test the lowest repeatable error (what a correction
    # changes; e_rms that close to the floor differs by the noise)
    score = [t.e_rms_um if test == "e_rms" else t.repeatable_um for t in end.trials]
    assert end.best_trial == int(np.argmin(score)) and end.best.e_rms_um == end.trials[end.best_trial].e_rms_um
    assert seen == [int(np.argmin(score[:i + 1])) for i in range(len(score))]
    step = json.dumps({"kind": "step", "amplitude": 1, "offset": 5, "duration_s": 0.3, "t_step_s": 0.1})
    res = IterativeLearning(model, "composite", step, settle_s=0.05,
                            settings=IlcSettings(trials=2, stop_at_floor=1.05, floor_test=test)).run(
        LoopTrialRunner(LoopRunner(SimulatedPlant("paper_stage"), model)))
    assert len(res.trials) == 3 and res.at_floor == "" and all(math.isnan(t.floor_um) for t in res.trials)
    assert all(math.isnan(t.repeatable_um) and math.isnan(t.repeatable_ratio) for t in res.trials)
    assert res.best_trial == int(np.argmin([t.e_rms_um for t in res.trials]))   # no period: ranked by e_rms
    with pytest.raises(ValueError):
        IlcSettings(stop_at_floor=0.5)
    with pytest.raises(ValueError, match="floor_test"):
        IlcSettings(floor_test="rms")
    with pytest.raises(ValueError, match="regularization_basis"):
        IlcSettings(regularization_basis="max")


def test_periodic_averaging_keeps_what_repeats_faded_in_over_the_lead_in():
    from piezo_core.signals import make_signal
    from piezo_core.signals import period_samples
    assert period_samples(make_signal({"kind": "sine", "frequency_hz": 150.0, "amplitude": 1.0})) == 400
    assert period_samples(make_signal({"kind": "multisine", "frequencies_hz": [10, 20, 30, 40, 50],
                                       "amplitudes": 0.5})) == 2000
    assert period_samples(make_signal({"kind": "raster", "frequency_hz": 50.0, "amplitude": 1.0})) == 400
    assert period_samples(make_signal({"kind": "step", "amplitude": 1.0})) is None
    model = _model()
    ilc = IterativeLearning(model, "composite", SINE, settle_s=0.25)          # 40 Hz: 500 samples a period
    assert ilc.period == 500
    n = ilc.signal.n_samples
    k = np.arange(n)
    rng = np.random.default_rng(11)
    repeating = 0.05 * np.sin(2 * np.pi * 40 * k / FS) + 0.02 * np.cos(2 * np.pi * 120 * k / FS)
    e = repeating + rng.normal(0, 0.01, n)
    got = ilc.learning_error(e)
    s = ilc.settle
    first = -(-s // 500) * 500
    periods = (n - first) // 500
    want = e[first:first + periods * 500].reshape(periods, 500).mean(axis=0)   # the slow way, phase by phase
    ramp, fade = 0.1 * FS, 0.05 * FS                                         # SINE's lead-in, samples
    for i in range(0, n, 37):                                                # the quintic fade-in, written out
        x = min(max((i - ramp) / fade, 0.0), 1.0)
        assert got[i] == pytest.approx(x ** 3 * (10 - 15 * x + 6 * x * x) * want[i % 500], abs=1e-15)
    assert np.all(got[:int(ramp) + 1] == 0.0)                                # nothing during the offset ramp
    # what repeats stays, the noise shrinks by the square root of the number of periods
    resid = got[s:] - repeating[s:]
    assert np.std(resid) < 0.01 / np.sqrt(periods) * 1.5
    # learn_lead_in: the samples before the settling time learn their own error
    raw = IterativeLearning(model, "composite", SINE, 0.25, IlcSettings(learn_lead_in=True)).learning_error(e)
    assert np.array_equal(raw[:s], e[:s]) and np.array_equal(raw[s:], got[s:])
    assert IterativeLearning(model, "composite", SINE, 0.25, IlcSettings(periodic_average=False)).period is None


def test_learning_from_a_stale_model_does_not_learn_the_lead_in_transient(tmp_path):
    """The paper's model (the bare stage) and 5 g mounted: the first mode moves 95.8 -> 91.3 Hz,
    the notch and G^-1 are detuned, and the fade-in of a 100 Hz sine rings at the moved mode for
    half a second.  Learned as it is (``learn_lead_in``), that transient grows from trial to trial
    -- L's phase at 91 Hz comes from the bare stage -- and learning stops at trial 3; learning only
    what repeats converges to within 2x the noise."""
    from piezo_core.stage import write_derived_profile
    model = _model()
    stage = write_derived_profile("payload", str(tmp_path / "payload_5g.yaml"), "payload_5g",
                                  {"payload": {"payload_kg": 0.005}})
    ref = json.dumps({"kind": "sine", "frequency_hz": 100, "amplitude": 2, "offset": 6, "duration_s": 1.8,
                      "ramp_s": 0.2, "fade_s": 0.1})
    noise = load_stage_profile(stage).noise_std_um
    runs = {lead: IterativeLearning(model, "composite", ref, settle_s=0.8,
                                    settings=IlcSettings(trials=6, learn_lead_in=lead)).run(
        LoopTrialRunner(LoopRunner(SimulatedPlant(stage), model))) for lead in (True, False)}
    errs = [t.e_rms_um for t in runs[False].trials]
    assert runs[False].stopped == "" and errs[-1] <= 2 * noise and errs[0] > 50 * noise, errs
    old = runs[True]
    assert "learning stopped" in old.stopped and len(old.trials) < 7, [t.e_rms_um for t in old.trials]
    assert old.trials[-1].e_rms_um > 20 * errs[-1]


def _trial(y, uff, reference=None):
    from piezo_feedback.ilc import TrialRecord
    r = np.zeros_like(y) if reference is None else reference
    return TrialRecord(reference_um=r, position_um=y, u_ff_v=uff, u_v=None, flags=None)


def test_harmonic_estimate_measures_the_loop_at_the_harmonics():
    """Synthetic trial pairs whose feed-forward change moves the position by c x the model's P_S at
    harmonics 1 and 3 (c known), with seeded noise: two agreeing pairs give c; an explicit DFT gives
    the same harmonic amplitudes; a harmonic without change stays unknown; a weaker response never
    raises L; a stage that stops responding (saturated) is not believed and is reported; a pair
    that does not repeat the one before is not used."""
    from piezo_feedback.ilc import HarmonicEstimate, process_sensitivity
    model = _model()
    P, settle, n = 400, 8000, 36000                   # 50 Hz fundamental, 70 periods after settling
    t = np.arange(n)
    est = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    assert est.first == 8000 and est.n_per == 70 and est.f_hz[0] == pytest.approx(50.0)
    rng = np.random.default_rng(11)
    ps = process_sensitivity(model, "composite", [50.0, 150.0])
    c = 1.8 * np.exp(1j * math.radians(12.0))
    du = np.zeros(n)
    dy = np.zeros(n)
    for h, a, p in ((1, 0.05, ps[0]), (3, 0.03, ps[1])):
        w = 2 * math.pi * h * t / P
        du += a * np.cos(w)
        dy += (a * c * p * np.exp(1j * w)).real
    noise = [rng.normal(0, 0.01, n) for _ in range(4)]
    before = _trial(noise[0], np.zeros(n), dy)       # the reference is dy: the change takes the error away
    after = _trial(noise[1] + dy, du, dy)

    def pair(scale=1.0):                            # another pair with fresh noise, the response x scale
        return _trial(noise[2], np.zeros(n), dy), _trial(noise[3] + dy * scale, du, dy)
    # harmonics against an explicit DFT of the period average
    X, sigma = est.harmonics(after.position_um)
    seg = after.position_um[8000:8000 + 70 * P].reshape(70, P).mean(axis=0)
    for i, h in enumerate(est.h[:4]):
        ref = 2.0 / P * np.sum(seg * np.exp(-2j * math.pi * h * np.arange(P) / P))
        assert X[i] == pytest.approx(ref, abs=1e-12)
    assert sigma == pytest.approx(0.01 * 2 / math.sqrt(P * 70), rel=0.05)
    assert est.update(before, after) == 0            # a first pair is only a candidate ...
    assert est.update(*pair()) == 2                  # ... the next one, agreeing, is used
    f, r = est.harmonic_ratios()
    assert f.tolist() == [50.0, 150.0]
    assert np.all(np.abs(r / c - 1) < 0.03), r
    # on a grid: c at the harmonics, linear between, 1 one fundamental beyond
    g = est.ratio([0.0, 50.0, 100.0, 150.0, 175.0, 200.0, 250.0])
    assert g[0] == 1 and g[5] == 1 and g[6] == 1 and g[4] == pytest.approx((1 + r[1]) / 2)
    assert g[1] == pytest.approx(r[0]) and g[2] == pytest.approx((r[0] + r[1]) / 2)
    # a weaker stage (c = 0.5) is not learned faster: the ratio stays at magnitude 1
    weak = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    weak.update(*pair(0.5 / abs(c)))
    assert weak.update(*pair(0.5 / abs(c))) == 2
    assert np.allclose(np.abs(weak.harmonic_ratios()[1]), 1.0)
    # a stage that barely responds (c = 0.1: saturated) is not used at all, and is reported
    sat = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    assert sat.update(*pair(0.1 / abs(c))) == 0 and sat.update(*pair(0.1 / abs(c))) == 0
    assert np.all(sat.ratio(np.linspace(0, 500, 11)) == 1)
    assert sat.unresponsive_hz() == [50.0, 150.0] and "saturated" in sat.warnings()[0]
    # a pair that does not repeat the one before (phase 40 deg off) is not used
    odd = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    odd.update(before, after)
    b2, a2 = pair()
    turned = _trial(b2.position_um + np.fft.irfft(np.fft.rfft(dy) * np.exp(0.7j), n), du, dy)   # 40 deg turned
    assert odd.update(b2, turned) == 0 and not odd.known.any()
    assert np.all(est.backoff == 1) and np.all(odd.backoff == 1)   # the error shrank: no backoff


def test_harmonic_estimate_backs_off_where_learning_made_the_error_grow():
    """A pair whose feed-forward change moves the stage as the model says at harmonics 1 and 3 but
    makes the error grow there (the change went the wrong way): the gain there halves per such
    pair, down to 1 / max_ratio, and L is divided by it; a harmonic whose error grows by less than
    its noise, or where the stage once did not respond (saturated), keeps its gain."""
    from piezo_feedback.ilc import HarmonicEstimate, process_sensitivity
    model = _model()
    P, settle, n = 400, 8000, 36000
    t = np.arange(n)
    ps = process_sensitivity(model, "composite", [50.0, 100.0, 150.0])
    du, dy, tiny = np.zeros(n), np.zeros(n), np.zeros(n)
    small = 0.5 * 8 * math.hypot(1, 1) * 0.01 * 2 / math.sqrt(P * 70) / abs(ps[1])   # moves it by half its noise
    for h, a, p in ((1, 0.05, ps[0]), (2, small, ps[1]), (3, 0.03, ps[2])):
        w = 2 * math.pi * h * t / P
        du += a * np.cos(w)
        (tiny if h == 2 else dy)[:] += (a * p * np.exp(1j * w)).real
    rng = np.random.default_rng(5)
    est = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    gains = []
    for _ in range(4):                              # each pair: from the noise alone to noise + the change
        est.update(_trial(rng.normal(0, 0.01, n), np.zeros(n)), _trial(rng.normal(0, 0.01, n) + dy + tiny, du))
        gains.append(est.backoff[[0, 1, 2]].tolist())
    assert gains == [[0.5, 1, 0.5], [0.25, 1, 0.25], [0.25, 1, 0.25], [0.25, 1, 0.25]]
    d = est.as_dict()
    assert d["backoff_f_hz"] == [50.0, 150.0] and d["backoff"] == [0.25, 0.25]
    g = est.ratio([50.0, 100.0, 150.0, 200.0])     # the measured ratio (1: as the model) over the gain
    assert np.allclose(np.abs(g), [4.0, 4.0, 4.0, 1.0], rtol=0.03) and np.allclose(np.angle(g), 0.0, atol=0.03)
    # where the stage once did not respond, the error's growth is saturation's, not L's
    sat = HarmonicEstimate(model, "composite", P, settle, n, f_max_hz=400.0)
    sat.update(_trial(rng.normal(0, 0.01, n), np.zeros(n)), _trial(rng.normal(0, 0.01, n) + 0.1 * dy, du))
    sat.update(_trial(rng.normal(0, 0.01, n), np.zeros(n)), _trial(rng.normal(0, 0.01, n) + dy, du))
    assert sat.unresponsive[[0, 2]].tolist() == [1, 1] and np.all(sat.backoff == 1)


def test_harmonic_estimate_lets_learning_converge_where_the_models_gain_is_wrong():
    """A model that says the stage moves half as far as it does (G's gain halved: identified with
    a miscalibrated amplifier, say; no measured response to check it against): above the loop's
    crossover its P_S is about half the loop's, L twice too large, |1 - L P_S| ~ 1 at 150 Hz, and
    learning from the model alone stalls.  The harmonic estimate measures the loop's P_S at the
    harmonics -- within 15 % and 12 deg of the closed form, the model's loop with its plant doubled
    (:func:`piezo_feedback.loop_analysis.process_sensitivity`) -- and learning reaches its floor."""
    from piezo_feedback.ilc import plant_response, process_sensitivity
    model = _model()
    wrong = dict(model, linear=dict(model["linear"], num=[0.5 * x for x in model["linear"]["num"]]))
    assert "frf" not in wrong
    noise = load_stage_profile("paper_stage").noise_std_um
    ref = json.dumps({"kind": "sine", "frequency_hz": 150, "amplitude": 1, "offset": 3, "duration_s": 1.3,
                      "ramp_s": 0.2, "fade_s": 0.1})
    out = {}
    for on in (False, True):
        runner = LoopTrialRunner(LoopRunner(SimulatedPlant("paper_stage"), wrong))
        res = IterativeLearning(wrong, "composite", ref, settle_s=0.5,
                                settings=IlcSettings(trials=8, harmonic_update=on, q_cutoff_hz=374.0)).run(runner)
        out[on] = (res, [t.e_rms_um for t in res.trials])
    plain, learned = out[False][1], out[True][1]
    assert min(plain) > 10 * noise, plain                              # stalls far above the noise
    res = out[True][0]
    assert min(learned) < min(plain) / 5, learned
    assert learned[-1] <= 1.1 * res.trials[-1].floor_um, (learned, res.trials[-1].floor_um)
    h = res.harmonic
    i = h["f_hz"].index(150.0)
    ratio = (process_sensitivity(wrong, "composite", [150.0], plant=2 * plant_response(wrong, [150.0]))
             / process_sensitivity(wrong, "composite", [150.0]))[0]
    assert h["ratio_abs"][i] == pytest.approx(abs(ratio), rel=0.15), (h, ratio)
    assert abs(h["ratio_deg"][i] - math.degrees(np.angle(ratio))) < 12.0, (h, ratio)
    # from trial 2 on no trial is worse than the one before, within a tenth of the noise
    assert all(b <= a + 0.1 * noise for a, b in zip(learned[2:], learned[3:])), learned


def test_learning_bandwidth_reaches_to_where_q_has_fallen_to_its_leak_at_the_measured_band_top():
    """A response measured (coherently) to 450 Hz and equal to the model: every cut-off converges,
    so the check takes the highest its candidates allow, where Q has fallen to ``q_band_leak`` at
    450 Hz -- 0.83 of the band at order 8, not half of it as before (225 Hz left a 150 Hz sine's
    300 Hz harmonic unlearned)."""
    from piezo_feedback.ilc import _q_magnitude
    assert band_reach(0.05, 8) == pytest.approx(19.0 ** (-1 / 16), rel=1e-12)
    assert _q_magnitude(1.0, band_reach(0.05, 8), 8) == pytest.approx(0.05, rel=1e-12)
    model = _model()
    f = np.linspace(1, 900, 400)
    num, den = model["linear"]["num"], model["linear"]["den"]
    H = np.polyval(num, 2j * np.pi * f) / np.polyval(den, 2j * np.pi * f) * np.exp(-2j * np.pi * f * 2.5 / FS)
    coh = np.where(f <= 450.0, 1.0, 0.0)
    model["frf"] = {"f_hz": f.tolist(), "re": H.real.tolist(), "im": H.imag.tolist(), "coherence": coh.tolist()}
    for leak in (0.05, 0.01):
        lf = LearningFilter(model, "composite", 4000, IlcSettings(q_band_leak=leak))
        top = lf.coherent_band_hz
        assert 440.0 < top <= 450.0
        fc = lf.report.q_cutoff_hz
        assert lf.report.monotonic and 0.95 * band_reach(leak, 8) * top < fc <= band_reach(leak, 8) * top, (leak, fc)
        assert _q_magnitude(top, fc, 8) <= leak * (1 + 1e-9)
    assert LearningFilter(model, "composite", 4000).report.q_cutoff_hz > 0.75 * top > top / 2
    with pytest.raises(ValueError, match="q_band_leak"):
        IlcSettings(q_band_leak=0.0)


def test_coherent_band_ends_where_coherence_is_lost_not_at_a_lucky_point():
    from piezo_feedback.ilc import coherent_band_top
    f = np.arange(1.0, 901.0, 10.0)
    coh = np.where(f <= 451.0, 0.95, 0.2)
    coh[f == 301.0] = 0.5                      # one dip inside the band does not end it
    coh[f == 811.0] = 0.9                      # one lucky point far above it does not extend it
    assert coherent_band_top(f, coh, 0.6) == 451.0
    assert coherent_band_top(f, np.full(f.size, 0.1), 0.6) == 0.0


def test_a_reference_the_stage_cannot_follow_is_reported_not_learned_faster():
    """payload (first mode 71.4 Hz), 150 Hz sine of 2 um: beyond the amplifier's slew, the stage
    moves far less than the model predicts for each learned change. The harmonic estimate does not
    believe those pairs (L is not raised), the result says where the stage did not respond, and
    learning stops once it is found saturated and ``saturation_patience`` trials bring no new best
    (with 0 it runs every trial)."""
    from piezo_ident.identify import IdentificationSettings, SimulatedRunner, identify
    quick = IdentificationSettings(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)
    model, _ = identify(SimulatedRunner("payload"), quick)
    ref = json.dumps({"kind": "sine", "frequency_hz": 150, "amplitude": 2, "offset": 6, "duration_s": 1.3,
                      "ramp_s": 0.2, "fade_s": 0.1})
    runs = {}
    for patience in (0, 2):
        runs[patience] = IterativeLearning(model, "composite", ref, settle_s=0.5,
                                           settings=IlcSettings(trials=6, saturation_patience=patience)).run(
            LoopTrialRunner(LoopRunner(SimulatedPlant("payload"), model)))
    res, stops = runs[0], runs[2]
    errs = [t.e_rms_um for t in res.trials]
    assert len(errs) == 7 and min(errs) > 0.8 * errs[0] and not res.stopped, errs  # nothing to learn, nothing blown up
    assert 150.0 in res.harmonic["unresponsive_hz"]
    assert res.warnings and "150 Hz" in res.warnings[0] and "saturated" in res.warnings[0]
    # the same trials until it stops (the simulation is seeded), the stop at the first trial allowed
    n = len(stops.trials)
    assert [t.e_rms_um for t in stops.trials] == errs[:n] and n < 7, stops.stopped
    assert "saturated at 150 Hz" in stops.stopped and "best correction kept" in stops.stopped
    assert n - 1 - stops.best_trial >= 2 and stops.best_trial == int(np.argmin(errs[:n]))
    assert 150.0 in stops.harmonic["unresponsive_hz"]
    ok = IterativeLearning(model, "composite", ref.replace("150", "100"), settle_s=0.5,
                           settings=IlcSettings(trials=3)).run(LoopTrialRunner(LoopRunner(SimulatedPlant("payload"),
                                                                                          model)))
    assert ok.warnings == [] and ok.harmonic["unresponsive_hz"] == []


def test_a_reference_with_fewer_than_two_whole_periods_learns_without_the_harmonic_estimate():
    """50 Hz (400 samples a period), 1000 samples, settling 2 samples: two periods fit after the
    settling time, but only one whole period counted from sample 0 -- no estimate, no error."""
    ref = json.dumps({"kind": "sine", "frequency_hz": 50, "amplitude": 1, "offset": 6, "duration_s": 0.05})
    ilc = IterativeLearning(_model(), "composite", ref, settle_s=0.0001)
    assert ilc.period == 400 and ilc.harmonic is None
    e = np.linspace(0, 1, 1000)
    assert np.array_equal(ilc.learning_error(e), e)


RASTER50 = {"kind": "raster", "frequency_hz": 50, "amplitude": 2, "offset": 6, "turnaround_fraction": 0.25,
            "duration_s": 0.8, "ramp_s": 0.2, "fade_s": 0.1}


def _slow_continuation(table, k, switch, period, periods):
    """Sample k of a correction continued periodically, the obvious way: as learned before the
    switch, after it the mean of the same phase over the ``periods`` whole periods before it."""
    if k < switch:
        return table[k]
    phase = (k - switch) % period
    return sum(table[switch - j * period + phase] for j in range(1, periods + 1)) / periods


def test_a_correction_applies_to_longer_and_shorter_runs_of_its_periodic_reference():
    from piezo_core.learned import CONTINUATION_PERIODS, CONTINUATION_TAIL_S
    rng = np.random.default_rng(5)
    n = 16000
    k = np.arange(n)
    table = 0.01 * np.sin(2 * np.pi * k / 400) + 1e-4 * rng.standard_normal(n)
    table[:2000] += 0.05 * np.exp(-k[:2000] / 300.0)        # a lead-in transient
    table[-1000:] = 3.0                                      # the table's end: never repeated
    clipped = np.zeros(n, dtype=bool)
    clipped[15000 - 400 + 17] = True                         # one phase clipped in one averaged period
    c = LearnedCorrection(json.dumps(RASTER50), "composite", 1, FS, table, clipped)
    longer = json.dumps(dict(RASTER50, duration_s=3.0))
    assert c.matches(longer, "composite", 1, 60000) is None
    a = c.applied(longer, "composite", 1, 60000)
    switch = n - int(round(CONTINUATION_TAIL_S * FS))
    assert (a.switch, a.period, a.periods) == (switch, 400, CONTINUATION_PERIODS) == (15000, 400, 8)
    whole = a.samples_at(0, 60000)
    slow = np.array([_slow_continuation(table, i, switch, 400, 8) for i in range(60000)])
    assert np.max(np.abs(whole - slow)) <= 1e-12
    assert np.array_equal(whole[:switch], table[:switch]) and np.max(np.abs(whole[switch:])) < 0.02
    blocks = np.concatenate([a.samples_at(f, min(333, 60000 - f)) for f in range(0, 60000, 333)])
    assert np.array_equal(blocks, whole)                     # any blocking, the same samples
    cl = a.clipped_at(0, 60000)
    assert np.array_equal(np.flatnonzero(cl[switch:]) % 400, np.full(np.count_nonzero(cl[switch:]), 17))
    assert np.count_nonzero(cl[switch:]) == 113 and a.n_clipped == 2     # 45000 samples: 112.5 periods
    assert "continued to 3 s" in a.describe()
    with pytest.raises(ValueError, match="outside"):
        a.samples_at(59990, 20)
    # a shorter run takes the first samples; the same run, the table
    short = c.applied(json.dumps(dict(RASTER50, duration_s=0.5)), "composite", 1, 10000)
    assert short.switch is None and np.array_equal(short.samples_at(0, 10000), table[:10000])
    assert np.array_equal(c.applied(json.dumps(RASTER50), "composite", 1, n).samples_at(0, n), table)
    # another reference, a reference that is not periodic, a learned run too short to continue
    assert "another reference" in c.matches(json.dumps(dict(RASTER50, amplitude=1.5, duration_s=3.0)),
                                            "composite", 1, 60000)
    step = {"kind": "step", "amplitude": 1, "offset": 6, "t_step_s": 0.2, "duration_s": 0.8}
    cs = LearnedCorrection(json.dumps(step), "composite", 1, FS, np.zeros(16000))
    assert "another reference (a periodic one's may differ in duration_s only)" in cs.matches(
        json.dumps(dict(step, duration_s=2.0)), "composite", 1, 40000)
    tiny = LearnedCorrection(json.dumps(dict(RASTER50, duration_s=0.35)), "composite", 1, FS, np.zeros(7000))
    assert "too short to continue" in tiny.matches(longer, "composite", 1, 60000)
    # a 150 Hz sine's period is three of its periods, 400 whole samples
    s150 = {"kind": "sine", "frequency_hz": 150, "amplitude": 2, "offset": 6, "duration_s": 0.8, "ramp_s": 0.2}
    c150 = LearnedCorrection(json.dumps(s150), "composite", 1, FS, np.zeros(16000))
    assert c150.applied(json.dumps(dict(s150, duration_s=2.0)), "composite", 1, 40000).period == 400


def test_a_correction_learned_on_a_short_run_holds_a_long_scan():
    """Learn a 50 Hz raster on 0.8 s, then scan 4 s of it with that correction, in process on a
    stage the model does not describe: up to the switch the scan is the learned run, sample for
    sample; over the whole scan its error stays at the learned run's."""
    model = _model()
    loop = LoopRunner(SimulatedPlant("play_hysteresis"), model)
    res = IterativeLearning(model, "composite", json.dumps(RASTER50), settle_s=0.3,
                            settings=IlcSettings(trials=5)).run(LoopTrialRunner(loop))
    assert res.best is not None and res.best_trial > 0
    loop.offer_correction(res.best)

    def run(reference, correction_id=""):
        blocks = []

        class IO(ExperimentIO):
            def block(self, record, seq, final):
                blocks.append(record)
        r = loop.run(ExperimentRequest("composite", json.dumps(reference), settle_s=0.3,
                                       correction_id=correction_id), io=IO())
        assert r.success, r.message
        return r, np.concatenate([b.error_um for b in blocks])[:r.n_samples]
    short, e_short = run(RASTER50, res.best.correction_id)
    assert short.metrics.e_rms_um == res.best.e_rms_um                  # the learned trial again
    scan = dict(RASTER50, duration_s=4.0)
    long_, e_long = run(scan, res.best.correction_id)
    plain, _ = run(scan)
    switch = 16000 - 1000
    assert np.array_equal(e_long[:switch], e_short[:switch])
    assert "continued to 4 s" in long_.message, long_.message
    assert long_.metrics.e_rms_um <= 1.15 * short.metrics.e_rms_um, (long_.metrics, short.metrics)
    assert long_.metrics.e_rms_um < plain.metrics.e_rms_um / 2.5, (long_.metrics, plain.metrics)
    tail = e_long[-20000:]                                               # the last second
    assert float(np.sqrt(np.mean(tail * tail))) <= 1.15 * short.metrics.e_rms_um


def test_learning_on_the_quiet_loop_leaves_the_stage_far_less_sensor_noise():
    """Learned under composite_quiet (the same feed-forward, the loop crossing over at 5 Hz), a
    scan reaches the same floor on the measurement as learned under composite, but the stage's true
    position -- which only a simulated stage tells, and nothing in control reads -- carries far
    less error: the loop at 150 Hz feeds the sensor noise into the stage (the complementary
    sensitivity T), the quiet one all but not.  The prediction, sigma^2 times the mean of |T|^2 over
    the band (Parseval), says how much each feeds in.  On the stage the model describes, but creeping
    10 % (its profile: 1 %): the quiet loop follows the creep with a lag (type 1 at 5 Hz), which
    learning removes only regularised relative to the plant (its ``auto`` basis), not relative to
    max |P_S| (``peak``: next to nothing learned below 2 Hz, and the stage no better off than under
    composite).  The quiet loop holds drift only slowly, so a feed-forward far off the stage leaves
    it a drift to follow (docs/beyond.md); the campaign runs it on identified models."""
    from piezo_feedback.loop_analysis import model_design, open_loop_response
    from piezo_ident.design import quiet_pi
    model = _model()
    d = model_design(model, "pi")
    q = quiet_pi(d.num, d.den, d.notches, d.kp, d.ki, 5.0, FS, d.delay_samples, plant_gain=d.plant_gain)
    model["pi_quiet"] = {"kp": q.kp, "ki": q.ki, "crossover_hz": 5.0}
    stage = "paper_stage"
    noise = load_stage_profile(stage).noise_std_um
    sine = json.dumps({"kind": "sine", "frequency_hz": 40, "amplitude": 2, "offset": 6, "duration_s": 1.8,
                       "ramp_s": 0.2, "fade_s": 0.1})                 # the campaign's: 0.3 s lead-in, 0.5 s settling
    settle = 16000
    f = np.linspace(0.0, FS / 2, 20001)[1:]
    fed = {}
    for ctrl, gains in (("composite", "pi"), ("composite_quiet", "pi_quiet")):
        L = open_loop_response(model_design(model, gains), f, discrete=True)
        fed[ctrl] = noise * float(np.sqrt(np.mean(np.abs(L / (1 + L)) ** 2)))
    assert fed["composite_quiet"] < 0.05 * noise < 0.1 * noise < fed["composite"], fed
    true_e, meas_e, offset = {}, {}, {}
    for ctrl, basis in (("composite", "auto"), ("composite_quiet", "auto"), ("composite_quiet peak", "peak")):
        loop = LoopRunner(SimulatedPlant(load_stage_profile(stage, creep_gain=0.1)), model)   # creeping 10 %
        res = IterativeLearning(model, ctrl.split()[0], sine, settle_s=0.8, settings=IlcSettings(
            trials=6, stop_at_floor=1.05, regularization_basis=basis)).run(LoopTrialRunner(loop))
        assert not res.stopped and res.best is not None, res.stopped
        loop.offer_correction(res.best)
        blocks = []

        class IO(ExperimentIO):
            def block(self, record, seq, final):
                blocks.append(record)
        r = loop.run(ExperimentRequest(ctrl.split()[0], sine, settle_s=0.8, correction_id=res.best.correction_id),
                     io=IO())
        assert r.success, r.message
        x = np.concatenate([b.true_position_um for b in blocks])[:r.n_samples]
        ref = np.concatenate([b.reference_um for b in blocks])[:r.n_samples]
        true_e[ctrl] = float(np.sqrt(np.mean((x - ref)[settle:] ** 2)))
        offset[ctrl] = float(np.mean((x - ref)[settle:]))
        meas_e[ctrl] = r.metrics.e_rms_um
    # the quiet loop follows the stage's creep with a lag (type 1, 5 Hz): learning relative to the plant
    # learns it (auto), relative to max |P_S| next to nothing below 2 Hz does (peak)
    assert abs(offset["composite_quiet"]) < 0.5 * abs(offset["composite_quiet peak"]), offset
    assert true_e["composite_quiet"] < 0.8 * true_e["composite_quiet peak"], true_e
    assert meas_e["composite_quiet"] <= 1.1 * noise and meas_e["composite"] <= 1.1 * noise, meas_e
    assert true_e["composite"] > fed["composite"]                    # at least the noise it feeds in
    assert true_e["composite_quiet"] < 0.4 * true_e["composite"], true_e
