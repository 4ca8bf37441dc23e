"""Loop analysis (Figs. 9-11) against the paper's numbers and against python-control."""
import math

import control
import numpy as np
import pytest

from piezo_feedback.loop_analysis import (LoopDesign, analyse_loop, open_loop_response, plant_response,
                                          process_sensitivity)
from piezo_feedback.notch import NotchParams, notch_sos, notch_tf

NUM, DEN = (3.62e5,), (1.0, 35.6, 3.62e5)
NOTCH = NotchParams(0.03, 95.76, 0.39, 135.0)
NO_NOTCH = LoopDesign(NUM, DEN, (), 0.73, 20.0)
WITH_NOTCH = LoopDesign(NUM, DEN, (NOTCH,), 0.73, 280.0)


def test_paper_without_notch_continuous():
    a = analyse_loop(NO_NOTCH)
    assert a.phase_margin_deg == pytest.approx(4.0, abs=0.5)      # paper: 4 deg
    assert a.bandwidth_hz == pytest.approx(2.3, abs=0.1)          # paper: 2.3 Hz
    assert a.stable


def _control_tf(design, dt=None):
    s = control.tf("s")
    L = design.plant_gain * control.tf(list(design.num), list(design.den)) * (design.kp + design.ki / s)
    for n in design.notches:
        b, a = notch_tf(n)
        L = L * control.tf(b, a)
    if dt is None:
        return L
    fs = design.sample_rate_hz
    G = control.sample_system(control.tf(list(design.num), list(design.den)), 1 / fs, method="zoh")
    z = control.tf([1.0, 0.0], [1.0], 1 / fs)
    Lz = design.plant_gain * G * (design.kp + design.ki / fs / (z - 1))
    for row in notch_sos(design.notches, fs):
        Lz = Lz * control.tf(row[:3], row[3:], 1 / fs)
    for _ in range(design.delay_samples):
        Lz = Lz / z
    return Lz


@pytest.mark.parametrize("design", [NO_NOTCH, WITH_NOTCH, LoopDesign(NUM, DEN, (NOTCH,), 0.73, 280.0, plant_gain=1.34)])
def test_continuous_margins_and_bandwidth_equal_python_control(design):
    a = analyse_loop(design)
    L = _control_tf(design)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(L)
    assert a.phase_margin_deg == pytest.approx(pm, abs=0.05)
    bw = control.bandwidth(control.feedback(L, 1)) / (2 * math.pi)
    assert a.bandwidth_hz == pytest.approx(bw, rel=1e-4)
    w = np.logspace(-1, 4, 500)
    resp = L(1j * w)
    assert np.allclose(open_loop_response(design, w / (2 * math.pi)), resp, rtol=1e-9)


@pytest.mark.parametrize("delay, gain", [(0, 1.0), (2, 1.0), (2, 1.34)])
def test_discrete_margins_equal_python_control(delay, gain):
    d = LoopDesign(NUM, DEN, (NOTCH,), 0.73, 280.0, 20000.0, delay, gain)
    a = analyse_loop(d, discrete=True)
    L = _control_tf(d, dt=True)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(L)
    assert a.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert a.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.05)
    f = np.logspace(-1, 3.5, 200)
    ours = open_loop_response(d, f, discrete=True)
    theirs = L(np.exp(2j * math.pi * f / 20000.0))   # one expanded polynomial: worse conditioned near z = 1
    assert np.max(np.abs(ours - theirs) / np.abs(theirs)) < 1e-4
    poles = control.poles(control.feedback(L, 1))
    assert a.stable == bool(np.all(np.abs(poles) < 1))


