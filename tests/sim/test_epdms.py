"""EPDMS (NAVSIM v2): each new sub-score by hand, the aggregation, the human filter, and a real scene."""

import numpy as np
import pytest

from r2se.sim.epdms import EPDMSScorer, aggregate_epdms, history_comfort, human_filter, lane_keeping
from r2se.sim.scorer import MetricCache
from tests.conftest import PARITY_FILES, load_parity


def test_lane_keeping_by_hand():
    dev = np.zeros((4, 30))
    dev[0, 5:24] = 1.0  # 19 steps off: passes (20 needed)
    dev[1, 5:25] = 1.0  # 20 steps off: fails
    dev[2, 5:25] = 1.0  # 20 steps off, but 5 of them in an intersection: skipped, so 15: passes
    dev[3, 0:10] = dev[3, 15:25] = 1.0  # 10 + 10 with 5 in-intersection steps between: no reset -> 20: fails
    inter = np.zeros((4, 30), dtype=bool)
    inter[2, 10:15] = True
    inter[3, 10:15] = True
    np.testing.assert_array_equal(lane_keeping(dev, inter, 0.5, 20), [1.0, 0.0, 1.0, 0.0])
    assert lane_keeping(np.full((1, 30), 0.5), np.zeros((1, 30), bool), 0.5, 20)[0] == 1.0  # limit is strict


def test_aggregate_and_human_filter_by_hand():
    sub = {"NC": np.array([1.0, 0.5]), "DAC": np.array([1.0, 1.0]), "DDC": np.array([1.0, 1.0]),
           "TLC": np.array([1.0, 1.0]), "EP": np.array([0.5, 1.0]), "TTC": np.array([1.0, 0.0]),
           "LK": np.array([0.0, 1.0]), "HC": np.array([1.0, 1.0])}
    np.testing.assert_allclose(aggregate_epdms(sub), [(2.5 + 5 + 0 + 2) / 14, 0.5 * (5 + 0 + 2 + 2) / 14])
    f = human_filter(sub, {"NC": 1.0, "DAC": 1.0, "DDC": 1.0, "TLC": 1.0, "EP": 1.0, "TTC": 0.0, "LK": 0.0, "HC": 1.0})
    np.testing.assert_array_equal(f["TTC"], [1.0, 1.0])  # the human fails TTC too: not the agent's fault
    np.testing.assert_array_equal(f["LK"], [1.0, 1.0])
    np.testing.assert_array_equal(f["NC"], sub["NC"])  # untouched where the human passes
    np.testing.assert_allclose(aggregate_epdms(f), [(2.5 + 5 + 2 + 2) / 14, 0.5 * 14 / 14])


def test_history_comfort_sees_the_history():
    t = np.arange(41) * 0.1
    states = np.zeros((1, 41, 9))
    states[0, :, 0] = 10 * t  # 10 m/s, straight: comfortable
    states[0, :, 3] = 10.0
    calm = np.zeros((15, 9))
    calm[:, 0] = 10 * (np.arange(-15, 0) * 0.1)
    calm[:, 3] = 10.0
    assert history_comfort(calm, states)[0] == 1.0
    jerky = calm.copy()
    jerky[::2, 5] = 6.0  # longitudinal acceleration flipping every 0.1 s in the history
    assert history_comfort(jerky, states)[0] == 0.0 and history_comfort(None, states)[0] == 1.0


@pytest.mark.parametrize("path", PARITY_FILES)
def test_epdms_on_a_scene_is_consistent_with_pdms(path):
    """Where LK, HC and TLC are 1 and no human filter applies, EPDMS = NC DAC DDC (5 EP + 5 TTC + 4) / 14
    with r2se's own PDMS sub-scores (EP against the reference, masked by the multipliers)."""
    scene, cases = load_parity(path)
    poses = np.array([c["poses"] for c in cases])
    cache = MetricCache(scene)
    v1 = cache.score(poses)
    from r2se.sim.epdms import EPDMSConfig

    e = EPDMSScorer(cache, EPDMSConfig(human_penalty_filter=False)).score(poses)
    for k in ("NC", "DAC", "DDC", "TTC"):
        np.testing.assert_array_equal(e[k], getattr(v1, k))
    assert np.all((e["EPDMS"] >= 0) & (e["EPDMS"] <= 1))
    plain = (e["LK"] == 1) & (e["HC"] == 1)
    want = e["NC"] * e["DAC"] * e["DDC"] * (5 * e["EP"] + 5 * e["TTC"] + 4) / 14
    np.testing.assert_allclose(e["EPDMS"][plain], want[plain])
    assert plain.any()


