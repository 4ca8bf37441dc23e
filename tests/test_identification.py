"""Identification: PSO, Bouc-Wen fit, FRF, Levy fit, controller design (paper Sects. 3.1-3.3)."""
import math

import numpy as np
import pytest
import scipy.optimize
import scipy.signal
from numpy.testing import assert_allclose

from piezo_core.bouc_wen import BoucWen, BoucWenParams, bouc_wen_fitness_many, bouc_wen_projected_fit_many
from piezo_core.sos import zoh_sos
from piezo_core.stage import load_stage_profile
from piezo_feedback.loop_analysis import LoopDesign, analyse_loop
from piezo_feedback.notch import NotchParams
from piezo_ident.bouc_wen_fit import fit_bouc_wen
from piezo_ident.design import design_notch, tune_pi
from piezo_ident.frf import estimate_frf
from piezo_ident.identify import IdentificationSettings, SimulatedRunner, hysteresis_excitation, identify
from piezo_ident.levy import levy_fit, second_order_parameters
from piezo_ident.pso import pso_minimize

TRUTH = np.array([0.78, 0.009, 0.007, 2.0])
NUM, DEN = [3.62e5], [1.0, 35.6, 3.62e5]


def test_pso_finds_the_minimum_of_a_known_function():
    # shifted sphere and Rosenbrock (2-D): closed-form minima
    sphere = lambda X: np.sum((X - [1.0, -2.0, 0.5]) ** 2, axis=1)  # noqa: E731
    r = pso_minimize(sphere, [-5] * 3, [5] * 3, swarm_size=30, iterations=200, seed=1)
    assert_allclose(r.x, [1.0, -2.0, 0.5], atol=1e-4)
    rosen = lambda X: np.array([scipy.optimize.rosen(x) for x in X])  # noqa: E731
    r = pso_minimize(rosen, [-2, -2], [2, 2], swarm_size=40, iterations=400, seed=2, stall_iterations=0)
    assert_allclose(r.x, [1.0, 1.0], atol=2e-2)
    assert r.history.shape == (r.nit + 1,) and np.all(np.diff(r.history) <= 0)


def test_pso_is_seeded_feasible_and_stops():
    seen = []

    def f(X):
        seen.append(X.copy())
        return np.sum(X ** 2, axis=1)
    a = pso_minimize(f, [1, 1], [2, 3], swarm_size=10, iterations=50, seed=5, stall_iterations=5)
    allx = np.concatenate(seen)
    assert np.all(allx >= [1, 1]) and np.all(allx <= [2, 3])
    assert "stalled" in a.message and a.nit < 50
    b = pso_minimize(lambda X: np.sum(X ** 2, axis=1), [1, 1], [2, 3], swarm_size=10, iterations=50, seed=5,
                     stall_iterations=5)
    assert np.array_equal(a.x, b.x)
    c = pso_minimize(lambda X: np.sum(X ** 2, axis=1), [-1, -1], [1, 1], variant="constriction", tol=1e-8,
                     iterations=500, seed=0)
    assert c.fun <= 1e-8 and c.message == "tolerance reached"


def test_projection_is_the_least_squares_optimum():
    rng = np.random.default_rng(4)
    v = hysteresis_excitation(IdentificationSettings()).evaluate()[0]
    y = BoucWen(BoucWenParams(*TRUTH)).process(v) + 0.01 * rng.standard_normal(v.size)
    bg = np.array([[0.009, 0.007], [0.02, -0.01]])
    res = bouc_wen_projected_fit_many(bg, v, y)
    for row, (b, g) in zip(res, bg):
        # an independent solve: lstsq on the simulated regressors
        h1 = v - BoucWen(BoucWenParams(1.0, b, g, 1.0)).process(v)   # y(alpha=1, d=1) = V - h1
        coef, *_ = np.linalg.lstsq(np.column_stack([v, -h1]), y, rcond=None)
        assert_allclose(row[[1, 0]], coef, rtol=1e-8)
        f = bouc_wen_fitness_many(np.array([[coef[1], b, g, coef[0]]]), v, y)[0]
        assert row[2] == pytest.approx(f, rel=1e-6)


