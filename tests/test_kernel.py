"""The loop kernel against the per-sample reference implementation; chunking; modes; limits."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from piezo_core import flags
from piezo_core.model_file import default_model_dict
from piezo_core.signals import Sine
from piezo_core.stage import SimulatedStage, load_stage_profile
from piezo_feedback.controller_config import controller_config
from piezo_feedback.kernel import MODE_OPEN, ClosedLoop
from piezo_feedforward.feedforward import FeedForward
from reference_impl import reference_closed_loop

MODEL = default_model_dict()
STAGE = load_stage_profile("paper_stage")
STAGE_NOQ = STAGE.with_changes(dac_bits=0, adc_bits=0)


def _loop(ctrl, stage=STAGE):
    cfg = controller_config(MODEL, ctrl)
    return ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(stage)), cfg


@pytest.mark.parametrize("ctrl", ["pi_notch", "composite", "pi"])
def test_kernel_equals_reference_implementation(ctrl):
    loop, cfg = _loop(ctrl, STAGE_NOQ)
    sig = Sine(40.0, 1.0, 5.0, duration_s=0.15, ramp_s=0.05, fade_s=0.02)
    if cfg.feedforward:
        r, uff = FeedForward(MODEL).compute(sig, 0, sig.n_samples)
    else:
        r, uff = sig.evaluate()[0], np.zeros(sig.n_samples)
    rec = loop.run(r, uff)
    u_ref, y_ref = reference_closed_loop(STAGE_NOQ, loop.notch.sos, cfg.pi, r, uff)
    assert_allclose(rec.u_v, u_ref, rtol=0, atol=1e-12)
    assert_allclose(rec.position_um, y_ref, rtol=0, atol=1e-12)


def test_open_loop_mode_equals_reference():
    loop, cfg = _loop("pi_notch", STAGE_NOQ)
    v = 5 + 3 * np.sin(np.arange(3000) * 2 * np.pi / 2000)
    rec = loop.run(np.zeros_like(v), v, MODE_OPEN)
    u_ref, y_ref = reference_closed_loop(STAGE_NOQ, loop.notch.sos, cfg.pi, np.zeros_like(v), v, closed=False)
    assert_allclose(rec.position_um, y_ref, rtol=0, atol=1e-12)
    assert np.all(rec.flags & flags.SERVO_OFF)


def test_composite_tracks_better_than_pi_notch():
    sig = Sine(40.0, 1.0, 5.0, duration_s=0.6, ramp_s=0.1, fade_s=0.1)
    r, uff = FeedForward(MODEL).compute(sig, 0, sig.n_samples)
    comp = _loop("composite")[0].run(r, uff)
    pin = _loop("pi_notch")[0].run(r, np.zeros_like(r))
    w = slice(-8000, None)
    rms = lambda e: float(np.sqrt(np.mean(e[w] ** 2)))  # noqa: E731
    assert rms(comp.error_um) < 0.3 * rms(pin.error_um)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-100, 100), min_size=1, max_size=300), st.lists(st.floats(-50, 50), min_size=1,
                                                                          max_size=300))
def test_property_kernel_limits_never_exceeded(rs, uffs):
    n = min(len(rs), len(uffs))
    loop, cfg = _loop("composite")
    rec = loop.run(np.array(rs[:n]), np.array(uffs[:n]))
    p = cfg.pi
    assert np.all((rec.u_v >= p.u_min_v) & (rec.u_v <= p.u_max_v))
    du = np.abs(np.diff(np.r_[0.0, rec.u_v]))
    assert np.all(du <= p.slew_rate_v_per_s * p.dt_s * (1 + 1e-12))
    assert np.all(np.isfinite(rec.position_um))
