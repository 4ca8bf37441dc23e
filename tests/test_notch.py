"""Notch filter (paper Eq. 8): design, discretisation accuracy, filtering against scipy."""
import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from piezo_feedback.notch import NotchFilter, NotchParams, notch_sos, notch_tf, unit_dc_gain

PAPER = NotchParams(zeta_n=0.03, f_n_hz=95.76, zeta_d=0.39, f_d_hz=135.0)
FS = 20000.0


def test_default_gain_is_unit_dc():
    assert PAPER.k == pytest.approx((135.0 / 95.76) ** 2, rel=1e-12)
    b, a = notch_tf(PAPER)
    assert np.polyval(b, 0) / np.polyval(a, 0) == pytest.approx(1.0, rel=1e-12)
    assert unit_dc_gain(100, 200) == pytest.approx(4.0)


@pytest.mark.parametrize("sections", [[PAPER], [PAPER, NotchParams(0.02, 1450.0, 0.3, 1800.0)]])
def test_discrete_response_matches_eq8_to_1khz(sections):
    f = np.linspace(0.5, 1000.0, 4000)
    nf = NotchFilter(sections, FS)
    hd = nf.freqresp(f)
    s = 2j * math.pi * f
    hc = np.ones_like(s)
    for p in sections:
        b, a = notch_tf(p)
        hc *= np.polyval(b, s) / np.polyval(a, s)
    db = 20 * np.log10(np.abs(hd) / np.abs(hc))
    deg = np.degrees(np.angle(hd / hc))
    assert np.max(np.abs(db)) < 0.1
    assert np.max(np.abs(deg)) < 1.0


def test_notch_frequency_is_exact_after_prewarping():
    hd = NotchFilter([PAPER], FS).freqresp([PAPER.f_n_hz])[0]
    b, a = notch_tf(PAPER)
    s = 2j * math.pi * PAPER.f_n_hz
    assert abs(hd) == pytest.approx(abs(np.polyval(b, s) / np.polyval(a, s)), rel=1e-9)


def test_sos_matches_scipy_freqz_and_sosfilt():
    sos = notch_sos([PAPER], FS)
    f = np.array([1.0, 50.0, 95.76, 135.0, 500.0])
    _, h = scipy.signal.sosfreqz(sos, worN=f, fs=FS)
    assert_allclose(NotchFilter([PAPER], FS).freqresp(f), h, rtol=1e-9, atol=1e-12)
    x = np.random.default_rng(1).standard_normal(5000)
    assert_allclose(NotchFilter([PAPER], FS).process(x), scipy.signal.sosfilt(sos, x), rtol=0, atol=1e-12)


def test_state_continues_like_sosfilt_zi():
    x = np.random.default_rng(2).standard_normal(3000)
    nf = NotchFilter([PAPER, PAPER], FS)
    nf.process(x[:1000])
    y2, _ = scipy.signal.sosfilt(nf.sos, x[1000:], zi=nf.get_state())
    assert_allclose(nf.process(x[1000:]), y2, rtol=0, atol=1e-12)


def test_steady_state_reset():
    nf = NotchFilter([PAPER], FS)
    nf.reset(3.0)
    assert_allclose(nf.process(np.full(10, 3.0)), 3.0, rtol=1e-12)


def test_empty_cascade_is_identity():
    nf = NotchFilter([], FS)
    x = np.arange(5.0)
    assert np.array_equal(nf.process(x), x)


@pytest.mark.parametrize("kw", [dict(zeta_n=0.03, f_n_hz=-1, zeta_d=0.39, f_d_hz=135),
                                dict(zeta_n=0.03, f_n_hz=95, zeta_d=0.0, f_d_hz=135),
                                dict(zeta_n=float("inf"), f_n_hz=95, zeta_d=0.39, f_d_hz=135)])
def test_malformed_notch_parameters_raise(kw):
    with pytest.raises(ValueError):
        NotchParams(**kw)


def test_notch_above_nyquist_raises():
    with pytest.raises(ValueError, match="Nyquist"):
        notch_sos([NotchParams(0.03, 12000.0, 0.3, 13000.0)], FS)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=300))
def test_property_finite_for_any_input(xs):
    one = NotchFilter([PAPER], FS).process(np.array(xs))
    assert np.all(np.isfinite(one))
