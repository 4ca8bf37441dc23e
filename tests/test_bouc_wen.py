"""Bouc-Wen model (paper Eq. 1/3) against closed forms and against itself."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from piezo_core.bouc_wen import BoucWen, BoucWenParams, bouc_wen_fitness_many, bouc_wen_response_many, fitness_eq2
from piezo_core.signals import Sine

PAPER = BoucWenParams(0.78, 0.009, 0.007, 2.0)


def test_linear_case_is_exact():
    # beta = gamma = 0: h = alpha (V - V0), y = (d - alpha) V
    p = BoucWenParams(0.78, 0.0, 0.0, 2.0)
    v = np.linspace(0, 10, 1001)
    y = BoucWen(p).process(v)
    assert_allclose(y, (2.0 - 0.78) * v, rtol=0, atol=1e-12)


def test_monotonic_loading_matches_closed_form():
    # dV > 0 and h >= 0: dh/dV = alpha - (beta + gamma) h  ->  h = alpha/s (1 - exp(-s V))
    v = np.linspace(0, 10, 200001)
    y = BoucWen(PAPER).process(v)
    s = PAPER.beta + PAPER.gamma
    h = PAPER.alpha / s * (1 - np.exp(-s * v))
    assert_allclose(y, PAPER.d * v - h, rtol=0, atol=2e-5)   # Euler in V, dV = 5e-5 V


def test_rate_independence():
    # the same voltage path at two sample rates gives the same loop (Eq. 3 uses dV only)
    v_fast = Sine(1.0, 5, 5, sample_rate_hz=20000, duration_s=1.0).evaluate()[0]
    y_fast = BoucWen(PAPER, v0_v=v_fast[0]).process(v_fast)
    v_slow = v_fast[::10]
    y_slow = BoucWen(PAPER, v0_v=v_fast[0]).process(v_slow)
    assert_allclose(y_fast[::10], y_slow, atol=2e-3)


def test_hysteresis_loop_is_clockwise_and_bounded():
    v = Sine(1.0, 5, 5, phase_rad=-math.pi / 2, duration_s=3.0).evaluate()[0]
    b = BoucWen(PAPER, v0_v=v[0])
    y = b.process(v)
    assert abs(b.h_um) <= PAPER.h_bound_um
    # last cycle: at V = 5 V the rising branch lies below the falling branch
    last = slice(40000, 60000)
    vv, yy = v[last], y[last]
    rising = np.gradient(vv) > 0
    i_up = np.argmin(np.where(rising, np.abs(vv - 5), np.inf))
    i_dn = np.argmin(np.where(~rising, np.abs(vv - 5), np.inf))
    assert yy[i_dn] - yy[i_up] > 0.3


def test_many_equals_single_and_fitness():
    rng = np.random.default_rng(7)
    v = Sine(1.0, 4, 5, duration_s=2.0).evaluate()[0]
    theta = np.column_stack([rng.uniform(0.5, 1, 9), rng.uniform(0.005, 0.02, 9), rng.uniform(0, 0.005, 9),
                             rng.uniform(1.5, 2.5, 9)])
    Y = bouc_wen_response_many(theta, v)
    for i in range(9):
        y = BoucWen(BoucWenParams.from_array(theta[i]), v0_v=v[0]).process(v)
        assert_allclose(Y[i], y, rtol=0, atol=1e-12)
    y_exp = Y[0] + 0.01 * rng.standard_normal(v.size)
    f = bouc_wen_fitness_many(theta, v, y_exp)
    ref = [fitness_eq2(y_exp, Y[i]) for i in range(9)]
    assert_allclose(f, ref, rtol=1e-10)


@pytest.mark.parametrize("kw, msg", [
    (dict(alpha=-1, beta=0.01, gamma=0, d=2), "alpha"),
    (dict(alpha=1, beta=float("nan"), gamma=0, d=2), "beta"),
    (dict(alpha=1, beta=0.01, gamma=0.02, d=2), "gamma"),
    (dict(alpha=1, beta=0.01, gamma=0, d=0), "d"),
])
def test_malformed_parameters_raise(kw, msg):
    with pytest.raises(ValueError, match=msg):
        BoucWenParams(**kw)


def test_malformed_records_raise():
    with pytest.raises(ValueError, match="non-finite"):
        BoucWen(PAPER).process([0.0, np.nan])
    with pytest.raises(ValueError, match="differ in length"):
        bouc_wen_fitness_many(PAPER.as_array(), np.zeros(10), np.ones(9))
    with pytest.raises(ValueError, match="shape"):
        bouc_wen_fitness_many(np.ones((3, 3)), np.zeros(10), np.ones(10))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=1, max_size=200))
def test_property_h_stays_bounded(vs):
    b = BoucWen(PAPER)
    y = b.process(np.array(vs))
    assert np.all(np.isfinite(y))
    # from h = 0 the bound alpha/(beta+gamma) holds while (beta+gamma)|dV| <= 1 (here <= 0.32)
    assert abs(b.h_um) <= PAPER.h_bound_um * (1 + 1e-12)
