"""The indexed closest-lane query answers exactly what highway-env's own query answers."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from r2se.bench import lane_index
from r2se.bench.episode import FAMILIES


def _hand_network() -> RoadNetwork:
    """Ten lanes of every bounded kind (so the index prunes), crossing and overlapping."""
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [50, 0]))
    net.add_lane("a", "b", StraightLane([0, 4], [50, 4]))
    net.add_lane("b", "c", CircularLane([50, 20], 20, -np.pi / 2, 0, clockwise=True))
    net.add_lane("c", "b", CircularLane([50, 20], 24, 0, -np.pi / 2, clockwise=False))
    net.add_lane("d", "e", SineLane([0, -30], [80, -30], amplitude=3.0, pulsation=2 * np.pi / 20, phase=0.3))
    net.add_lane("e", "f", StraightLane([80, -30], [80, 40]))
    net.add_lane("f", "g", CircularLane([60, 40], 20, 0, np.pi, clockwise=True))
    net.add_lane("g", "h", StraightLane([40, 40], [-20, -10]))
    net.add_lane("h", "a", SineLane([-20, -10], [0, 0], amplitude=1.0, pulsation=0.5, phase=0.0))
    net.add_lane("x", "y", StraightLane([25, -40], [25, 60]))
    return net


def test_bound_never_exceeds_the_lane_distance():
    """lb_i = dist(p, box_i) / kappa_i <= highway-env's distance to lane i, for every lane and point."""
    net = _hand_network()
    idx = lane_index._Index(net.graph)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-60, -80], [140, 100], size=(3000, 2))
    for p in pts:
        gap = np.maximum(np.maximum(idx.lo - p, p - idx.hi), 0.0)
        lb = np.hypot(gap[:, 0], gap[:, 1]) * idx.inv_kappa
        d = np.array([lane.distance(p) for lane in idx.lanes])
        assert np.all(lb <= d + 1e-9), (p, lb - d)
    assert np.all(idx.inv_kappa > 0)  # every lane of the hand network is bounded
    assert idx.inv_kappa[4] == pytest.approx(1 / np.hypot(1, 3.0 * 2 * np.pi / 20))  # the sine lane's kappa


def test_same_answers_as_highway_env_on_a_hand_network():
    net = _hand_network()
    plain = RoadNetwork.get_closest_lane_index
    lane_index.index_network(net)
    assert type(net).__name__ == "IndexedRoadNetwork"
    rng = np.random.default_rng(1)
    for p, h in zip(rng.uniform([-60, -80], [140, 100], size=(2000, 2)), rng.uniform(-4, 4, size=2000)):
        assert net.get_closest_lane_index(p, h) == plain(net, p, h)
        assert net.get_closest_lane_index(p) == plain(net, p)
    # ties go to the first lane in graph order, as argmin does: a point equidistant from two lanes
    assert net.get_closest_lane_index(np.array([10.0, 2.0]), 0.0) == plain(net, np.array([10.0, 2.0]), 0.0)
    # a lane added later is seen (the index is rebuilt)
    net.add_lane("y", "z", StraightLane([200, 200], [260, 200]))
    assert net.get_closest_lane_index(np.array([230.0, 201.0]), 0.0) == ("y", "z", 0)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_same_answers_as_highway_env_in_every_family(family):
    """Every query of a simulated episode (all vehicles, every step) gets highway-env's own answer."""
    calls = lane_index.recorded_queries(family, 5, 3.0)
    plain = RoadNetwork.get_closest_lane_index
    assert len(calls) > 50
    net = calls[0][0]
    indexed = lane_index._network_class().get_closest_lane_index
    for _, p, h in calls:
        assert indexed(net, p, h) == plain(net, p, h)