@pytest.mark.parametrize("fc", [2.0, 5.0, 15.0])
def test_quiet_pi_crosses_over_where_asked_on_python_controls_discrete_loop(fc):
    """composite_quiet's PI (piezo_ident.design.quiet_pi): the paper's PI scaled by one factor (its
    zero stays), so that the discrete loop with the delay and the hysteresis' gain crosses over at
    ``fc``: python-control's margins of that loop put the gain crossover there, say it is stable and
    give the phase margin the design reports."""
    from piezo_ident.design import quiet_pi
    q = quiet_pi(NUM, DEN, [NOTCH], 0.73, 280.0, fc, 20000.0, 2, plant_gain=1.34)
    assert q.ki / q.kp == pytest.approx(280.0 / 0.73, rel=1e-12) and q.kp < 0.73
    L = _control_tf(LoopDesign(NUM, DEN, (NOTCH,), q.kp, q.ki, 20000.0, 2, 1.34), dt=True)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(L)
    assert wgc / (2 * math.pi) == pytest.approx(fc, rel=1e-3)
    assert abs(L(np.exp(2j * math.pi * fc / 20000.0))) == pytest.approx(1.0, abs=1e-3)
    assert pm == pytest.approx(q.analysis.phase_margin_deg, abs=0.05) and pm > 80.0
    assert q.analysis.stable and np.all(np.abs(control.poles(control.feedback(L, 1))) < 1)


def test_quiet_pi_refuses_a_crossover_near_the_mode_and_bad_gains():
    from piezo_ident.design import quiet_pi
    with pytest.raises(ValueError, match="fifth of it"):
        quiet_pi(NUM, DEN, [NOTCH], 0.73, 280.0, 20.0, 20000.0, 2)          # 95.8 Hz / 5 = 19.2 Hz
    with pytest.raises(ValueError, match="quiet crossover"):
        quiet_pi(NUM, DEN, [NOTCH], 0.73, 280.0, float("nan"), 20000.0, 2)
    with pytest.raises(ValueError, match="ki > 0"):
        quiet_pi(NUM, DEN, [NOTCH], 0.73, 0.0, 5.0, 20000.0, 2)


@pytest.mark.parametrize("notches, gain", [((NOTCH,), 1.0), ((NOTCH,), 1.34), ((), 1.2)])
def test_process_sensitivity_is_python_controls_plant_over_one_plus_the_loop(notches, gain):
    """P_S = P / (1 + C N P), the plant the feed-forward drives with the feedback running (ILC's
    learning filter inverts it): against python-control's feedback(P, C N), and exactly 0 at DC."""
    d = LoopDesign(NUM, DEN, notches, 0.73, 280.0, 20000.0, 2, gain)
    fs = d.sample_rate_hz
    z = control.tf([1.0, 0.0], [1.0], 1 / fs)
    P = gain * control.sample_system(control.tf(list(NUM), list(DEN)), 1 / fs, method="zoh") / (z * z)
    CN = d.kp + d.ki / fs / (z - 1)
    for row in notch_sos(notches, fs):
        CN = CN * control.tf(row[:3], row[3:], 1 / fs)
    f = np.logspace(-1, math.log10(9000.0), 300)
    x = np.exp(2j * math.pi * f / fs)
    assert np.max(np.abs(plant_response(d, f) / P(x) - 1)) < 1e-9
    theirs = control.feedback(P, CN)(x)
    assert np.max(np.abs(process_sensitivity(d, f) / theirs - 1)) < 1e-4   # one expanded polynomial near z = 1
    assert process_sensitivity(d, [0.0])[0] == 0.0
    meas = 1.1 * plant_response(d, f)                                      # a measured plant replaces the model's
    assert np.max(np.abs(process_sensitivity(d, f, plant=meas) / control.feedback(1.1 * P, CN)(x) - 1)) < 1e-4


def test_delay_costs_phase_and_can_destabilise_the_no_notch_loop():
    pms = [analyse_loop(LoopDesign(NUM, DEN, (), 0.73, 20.0, 20000.0, nd), discrete=True) for nd in (0, 1, 3)]
    assert pms[0].phase_margin_deg > pms[1].phase_margin_deg > pms[2].phase_margin_deg
    assert not pms[2].stable


def test_with_notch_reported_as_it_comes_out():
    # the paper's 39 deg / 72 Hz is not what Eqs. 5, 8, 9 give (see README): ~63 deg / ~41 Hz
    a = analyse_loop(WITH_NOTCH)
    assert 55 < a.phase_margin_deg < 70 and 35 < a.bandwidth_hz < 50


