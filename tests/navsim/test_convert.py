"""NAVSIM logs and nuPlan maps into r2se scenes: the fixtures written in the real formats
(tests/fixtures/navsim/make_fixtures.py), the round trips, filters, and bad files."""

import dataclasses
import math
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from r2se.data.io import load_json, load_scene, scene_to_dict
from r2se.navsim.export import scene_to_navsim, write_gpkg, write_log
from r2se.navsim.logs import (NavsimFormatError, SceneFilter, frames_to_scene, iter_log_scenes, load_scene_filter,
                              quaternion_yaw, read_log, windows, yaw_quaternion)
from r2se.navsim.maps import MapFormatError, read_map
from r2se.navsim.pickles import ForeignPickleError
from r2se.sim.scorer import MetricCache

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "navsim"
LOGS, MAPS = FIX / "navsim_logs" / "mini", FIX / "maps"
ORIGIN_UTM = np.array([330000.0, 4690000.0])  # where make_fixtures.py put the scene


@pytest.fixture(scope="module")
def converted():
    return list(iter_log_scenes(LOGS, MAPS))


@pytest.fixture(scope="module")
def original():
    return load_scene(ROOT / "examples" / "scene_junction.json")


def test_quaternion_yaw_hand_computed():
    assert quaternion_yaw([1, 0, 0, 0]) == 0.0
    assert quaternion_yaw([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]) == pytest.approx(math.pi / 2)
    assert quaternion_yaw([0, 0, 0, 1]) == pytest.approx(math.pi)  # 180 deg about z
    for yaw in (-3.0, -0.4, 0.0, 1.2, 3.1):
        assert quaternion_yaw(yaw_quaternion(yaw)) == pytest.approx(yaw, abs=1e-12)


def _frames(n, route_empty=()):
    return [{"token": f"t{i}", "roadblock_ids": [] if i in route_empty else ["1"]} for i in range(n)]


def test_windows_follow_navsim_filter_scenes():
    # 30 frames, 4 + 10 per scene: navsim's default interval (= 14) gives starts 0 and 14 (28 is too short)
    assert [s for s, _ in windows(_frames(30), SceneFilter())] == [0, 14]
    # frame_interval 1 (navtrain / navtest): every start with 14 frames left: 0 .. 16
    assert [s for s, _ in windows(_frames(30), SceneFilter(frame_interval=1))] == list(range(17))
    # has_route: a window whose current frame (index 3) has no roadblock ids is dropped
    assert [s for s, _ in windows(_frames(30, route_empty={3 + 14}), SceneFilter())] == [0]
    assert [s for s, _ in windows(_frames(30, route_empty={17}), SceneFilter(has_route=False))] == [0, 14]


def test_scene_filter_yaml(tmp_path):
    p = tmp_path / "navtest.yaml"
    p.write_text("_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
                 "num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
                 "log_names:\n  - 'a'\ntokens:\n  - 'x'\n  - 'y'\n")
    f = load_scene_filter(p)
    assert (f.num_frames, f.frame_interval, f.log_names, f.tokens) == (14, 1, ("a",), ("x", "y"))


