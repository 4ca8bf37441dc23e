"""PI controller (paper Eq. 9) with limits, slew, anti-windup and bumpless reset."""
import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from piezo_feedback.pi import FLAG_SATURATED, FLAG_SLEW_LIMITED, PIController, PIParams

FS = 20000.0
T = 1 / FS


def test_unsaturated_pi_is_kp_plus_ki_T_over_z_minus_1():
    p = PIParams(0.73, 280.0, FS, -1e9, 1e9)
    e = np.random.default_rng(0).standard_normal(4000) * 0.1
    u = PIController(p, u0_v=0.0).process(e)
    ref = scipy.signal.lfilter([0.73, 280.0 * T - 0.73], [1.0, -1.0], e)
    assert_allclose(u, ref, rtol=0, atol=1e-12)


def test_frequency_response_approaches_continuous_pi():
    b, a = [0.73, 280.0 * T - 0.73], [1.0, -1.0]
    for f in (1.0, 10.0, 100.0):
        _, h = scipy.signal.freqz(b, a, worN=[f], fs=FS)
        c = 0.73 + 280.0 / (2j * math.pi * f)
        assert abs(h[0] / c - 1) < 0.01


def test_limits_and_flags():
    p = PIParams(1.0, 0.0, FS, 0.0, 10.0, slew_rate_v_per_s=1000.0)
    pi = PIController(p, u0_v=5.0)
    u = pi.step(100.0)
    assert u == pytest.approx(5.0 + 1000.0 * T)
    assert pi.last_flags & FLAG_SLEW_LIMITED and pi.last_flags & FLAG_SATURATED
    out, flags = pi.process(np.full(20000, 100.0), return_flags=True)
    assert out.max() == 10.0 and np.all(np.diff(out) <= 1000.0 * T + 1e-12)


@pytest.mark.parametrize("mode", ["conditional", "back_calculation"])
def test_anti_windup_limits_integral_growth_and_recovers_fast(mode):
    p_aw = PIParams(0.5, 200.0, FS, 0.0, 10.0, anti_windup=mode)
    p_none = PIParams(0.5, 200.0, FS, 0.0, 10.0, anti_windup="none")
    e = np.r_[np.full(20000, 5.0), np.full(4000, -1.0)]  # long saturation, then reversal
    u_aw = PIController(p_aw, 0.0).process(e)
    u_none = PIController(p_none, 0.0).process(e)
    # after the reversal the protected controller leaves the upper limit far sooner
    leave_aw = np.argmax(u_aw[20000:] < 9.99)
    leave_none = np.argmax(u_none[20000:] < 9.99) if np.any(u_none[20000:] < 9.99) else 4000
    assert leave_aw < 0.2 * leave_none


def test_bumpless_reset_continues_the_present_command():
    p = PIParams(0.73, 280.0, FS, 0.0, 10.0)
    pi = PIController(p)
    pi.reset_bumpless(4.2, e_um=0.3, u_ff_v=0.5)
    assert pi.step(0.3, 0.5) == pytest.approx(4.2, abs=1e-12)


@pytest.mark.parametrize("kw, msg", [(dict(kp=-1, ki=0), "kp"), (dict(kp=1, ki=float("nan")), "ki"),
                                     (dict(kp=1, ki=1, u_min_v=5, u_max_v=1), "u_min"),
                                     (dict(kp=1, ki=1, anti_windup="magic"), "anti_windup"),
                                     (dict(kp=1, ki=1, slew_rate_v_per_s=0), "slew")])
def test_malformed_parameters_raise(kw, msg):
    with pytest.raises(ValueError, match=msg):
        PIParams(**kw)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=200),
       st.sampled_from(["none", "conditional", "back_calculation"]))
def test_property_limits_never_exceeded(es, mode):
    p = PIParams(0.73, 280.0, FS, 0.0, 10.0, slew_rate_v_per_s=5000.0, anti_windup=mode)
    e = np.array(es)
    a = PIController(p, 3.0)
    u = a.process(e)
    assert np.all((u >= 0.0) & (u <= 10.0))
    assert np.all(np.abs(np.diff(np.r_[3.0, u])) <= 5000.0 * T * (1 + 1e-12))
