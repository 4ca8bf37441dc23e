"""Reference and excitation signals: exact derivatives, lead-in, band limits, specs."""
import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from piezo_core.signals import (BandLimitedNoise, Chirp, Multisine, Raster, Recorded, Sine, Step, Triangle,
                                make_signal, smoothstep5)

FS = 20000.0


@pytest.mark.parametrize("sig", [
    Sine(40.0, 2.0, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.05),
    Multisine([10, 20, 30, 40, 50], 0.5, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.1),
    Chirp(1.0, 100.0, 1.0, 2.0, duration_s=0.5),
    Raster(25.0, 2.0, 6.0, turnaround_fraction=0.2, duration_s=0.5, ramp_s=0.1, fade_s=0.05),
])
def test_derivatives_match_finite_differences(sig):
    pos, vel, acc = sig.evaluate()
    dt = 1 / FS
    assert_allclose(np.gradient(pos, dt)[2:-2], vel[2:-2], rtol=0, atol=2e-3 * np.max(np.abs(vel)))
    assert_allclose(np.gradient(vel, dt)[2:-2], acc[2:-2], rtol=0, atol=2e-3 * np.max(np.abs(acc)))


def test_lead_in_starts_at_rest_and_is_c2():
    sig = Sine(40.0, 2.0, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.05)
    pos, vel, acc = sig.evaluate(0, 1)
    assert pos[0] == 0 and vel[0] == 0 and acc[0] == 0
    s, ds, dds = smoothstep5(np.array([0.0, 0.5, 1.0]), 0.0, 1.0)
    assert_allclose(s, [0, 0.5, 1]) and ds[0] == 0 and dds[-1] == 0
    assert sig.lead_in_samples == 3000


def test_blocks_equal_whole_and_shift():
    sig = Multisine([10, 30], [1, 0.5], 1.0, duration_s=0.1)
    whole = sig.evaluate()[0]
    parts = np.concatenate([sig.evaluate(a, b - a)[0] for a, b in [(0, 7), (7, 1500), (1500, 2000)]])
    assert np.array_equal(parts, whole)
    assert_allclose(sig.evaluate(0, 10, shift_samples=5)[0], whole[5:15], rtol=0, atol=1e-12)
    rec = Recorded(whole)
    assert_allclose(rec.evaluate(1990, 10, shift_samples=3)[0], np.r_[whole[1993:], [whole[-1]] * 3])


def test_band_limited_noise_spectrum_rms_and_seed():
    n = BandLimitedNoise(0.05, 300.0, seed=4, duration_s=4.0)
    x = n.evaluate()[0]
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(0.05, rel=1e-9)
    f, p = scipy.signal.welch(x, fs=FS, nperseg=8192)
    inband = p[(f > 10) & (f < 250)].mean()
    assert p[(f > 600) & (f < 2000)].mean() < 1e-3 * inband
    assert np.array_equal(BandLimitedNoise(0.05, 300.0, seed=4, duration_s=4.0).evaluate()[0], x)


def test_other_shapes():
    tri = Triangle(10.0, 1.0, 0.0, duration_s=0.1).evaluate()[0]
    assert tri.max() == pytest.approx(1.0, abs=1e-3) and tri.min() == pytest.approx(-1.0, abs=1e-3)
    st = Step(2.0, 1.0, t_step_s=0.05, duration_s=0.1).evaluate()[0]
    assert st[0] == 1.0 and st[-1] == 3.0


def test_make_signal_roundtrip_and_malformed_specs():
    for sig in (Sine(40.0, 2.0, 6.0, duration_s=0.2), Chirp(1, 50, 1, 0, duration_s=0.2),
                BandLimitedNoise(0.1, 200.0, seed=1, duration_s=0.2)):
        again = make_signal(sig.describe())
        assert np.array_equal(again.evaluate()[0], sig.evaluate()[0])
    with pytest.raises(ValueError, match="unknown signal kind"):
        make_signal({"kind": "sawtooth"})
    with pytest.raises(ValueError, match="frequencies"):
        Sine(15000.0, 1.0)
    with pytest.raises(ValueError, match="lead-in"):
        Sine(10.0, 1.0, duration_s=0.1, ramp_s=0.1)


@pytest.mark.parametrize("f_hz, frac", [(25.0, 0.2), (50.0, 0.3), (10.0, 0.05)])
def test_raster_lines_turnarounds_and_linear_part(f_hz, frac):
    r = Raster(f_hz, 2.0, 5.0, turnaround_fraction=frac, duration_s=4 / f_hz)
    pos, vel, acc = r.evaluate()
    T, L, v = 1 / f_hz, frac / (2 * f_hz), r.line_velocity
    assert v == pytest.approx(4.0 / (T / 2 - 5 * L / 16), rel=1e-15)
    # the range is exactly offset +- amplitude, reached at the turnarounds' centres (quarter periods)
    apex = r.evaluate(0, 1, shift_samples=FS * T / 4)
    assert apex[0][0] == pytest.approx(7.0, abs=1e-12) and abs(apex[1][0]) < 1e-9 * v
    assert pos.max() <= 7.0 + 1e-12 and pos.min() >= 3.0 - 1e-12
    assert pos.max() > 7.0 - 1e-6 and pos.min() < 3.0 + 1e-6
    # derivatives exact: a fine central difference of the analytic position
    h = 1e-3                                                            # samples
    for k0 in (0, int(FS * T / 4) - 7, int(FS * (T / 2 + L / 2)) - 3, int(FS * 0.77 * T)):
        p_plus = r.evaluate(k0, 50, shift_samples=h)[0]
        p_minus = r.evaluate(k0, 50, shift_samples=-h)[0]
        p, vv, aa = r.evaluate(k0, 50)
        assert_allclose((p_plus - p_minus) / (2 * h / FS), vv, rtol=0, atol=1e-6 * v)
        assert_allclose((p_plus - 2 * p + p_minus) / (h / FS) ** 2, aa, rtol=0, atol=2e-3 * (4 * v / L))
    # continuity and the bound on acceleration (1.875 is the peak of the quintic step's slope)
    assert np.max(np.abs(np.diff(pos))) <= v / FS * (1 + 1e-9)
    assert np.max(np.abs(acc)) <= 1.875 * 2 * v / L * (1 + 1e-9)
    # the linear part: constant velocity, the stated share of the time
    m = r.linear_mask()
    assert np.all(np.abs(np.abs(vel[m]) - v) == 0)
    assert m.mean() == pytest.approx(1 - frac, abs=2 / (FS * T))
    # close to the plain triangle (the turnarounds cut the corners by v L 11/32 at most)
    tri = Triangle(f_hz, 2.0, 5.0, duration_s=4 / f_hz).evaluate()[0]
    assert np.max(np.abs(pos - tri)) <= v * L * 11 / 32 + 4.0 * 5 * L / 16 / (T / 2) + 1e-9
    assert make_signal(r.describe()).describe() == r.describe()


def test_raster_refuses_bad_parameters():
    with pytest.raises(ValueError, match="turnaround_fraction"):
        Raster(25.0, 2.0, turnaround_fraction=0.0)
    with pytest.raises(ValueError, match="frequency_hz"):
        Raster(5000.0, 2.0)
    with pytest.raises(ValueError, match="lead-in"):
        Raster(25.0, 2.0, duration_s=0.1, ramp_s=0.1)