def test_fixture_converts_to_the_scene_it_was_written_from(converted, original):
    assert len(converted) == 1
    s = converted[0]
    assert s.token == original.token and s.meta["navsim"]["map_location"] == "us-ma-boston"
    off = np.asarray(s.meta["navsim"]["origin"]) - ORIGIN_UTM  # scene frame -> the original's frame
    np.testing.assert_allclose(s.ego.t, np.arange(-1.5, 5.01, 0.5), atol=1e-9)
    idx = [int(np.argmin(np.abs(original.ego.t - t))) for t in s.ego.t]
    # through WGS84 and back (the map) and the ego-frame boxes (the log): micrometres at most
    for f in ("x", "y"):
        np.testing.assert_allclose(getattr(s.ego, f) + off[0 if f == "x" else 1], getattr(original.ego, f)[idx],
                                   atol=1e-6)
    for f in ("heading", "vx", "vy", "ax", "ay"):
        np.testing.assert_allclose(getattr(s.ego, f), getattr(original.ego, f)[idx], atol=1e-12)
    by_id = {a.id: a for a in original.agents}
    assert {a.id for a in s.agents} == set(by_id)
    for a in s.agents:
        o = by_id[a.id]
        k = [int(np.argmin(np.abs(o.t - t))) for t in a.t]
        np.testing.assert_allclose(o.t[k], a.t, atol=1e-9)
        np.testing.assert_allclose(a.x + off[0], o.x[k], atol=1e-6)
        np.testing.assert_allclose(np.cos(a.heading - o.heading[k]), 1.0, atol=1e-12)
        np.testing.assert_allclose(a.vx, o.vx[k], atol=1e-9)
        assert (a.type, a.length, a.width) == (o.type, o.length, o.width)
    lanes = {lane.id: lane for lane in s.map.lanes}
    assert len(lanes) == len(original.map.lanes)
    assert s.route.lane_ids[0] in lanes
    np.testing.assert_allclose(s.route.centerline + off, original.route.centerline, atol=1e-6)


def test_converted_scene_scores_as_the_original(converted, original):
    """The scorer sees the same world: every candidate's sub-scores agree (the original without its stored
    reference, since NAVSIM logs carry none and r2se computes PDM-Closed for both)."""
    cand = np.asarray(load_json(ROOT / "examples" / "candidates_junction.json")["poses"])
    a = MetricCache(dataclasses.replace(original, reference=None)).score(cand)
    b = MetricCache(converted[0]).score(cand)
    for f in ("NC", "DAC", "TTC", "C", "EP", "PDMS"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), atol=1e-6, err_msg=f)
    assert 0 < a.PDMS.max() and a.PDMS.min() == 0  # the candidates span passing and failing plans


def _compare(x, y, path=""):
    """Scene dicts equal: strings and counts exactly, numbers within 1e-9 (rotations round at 1e-16)."""
    if isinstance(x, dict):
        assert set(x) == set(y), (path, set(x) ^ set(y))
        for k in x:
            _compare(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y), (path, len(x), len(y))
        for i, (u, v) in enumerate(zip(x, y)):
            _compare(u, v, f"{path}[{i}]")
    elif isinstance(x, float) and not isinstance(y, bool):
        assert y == pytest.approx(x, abs=1e-9), path
    else:
        assert x == y, path


def test_navsim_r2se_navsim_r2se_is_lossless(converted, tmp_path):
    a = converted[0]
    frames, layers = scene_to_navsim(a)
    write_log(tmp_path / "log.pkl", frames)
    write_gpkg(tmp_path / "map.gpkg", layers, crs=a.meta["navsim"]["crs"])
    b = frames_to_scene(read_log(tmp_path / "log.pkl"), SceneFilter(), read_map(tmp_path / "map.gpkg"))
    _compare(scene_to_dict(a), scene_to_dict(b))


