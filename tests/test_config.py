"""Config helpers: a config compares equal to itself after a JSON round trip only via to_json_dict."""

import json

from r2se.config import PretrainConfig, to_dict, to_json_dict


def test_to_json_dict_equals_the_config_read_back_from_json():
    cfg = PretrainConfig()
    stored = json.loads(json.dumps(to_dict(cfg)))  # what a checkpoint's metadata gives back
    assert isinstance(to_dict(cfg)["w_subscores"], tuple) and stored != to_dict(cfg)  # the trap: tuple != list
    assert stored == to_json_dict(cfg)
    assert to_json_dict({"a": (1, 2), "cfg": to_dict(cfg)}) == {"a": [1, 2], "cfg": stored}