def test_malformed_design_raises():
    with pytest.raises(ValueError):
        LoopDesign(NUM, DEN, (), -1.0, 20.0)
    with pytest.raises(ValueError):
        LoopDesign(NUM, (1.0, float("nan"), 1.0), (), 1.0, 20.0)


def _heavier(m, c, k, gain, r):
    """gain * k / (r m s^2 + c s + k) normalised: the closed form of a mode carrying r times its mass."""
    return np.array([gain * k / (r * m)]), np.array([1.0, c / (r * m), k / (r * m)])


def test_first_mode_scaled_is_the_closed_form_of_a_heavier_mass():
    from piezo_feedback.loop_analysis import first_mode_scaled
    m, c, k = 0.05, 0.05 * 35.6, 0.05 * 3.62e5                    # the paper's mode as m, c, k
    n0, d0 = _heavier(m, c, k, 1.0, 1.0)
    for r in (1.3, 0.7):
        n, d = first_mode_scaled(n0, d0, r)
        nr, dr = _heavier(m, c, k, 1.0, r)
        assert np.allclose(d, dr, rtol=1e-12) and np.allclose(n, nr, rtol=1e-12)
    # a fourth-order model: only the lower pair moves, the DC gain stays
    w2, z2 = 2 * math.pi * 410.0, 0.015
    hi = np.array([1.0, 2 * z2 * w2, w2 * w2])
    n4, d4 = np.convolve(n0, [w2 * w2]), np.convolve(d0, hi)
    n, d = first_mode_scaled(n4, d4, 1.5)
    nr, dr = _heavier(m, c, k, 1.0, 1.5)
    assert np.allclose(np.sort_complex(np.roots(d)), np.sort_complex(np.r_[np.roots(dr), np.roots(hi)]), rtol=1e-9)
    assert n[0] / d[-1] == pytest.approx(n4[0] / d4[-1], rel=1e-12)
    with pytest.raises(ValueError, match="no resonance"):
        first_mode_scaled([1.0], [1.0, 3.0, 2.0], 1.2)              # real poles only
    with pytest.raises(ValueError):
        first_mode_scaled(n0, d0, 0.0)


@pytest.mark.parametrize("kp, ki", [(0.73, 280.0), (0.35, 455.0)])
def test_mass_tolerance_edges_are_where_python_control_finds_the_loop_unstable(kp, ki):
    """The edges come from our characteristic polynomial; python-control's closed-loop poles of the
    closed-form heavier (lighter) plant must be stable just inside them and unstable just outside."""
    from piezo_feedback.loop_analysis import mass_tolerance
    m, c, k = 0.05, 0.05 * 35.6, 0.05 * 3.62e5
    design = LoopDesign(NUM, DEN, (NOTCH,), kp, ki, 20000.0, 2)
    t = mass_tolerance(design)
    assert t["f_identified_hz"] == pytest.approx(math.sqrt(3.62e5) / (2 * math.pi), rel=1e-9)
    edges = [r for r in (t["mass_ratio_max"], t["mass_ratio_min"]) if r is not None]
    assert t["mass_ratio_max"] is not None and 1.0 < t["mass_ratio_max"] < 1.5
    for r_edge in edges:
        for r, stable in ((r_edge ** 0.999, True), (r_edge ** 1.001, False)):
            num, den = _heavier(m, c, k, NUM[0] / 3.62e5, r)
            poles = control.poles(control.feedback(_control_tf(LoopDesign(num, den, (NOTCH,), kp, ki, 20000.0, 2),
                                                               dt=True), 1))
            assert bool(np.all(np.abs(poles) < 1)) == stable, (r_edge, r)
    assert t["f_low_hz"] == pytest.approx(t["f_identified_hz"] / math.sqrt(t["mass_ratio_max"]), rel=1e-12)
    assert t["f_shift_down_pct"] == pytest.approx(100 * (1 - t["f_low_hz"] / t["f_identified_hz"]), rel=1e-12)
    with pytest.raises(ValueError, match="unstable on the model"):
        mass_tolerance(LoopDesign(NUM, DEN, (), 0.73, 20.0, 20000.0, 3))