def _record(profile):
    v = hysteresis_excitation(IdentificationSettings()).evaluate()[0]
    return v, SimulatedRunner(profile).run_voltage(v)


def test_noise_free_stage_pso_recovers_the_truth():
    st = load_stage_profile("paper_stage_ideal")
    v, y = _record("paper_stage_ideal")
    sos, extra = zoh_sos(*st.linear_tf(), st.sample_rate_hz)
    fit = fit_bouc_wen(v, y, swarm_size=40, iterations=80, seed=0, dynamics_sos=sos, delay_samples=extra)
    assert_allclose(fit.params.as_array(), TRUTH, rtol=0.01)
    assert fit.fitness < 0.001


def test_default_noisy_stage_fitness_within_paper_modelling_error():
    fit = fit_bouc_wen(*_record("paper_stage"), swarm_size=40, iterations=80, seed=0)
    assert fit.fitness <= 0.02


def test_decimated_fit_is_unchanged():
    # the model is rate independent: a record at 2 kHz (every 10th sample) gives the same fit
    v, y = _record("paper_stage_ideal")
    a = fit_bouc_wen(v, y, seed=3)
    b = fit_bouc_wen(v[::10], y[::10], seed=3)
    assert_allclose(b.params.as_array(), a.params.as_array(), rtol=0.02)


@pytest.mark.parametrize("bad, msg", [
    (lambda v, y: (np.r_[v[:-1], np.nan], y), "non-finite"),
    (lambda v, y: (np.full_like(v, 3.0), y), "constant"),
    (lambda v, y: (v[:50], y[:50]), "at least"),
    (lambda v, y: (v, y[:-3]), "differ in length"),
    (lambda v, y: (v.reshape(-1, 2), y), "dimensional"),
])
def test_malformed_records_raise_why(bad, msg):
    v = np.linspace(0, 5, 1000)
    y = 1.2 * v
    with pytest.raises(ValueError, match=msg):
        fit_bouc_wen(*bad(v, y), iterations=2)


def test_levy_on_exact_response_returns_eq5():
    f = np.linspace(1, 200, 300)
    H = np.polyval(NUM, 2j * np.pi * f) / np.polyval(DEN, 2j * np.pi * f)
    for sk in (0, 5):
        fit = levy_fit(f, H, 0, 2, sk_iterations=sk)
        assert_allclose(fit.num, NUM, rtol=0.005)
        assert_allclose(fit.den, DEN, rtol=0.005)
    f_n, zeta = second_order_parameters(fit.den)
    assert f_n == pytest.approx(math.sqrt(3.62e5) / (2 * math.pi), rel=1e-9)


def test_levy_recovers_a_higher_order_model_with_sk():
    num = np.polymul([1.0, 400.0], [5e7])
    den = np.polymul([1, 35.6, 3.62e5], [1, 800.0, 8.3e7])
    f = np.logspace(0, 3.3, 400)
    H = np.polyval(num, 2j * np.pi * f) / np.polyval(den, 2j * np.pi * f)
    fit = levy_fit(f, H, 1, 4, sk_iterations=20)
    assert_allclose(fit.den / fit.den[0], den / den[0], rtol=1e-4)
    assert fit.rel_error < 1e-6


def test_frf_estimate_of_a_known_filter():
    rng = np.random.default_rng(0)
    u = rng.standard_normal(400000)
    b, a = scipy.signal.butter(2, 0.01)
    y = scipy.signal.lfilter(b, a, u) + 1e-3 * rng.standard_normal(u.size)
    frf = estimate_frf(u, y, 20000.0, nperseg=8192)
    _, h = scipy.signal.freqz(b, a, worN=frf.f_hz, fs=20000.0)
    band = frf.f_hz < 150
    assert np.max(np.abs(frf.H[band] / h[band] - 1)) < 0.02
    assert np.all(frf.coherence[band] > 0.99)
    with pytest.raises(ValueError, match="constant"):
        estimate_frf(np.ones(20000), np.ones(20000), 20000.0, 1024)