def test_the_human_filter_only_lifts_scores():
    scene, cases = load_parity(PARITY_FILES[-1])
    poses = np.array([c["poses"] for c in cases])
    cache = MetricCache(scene)
    from r2se.sim.epdms import EPDMSConfig

    off = EPDMSScorer(cache, EPDMSConfig(human_penalty_filter=False)).score(poses)
    scorer = EPDMSScorer(cache)
    on = scorer.score(poses)
    assert scorer.human is not None and set(scorer.human) >= {"NC", "DAC", "DDC", "TTC", "LK", "HC"}
    assert np.all(on["EPDMS"] >= off["EPDMS"] - 1e-12)
    lifted = [k for k, v in scorer.human.items() if v == 0.0 and k != "raw"]
    for k in lifted:
        assert np.all(on[k][np.array([r == "" for r in on["reason"]])] == 1.0)


def test_cli_epdms_json(capsys):
    import json
    from pathlib import Path

    from r2se.cli import main

    root = Path(__file__).resolve().parents[2]
    assert main(["score", str(root / "examples" / "scene_junction.json"), str(root / "examples" / "candidates_junction.json"),
                 "--metric", "epdms", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows and all(set(r) == {"NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EPDMS"} for r in rows)
    assert all(0 <= r["EPDMS"] <= 1 for r in rows)


def test_evaluate_with_epdms_adds_its_columns(smoke_data, tmp_path):
    import csv
    import json

    from r2se.cli import main

    assert main(["evaluate", "--data", str(smoke_data), "--planners", "expert", "constant_velocity", "--metric", "epdms",
                 "--out", str(tmp_path / "ev")]) == 0
    s = json.loads((tmp_path / "ev" / "summary.json").read_text())
    for p in ("expert", "constant_velocity"):
        assert {"TLC", "LK", "HC", "EPDMS"} <= set(s[p]["all"]) and 0 <= s[p]["all"]["EPDMS"] <= 1
    assert s["expert"]["all"]["TLC"] == 1.0
    head = next(csv.reader(open(tmp_path / "ev" / "per_scene.csv")))
    assert head[-5:] == ["TLC", "LK", "HC", "EPDMS", "reason"]


def test_traffic_light_compliance_by_hand():
    import shapely

    from r2se.sim.epdms import traffic_light_compliance

    red = [shapely.box(10.0, -2.0, 12.0, 2.0)]  # a red lane connector 10 .. 12 m ahead
    # two plans, two steps each, a 2 m x 1 m box: plan 0 stops with its front at 9.5 m, plan 1 reaches 10.5 m
    def box(x):
        return [[x + 1, 0.5], [x - 1, 0.5], [x - 1, -0.5], [x + 1, -0.5]]
    corners = np.array([[box(5.0), box(8.5)], [box(5.0), box(9.5)]])
    np.testing.assert_array_equal(traffic_light_compliance(corners, red), [1.0, 0.0])
    np.testing.assert_array_equal(traffic_light_compliance(corners, []), [1.0, 1.0])


def test_red_light_of_a_converted_navsim_scene_sets_tlc(tmp_path):
    """A NAVSIM scene whose route has a red lane connector ahead: the plan that drives into it gets TLC 0."""
    import dataclasses

    from r2se.data.scene import Lane, MapData
    from r2se.navsim.logs import iter_log_scenes
    from r2se.sim.epdms import red_light_lanes

    fix = PARITY_FILES[0].parents[1] / "navsim"
    sc = next(iter_log_scenes(fix / "navsim_logs" / "mini", fix / "maps"))
    x0, y0, h = sc.ego.state_at_t0()[:3]
    c, s = np.cos(h), np.sin(h)
    ahead = np.array([[x0 + c * a - s * b, y0 + s * a + c * b] for a, b in ((14, 2), (14, -2), (18, -2), (18, 2))])
    light = Lane(id="red_1", polygon=ahead, centerline=ahead[[0, 3]])
    meta = {**sc.meta, "navsim": {**sc.meta["navsim"], "traffic_lights": [["red_1", True], ["x", False]]}}
    sc = dataclasses.replace(sc, map=MapData(sc.map.drivable_areas, sc.map.intersections, sc.map.lanes + (light,)),
                             route=dataclasses.replace(sc.route, lane_ids=sc.route.lane_ids + ("red_1",)), meta=meta)
    assert red_light_lanes(sc) == ["red_1"]
    t = np.arange(1, 9) * 0.5
    stop = np.stack([np.minimum(2.0 * t, 5.0), 0 * t, 0 * t], axis=1)  # stops at 5 m
    go = np.stack([6.0 * t, 0 * t, 0 * t], axis=1)  # 24 m in 4 s: through the light
    from r2se.sim.epdms import EPDMSConfig

    cache = MetricCache(sc)
    out = EPDMSScorer(cache, EPDMSConfig(human_penalty_filter=False)).score(np.stack([stop, go]))
    np.testing.assert_array_equal(out["TLC"], [1.0, 0.0])
    assert out["EPDMS"][1] == 0.0
    # the logged human drives through this (made-up) light too, so navsim's human filter lifts TLC to 1
    filtered = EPDMSScorer(cache)
    assert filtered.human["TLC"] == 0.0
    np.testing.assert_array_equal(filtered.score(np.stack([stop, go]))["TLC"], [1.0, 1.0])
