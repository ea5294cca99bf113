"""Scene JSON and bulk format: lossless round trips, clear errors for malformed files, fuzzing."""

import copy
import json
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from r2se.data.io import (bulk_to_json_dir, json_dir_to_bulk, load_bulk, load_scene, save_bulk, save_scene,
                          scene_from_dict, scene_to_dict)
from r2se.data.scene import SceneFormatError
from tests.conftest import PARITY_FILES


def raw_scene(i=2):
    return json.loads(PARITY_FILES[i].read_text())["scene"]


def test_json_round_trip_is_lossless(tmp_path):
    for path in PARITY_FILES:
        raw = json.loads(path.read_text())["scene"]
        scene = scene_from_dict(raw)
        out = scene_to_dict(scene)
        for key in ("token", "log", "dt", "vehicle", "ego", "agents", "map", "route", "reference"):
            assert out[key] == raw[key], key  # float64 values equal to the bit
        save_scene(tmp_path / "s.json", scene)
        again = load_scene(tmp_path / "s.json")
        assert scene_to_dict(again) == out


def test_unknown_keys_ignored_meta_kept():
    raw = raw_scene()
    raw["meta"] = {"source": "test"}
    raw["something_else"] = 1
    d = scene_to_dict(scene_from_dict(raw))
    assert d["meta"] == {"source": "test"} and "something_else" not in d


@pytest.mark.parametrize(
    "mutate,field",
    [
        (lambda d: d["ego"].pop("vx"), "ego.vx"),
        (lambda d: d.pop("route"), "route"),
        (lambda d: d["ego"]["x"].pop(), "ego.x"),
        (lambda d: d["ego"]["y"].__setitem__(3, float("nan")), "ego.y"),
        (lambda d: d["agents"][0]["x"].__setitem__(0, float("inf")), "agents[crossing_car].x"),
        (lambda d: d["ego"].__setitem__("t", [t + 0.05 for t in d["ego"]["t"]]), "ego.t"),
        (lambda d: d["agents"][0].__setitem__("type", "spaceship"), "agents[crossing_car].type"),
        (lambda d: d["route"].__setitem__("lane_ids", ["nope"]), "route.lane_ids"),
        (lambda d: d.__setitem__("format", "r2se.scene/0"), "format"),
        (lambda d: d["map"]["lanes"][0].__setitem__("polygon", [[0, 0], [1, 1]]), "map.lanes[lane_0].polygon"),
    ],
)
def test_malformed_scene_names_file_and_field(tmp_path, mutate, field):
    raw = raw_scene()
    mutate(raw)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(SceneFormatError) as err:
        load_scene(path)
    assert err.value.field == field
    assert str(path) in str(err.value) and field in str(err.value)


def test_nan_token_in_json_file_rejected(tmp_path):
    text = json.dumps(raw_scene()).replace('"dt": 0.1', '"dt": NaN')
    path = tmp_path / "nan.json"
    path.write_text(text)
    with pytest.raises(SceneFormatError, match="nan.json"):
        load_scene(path)


def test_not_json_rejected(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(SceneFormatError, match="invalid JSON"):
        load_scene(path)


_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True, allow_infinity=True),
                  st.text(max_size=3), st.lists(st.floats(), max_size=3), st.dictionaries(st.text(max_size=2),
                                                                                          st.integers(), max_size=2))


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list) and obj and not isinstance(obj[0], (int, float)):
        for i, v in enumerate(obj[:2]):
            yield from _paths(v, prefix + (i,))


_BASE = raw_scene(0)
_ALL_PATHS = [p for p in _paths(_BASE) if p]


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(_ALL_PATHS), st.booleans(), _JUNK), min_size=1, max_size=3))
def test_fuzzed_scenes_rejected_cleanly(edits):
    d = copy.deepcopy(_BASE)
    for path, delete, junk in edits:
        parent = d
        try:
            for k in path[:-1]:
                parent = parent[k]
            if delete and isinstance(parent, dict):
                parent.pop(path[-1], None)
            else:
                parent[path[-1]] = junk
        except (KeyError, IndexError, TypeError):
            continue
    try:
        scene_from_dict(d, "fuzz.json")
    except SceneFormatError as err:
        assert "fuzz.json" in str(err)


