"""highway-env's closest-lane query, answered exactly with far fewer lane evaluations.

Every vehicle asks ``RoadNetwork.get_closest_lane_index(position, heading)`` once per simulation
step, and highway-env answers it by evaluating every lane of the map: the weighted distance

    d_i = |r| + max(s - L, 0) + max(-s, 0) + |heading - lane heading at s|      (s, r: lane coordinates)

then ``argmin`` (the first lane at the minimum, in graph order). On the junction and roundabout
maps that is a third of the benchmark build's simulation time.

:class:`IndexedRoadNetwork` returns the same lane index, bit for bit, by skipping lanes that cannot
win. For every lane, the Euclidean distance from the position to the lane's centre curve is at most
kappa (|r| + max(s - L, 0) + max(-s, 0)) <= kappa d_i, where kappa = 1 for straight and circular lanes
(an arc's chord is shorter than the arc) and kappa = sqrt(1 + (A omega)^2) for highway-env's sine
lanes (amplitude A, pulsation omega: the curve's slope bound beyond the lane's end). The distance
to an axis-aligned box around the curve is smaller still, so

    lb_i = dist(position, box_i) / kappa_i <= d_i.

Lanes are evaluated in ascending lb; once the next lb exceeds the best d found, no remaining lane
can reach it. Every lane at the minimum has lb <= min, so all of them are evaluated, and the tie
goes to the first in graph order, as ``argmin`` does. Lanes of any other class get lb = 0 (always
evaluated). The distances themselves come from the lane's own ``distance_with_heading``, so the
values compared are highway-env's.
"""

from __future__ import annotations

import numpy as np

_SAMPLE_M = 1.0  # [m] spacing of the centre-curve samples that the boxes are built from
_SLACK = 1e-6  # [m] subtracted from every bound (float rounding of the box and the hypot)
_PLAIN_UP_TO = 6  # lanes: maps this small are searched lane by lane, as highway-env does


def lane_bound(lane) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(box lo [2], box hi [2], 1 / kappa) of a lane's centre curve, or None (no safe bound known)."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    length = float(lane.length)
    if not np.isfinite(length) or length <= 0:
        return None
    if type(lane) is StraightLane:
        pts, kappa, margin = np.stack([lane.start, lane.end]).astype(np.float64), 1.0, 0.0
    elif type(lane) in (CircularLane, SineLane):
        kappa = 1.0 if type(lane) is CircularLane else float(np.hypot(1.0, lane.amplitude * lane.pulsation))
        n = int(np.ceil(length / _SAMPLE_M)) + 1
        s = np.linspace(0.0, length, n)
        pts = np.array([lane.position(float(si), 0.0) for si in s], dtype=np.float64)
        # every point of the curve lies within half a sample spacing of arc length (<= kappa * h / 2
        # in a straight line) of a sample
        margin = kappa * (length / max(n - 1, 1)) / 2.0
    else:
        return None
    return pts.min(axis=0) - margin, pts.max(axis=0) + margin, 1.0 / kappa


class _Index:
    def __init__(self, graph: dict):
        self.indexes, self.lanes = [], []
        for _from, to_dict in graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
        n = len(self.lanes)
        self.lo = np.full((n, 2), -np.inf)
        self.hi = np.full((n, 2), np.inf)
        self.inv_kappa = np.zeros(n)
        for i, lane in enumerate(self.lanes):
            b = lane_bound(lane)
            if b is not None:
                self.lo[i], self.hi[i], self.inv_kappa[i] = b

    def closest(self, position, heading) -> tuple:
        if len(self.lanes) <= _PLAIN_UP_TO:  # a bound costs more than it saves: evaluate every lane
            d = [lane.distance_with_heading(position, heading) for lane in self.lanes]
            return self.indexes[int(np.argmin(d))]
        p = np.asarray(position, dtype=np.float64)
        gap = np.maximum(np.maximum(self.lo - p, p - self.hi), 0.0)  # [n, 2] per-axis distance to each box
        with np.errstate(invalid="ignore"):  # inf - inf of unbounded lanes: their bound is 0 anyway
            lb = np.where(self.inv_kappa > 0, np.hypot(gap[:, 0], gap[:, 1]) * self.inv_kappa - _SLACK, -np.inf)
        best, best_i = np.inf, -1
        for i in np.argsort(lb, kind="stable"):
            if lb[i] > best:
                break
            d = self.lanes[i].distance_with_heading(position, heading)
            if d < best or (d == best and i < best_i) or best_i < 0:
                best, best_i = d, int(i)
        return self.indexes[best_i]


def _network_class():
    from highway_env.road.road import RoadNetwork

    class IndexedRoadNetwork(RoadNetwork):
        """highway-env's RoadNetwork whose closest-lane query prunes lanes by a distance bound (module doc)."""

        def add_lane(self, _from, _to, lane):
            self.__dict__.pop("_r2se_lane_index", None)  # the index is rebuilt at the next query
            return super().add_lane(_from, _to, lane)

        def get_closest_lane_index(self, position, heading=None):
            idx = self.__dict__.get("_r2se_lane_index")
            if idx is None:
                idx = _Index(self.graph)
                self.__dict__["_r2se_lane_index"] = idx
            return idx.closest(position, heading)

    return IndexedRoadNetwork


_CLASS = None


def index_network(network) -> None:
    """Make ``network`` (a highway-env RoadNetwork, in place) answer closest-lane queries through the index."""
    global _CLASS
    if _CLASS is None:
        _CLASS = _network_class()
    if type(network).__name__ == "RoadNetwork":
        network.__class__ = _CLASS


def recorded_queries(family: str, seed: int, seconds: float) -> list[tuple]:
    """Every closest-lane query of one simulated episode, (network, position [2], heading), answered by
    highway-env's own method while recorded (for the equality test and the benchmark)."""
    from highway_env.road.road import RoadNetwork

    from r2se.bench.episode import run_episode

    global _CLASS
    calls = []
    plain = RoadNetwork.get_closest_lane_index

    def recording(self, position, heading=None):
        calls.append((self, np.array(position, dtype=float), heading))
        return plain(self, position, heading)

    saved = _CLASS
    _CLASS = type("Recording", (RoadNetwork,), {"get_closest_lane_index": recording})
    try:
        run_episode(family, seed, seconds)
    finally:
        _CLASS = saved
    return calls
