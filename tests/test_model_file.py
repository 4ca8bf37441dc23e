"""Model YAML: round trip and clear errors."""
import copy

import pytest

from piezo_core.model_file import default_model_dict, load_model, save_model, validate_model


def test_roundtrip(tmp_path):
    m = default_model_dict()
    p = tmp_path / "model.yaml"
    save_model(m, str(p))
    assert load_model(str(p)) == m
    assert m["notches"][0]["k"] == pytest.approx((135.0 / 95.76) ** 2)


@pytest.mark.parametrize("mutate, msg", [
    (lambda m: m["bouc_wen"].pop("alpha"), "bouc_wen.alpha"),
    (lambda m: m["bouc_wen"].__setitem__("d", float("nan")), "bouc_wen.d"),
    (lambda m: m["linear"].__setitem__("den", []), "linear.den"),
    (lambda m: m["pi"].__setitem__("kp", float("inf")), "pi.kp"),
    (lambda m: m.__setitem__("schema_version", 99), "schema_version"),
    (lambda m: m["limits"].__setitem__("u_max_v", -5.0), "u_min_v < u_max_v"),
    (lambda m: m["notches"][0].pop("f_d_hz"), "notches\\[0\\].f_d_hz"),
    (lambda m: m.pop("pi"), "pi"),
])
def test_malformed_models_name_the_key(mutate, msg):
    m = copy.deepcopy(default_model_dict())
    mutate(m)
    with pytest.raises(ValueError, match=msg):
        validate_model(m, "test")


def test_malformed_files(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        load_model(str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("bouc_wen: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_model(str(bad))
