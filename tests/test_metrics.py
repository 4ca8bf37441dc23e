"""Metrics of Sect. 4.1 against closed forms."""
import math

import numpy as np
import pytest

from piezo_core.metrics import (compute_metrics, e_max_abs, e_pv, e_rms, scan_metrics, steady_state_window,
                                step_metrics, tracking_error)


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


def _second_order_step(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta * zeta)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * t))


@pytest.mark.parametrize("zeta, f_n", [(0.3, 100.0), (0.6, 40.0), (0.05, 300.0)])
def test_step_metrics_against_the_second_order_closed_form(zeta, f_n):
    import scipy.optimize
    fs, wn, height, y0 = 20000.0, 2 * math.pi * f_n, 2.0, 1.0
    k0 = 200
    t = np.arange(int(fs * 12 / (zeta * f_n))) / fs
    y = y0 + height * np.where(t >= k0 / fs, _second_order_step(np.maximum(t - k0 / fs, 0), zeta, wn), 0.0)
    m = step_metrics(y, fs, k0, y0, y0 + height, abs_band_um=0.1)
    g = lambda tau, c: _second_order_step(np.array([tau]), zeta, wn)[0] - c  # noqa: E731
    wd = wn * math.sqrt(1 - zeta ** 2)
    t10 = scipy.optimize.brentq(g, 0, math.pi / wd, args=(0.1,))
    t90 = scipy.optimize.brentq(g, 0, math.pi / wd, args=(0.9,))
    dt = 1 / fs
    assert m.rise_time_s == pytest.approx(t90 - t10, abs=0.02 * dt + 1e-4 * (t90 - t10))
    os_exact = math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))
    miss = wn * wn * (1 + os_exact) * (dt / 2) ** 2 / 2       # a sample misses the peak by at most this
    assert 100 * (os_exact - miss) - 1e-9 <= m.overshoot_pct <= 100 * os_exact + 1e-9

    def settle(band):      # the last exit from the band: the extremum envelope, then the crossing
        ext = [j * math.pi / wd for j in range(1, 10000)
               if abs(_second_order_step(np.array([j * math.pi / wd]), zeta, wn)[0] - 1) > band]
        j_last = ext[-1]
        sign = 1.0 if _second_order_step(np.array([j_last]), zeta, wn)[0] > 1 else -1.0
        return scipy.optimize.brentq(lambda tau: sign * g(tau, 1.0) - band, j_last, j_last + math.pi / wd)
    assert m.settling_time_1pct_s == pytest.approx(settle(0.01), abs=0.25 * dt)     # interpolated: within 1/4 sample
    assert m.settling_time_abs_s == pytest.approx(settle(0.1 / height), abs=0.25 * dt)
    # a downward step is the mirror image
    down = step_metrics(2 * y0 - y, fs, k0, y0, y0 - height)
    assert down.rise_time_s == pytest.approx(m.rise_time_s, rel=1e-9)
    assert down.overshoot_pct == pytest.approx(m.overshoot_pct, rel=1e-9)


def test_step_metrics_unsettled_and_bad_input():
    y = np.concatenate([np.zeros(10), np.linspace(0, 1, 50), np.full(40, 1.5)])
    m = step_metrics(y, 1000.0, 10, 0.0, 1.0)
    assert m.settling_time_1pct_s is None and m.overshoot_pct == pytest.approx(50.0)
    with pytest.raises(ValueError, match="no height"):
        step_metrics(y, 1000.0, 10, 1.0, 1.0)
    with pytest.raises(ValueError, match="outside the record"):
        step_metrics(y, 1000.0, 500, 0.0, 1.0)


def test_scan_metrics_percent_and_linear_part():
    t = np.arange(4000) / 20000.0
    r = 2.0 * np.sin(2 * math.pi * 50 * t)
    e = 0.01 * np.cos(2 * math.pi * 50 * t)
    m = scan_metrics(e, r, mask=np.abs(r) < 1.0)
    assert m["range_um"] == pytest.approx(4.0, rel=1e-6)
    assert m["e_rms_pct"] == pytest.approx(100 * 0.01 / math.sqrt(2) / 4.0, rel=1e-3)
    lin = m["linear"]
    assert lin["fraction"] == pytest.approx(1 / 3, abs=4 / 400)       # 4 crossings per 400-sample period
    # |r| < A/2 is where |cos| > sqrt(3)/2: the error's rms there is above the whole record's
    assert lin["e_rms_um"] > m["e_rms_um"]
    with pytest.raises(ValueError, match="does not move"):
        scan_metrics(e, np.ones_like(e))


def test_step_metrics_smoothing_sees_through_sensor_noise():
    fs, zeta, wn = 20000.0, 0.5, 2 * math.pi * 200.0
    t = np.arange(8000) / fs
    k0 = 400
    clean = 5 + 2 * np.where(t >= k0 / fs, _second_order_step(np.maximum(t - k0 / fs, 0), zeta, wn), 0.0)
    noisy = clean + 0.01 * np.random.default_rng(5).standard_normal(t.size)
    exact = step_metrics(clean, fs, k0, 5.0, 7.0)
    raw = step_metrics(noisy, fs, k0, 5.0, 7.0)
    smooth = step_metrics(noisy, fs, k0, 5.0, 7.0, smooth_samples=20)
    assert raw.settling_time_1pct_s > 5 * exact.settling_time_1pct_s       # noise leaves the 2-sigma band
    assert smooth.settling_time_1pct_s == pytest.approx(exact.settling_time_1pct_s, rel=0.1)
    assert smooth.rise_time_s == pytest.approx(exact.rise_time_s, rel=0.15)     # a 1.3 ms rise, 1 ms average
    assert smooth.overshoot_pct == pytest.approx(exact.overshoot_pct, abs=1.5)    # the average rounds the peak


