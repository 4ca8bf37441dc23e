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


def test_accumulator_equals_the_whole_array_bit_for_bit_whatever_the_blocks():
    """Constant-memory metrics: any split into blocks gives compute_metrics' bits; against numpy's
    two-pass formulas to 1e-12 relative."""
    from piezo_core.metrics import MetricsAccumulator
    rng = np.random.default_rng(7)
    e = rng.normal(0.0, 0.01, 50000) + 0.003 * np.sin(np.arange(50000) / 300.0)
    whole = compute_metrics(e, settle_samples=1234)
    for sizes in ([1000], [1], [4096], [777, 5000, 3], list(rng.integers(1, 9000, 40))):
        acc = MetricsAccumulator(1234)
        first = 0
        k = 0
        while first < e.size:
            n = int(sizes[k % len(sizes)])
            acc.add(first, e[first:first + n])
            first += n
            k += 1
        assert acc.result() == whole, sizes
    ew = e[1234:]
    assert whole.e_rms_um == pytest.approx(np.sqrt(np.mean(ew * ew)), rel=1e-12)
    assert whole.e_pv_um == ew.max() - ew.min() and whole.e_max_abs_um == np.abs(ew).max()
    assert (whole.first_sample, whole.n_samples) == (1234, e.size - 1234)


def test_accumulator_gaps_order_and_bad_values():
    from piezo_core.metrics import MetricsAccumulator
    acc = MetricsAccumulator(0)
    acc.add(0, [1.0, -1.0])
    acc.add(10, [2.0])                                  # a lost block: skipped, not an error
    m = acc.result()
    assert (m.n_samples, m.e_pv_um, m.e_max_abs_um) == (3, 3.0, 2.0)
    assert m.e_rms_um == pytest.approx(math.sqrt(6.0 / 3))
    with pytest.raises(ValueError, match="out of order"):
        acc.add(5, [0.0])
    with pytest.raises(ValueError, match="non-finite"):
        acc.add(20, [np.nan])
    with pytest.raises(ValueError, match="no error samples"):
        MetricsAccumulator(5).result()
