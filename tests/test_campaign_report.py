"""Campaign pieces that need no graph: reference specs, loop analysis of a design, summary keys."""
import json

import pytest

from piezo_core.model_file import default_model_dict


def test_reference_specs_build_signals_of_the_right_length():
    from piezo_bringup.campaign import load_campaign_config, reference_spec
    from piezo_core.signals import make_signal
    cfg = load_campaign_config()
    for ref in cfg["references"]:
        spec = reference_spec(cfg, ref)
        sig = make_signal(dict(spec, sample_rate_hz=20000.0))
        measured = sig.n_samples - int(round((spec["duration_s"] - cfg["measure_s"]) * 20000))
        assert measured == 20000
        json.dumps(spec)


def test_analyse_design_reproduces_the_paper_without_notch():
    from piezo_bringup.report import analyse_design
    a = analyse_design(default_model_dict())
    assert a["continuous"]["without_notch"]["phase_margin_deg"] == pytest.approx(4.0, abs=0.5)
    assert a["continuous"]["without_notch"]["bandwidth_hz"] == pytest.approx(2.3, abs=0.1)
    assert a["discrete"]["without_notch"]["stable"] is False       # two samples of loop delay
    assert a["discrete"]["with_notch"]["stable"] is True
