"""Simulated stage: physics, noise, quantisation, delay, limits, determinism."""
import math

import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from piezo_core.stage import SimulatedStage, StageParams, gauss_noise, load_stage_profile
from reference_impl import RefStage, gauss

PAPER = load_stage_profile("paper_stage")


def test_profile_loads_with_paper_values():
    bw = PAPER.bouc_wen
    assert (bw.alpha, bw.beta, bw.gamma, bw.d) == (0.78, 0.009, 0.007, 2.0)
    w = 2 * math.pi * PAPER.modes[0].f_n_hz
    assert w * w == pytest.approx(3.62e5, rel=1e-4)
    assert 2 * PAPER.modes[0].zeta * w == pytest.approx(35.6, rel=1e-4)
    assert PAPER.delay_samples >= 1


def test_noise_is_the_counter_based_normal_of_the_reference():
    for k in (0, 1, 2, 3, 12345, 2**40 + 1):
        assert gauss_noise(7, k) == pytest.approx(gauss(7, k), abs=0, rel=1e-15)
    z = np.array([gauss_noise(3, k) for k in range(200000)])
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 0.01


def _reference_run(params, u):
    """The measurement after each command, sample by sample from the reference stage."""
    ref = RefStage(params)
    out = []
    for uk in u:
        ref.advance(uk)
        out.append(ref.measure())
    return out


def test_stage_matches_reference_implementation_without_quantisation():
    p = PAPER.with_changes(dac_bits=0, adc_bits=0)
    u = 3 + 2 * np.sin(2 * np.pi * 30 * np.arange(4000) / 20000)
    assert_allclose(SimulatedStage(p).process(u), _reference_run(p, u), rtol=0, atol=1e-12)


@pytest.mark.parametrize("profile", ["play_hysteresis", "rate_dependent", "second_mode", "payload", "realistic"])
def test_profiles_beyond_the_model_match_the_reference_implementation(profile):
    p = load_stage_profile(profile).with_changes(dac_bits=0, adc_bits=0)
    t = np.arange(6000) / 20000
    u = 4 + 3 * np.sin(2 * np.pi * 60 * t) * np.minimum(1, t / 0.05) + 1.5 * np.sin(2 * np.pi * 7 * t)
    assert_allclose(SimulatedStage(p).process(u), _reference_run(p, u), rtol=0, atol=1e-11)


def _loop_width(params, f_hz, cycles=12):
    """Largest gap between the descending and ascending branches of the quasi-static output
    (dynamics pushed to 8 kHz) over a 0-10 V sine, in um."""
    p = params.with_changes(noise_std_um=0.0, creep_gain=0.0, delay_samples=0, dac_bits=0, adc_bits=0,
                            amp_slew_v_per_s=1e9, modes=[{"f_n_hz": 8000.0, "zeta": 0.7}], payload=None)
    n = int(20000 / f_hz)
    t = np.arange(cycles * n) / 20000
    u = 5 - 5 * np.cos(2 * np.pi * f_hz * t)
    x = SimulatedStage(p).process(u, return_true=True)[1][-n:]
    u = u[-n:]
    up = np.arange(n) < n // 2
    grid = np.linspace(1, 9, 81)
    xu = np.interp(grid, u[up], x[up])
    xd = np.interp(grid, u[~up][::-1], x[~up][::-1])
    return float(np.max(xd - xu))


def test_rate_dependent_loop_widens_with_frequency_and_play_loop_is_asymmetric():
    rd = load_stage_profile("rate_dependent")
    ratios = [_loop_width(rd, f) / _loop_width(rd.with_changes(rate_dependence=None), f) for f in (1, 40, 100, 150)]
    assert ratios[0] == pytest.approx(1.0, abs=0.02)
    assert ratios[1] < ratios[2] < ratios[3] and ratios[3] > 1.6
    play = load_stage_profile("play_hysteresis")
    assert _loop_width(play, 1) > 2 * _loop_width(PAPER, 1)
    symmetric = play.with_changes(hysteresis=dict(play.to_dict()["hysteresis"], down_ratio=1.0))
    # asymmetric thresholds: the turning points differ from the symmetric operator's
    assert abs(_loop_width(play, 1) - _loop_width(symmetric, 1)) > 0.01


