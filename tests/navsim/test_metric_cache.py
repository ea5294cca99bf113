"""NAVSIM v1.1 metric caches read without running code: the fixture (written in navsim's structure by
tests/fixtures/navsim/make_fixtures.py) describes the scene r2se converts from the same log and map, and
scores the same."""

import lzma
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from r2se.data.io import load_json
from r2se.navsim.logs import iter_log_scenes
from r2se.navsim.metric_cache import (CacheFormatError, cache_files, cache_to_scene, dumps_metric_cache,
                                      iter_cache_scenes, load_metric_cache, scene_to_metric_cache)
from r2se.sim.scorer import MetricCache

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "navsim"
CACHE = FIX / "metric_cache"


@pytest.fixture(scope="module")
def pair():
    """(r2se's conversion of the log + map, the scene the metric cache describes)."""
    converted = next(iter_log_scenes(FIX / "navsim_logs" / "mini", FIX / "maps"))
    return converted, next(iter_cache_scenes(CACHE))


def test_the_index_lists_the_cache_rerooted():
    files = cache_files(CACHE)  # metadata/*.csv holds the path on the machine that wrote it
    assert len(files) == 1 and files[0].is_file() and files[0].name == "metric_cache.pkl"


def test_the_pickle_names_navsim_and_nuplan_classes():
    raw = lzma.decompress(cache_files(CACHE)[0].read_bytes())
    for name in (b"navsim.planning.metric_caching.metric_cache", b"MetricCache", b"PDMObservation", b"PDMDrivableMap",
                 b"nuplan.common.actor_state.ego_state", b"EgoState", b"InterpolatedTrajectory", b"shapely.io"):
        assert name in raw, name


def test_cache_parity_with_the_converted_scene(pair):
    converted, cached = pair
    assert cached.token == converted.token
    a, b = MetricCache(converted), MetricCache(cached)
    # the same observation at the 51 frames, the same ego, the same PDM-Closed reference
    np.testing.assert_array_equal(a.observation.present, b.observation.present)
    p = a.observation.present
    for f in ("x", "y"):
        np.testing.assert_allclose(getattr(b.observation, f)[p], getattr(a.observation, f)[p], atol=1e-6)
    np.testing.assert_allclose(np.cos(b.observation.heading[p] - a.observation.heading[p]), 1.0, atol=1e-12)
    np.testing.assert_array_equal(a.observation.stopped, b.observation.stopped)
    np.testing.assert_allclose(b.initial_state, a.initial_state, atol=1e-9)
    np.testing.assert_allclose(b.reference_states, a.reference_states, atol=1e-6)
    cand = np.asarray(load_json(ROOT / "examples" / "candidates_junction.json")["poses"])
    sa, sb = a.score(cand), b.score(cand)
    for f in ("NC", "DAC", "DDC", "TTC", "C", "EP", "PDMS"):
        np.testing.assert_allclose(getattr(sb, f), getattr(sa, f), atol=1e-6, err_msg=f)


def test_write_read_is_stable(pair, tmp_path):
    converted, cached = pair
    p = tmp_path / "metric_cache.pkl"
    p.write_bytes(dumps_metric_cache(scene_to_metric_cache(cached)))
    again = cache_to_scene(load_metric_cache(p), cached.token)
    np.testing.assert_array_equal(again.reference.x, cached.reference.x)
    assert [a.id for a in again.agents] == [a.id for a in cached.agents]
    assert "nuplan" not in sys.modules  # the stand-ins' module paths are gone after writing


def test_a_foreign_or_damaged_cache_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (subprocess.call, (["true"],))

    p = tmp_path / "metric_cache.pkl"
    p.write_bytes(lzma.compress(pickle.dumps(Evil())))
    with pytest.raises(CacheFormatError, match="refused class subprocess.call"):
        load_metric_cache(p)
    p.write_bytes(lzma.compress(pickle.dumps({"a": 1})))
    with pytest.raises(CacheFormatError, match="holds a dict, not navsim's MetricCache"):
        load_metric_cache(p)
    good = cache_files(CACHE)[0].read_bytes()
    p.write_bytes(good[: len(good) // 2])
    with pytest.raises(CacheFormatError, match="damaged lzma stream|not a readable metric cache"):
        load_metric_cache(p)
    mc = load_metric_cache(cache_files(CACHE)[0])
    del mc.__dict__["observation"]
    with pytest.raises(CacheFormatError, match="field 'observation' missing"):
        cache_to_scene(mc, "t")


def test_cli_converts_a_metric_cache(tmp_path, capsys):
    from r2se.cli import main

    assert main(["navsim", "convert", "--metric-cache", str(CACHE), "--out", str(tmp_path / "bench"), "--split",
                 "test", "--no-progress"]) == 0
    assert "converted 1 metric caches of 1 logs" in capsys.readouterr().out
    assert main(["navsim", "convert", "--metric-cache", str(CACHE), "--logs", "x", "--out", str(tmp_path / "b2")]) == 2
    assert "--metric-cache DIR" in capsys.readouterr().err