def test_whole_identification_on_the_default_stage():
    st = load_stage_profile("paper_stage")
    model, rep = identify(SimulatedRunner("paper_stage"), IdentificationSettings(loop_delay_samples=st.delay_samples))
    assert model["bouc_wen"]["fitness"] <= 0.02
    assert model["linear"]["f_n_hz"] == pytest.approx(st.modes[0].f_n_hz, rel=0.01)
    assert model["linear"]["zeta"] == pytest.approx(st.modes[0].zeta, rel=0.15)
    comp = rep["hysteresis_compensation"]
    assert comp["e_pv_um_with"] < 0.3 * comp["e_pv_um_without"]
    # the notch sits on the identified resonance
    assert model["notches"][0]["f_n_hz"] == pytest.approx(model["linear"]["f_n_hz"])


def test_auto_tuned_pi_meets_its_phase_margin_on_the_discrete_loop():
    notch = design_notch(95.76, 0.03)
    for target in (45.0, 60.0):
        t = tune_pi(NUM, DEN, [notch], 20000.0, 2, target)
        a = analyse_loop(LoopDesign(NUM, DEN, (notch,), t.kp, t.ki, 20000.0, 2), discrete=True)
        assert a.stable and abs(a.phase_margin_deg - target) < 1.0
        assert a.gain_margin_db >= 6.0
    with pytest.raises(ValueError):
        tune_pi(NUM, DEN, [notch], 20000.0, 2, 89.0, kp_range=(5.0, 6.0), n_kp=2)


def test_design_notch_uses_the_model():
    n = design_notch(95.5, 0.031)
    assert isinstance(n, NotchParams) and n.f_n_hz == 95.5 and n.zeta_n == 0.031 and n.f_d_hz == 135.0


def test_malformed_settings_refuse_a_too_short_noise_record():
    with pytest.raises(ValueError, match="Welch"):
        IdentificationSettings(noise_duration_s=2.0)
    with pytest.raises(ValueError, match="voltage range"):
        IdentificationSettings(sine_amplitude_v=8.0)
    with pytest.raises(ValueError, match="min_gain_margin_db"):
        IdentificationSettings(min_gain_margin_db=-1.0)
    with pytest.raises(ValueError, match="target_phase_margin_deg"):
        IdentificationSettings(target_phase_margin_deg=float("nan"))
    with pytest.raises(ValueError, match="quiet_crossover_hz"):
        IdentificationSettings(quiet_crossover_hz=0.0)


QUICK = dict(swarm_size=20, iterations=25, noise_duration_s=4.0, nperseg=16384)


@pytest.mark.parametrize("profile, order, warned", [
    ("paper_stage", 2, set()), ("second_mode", 4, {"margins"}), ("payload", 2, None),
    ("play_hysteresis", 2, {"bound", "held-out"}), ("rate_dependent", 2, set()),
    ("realistic", 4, {"bound", "held-out", "margins"})])