def test_repeatable_error_against_its_closed_form():
    """A periodic error (rms A / sqrt 2) plus seeded white noise sigma: the period average keeps the
    periodic part (its rms, with noise^2 / n_periods on top) and the noise estimate is sigma / sqrt(n);
    a mask picks phases; a record shorter than two periods gives None."""
    from piezo_core.metrics import period_average, repeatable_error
    rng = np.random.default_rng(5)
    P, n, A, sigma = 400, 30000, 0.03, 0.01
    t = np.arange(n)
    periodic = A * np.sin(2 * np.pi * t / P)
    e = periodic + rng.normal(0, sigma, n)
    seg, first = period_average(e, 1234, P)
    assert first == 1600 and seg.shape == ((n - 1600) // P, P)
    np.testing.assert_array_equal(seg[1], e[2000:2400])
    rep = repeatable_error(e, 1234, P)
    k = rep["periods"]
    assert k == 71 and rep["period_samples"] == P
    assert rep["e_rms_um"] == pytest.approx(np.sqrt(A ** 2 / 2 + sigma ** 2 / k), rel=0.02)
    assert rep["noise_um"] == pytest.approx(sigma / np.sqrt(k), rel=0.05)
    # the part that does not repeat: sigma per sample (what no learned feed-forward removes), from
    # a second implementation (each sample's deviation from its phase's mean, ddof 1 per phase)
    assert rep["nonrep_um"] == pytest.approx(sigma, rel=0.02)
    whole = e[1600:1600 + k * P].reshape(k, P)
    dev = np.array([[whole[i, j] - np.mean(whole[:, j]) for j in range(P)] for i in range(k)])
    assert rep["nonrep_um"] == pytest.approx(np.sqrt(np.sum(dev ** 2) / (P * (k - 1))), rel=1e-12)
    assert rep["noise_um"] == pytest.approx(rep["nonrep_um"] / np.sqrt(k), rel=1e-12)
    mask = (t % P) < P // 2                       # the positive half of the sine: rms A / sqrt 2 too
    half = repeatable_error(e, 1234, P, mask)
    assert half["e_rms_um"] == pytest.approx(rep["e_rms_um"], rel=0.03)
    only_noise = repeatable_error(rng.normal(0, sigma, n), 0, P)
    assert only_noise["e_rms_um"] == pytest.approx(only_noise["noise_um"], rel=0.15)
    assert repeatable_error(e[:700], 0, P) is None
    with pytest.raises(ValueError):
        repeatable_error(e, 0, P, np.zeros(n, dtype=bool))


@pytest.mark.parametrize("bit, kind", [(8, "sensor fault"), (512, "following error"), (1024, "growing error")])
def test_the_monitors_tally_ends_its_metrics_at_a_latched_fault(bit, kind):
    """From the first sample flagged SENSOR_FAULT, FOLLOWING_ERROR or GROWING_ERROR on nothing is measured, and the
    tally names which it was (the monitor's alarm text)."""
    from piezo_bringup.monitor_node import ExperimentTally
    from piezo_core.metrics import e_pv, e_rms
    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 0.01, 2000)
    flags = np.zeros(2000, np.uint32)
    flags[1234:] = bit | 16
    t = ExperimentTally("x", 2000, 100)
    t.add(0, 0, e[:1000], flags[:1000], False)
    t.add(1, 1000, e[1000:], flags[1000:], True)
    assert t.fault_sample == 1234 and t.fault_kind == kind and t.flag_counts[bit] == 766
    assert t.metrics()[:2] == pytest.approx((e_pv(e[100:1234]), e_rms(e[100:1234])), rel=1e-12)


def test_the_monitors_tally_counts_a_block_behind_as_a_gap_and_measures_on():
    """A block that comes again or belongs to another run is not measured (the accumulator refuses
    samples out of order); the tally says so and the node goes on (a monitor exited on it once)."""
    from piezo_bringup.monitor_node import ExperimentTally
    rng = np.random.default_rng(3)
    e = rng.normal(0.0, 0.01, 3000)
    flags = np.zeros(1000, np.uint32)
    t, ref = ExperimentTally("x", 3000, 0), ExperimentTally("ref", 3000, 0)
    for seq in range(3):
        ref.add(seq, 1000 * seq, e[1000 * seq:1000 * (seq + 1)], flags, seq == 2)
    t.add(0, 0, e[:1000], flags, False)
    t.add(1, 1000, e[1000:2000], flags, False)
    assert t.add(0, 0, e[:1000], flags, False) is not None              # again: a gap, not an exception
    t.add(2, 2000, e[2000:], flags, True)
    assert t.lost_blocks >= 1 and not t.complete
    assert t.metrics() == ref.metrics() and ref.complete