def test_r2se_scene_with_lane_successors_round_trips(smoke_data, tmp_path):
    """An embedded-benchmark scene (lanes that succeed lanes) -> NAVSIM log + nuPlan map -> r2se: the ego and
    agents at the 2 Hz frames, the lanes and their successors (through nuPlan's lane connectors) are kept."""
    from r2se.bench.build import iter_scenes

    scene = next(s for s in iter_scenes(smoke_data, "train") if any(lane.successors for lane in s.map.lanes)
                 and s.ego.t[0] <= -1.5 and s.ego.t[-1] >= 5.0)
    frames, layers = scene_to_navsim(scene, origin=ORIGIN_UTM)
    write_log(tmp_path / "log.pkl", frames)
    write_gpkg(tmp_path / "map.gpkg", layers, crs="EPSG:32619")
    back = frames_to_scene(read_log(tmp_path / "log.pkl"), SceneFilter(), read_map(tmp_path / "map.gpkg"),
                           radius_m=1e4)
    off = np.asarray(back.meta["navsim"]["origin"]) - ORIGIN_UTM
    idx = [int(np.argmin(np.abs(scene.ego.t - t))) for t in back.ego.t]
    np.testing.assert_allclose(back.ego.x + off[0], scene.ego.x[idx], atol=1e-9)
    np.testing.assert_allclose(back.ego.heading, scene.ego.heading[idx], atol=1e-12)
    assert {a.id for a in back.agents} <= {a.id for a in scene.agents}
    fid = {lane.id: str(1000 + i) for i, lane in enumerate(scene.map.lanes)}
    got = {lane.id: lane for lane in back.map.lanes}
    for lane in scene.map.lanes:
        b = got[fid[lane.id]]
        np.testing.assert_allclose(b.centerline + off, lane.centerline, atol=1e-9)
        # lane -> connector -> lane in nuPlan; two hops here
        two_hop = {s2 for s in b.successors for s2 in got[s].successors}
        assert two_hop == {fid[s] for s in lane.successors if s in fid}, lane.id


def test_bad_files_name_the_file_and_field(tmp_path):
    frames = read_log(next(LOGS.glob("*.pkl")))
    broken = [dict(f) for f in frames]
    del broken[5]["ego2global_rotation"]
    p = tmp_path / "broken.pkl"
    p.write_bytes(pickle.dumps(broken))
    with pytest.raises(NavsimFormatError, match=r"broken.pkl: frame 5: field 'ego2global_rotation' missing"):
        read_log(p)
    bad_anns = [dict(f) for f in frames]
    k = next(i for i, f in enumerate(frames) if len(f["anns"]["gt_names"]))
    bad_anns[k] = {**bad_anns[k], "anns": {**bad_anns[k]["anns"], "track_tokens": []}}
    p.write_bytes(pickle.dumps(bad_anns))
    with pytest.raises(NavsimFormatError, match=rf"frame {k}: field 'anns'.*track_tokens 0"):
        read_log(p)

    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))

    p.write_bytes(pickle.dumps([Evil()]))
    with pytest.raises(ForeignPickleError, match="refused class builtins.print"):
        read_log(p)
    p.write_bytes(pickle.dumps(frames)[:100])
    with pytest.raises(ForeignPickleError, match="not a readable pickle"):
        read_log(p)
    g = tmp_path / "map.gpkg"
    shutil.copyfile(next(MAPS.rglob("map.gpkg")), g)
    g.write_bytes(g.read_bytes()[:5000])
    with pytest.raises(MapFormatError, match="map.gpkg"):
        read_map(g)
    with pytest.raises(MapFormatError, match="no <version>/map.gpkg"):
        list(iter_log_scenes(LOGS, tmp_path))


def test_cli_convert_into_a_benchmark_split(tmp_path, capsys):
    from r2se.cli import main

    out = tmp_path / "bench"
    args = ["navsim", "convert", "--logs", str(LOGS), "--maps", str(MAPS), "--out", str(out), "--split", "test",
            "--no-progress"]
    assert main(args) == 0
    assert "converted 1 scenes from 1 logs" in capsys.readouterr().out
    man = load_json(out / "manifest.json")
    assert man["scenes"] == {"test": 1} and man["shards"][0]["path"] == "test/navsim_0000.r2sb"
    # a failing conversion leaves the split as it was
    bad = args[:5] + [str(tmp_path)] + args[6:]  # --maps: a folder without the map
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert "r2se: error:" in err and "no <version>/map.gpkg" in err
    assert (out / "test" / "navsim_0000.r2sb").exists()
    assert main(["evaluate", "--data", str(out), "--split", "test", "--planners", "constant_velocity", "--out",
                 str(tmp_path / "eval"), "--workers", "1"]) == 0