def test_identification_on_every_profile_finds_order_notches_and_warns(profile, order, warned):
    """The order and the notches come from the measurement; the warnings say when Bouc-Wen does not
    describe the stage, and where the paper's fixed PI keeps thin margins (the second mode, under
    30 deg and 6 dB).  The profile's truth is only read here, to check the answer."""
    from piezo_core.stage import load_stage_profile
    from piezo_ident.identify import IdentificationSettings, SimulatedRunner, identify
    truth = load_stage_profile(profile).effective_modes
    model, rep = identify(SimulatedRunner(profile), IdentificationSettings(**QUICK))
    assert rep["order"]["order"] == order == len(model["linear"]["den"]) - 1
    lightly_damped = [m for m in truth if m.f_n_hz < 450]            # the modes inside the excitation band
    assert len(rep["modes"]) == len(lightly_damped)
    for (f, z), m in zip(rep["modes"], lightly_damped):
        assert f == pytest.approx(m.f_n_hz, rel=0.01)
    assert len(model["notches"]) == len(lightly_damped)
    for n, (f, _) in zip(model["notches"], rep["modes"]):
        assert n["f_n_hz"] == pytest.approx(f) and n["f_d_hz"] == pytest.approx(f * 135.0 / 95.758)
    assert model["frf"]["f_hz"] and len(model["frf"]["re"]) == len(model["frf"]["f_hz"])
    kinds = {"bound": "search bound", "held-out": "held-out", "margins": "phase margin"}
    found = {k for k, words in kinds.items() if any(words in w for w in rep["warnings"])}
    assert all(any(words in w for words in kinds.values()) for w in rep["warnings"]), rep["warnings"]
    assert model["identification"]["warnings"] == rep["warnings"]
    if warned is not None:
        assert found == warned, rep["warnings"]
    if "held-out" in (warned or ()):
        assert rep["holdout"]["rel_rms_error"] > 0.1
    pm, gm = rep["paper_pi_check"]["phase_margin_deg"], rep["paper_pi_check"]["gain_margin_db"]
    st = IdentificationSettings()
    assert ("margins" in found) == (pm < st.pi_warn_phase_margin_deg or gm < st.pi_warn_gain_margin_db), (pm, gm)
    # composite_quiet's PI: the paper's scaled to cross over at 5 Hz on this model's discrete loop; in
    # the model file and the PiezoModel message alike
    from piezo_feedback.controller_config import controller_config
    from piezo_feedback.loop_analysis import model_design
    from piezo_ros.conversions import model_to_msg, msg_to_model
    q = analyse_loop(model_design(model, "pi_quiet"), discrete=True)
    assert model["pi_quiet"]["crossover_hz"] == st.quiet_crossover_hz == 5.0
    assert q.stable and q.phase_crossover_hz == pytest.approx(5.0, rel=1e-6) and q.phase_margin_deg > 80.0
    assert model["pi_quiet"]["ki"] / model["pi_quiet"]["kp"] == pytest.approx(st.pi[1] / st.pi[0], rel=1e-12)
    cfg = controller_config(model, "composite_quiet")
    assert (cfg.pi.kp, cfg.pi.ki) == (model["pi_quiet"]["kp"], model["pi_quiet"]["ki"]) and cfg.feedforward
    assert len(cfg.notches) == len(model["notches"])
    assert msg_to_model(model_to_msg(model))["pi_quiet"] == model["pi_quiet"]


def test_a_quiet_crossover_too_near_the_mode_leaves_composite_quiet_out_and_says_why():
    """25 Hz is more than a fifth of the 95.8 Hz mode: the model goes without pi_quiet (warned), the
    rest of the identification as ever, and composite_quiet is refused on it by name."""
    from piezo_feedback.controller_config import controller_config
    model, rep = identify(SimulatedRunner("paper_stage"), IdentificationSettings(quiet_crossover_hz=25.0, **QUICK))
    assert "pi_quiet" not in model and "pi_tuned" in model
    assert set(model["identification"]["mode_shift_tolerance"]) == {"pi", "pi_tuned"}
    w, = [w for w in rep["warnings"] if "composite_quiet" in w]
    assert w.startswith("no composite_quiet on this model: a quiet crossover of 25 Hz is not far below the first "
                        "resonance (95."), w
    with pytest.raises(ValueError, match="controller 'composite_quiet' needs 'pi_quiet' in the model"):
        controller_config(model, "composite_quiet")