def test_describe_tolerance_says_each_edge_or_that_the_scan_ended_stable():
    from piezo_feedback.loop_analysis import describe_tolerance
    both = {"f_shift_down_pct": 3.54, "f_shift_up_pct": 29.6, "scanned_mass_ratio": [0.25, 4.0]}
    assert describe_tolerance(both) == "-3.5 % to +29.6 %"
    assert describe_tolerance(dict(both, f_shift_up_pct=None)) == "-3.5 % to > +100 %"
    assert describe_tolerance(dict(both, f_shift_down_pct=None, scanned_mass_ratio=[0.5, 2.0])) == "< -29 % to +29.6 %"
    assert describe_tolerance({"error": "the loop is unstable on the model itself"}) == "unstable on the model"
    assert describe_tolerance(None) == "--"


def test_pi_tuning_does_not_rest_on_a_stability_verdict_below_root_finding_precision():
    """The model identified on ``rate_dependent`` with a 0.5 nm sensor: with the tuning's search
    starting at ki = 1e-6 the integrator's closed-loop pole sat 8e-12 inside the unit circle, below
    what the characteristic polynomial's roots resolve (about 1e-9 there), so the stability verdict
    flipped from kp to kp and on this model every kp came out unstable: no gains. The search now
    starts at ``KI_FLOOR``; the gains it finds meet the target on python-control's loop, and equal
    those of a model differing in the seventh digit."""
    from piezo_ident.design import KI_FLOOR, tune_pi
    num, den = [364976.43277359], [1.0, 3.82552851e+01, 3.61608296e+05]
    notch = NotchParams(zeta_n=0.0318084315, f_n_hz=95.706035039, zeta_d=0.39, f_d_hz=134.92673959632617,
                        k=1.9875469817991402)
    for kp in np.geomspace(0.02, 5.0, 60):       # the floor's verdict agrees with python-control's poles
        d = LoopDesign(num, den, (notch,), float(kp), KI_FLOOR, 20000.0, 2)
        poles = control.poles(control.feedback(_control_tf(d, dt=True), 1))
        assert np.all(np.abs(poles) < 1), kp                     # stable at the floor, every kp
        assert analyse_loop(d, discrete=True, refine=False).stable, kp
    t = tune_pi(num, den, [notch], 20000.0, 2, 45.0)
    near = tune_pi(num, [1.0, 3.825528e+01, 3.616083e+05], [notch], 20000.0, 2, 45.0)
    assert t.kp == near.kp and t.ki == pytest.approx(near.ki, rel=1e-3)
    L = _control_tf(LoopDesign(num, den, (notch,), t.kp, t.ki, 20000.0, 2), dt=True)
    gm, pm, *_ = control.stability_margins(L)
    assert pm == pytest.approx(45.0, abs=0.5) and 20 * math.log10(gm) >= 6.0
    assert np.all(np.abs(control.poles(control.feedback(L, 1))) < 1)