def test_bulk_round_trip(tmp_path):
    scenes = [scene_from_dict(json.loads(p.read_text())["scene"]) for p in PARITY_FILES]
    n = save_bulk(tmp_path / "a.r2sb", scenes)
    assert n == 3
    back = load_bulk(tmp_path / "a.r2sb")
    assert [scene_to_dict(s) for s in back] == [scene_to_dict(s) for s in scenes]
    # JSON folder <-> bulk, both ways
    assert bulk_to_json_dir(tmp_path / "a.r2sb", tmp_path / "json") == 3
    assert json_dir_to_bulk(tmp_path / "json", tmp_path / "b.r2sb") == 3
    again = load_bulk(tmp_path / "b.r2sb")
    assert sorted(scene_to_dict(s)["token"] for s in again) == sorted(s.token for s in scenes)
    assert not list(tmp_path.glob(".*.tmp"))  # nothing half-written left behind


def test_bulk_bad_file(tmp_path):
    path = tmp_path / "junk.r2sb"
    path.write_bytes(b"not a zip")
    with pytest.raises(SceneFormatError, match="junk.r2sb"):
        load_bulk(path)
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(SceneFormatError, match="index_json"):
        load_bulk(tmp_path / "x.npz")


@pytest.mark.parametrize("token", ["../../x", "/abs/path", "a/b", ".hidden", "", "x" * 201, "sp ace", "é"])
def test_unsafe_tokens_are_rejected(token):
    raw = raw_scene()
    raw["token"] = token
    with pytest.raises(SceneFormatError, match="token"):
        scene_from_dict(raw)


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d["ego"]["x"].__setitem__(0, 1e30), "ego.x"),
    (lambda d: d["agents"][0]["y"].__setitem__(0, -2e6), "agents[crossing_car].y"),
    (lambda d: d["map"]["lanes"][0]["centerline"].__setitem__(0, [5e6, 0.0]), "centerline"),
    (lambda d: d["ego"]["vx"].__setitem__(0, 1e4), "ego.vx"),
    (lambda d: d["agents"][0].__setitem__("length", 1e5), "length"),
    (lambda d: d.__setitem__("dt", 100.0), "dt"),
    (lambda d: d["ego"]["x"].__setitem__(0, 10 ** 400), "ego.x"),
])
def test_values_no_physical_scene_has_are_rejected(mutate, needle):
    raw = raw_scene()
    mutate(raw)
    with pytest.raises(SceneFormatError, match=re.escape(needle)):
        scene_from_dict(raw)


def test_convert_never_writes_outside_and_refuses_duplicates(tmp_path):
    scene = scene_from_dict(raw_scene())
    with pytest.raises(SceneFormatError, match="duplicate token"):
        save_bulk(tmp_path / "dup.r2sb", [scene, scene])
    src = tmp_path / "json"
    save_scene(src / "a.json", scene)
    save_scene(src / "b.json", scene)
    with pytest.raises(SceneFormatError, match="duplicate token"):
        json_dir_to_bulk(src, tmp_path / "x.r2sb")
    assert not (tmp_path / "x.r2sb").exists()


def test_damaged_shard_members_are_clean_errors(tmp_path):
    import io as _io
    import zipfile

    save_bulk(tmp_path / "s.r2sb", [scene_from_dict(raw_scene())])
    with np.load(tmp_path / "s.r2sb") as z:
        arrays = {k: z[k] for k in z.files}

    def write(arr_map):
        buf = _io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for k, v in arr_map.items():
                m = _io.BytesIO()
                np.lib.format.write_array(m, v)
                zf.writestr(f"{k}.npy", m.getvalue())
        (tmp_path / "bad.r2sb").write_bytes(buf.getvalue())

    cases = [({k: v for k, v in arrays.items() if k != "agents_data"}, "agents_data"),
             ({**arrays, "ego_off": arrays["ego_off"] + 5}, "ego_off"),
             ({**arrays, "poly_off": arrays["poly_off"][:-1]}, "poly_off"),
             ({**arrays, "line_data": arrays["line_data"][:, :1]}, "line_data")]
    for arr_map, field in cases:
        write(arr_map)
        with pytest.raises(SceneFormatError, match=field):
            load_bulk(tmp_path / "bad.r2sb")
