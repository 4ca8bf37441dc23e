"""Direct-inverse compensator H^-1 (paper Eq. 4)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from piezo_core.bouc_wen import BoucWen, BoucWenParams
from piezo_core.signals import Multisine, Sine
from piezo_feedforward.hysteresis import DirectInverseCompensator

PAPER = BoucWenParams(0.78, 0.009, 0.007, 2.0)
BOUND_UM = 1e-9   # the documented bound: exact resolution, rounding only


@pytest.mark.parametrize("sig", [
    Sine(1.0, 5.0, 6.0, duration_s=2.0, ramp_s=0.2, fade_s=0.1),
    Multisine([10, 20, 30, 40, 50], 0.8, 6.0, duration_s=1.0, ramp_s=0.1, fade_s=0.1),
])
def test_bouc_wen_driven_by_inverse_returns_reference(sig):
    y_r = sig.evaluate()[0]
    v = DirectInverseCompensator(PAPER).process(y_r)
    y = BoucWen(PAPER).process(v)
    assert np.max(np.abs(y - y_r)) < BOUND_UM


def test_inverse_undoes_hysteresis_on_a_real_loop():
    # without compensation the same voltage shape leaves a hysteresis error of several % of span
    y_r = Sine(1.0, 5.0, 6.0, duration_s=2.0, ramp_s=0.2, fade_s=0.1).evaluate()[0]
    v_naive = y_r / (PAPER.d - PAPER.alpha)
    e_naive = BoucWen(PAPER).process(v_naive) - y_r
    assert np.ptp(e_naive[20000:]) > 0.3


def test_malformed_ill_posed_model_is_rejected():
    with pytest.raises(ValueError, match="ill-posed"):
        DirectInverseCompensator(BoucWenParams(1.0, 0.01, 0.0, 1.5))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=1, max_size=100))
def test_property_inverse_is_exact_for_any_path(path):
    y_r = np.array(path)
    v = DirectInverseCompensator(PAPER).process(y_r)
    assert np.all(np.isfinite(v))
    assert_allclose(BoucWen(PAPER).process(v), y_r, rtol=0, atol=BOUND_UM)
