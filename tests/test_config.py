"""Config helpers: a config compares equal to itself after a JSON round trip only via to_json_dict."""

import json

from r2se.config import PretrainConfig, to_dict, to_json_dict


def test_to_json_dict_equals_the_config_read_back_from_json():
    cfg = PretrainConfig()
    stored = json.loads(json.dumps(to_dict(cfg)))  # what a checkpoint's metadata gives back
    assert isinstance(to_dict(cfg)["w_subscores"], tuple) and stored != to_dict(cfg)  # the trap: tuple != list
    assert stored == to_json_dict(cfg)
    assert to_json_dict({"a": (1, 2), "cfg": to_dict(cfg)}) == {"a": [1, 2], "cfg": stored}


def test_a_number_beyond_the_float_range_is_a_config_error_naming_the_field():
    import pytest

    from r2se.config import ConfigError, GateConfig, from_dict

    with pytest.raises(ConfigError, match=r"gate\.doubt_grid'\[1\].*finite"):  # found by tests/test_fuzz.py
        from_dict(GateConfig, {"doubt_grid": [0.1, 10 ** 400]}, prefix="gate.")
    with pytest.raises(ConfigError, match="finite"):
        from_dict(GateConfig, {"sigma": -(10 ** 400)})
    assert from_dict(GateConfig, {"doubt_grid": [0, 1e-3]}).doubt_grid == (0.0, 0.001)