def test_the_loop_the_stage_closes_has_the_hysteresis_gain_in_front_of_g():
    """The PI's output is a voltage; G (identified from the displacement asked of H^-1 to the
    position) takes um.  So H's slope is a gain of the loop.  PI gains tuned for 45 deg on G alone
    (what ``tune_pi`` did before ``plant_gain``) run on the simulated paper stage at rest, 10 s at
    6 um: the sensitivity its white sensor noise shows -- the error's spectrum over its level at high
    frequency, where |S| = 1 -- peaks well above what G alone predicts and stays below the loop with
    the model's mean hysteresis slope in front of G (the design value: the Bouc-Wen's slope at 6 um
    is lower than over the whole range).  Tuned with that gain, python-control's loop with it has the
    45 deg and 6 dB asked for."""
    import dataclasses
    import json
    import scipy.signal
    from piezo_core.model_file import default_model_dict, validate_model
    from piezo_feedback.ilc import LoopTrialRunner, TrialRequest
    from piezo_feedback.loop_analysis import hysteresis_gain_um_per_v, model_design
    from piezo_feedback.runner import LoopRunner, SimulatedPlant
    from piezo_ident.design import tune_pi
    model = validate_model(dict(default_model_dict(), model_version=1))
    lin, notches = model["linear"], [NotchParams(**n) for n in model["notches"]]
    alone = tune_pi(lin["num"], lin["den"], notches, 20000.0, model["loop_delay_samples"], 45.0)
    model = validate_model(dict(model, pi_tuned={"kp": alone.kp, "ki": alone.ki}))
    k = hysteresis_gain_um_per_v(model)
    assert 1.30 < k < 1.38                          # 0-10 V of the paper's Bouc-Wen: about 13.4 um
    design = model_design(model, "pi_tuned")
    assert design.plant_gain == k
    rest = {"kind": "step", "amplitude": 0.0, "offset": 6.0, "t_step_s": 0.3, "ramp_s": 0.2, "transition_s": 0.01,
            "duration_s": 10.5}
    rec = LoopTrialRunner(LoopRunner(SimulatedPlant("paper_stage"), model)).run_trial(
        TrialRequest(json.dumps(rest), "composite_tuned", None, 0.5))
    e = (rec.position_um - rec.reference_um)[10000:]
    f, p = scipy.signal.welch(e - e.mean(), fs=20000.0, nperseg=4096)
    f, p = f[1:], p[1:]

    def sens(d):
        return np.abs(1.0 / (1.0 + open_loop_response(d, f, discrete=True)))

    with_k, g_alone = sens(design), sens(dataclasses.replace(design, plant_gain=1.0))
    high = (f > 2500.0) & (f < 9000.0)
    measured = np.sqrt(p / np.median(p[high] / with_k[high] ** 2))
    band = (f > 20.0) & (f < 1000.0)
    peak = measured[band].max()                     # here 3.50; with k 4.26, G alone 2.64
    assert 1.2 * g_alone[band].max() < peak < 1.05 * with_k[band].max()
    near = band & (with_k > 2.0)                    # around the peak, bin by bin
    assert 0.8 < np.median(measured[near] / with_k[near]) < 1.1
    assert np.median(measured[near] / g_alone[near]) > 1.08
    assert analyse_loop(design, discrete=True).phase_margin_deg < 30.0       # 45 deg on G alone
    tuned = tune_pi(lin["num"], lin["den"], notches, 20000.0, model["loop_delay_samples"], 45.0, plant_gain=k)
    assert tuned.kp < alone.kp and tuned.ki < alone.ki
    L = _control_tf(dataclasses.replace(design, kp=tuned.kp, ki=tuned.ki), dt=True)
    gm, pm, *_ = control.stability_margins(L)
    assert pm == pytest.approx(45.0, abs=0.5) and 20 * math.log10(gm) >= 6.0


def test_pi_tuning_keeps_the_gain_margin_where_it_binds_before_the_phase_margin():
    """The model identified on ``second_mode`` (fourth order, a notch on each mode) with the
    hysteresis' gain: there the 6 dB gain margin binds before the 45 deg phase margin.  The tuning's
    last, refined step used to check the phase margin only and ended 10 % past the gain-margin edge
    (5.2 dB); python-control's loop with the gains it returns has both."""
    from piezo_ident.design import tune_pi
    num, den = [2418483574727.9844], [1.0, 107.88715708876694, 6995617.951942752, 264749093.1583584,
                                      2399811265939.377]
    notches = [NotchParams(zeta_n=0.029922757031, f_n_hz=95.744742226, zeta_d=0.39, f_d_hz=134.98130913876648,
                           k=1.9875469817991402),
               NotchParams(zeta_n=0.013957755964, f_n_hz=409.839556544, zeta_d=0.39, f_d_hz=577.7933972455565,
                           k=1.9875469817991402)]
    k = 1.3394958277944453
    t = tune_pi(num, den, notches, 20000.0, 2, 45.0, plant_gain=k)
    L = _control_tf(LoopDesign(num, den, tuple(notches), t.kp, t.ki, 20000.0, 2, k), dt=True)
    gm, pm, *_ = control.stability_margins(L)
    assert 20 * math.log10(gm) >= 6.0 - 0.01 and pm >= 45.0 - 0.5
    assert t.analysis.gain_margin_db == pytest.approx(6.0, abs=0.05)          # it binds: on the edge
    assert np.all(np.abs(control.poles(control.feedback(L, 1))) < 1)