def test_predicted_mode_shift_tolerance_holds_on_the_simulated_stage(tmp_path):
    """The tolerance comes from the identified model only; the simulated stage (its truth, its 1450 Hz
    mode, its quantisation) must run composite_tuned with a payload inside it and lose the loop with
    one outside."""
    import json
    from piezo_core.stage import write_derived_profile
    from piezo_feedback.ilc import LoopTrialRunner, TrialRequest
    from piezo_feedback.runner import LoopRunner, SimulatedPlant
    model, _ = identify(SimulatedRunner("paper_stage"), IdentificationSettings(**QUICK))
    tol = model["identification"]["mode_shift_tolerance"]
    assert set(tol) == {"pi", "pi_tuned", "pi_quiet"}
    t = tol["pi_tuned"]
    assert 1.02 < t["mass_ratio_max"] < 1.3 and 0.0 < t["f_shift_down_pct"] < 15.0
    assert tol["pi"]["mass_ratio_max"] > t["mass_ratio_max"]            # the paper's slower PI tolerates more
    m = load_stage_profile("payload").payload.moving_mass_kg
    spec = json.dumps({"kind": "sine", "frequency_hz": 10.0, "amplitude": 0.5, "offset": 6.0, "duration_s": 3.0,
                       "ramp_s": 0.2, "fade_s": 0.1})
    outcome = {}
    for frac in (0.8, 1.35):
        payload_kg = frac * (t["mass_ratio_max"] - 1.0) * m
        prof = write_derived_profile("paper_stage", str(tmp_path / ("p%.2f.yaml" % frac)), "p",
                                     {"payload": {"moving_mass_kg": m, "payload_kg": payload_kg}})
        runner = LoopTrialRunner(LoopRunner(SimulatedPlant(prof), model))
        try:
            runner.run_trial(TrialRequest(reference_json=spec, controller="composite_tuned", settle_s=0.5))
            outcome[frac] = "ran"
        except RuntimeError as exc:
            outcome[frac] = str(exc)
    assert outcome[0.8] == "ran"
    assert any(w in outcome[1.35] for w in ("growing error", "following error", "sensor fault")), outcome[1.35]