def test_payload_lowers_the_first_mode_by_the_mass_ratio():
    p = load_stage_profile("payload")
    num, den = p.linear_tf()
    poles = np.roots(den)
    f = np.sort(np.abs(poles)) / (2 * math.pi)
    m, dm = p.payload.moving_mass_kg, p.payload.payload_kg
    assert f[0] == pytest.approx(PAPER.modes[0].f_n_hz * math.sqrt(m / (m + dm)), rel=1e-9)
    # same stiffness: the static gain is unchanged; same damping coefficient c = 2 zeta w m
    assert num[-1] / den[-1] == pytest.approx(1.0, rel=1e-12)
    w0, w1 = 2 * math.pi * PAPER.modes[0].f_n_hz, 2 * math.pi * f[0]
    zeta1 = -np.real(poles[np.argmin(np.abs(poles))]) / w1
    assert 2 * zeta1 * w1 * (m + dm) == pytest.approx(2 * PAPER.modes[0].zeta * w0 * m, rel=1e-9)


def test_static_gain_includes_creep():
    p = PAPER.with_changes(noise_std_um=0.0, adc_bits=0, dac_bits=0)
    st = SimulatedStage(p)
    y = st.process(np.full(int(20 * 20000), 5.0))   # 20 s >> creep tau
    h = st.hysteresis_um
    assert y[-1] == pytest.approx((2.0 * 5.0 - h) * (1 + p.creep_gain), rel=1e-6)


def test_linear_part_frequency_response():
    # small-signal around 5 V with hysteresis off equals the ZOH of the modes' transfer function
    p = PAPER.with_changes(noise_std_um=0.0, adc_bits=0, dac_bits=0, delay_samples=0, creep_gain=0.0,
                           amp_slew_v_per_s=1e9,
                           bouc_wen={"alpha": 0.78, "beta": 0.0, "gamma": 0.0, "d": 2.0})
    num, den = p.linear_tf()
    bz, az, _ = scipy.signal.cont2discrete((num, den), p.dt_s, method="zoh")
    u = np.random.default_rng(0).standard_normal(20000) * 0.1 + 5.0
    st = SimulatedStage(p, v0_v=5.0)
    y = st.process(u)
    lin = scipy.signal.lfilter(np.squeeze(bz), az, (2.0 - 0.78) * (u - 5.0))
    # step(u_k) returns the measurement after u_k was applied: lfilter's output one sample later
    assert_allclose(y[:-1] - 2.0 * 5.0, lin[1:], rtol=0, atol=1e-9)   # at rest: h = 0, y = d v0


def test_delay_quantisation_and_slew():
    p = PAPER.with_changes(noise_std_um=0.0)
    st = SimulatedStage(p, v0_v=0.0)
    y = st.process(np.r_[np.zeros(5), np.full(100, 10.0)])
    lsb = 50.0 / (2 ** 24 - 1)
    assert_allclose(((y + 25.0) / lsb) % 1.0 * 0, 0)  # on the ADC grid
    frac = ((y + 25.0) / lsb) - np.round((y + 25.0) / lsb)
    assert np.max(np.abs(frac)) < 1e-6
    # delay: the command at sample 5 reaches the amplifier at sample 5 + delay
    st2 = SimulatedStage(p, v0_v=0.0)
    vs = []
    for uk in np.r_[np.zeros(5), np.full(10, 10.0)]:
        st2.step(uk)
        vs.append(st2.amplifier_voltage_v)
    first = int(np.argmax(np.array(vs) > 0))
    assert first == 5 + p.delay_samples
    assert vs[first] == pytest.approx(p.amp_slew_v_per_s * p.dt_s)   # slew-limited amplifier


def test_deterministic_and_seeded():
    u = 4 + np.sin(np.arange(3000) * 0.01)
    a = SimulatedStage(PAPER).process(u)
    assert np.array_equal(SimulatedStage(PAPER).process(u), a)
    other = SimulatedStage(PAPER.with_changes(seed=2)).process(u)
    assert not np.array_equal(other, a)


