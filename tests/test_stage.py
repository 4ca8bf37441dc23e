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


def test_stage_matches_reference_implementation_without_quantisation():
    p = PAPER.with_changes(dac_bits=0, adc_bits=0)
    u = 3 + 2 * np.sin(2 * np.pi * 30 * np.arange(4000) / 20000)
    st = SimulatedStage(p)
    y = st.process(u)
    ref = RefStage(p)
    yr = []
    for uk in u:
        ref.advance(uk)
        yr.append(ref.measure())
    assert_allclose(y, yr, rtol=0, atol=1e-12)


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


def test_malformed_profiles_raise():
    with pytest.raises(ValueError, match="delay_samples"):
        PAPER.with_changes(delay_samples=1000)
    with pytest.raises(ValueError, match="unknown stage profile keys"):
        StageParams.from_dict({"colour": "blue"})
    with pytest.raises(ValueError, match="cannot read"):
        load_stage_profile("/nonexistent/stage.yaml")
    with pytest.raises(ValueError, match="non-finite"):
        SimulatedStage(PAPER).process([1.0, float("inf")])
