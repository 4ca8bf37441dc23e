"""Every stateful block against the one contract of piezo_core.block.StatefulBlock: chunked
processing equals one call bit for bit, a saved state replays exactly, reset returns to the
start, step equals process."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from piezo_core.block import StatefulBlock
from piezo_core.bouc_wen import BoucWen, BoucWenParams
from piezo_core.model_file import default_model_dict
from piezo_core.signals import Multisine, Sine, Triangle
from piezo_core.sos import SosFilter
from piezo_core.stage import SimulatedStage, load_stage_profile
from piezo_feedback.controller_config import controller_config
from piezo_feedback.kernel import ClosedLoop
from piezo_feedback.notch import NotchFilter, NotchParams
from piezo_feedback.pi import PIController, PIParams
from piezo_feedforward.feedforward import FeedForward
from piezo_feedforward.hysteresis import DirectInverseCompensator
from piezo_feedforward.inverse_dynamics import InverseDynamics

FS = 20000.0
PAPER_BW = BoucWenParams(0.78, 0.009, 0.007, 2.0)
NUM, DEN = [3.62e5], [1.0, 35.6, 3.62e5]
NOTCH = NotchParams(0.0296, 95.76, 0.39, 135.0)
MODEL = default_model_dict()
RNG = np.random.default_rng(11)
SINE = Sine(40.0, 2.0, 6.0, duration_s=0.3, ramp_s=0.05, fade_s=0.05).evaluate()
MULTI = Multisine([10, 20, 30, 40, 50], 0.5, 5.0, duration_s=0.3, ramp_s=0.05, fade_s=0.05)


def _composite_loop():
    cfg = controller_config(MODEL, "composite")
    return ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage("paper_stage"))


def _composite_inputs():
    return FeedForward(MODEL).compute(MULTI, 0, MULTI.n_samples)


# name -> (factory, inputs): inputs are the per-sample arrays process() takes
BLOCKS = {
    "bouc_wen": (lambda: BoucWen(PAPER_BW), (np.cumsum(RNG.normal(0, 0.05, 5000)),)),
    "direct_inverse_H^-1": (lambda: DirectInverseCompensator(PAPER_BW), (SINE[0],)),
    "inverse_dynamics_G^-1_exact": (lambda: InverseDynamics(NUM, DEN, "exact"), SINE),
    "inverse_dynamics_G^-1_epsilon": (lambda: InverseDynamics(NUM, DEN, "epsilon"),
                                      (Triangle(20.0, 2.0, 1.0, duration_s=0.2).evaluate()[0],)),
    "sos_filter": (lambda: SosFilter(NotchFilter([NOTCH, NOTCH], FS).sos, FS), (RNG.standard_normal(3000),)),
    "notch": (lambda: NotchFilter([NOTCH], FS), (RNG.standard_normal(3000),)),
    "pi": (lambda: PIController(PIParams(0.73, 280.0, FS, 0.0, 10.0, slew_rate_v_per_s=5000.0), 3.0),
           (RNG.normal(0, 3, 3000), RNG.uniform(0, 10, 3000))),
    "pi_back_calculation": (lambda: PIController(PIParams(0.73, 280.0, FS, 0.0, 10.0, anti_windup="back_calculation")),
                            (RNG.normal(0, 30, 3000), np.zeros(3000))),
    "simulated_stage": (lambda: SimulatedStage(load_stage_profile("paper_stage")),
                        (4 + np.sin(np.arange(3000) * 0.01),)),
    "feedforward_H^-1_G^-1": (lambda: FeedForward(MODEL), SINE),
    "closed_loop": (_composite_loop, _composite_inputs()),
}
CUTS = (1, 2, 17, 1000, 1001)


def _chunks(inputs, cuts):
    n = inputs[0].size
    edges = [0] + [c for c in cuts if c < n] + [n]
    return [tuple(None if x is None else x[a:b] for x in inputs) for a, b in zip(edges[:-1], edges[1:])]


def _equal(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a is None and b is None or np.array_equal(a, b)


@pytest.mark.parametrize("name", list(BLOCKS))
def test_every_stateful_block_keeps_the_contract(name):
    factory, inputs = BLOCKS[name]
    block = factory()
    assert isinstance(block, StatefulBlock)
    one = block.process(*inputs)
    assert np.all(np.isfinite(one)) and one.shape == inputs[0].shape
    # chunked == one call, bit for bit
    chunked = factory()
    assert np.array_equal(np.concatenate([chunked.process(*c) for c in _chunks(inputs, CUTS)]), one)
    # reset: the same again
    chunked.reset()
    assert np.array_equal(chunked.process(*inputs), one)
    # a saved state replays exactly
    b = factory()
    head, tail = _chunks(inputs, (1000,))
    b.process(*head)
    s = b.get_state()
    rest = b.process(*tail)
    assert not _equal(b.get_state(), s) or name.endswith("exact")      # state moved on (exact G^-1: stateless)
    b.set_state(s)
    assert np.array_equal(b.process(*tail), rest)
    # step == process
    c = factory()
    k = 50
    steps = [c.step(*(None if x is None else x[i] for x in inputs)) for i in range(k)]
    assert np.array_equal(np.array(steps), one[:k])


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(1, 2999), max_size=6))
@pytest.mark.parametrize("name", list(BLOCKS))
def test_property_any_chunking_gives_the_one_call_result(name, cuts):
    factory, inputs = BLOCKS[name]
    one = factory().process(*inputs)
    b = factory()
    assert np.array_equal(np.concatenate([b.process(*c) for c in _chunks(inputs, sorted(set(cuts)))]), one)


def test_closed_loop_chunks_are_bit_identical_in_every_signal():
    r, uff = _composite_inputs()
    one = _composite_loop().run(r, uff)
    b = _composite_loop()
    cuts = [0, 1, 2, 1000, 1001, 5999, r.size]
    cat = type(one).concatenate([b.run(r[i:j], uff[i:j]) for i, j in zip(cuts[:-1], cuts[1:])])
    for name in ("u_v", "position_um", "true_position_um", "error_um", "flags"):
        assert np.array_equal(getattr(cat, name), getattr(one, name)), name