def test_a_noise_stream_is_the_seed_offset_and_a_reset_keeps_it():
    """set_noise_stream(s) = a stage whose profile seed is seed + s (mod 2**53), from the next
    sample on; 0 is the profile's own stream; reset() keeps the stream (the emulator sets it at START)."""
    from piezo_core.stage import noise_stream
    u = 4 + np.sin(np.arange(3000) * 0.01)
    s = noise_stream("lc-feedfacecafebeef")
    ref = SimulatedStage(PAPER.with_changes(seed=(PAPER.seed + s) % 2 ** 53)).process(u)
    st = SimulatedStage(PAPER)
    st.set_noise_stream(s)
    assert np.array_equal(st.process(u), ref)
    st.reset()
    assert np.array_equal(st.process(u), ref)
    st.set_noise_stream(0)
    st.reset()
    assert np.array_equal(st.process(u), SimulatedStage(PAPER).process(u))
    big = SimulatedStage(PAPER.with_changes(seed=2 ** 53 - 1))
    big.set_noise_stream(3)                               # wraps: seed 2
    assert np.array_equal(big.process(u), SimulatedStage(PAPER.with_changes(seed=2)).process(u))
    with pytest.raises(ValueError, match="64-bit"):
        st.set_noise_stream(-1)


def test_malformed_profiles_raise():
    with pytest.raises(ValueError, match="delay_samples"):
        PAPER.with_changes(delay_samples=1000)
    with pytest.raises(ValueError, match="unknown stage profile keys"):
        StageParams.from_dict({"colour": "blue"})
    with pytest.raises(ValueError, match="cannot read"):
        load_stage_profile("/nonexistent/stage.yaml")
    with pytest.raises(ValueError, match="non-finite"):
        SimulatedStage(PAPER).process([1.0, float("inf")])
    with pytest.raises(ValueError, match="hysteresis kind"):
        PAPER.with_changes(hysteresis={"kind": "preisach"})
    with pytest.raises(ValueError, match="ascending"):
        PAPER.with_changes(hysteresis={"kind": "prandtl_ishlinskii", "thresholds_v": [1.0, 0.5],
                                       "weights_um_per_v": [1.0, 0.1]})
    with pytest.raises(ValueError, match="as many weights"):
        PAPER.with_changes(hysteresis={"kind": "prandtl_ishlinskii", "thresholds_v": [0.0, 0.5],
                                       "weights_um_per_v": [1.0]})
    with pytest.raises(ValueError, match="rate gain"):
        PAPER.with_changes(rate_dependence={"gain_s_per_v": -1.0})
    with pytest.raises(ValueError, match="moving_mass"):
        PAPER.with_changes(payload={"moving_mass_kg": 0.0, "payload_kg": 0.01})
    with pytest.raises(ValueError, match="payload"):
        PAPER.with_changes(payload={"mass": 1.0})


def test_derived_profile_merges_nested_changes_and_validates(tmp_path):
    from piezo_core.stage import write_derived_profile
    p = write_derived_profile("payload", str(tmp_path / "light.yaml"), "payload_light",
                              {"payload": {"payload_kg": 0.003}, "seed": 11}, "a 3 g sample")
    st, base = load_stage_profile(p), load_stage_profile("payload")
    assert st.name == "payload_light" and st.seed == 11
    assert st.payload.payload_kg == 0.003 and st.payload.moving_mass_kg == base.payload.moving_mass_kg
    assert st.effective_modes[0].f_n_hz == pytest.approx(base.modes[0].f_n_hz * math.sqrt(0.05 / 0.053), rel=1e-12)
    assert st.modes == base.modes and st.bouc_wen == base.bouc_wen
    assert "a 3 g sample" in open(p).readline()
    with pytest.raises(ValueError, match="payload"):
        write_derived_profile("payload", str(tmp_path / "bad.yaml"), "bad", {"payload": {"payload_kg": -1.0}})
    assert not (tmp_path / "bad.yaml").exists()
    with pytest.raises(ValueError, match="mapping"):
        write_derived_profile("payload", str(tmp_path / "bad.yaml"), "bad", [1, 2])
