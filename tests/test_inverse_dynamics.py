"""Inverse dynamics G^-1 (paper Eqs. 6-7) and the composed feed-forward."""
import math

import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from piezo_core.model_file import default_model_dict
from piezo_core.signals import Chirp, Sine
from piezo_feedforward.feedforward import FeedForward
from piezo_feedforward.inverse_dynamics import InverseDynamics, inverse_dynamics_epsilon_sos

NUM, DEN = [3.62e5], [1.0, 35.6, 3.62e5]
FS = 20000.0


def test_exact_form_equals_the_inverse_frequency_response():
    for f in (10.0, 40.0, 70.0, 95.0):
        sig = Sine(f, 1.0, 0.0, duration_s=0.2)
        pos, vel, acc = sig.evaluate()
        w = InverseDynamics(NUM, DEN, "exact").process(pos, vel, acc)
        Ginv = np.polyval(DEN, 2j * math.pi * f) / NUM[0]
        t = sig.times()
        expected = abs(Ginv) * np.sin(2 * math.pi * f * t + np.angle(Ginv))
        assert_allclose(w, expected, rtol=0, atol=1e-9 * abs(Ginv))


def test_exact_form_then_plant_returns_reference():
    # lsim of G on G^-1 (exact) of a chirp returns the chirp after the transient
    sig = Chirp(1.0, 80.0, 1.0, 0.0, duration_s=1.0)
    pos, vel, acc = sig.evaluate()
    w = InverseDynamics(NUM, DEN, "exact").process(pos, vel, acc)
    t = sig.times()
    _, y, _ = scipy.signal.lsim((NUM, DEN), w, t, X0=None, interp=True)
    # the exact inverse needs matching initial conditions; compare after the natural response decays
    assert np.max(np.abs(y[int(0.5 * FS):] - pos[int(0.5 * FS):])) < 5e-3


def test_epsilon_form_matches_its_continuous_definition():
    eps = 1e-4
    sos = inverse_dynamics_epsilon_sos(NUM, DEN, eps, FS)
    f = np.logspace(0, np.log10(300.0), 50)   # the reference band; bilinear warping grows beyond
    _, hd = scipy.signal.sosfreqz(sos, worN=f, fs=FS)
    s = 2j * math.pi * f
    hc = np.polyval(DEN, s) / (NUM[0] * (eps * s + 1) ** 2)
    assert_allclose(np.abs(hd), np.abs(hc), rtol=2e-3)
    assert_allclose(np.unwrap(np.angle(hd)), np.unwrap(np.angle(hc)), atol=math.radians(0.5))


def test_epsilon_form_is_stable_and_unit_dc():
    g = InverseDynamics(NUM, DEN, "epsilon", 1e-4)
    y = g.process(np.ones(20000))
    assert_allclose(y[-1], 1.0, rtol=1e-9)
    assert g.dc_gain == pytest.approx(1.0)


def test_malformed_input_errors_are_clear():
    with pytest.raises(ValueError, match="derivative"):
        InverseDynamics(NUM, DEN, "exact").process(np.zeros(3))
    with pytest.raises(ValueError, match="right half plane"):
        InverseDynamics([1.0, -5.0], DEN, "epsilon")
    with pytest.raises(ValueError, match="proper"):
        InverseDynamics([1.0, 0, 0, 0], DEN, "epsilon")
    with pytest.raises(ValueError, match="method"):
        InverseDynamics(NUM, DEN, "paper")


def test_feedforward_blocks_equal_one_call_and_must_be_contiguous():
    m = default_model_dict()
    sig = Sine(40.0, 2.0, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.05)
    r1, u1 = FeedForward(m).compute(sig, 0, sig.n_samples)
    ff = FeedForward(m)
    parts = [ff.compute(sig, a, b - a) for a, b in [(0, 1000), (1000, 1001), (1001, sig.n_samples)]]
    assert np.array_equal(np.concatenate([p[1] for p in parts]), u1)
    assert np.array_equal(np.concatenate([p[0] for p in parts]), r1)
    with pytest.raises(ValueError, match="contiguous"):
        ff.compute(sig, 5, 10)
