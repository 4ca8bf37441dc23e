"""Reference and excitation signals: exact derivatives, lead-in, band limits, specs."""
import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from piezo_core.signals import (BandLimitedNoise, Chirp, Multisine, Recorded, Sine, Step, Triangle, make_signal,
                                smoothstep5)

FS = 20000.0


@pytest.mark.parametrize("sig", [
    Sine(40.0, 2.0, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.05),
    Multisine([10, 20, 30, 40, 50], 0.5, 6.0, duration_s=0.5, ramp_s=0.1, fade_s=0.1),
    Chirp(1.0, 100.0, 1.0, 2.0, duration_s=0.5),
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
