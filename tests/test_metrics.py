"""Metrics of Sect. 4.1 against closed forms."""
import math

import numpy as np
import pytest

from piezo_core.metrics import compute_metrics, e_max_abs, e_pv, e_rms, steady_state_window, tracking_error


def test_sine_error_closed_forms():
    t = np.arange(20000) / 20000.0
    x_d = 3.0 * np.sin(2 * math.pi * 40 * t)
    x = x_d + 0.1 * np.sin(2 * math.pi * 40 * t + 1.0)
    e = tracking_error(x, x_d)
    # sampled at 20 kHz the peaks are missed by at most 1 - cos(pi 40/20000) = 2e-5 (relative)
    assert e_pv(e) == pytest.approx(0.2, rel=2e-5)
    assert e_rms(e) == pytest.approx(0.1 / math.sqrt(2), rel=1e-9)
    assert e_max_abs(e) == pytest.approx(0.1, rel=2e-5)


def test_sign_is_x_minus_xd():
    assert tracking_error([2.0], [1.0])[0] == 1.0


def test_window():
    e = np.r_[np.full(100, 50.0), np.zeros(900)]
    m = compute_metrics(e, n_samples=900)
    assert m.e_pv_um == 0 and m.first_sample == 100 and m.n_samples == 900
    assert steady_state_window(1000, None, 200) == slice(200, 1000)
    with pytest.raises(ValueError):
        steady_state_window(1000, 2000)
    with pytest.raises(ValueError, match="non-finite"):
        e_rms([0.0, float("nan")])