def test_model_check_measures_how_far_the_first_mode_moved_and_which_loops_still_hold(tmp_path):
    """Identified bare, checked in open loop with 0, 3 and 6 g on: the measured shift against the
    profiles' truth (read only here), the tolerance verdict per controller, the warnings."""
    from piezo_core.stage import write_derived_profile
    from piezo_ident.check import check_first_mode
    bare = write_derived_profile("payload", str(tmp_path / "bare.yaml"), "bare", {"payload": {"payload_kg": 0.0}})
    model, _ = identify(SimulatedRunner(bare), IdentificationSettings(**QUICK))
    res = {}
    for grams in (0, 3, 6):
        prof = write_derived_profile("payload", str(tmp_path / ("p%d.yaml" % grams)), "p",
                                     {"payload": {"payload_kg": grams / 1000.0}})
        res[grams] = r = check_first_mode(SimulatedRunner(prof), model)
        truth = load_stage_profile(prof).effective_modes[0].f_n_hz
        assert r["f_measured_hz"] == pytest.approx(truth, rel=0.002)
        assert r["shift_pct"] == pytest.approx(100 * (truth / load_stage_profile(bare).modes[0].f_n_hz - 1), abs=0.3)
    assert res[0]["warnings"] == [] and all(c["within"] for c in res[0]["controllers"].values())
    assert all(c["within"] for c in res[3]["controllers"].values())
    assert len(res[3]["warnings"]) == 1 and "detuned" in res[3]["warnings"][0]
    six = res[6]["controllers"]
    assert six["composite"]["within"] and six["pi_notch"]["within"] and not six["composite_tuned"]["within"]
    assert six["composite_quiet"]["within"]                 # a loop at 5 Hz does not mind the mode moving
    assert len(res[6]["warnings"]) == 1 and "composite_tuned (" in res[6]["warnings"][0]
    assert "composite (" not in res[6]["warnings"][0]
    # a model without a stored tolerance (an older file, the default model) gets it computed: same verdicts
    again = check_first_mode(SimulatedRunner(str(tmp_path / "p6.yaml")), dict(model, identification={}))
    assert again["controllers"] == six and again["warnings"] == res[6]["warnings"]
    with pytest.raises(ValueError, match="no resonance"):
        check_first_mode(SimulatedRunner(bare), dict(model, linear=dict(model["linear"], den=[1.0, 3.0, 2.0])))
    # the verdict as the ident node publishes it (ModelCheck), and the loop that runs the 6 g stage
    # on that model refuses composite_tuned by it, before a sample
    import json
    import math
    from piezo_feedback.runner import ExperimentRequest, LoopRunner, SimulatedPlant
    from piezo_ros.conversions import check_to_msg, msg_to_check
    msg = check_to_msg(res[6], model["model_version"])
    assert msg_to_check(msg) == dict(res[6], model_version=model["model_version"])
    runner = LoopRunner(SimulatedPlant(load_stage_profile(str(tmp_path / "p6.yaml"))), model)
    runner.set_model_check(msg_to_check(msg))
    sine = json.dumps({"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 0.3})
    refused = runner.run(ExperimentRequest("composite_tuned", sine))
    assert refused.status == "refused" and refused.message.startswith(
        "the model check measured the first mode at %.2f Hz" % res[6]["f_measured_hz"]), refused.message
    assert runner.run(ExperimentRequest("composite", sine)).success
    # the verdict of the model's own identification: what the bare stage's check found, at shift 0
    from piezo_ident.check import identification_verdict
    own = identification_verdict(model)
    assert own["basis"] == "identification" and res[0]["basis"] == "check"
    assert own["shift_pct"] == 0.0 and own["f_measured_hz"] == own["f_model_hz"]
    assert own["f_model_hz"] == pytest.approx(model["linear"]["f_n_hz"], rel=1e-9)
    assert own["f_model_hz"] == res[0]["f_model_hz"] and own["order"] == len(model["linear"]["den"]) - 1
    assert own["controllers"] == res[0]["controllers"] and own["warnings"] == []
    assert msg_to_check(check_to_msg(own, 4)) == dict(own, model_version=4)
    with pytest.raises(ValueError, match="no resonance in the model"):
        identification_verdict(dict(model, linear=dict(model["linear"], den=[1.0, 3.0, 2.0])))
    old = check_to_msg(res[6], model["model_version"])
    old.basis = ""                                        # a publisher from before the field: a check
    assert msg_to_check(old)["basis"] == "check"
    for bad, words in ((dict(within=[True]), "4 controllers, 1 within"), (dict(basis="guess"), "basis 'guess' is none"),
                       (dict(f_measured_hz=math.nan), "first modes"), (dict(f_model_hz=0.0), "first modes")):
        m = check_to_msg(res[6], model["model_version"])
        for k, v in bad.items():
            setattr(m, k, v)
        with pytest.raises(ValueError, match=words):
            msg_to_check(m)


def test_a_tolerance_stored_before_the_hysteresis_gain_is_computed_again():
    """A model file written before identification put the hysteresis' gain into the loop analysis
    (no ``identification.hysteresis_gain_um_per_v``) carries first-mode tolerances computed on G
    alone; the verdict computes them again on the loop as it closes, and trusts a stored one only
    from a model that has the gain."""
    from piezo_core.model_file import default_model_dict, validate_model
    from piezo_feedback.loop_analysis import describe_tolerance, model_design
    from piezo_ident.check import identification_verdict
    from piezo_ident.identify import mode_shift_tolerance
    model = validate_model(dict(default_model_dict(), model_version=1))
    fresh = describe_tolerance(mode_shift_tolerance(model_design(model, "pi")))
    old = {"f_shift_down_pct": 1.0, "f_shift_up_pct": 2.0, "scanned_mass_ratio": [0.25, 4.0]}
    stale = dict(model, identification={"mode_shift_tolerance": {"pi": old}})
    assert identification_verdict(stale)["controllers"]["composite"]["tolerance"] == fresh != "-1.0 % to +2.0 %"
    kept = dict(model, identification={"mode_shift_tolerance": {"pi": old}, "hysteresis_gain_um_per_v": 1.34})
    assert identification_verdict(kept)["controllers"]["composite"]["tolerance"] == "-1.0 % to +2.0 %"
