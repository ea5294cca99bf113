"""PDM-Closed reference for scenes without one."""

import numpy as np

from r2se.sim.pdm_closed import idm_proposals
from r2se.sim.scorer import MetricCache
from tests.scenes import agent, road_scene, straight_plan


def test_free_road_reference_is_clean_and_fast():
    scene = road_scene(v0=10.0).with_reference(None)
    cache = MetricCache(scene)
    ref = cache.reference
    assert len(ref.t) == 51 and ref.t[-1] == 5.0
    assert cache.reference_metrics["NC"] == 1.0 and cache.reference_metrics["DAC"] == 1.0
    # speed limit 15 m/s, IDM a_max 1.5: from 10 m/s the full-speed proposal covers > 40 m in 4 s
    assert cache.reference_raw_progress_m > 40.0
    t = cache.score(np.array([straight_plan(10.0)]))
    assert 0.8 < t.EP[0] <= 1.0


def test_idm_stops_behind_a_parked_car():
    # Parked car 30 m ahead in the ego lane; the on-lane proposals must brake and not reach it.
    scene = road_scene([agent("parked", 30.0, 1.75)], v0=10.0).with_reference(None)
    cache = MetricCache(scene)
    props = idm_proposals(cache)
    on_lane = props[5:10]  # lateral offset 0
    front = on_lane[:, :, 0] + cache.vehicle.rear_axle_to_center + cache.vehicle.half_length
    assert np.all(front[:, -1] < 30.0 - 2.4)
    assert cache.reference_metrics["NC"] == 1.0


def test_proposal_grid_shape():
    cache = MetricCache(road_scene().with_reference(None))
    props = idm_proposals(cache)
    assert props.shape == (15, 51, 7)
    np.testing.assert_allclose(props[:, 0, :3], np.broadcast_to(cache.initial_state[:3], (15, 3)))
