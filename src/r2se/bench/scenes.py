"""Cut an episode log into ``r2se.scene/1`` windows: 2 s history, the current frame, 5 s future.

Map: every lane of the road network sampled as a polygon (boundaries at +-width/2, highway-env's
own lane widths) with its centerline, cropped to the neighbourhood of the ego; the drivable area
is the union of the lane polygons grown by a ``SHOULDER_M`` shoulder and cut into hole-free pieces
(highway-env counts a vehicle on the road while its centre is on a lane, so its box reaches past
the lane edge by up to its half width plus the yaw of a curve; ``docs/benchmark.md``); junction
areas (intersection connectors, the roundabout ring) are the intersections. The route is the
chain of lanes the expert drives through, lane changes included (``route_centerline``). The ego's
accelerations are backward differences (no sample depends on a later one). The reference is
PDM-Closed, computed once here (the metric cache). Windows that reach an expert collision, or
the U-turn highway-env makes at the end of a road, are not cut (``RoadGeometry.valid_windows``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import shapely
from shapely.ops import split

from r2se.bench.episode import DT, EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH, EpisodeLog
from r2se.data.plans import expert_plan
from r2se.data.scene import AgentTrack, EgoTrack, Lane, MapData, Route, Scene, VehicleParams

HISTORY_FRAMES = 20  # 2 s
FUTURE_FRAMES = 50  # 5 s
MAP_RADIUS_M = 100.0  # as NAVSIM's metric cache
LANE_STEP_M = 2.0
SHOULDER_M = 1.5  # [m] drivable margin beyond the outer lane edges (docs/benchmark.md: why 1.5)


def lane_name(index) -> str:
    return f"{index[0]}>{index[1]}>{index[2]}"


class RoadGeometry:
    """Sampled lanes of an episode's road network (sampling restricted to near the ego's path)."""

    def __init__(self, log: EpisodeLog, margin_m: float = 160.0):
        net = log.road.network
        path = log.ego[:, :2]
        lo, hi = path.min(axis=0) - margin_m, path.max(axis=0) + margin_m
        self.lanes: dict[str, dict] = {}
        self.successors: dict[str, list[str]] = {}
        for a, nexts in net.graph.items():
            for b, lanes in nexts.items():
                for k, lane in enumerate(lanes):
                    name = lane_name((a, b, k))
                    # coarse pass (every 20 m) to find the part of the lane near the ego's path
                    coarse = np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length / 20.0)) + 1))
                    cc = np.array([lane.position(si, 0.0) for si in coarse])
                    near = np.flatnonzero(np.all((cc >= lo) & (cc <= hi), axis=1))
                    if len(near) == 0:
                        continue
                    s_lo = coarse[max(near[0] - 1, 0)]
                    s_hi = coarse[min(near[-1] + 1, len(coarse) - 1)]
                    n = max(2, int(np.ceil((s_hi - s_lo) / LANE_STEP_M)) + 1)
                    s = np.linspace(s_lo, s_hi, n)
                    c = np.array([lane.position(si, 0.0) for si in s])
                    w = np.array([lane.width_at(si) for si in s]) / 2.0
                    h = np.array([lane.heading_at(si) for si in s])
                    nrm = np.stack([-np.sin(h), np.cos(h)], axis=1)
                    self.lanes[name] = {"s": s, "c": c, "left": c + nrm * w[:, None], "right": c - nrm * w[:, None],
                                        "speed_limit": getattr(lane, "speed_limit", None), "edge": (a, b),
                                        "junction": _is_junction(log.family, a, b)}
        for name, d in self.lanes.items():
            a, b = d["edge"]
            self.successors[name] = [n for n, e in self.lanes.items() if e["edge"][0] == b]
        # static per episode: the drivable area and the junctions, as hole-free shapely pieces
        polys = [np.concatenate([d["left"], d["right"][::-1]]) for d in self.lanes.values()]
        self.drivable = [shapely.Polygon(p) for p in _hole_free(_closed_union(polys))]
        junction = [np.concatenate([d["left"], d["right"][::-1]]) for d in self.lanes.values() if d["junction"]]
        if junction and log.family == "intersection":  # the junction box: hull of its connectors
            hull = shapely.union_all([shapely.Polygon(p).buffer(0) for p in junction]).convex_hull
            self.junctions = [shapely.Polygon(p) for p in _hole_free(hull)]
        else:  # the roundabout ring (its island is not drivable)
            self.junctions = [shapely.Polygon(p) for p in _hole_free(_closed_union(junction, 0.0))] if junction else []

    def continues(self, a: str, b: str, max_turn_rad: float = np.deg2rad(60), max_gap_m: float = 3.0) -> bool:
        """Lane ``b`` starts roughly where and in the direction that lane ``a`` ends (no U-turns)."""
        ca, cb = self.lanes[a]["c"], self.lanes[b]["c"]
        if np.hypot(*(ca[-1] - cb[0])) > max_gap_m:
            return False
        ha = np.arctan2(*(ca[-1] - ca[-2])[::-1])
        hb = np.arctan2(*(cb[1] - cb[0])[::-1])
        return abs(np.angle(np.exp(1j * (hb - ha)))) <= max_turn_rad

    def same_edge(self, a: str, b: str) -> bool:
        return self.lanes[a]["edge"] == self.lanes[b]["edge"]

    def connected(self, a: str, b: str) -> bool:
        """The expert can go from lane ``a`` to lane ``b`` directly: a lane change within one road
        edge, or ``b`` on an edge after ``a``'s that continues it (into another lane of that edge
        too: a roundabout entry joins the ring's outer lane, the expert may take the inner one)."""
        return self.same_edge(a, b) or (self.lanes[a]["edge"][1] == self.lanes[b]["edge"][0]
                                        and self.continues(a, b, max_gap_m=6.0))

    def on_map(self, xy: np.ndarray) -> np.ndarray:
        """[F] True where the points [F, 2] lie on the episode's drivable area (shoulder included)."""
        out = np.zeros(len(xy), dtype=bool)
        for p in self.drivable + self.junctions:
            out |= shapely.contains_xy(p, xy[:, 0], xy[:, 1])
        return out

    def valid_windows(self, log: EpisodeLog, stride: int) -> list[int]:
        """Current frames of the windows whose whole span keeps the expert on the map and free of
        collisions.

        highway-env roads end (merge, junction and roundabout exits): once the expert drives past
        the last lane its scenes would score it off-road, so such windows are not cut. highway-env's
        IDM expert is not collision-free at junctions; a window whose span reaches its collision
        (or lies after it: a crashed vehicle stands still for good) is no demonstration, so it is
        not cut either (NAVSIM's human has NC = 100 on navtest).
        """
        ok = self.on_map(log.ego[:, :2])
        crashed = np.cumsum(log.ego_crashed) > 0  # from the expert's first collision on
        ended = np.cumsum(self.turned_back(log)) > 0  # from a U-turn at the end of the road on
        n = len(ok)
        return [f0 for f0 in range(HISTORY_FRAMES, n - FUTURE_FRAMES, stride)
                if ok[f0 - HISTORY_FRAMES:f0 + FUTURE_FRAMES + 1].all() and not crashed[f0 + FUTURE_FRAMES]
                and not ended[f0 + FUTURE_FRAMES]]

    def turned_back(self, log: EpisodeLog, min_turn_rad: float = np.deg2rad(120)) -> np.ndarray:
        """[F] True at the frames where the expert enters a lane that starts where its previous
        one ends but runs back the other way: highway-env turns a vehicle around at the end of
        its road (the intersection's and the roundabout's outer ends), which no route does."""
        out = np.zeros(len(log.ego_lane), dtype=bool)
        prev = None
        for f, li in enumerate(log.ego_lane):
            if li is None:
                continue
            n = lane_name(li)
            if n not in self.lanes:
                continue
            if prev is not None and n != prev and self.lanes[prev]["edge"][1] == self.lanes[n]["edge"][0]:
                ca, cb = self.lanes[prev]["c"], self.lanes[n]["c"]
                ha = np.arctan2(*(ca[-1] - ca[-2])[::-1])
                hb = np.arctan2(*(cb[1] - cb[0])[::-1])
                out[f] = abs(np.angle(np.exp(1j * (hb - ha)))) > min_turn_rad
            prev = n
        return out

    @staticmethod
    def clip(pieces: list, center: np.ndarray, radius: float) -> list[np.ndarray]:
        """Pieces cut to the square of half-size ``radius`` around ``center`` (still hole-free)."""
        x0, y0, x1, y1 = center[0] - radius, center[1] - radius, center[0] + radius, center[1] + radius
        box = None
        out = []
        for p in pieces:
            bx0, by0, bx1, by1 = p.bounds
            if bx1 <= x0 or bx0 >= x1 or by1 <= y0 or by0 >= y1:
                continue
            if bx0 >= x0 and bx1 <= x1 and by0 >= y0 and by1 <= y1:  # wholly inside: no clipping
                out.append(np.asarray(p.exterior.coords)[:-1])
                continue
            box = box if box is not None else shapely.box(x0, y0, x1, y1)
            out.extend(_hole_free(p.intersection(box)))
        return out

    def _near(self, center: np.ndarray, radius: float) -> dict[str, np.ndarray]:
        """Per lane, which centerline samples lie within ``radius`` (one vectorised pass, memoised)."""
        key = (float(center[0]), float(center[1]), float(radius))
        if getattr(self, "_near_key", None) != key:
            if not hasattr(self, "_all_c"):
                self._names = list(self.lanes)
                self._all_c = np.concatenate([self.lanes[n]["c"] for n in self._names])
                self._cuts = np.cumsum([len(self.lanes[n]["c"]) for n in self._names])[:-1]
            d2 = ((self._all_c - center) ** 2).sum(axis=1) <= radius * radius
            self._near_cache = dict(zip(self._names, np.split(d2, self._cuts)))
            self._near_key = key
        return self._near_cache

    def cropped(self, name: str, center: np.ndarray, radius: float):
        """(centerline, polygon) of the lane part within ``radius`` of ``center``, or None."""
        d = self.lanes[name]
        near = self._near(center, radius)[name]
        if np.count_nonzero(near) < 2:
            return None
        idx = np.flatnonzero(near)
        i0, i1 = max(idx[0] - 1, 0), min(idx[-1] + 1, len(d["s"]) - 1)
        c = d["c"][i0:i1 + 1]
        poly = np.concatenate([d["left"][i0:i1 + 1], d["right"][i0:i1 + 1][::-1]])
        return c, poly


def _is_junction(family: str, a: str, b: str) -> bool:
    if family == "intersection":
        return a.startswith("ir") and b.startswith("il")
    if family == "roundabout":
        ring = {"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"}
        return a in ring and b in ring
    return False


def _hole_free(geom) -> list[np.ndarray]:
    """Exterior rings of ``geom`` cut so that no piece has a hole (the scene format has none)."""
    polys = list(getattr(geom, "geoms", [geom]))
    out: list[np.ndarray] = []
    while polys:
        p = polys.pop()
        if p.is_empty or p.area < 1e-6:
            continue
        if not isinstance(p, shapely.Polygon):
            polys.extend(getattr(p, "geoms", []))
            continue
        if len(p.interiors) == 0:
            out.append(np.asarray(p.exterior.coords)[:-1])
            continue
        hx = shapely.Polygon(p.interiors[0]).centroid.x
        y0, y1 = p.bounds[1] - 1, p.bounds[3] + 1
        polys.extend(split(p, shapely.LineString([(hx, y0), (hx, y1)])).geoms)
    return out


def _closed_union(polys: list[np.ndarray], shoulder_m: float = SHOULDER_M):
    """Union of lane polygons grown by a ``shoulder_m`` margin (closes the gaps between lanes)."""
    if not polys:
        return shapely.Polygon()
    u = shapely.union_all([shapely.Polygon(p).buffer(0) for p in polys])
    return u.buffer(shoulder_m, quad_segs=2).simplify(0.05)


LANE_CHANGE_BLEND_S = 2.0  # [s] a lane change in the route is a blend over this much driving ...
LANE_CHANGE_BLEND_M = (10.0, 60.0)  # [m] ... clipped to this range of arc length


def _lane(log: EpisodeLog, name: str):
    a, b, k = name.split(">")
    return log.road.network.get_lane((a, b, int(k)))


def route_runs(log: EpisodeLog, roads: RoadGeometry, first: int) -> list[list]:
    """The expert's lanes from frame ``first`` on as runs [lane name, first frame, last frame],
    each run connected to the one before it: the same road edge (a lane change) or a successor
    edge that continues it. highway-env assigns the closest lane each step; a lane that does not
    connect (a wrong connector inside a junction, an entry lane passed at a roundabout exit) is
    dropped, and so is a run that the next one does not continue from when the one before it
    does, or that leaves the same node as the next one (the other branch of a fork)."""
    runs: list[list] = []
    for f in range(max(first, 0), len(log.ego_lane)):
        li = log.ego_lane[f]
        if li is None:
            continue
        n = lane_name(li)
        if n not in roads.lanes:
            continue
        if runs and runs[-1][0] == n:
            runs[-1][2] = f
        else:
            runs.append([n, f, f])
    seq: list[list] = []
    for r in runs:
        if not seq:
            seq.append(r)
        elif seq[-1][0] == r[0]:  # back on the lane after a dropped run
            seq[-1][2] = r[2]
        elif roads.connected(seq[-1][0], r[0]):
            seq.append(r)
        elif (len(seq) >= 2 and roads.connected(seq[-2][0], r[0])) or \
                roads.lanes[seq[-1][0]]["edge"][0] == roads.lanes[r[0]]["edge"][0]:
            seq.pop()  # the other branch of a fork: highway-env had assigned the wrong one by proximity
            if seq and seq[-1][0] == r[0]:
                seq[-1][2] = r[2]
            else:
                seq.append(r)
    return seq


def route_centerline(log: EpisodeLog, roads: RoadGeometry, f0: int, kept: set, center: np.ndarray,
                     radius: float) -> tuple[list[str], np.ndarray]:
    """(lanes, centerline [P, 2]) of the route of the window at ``f0``: the lanes the expert
    drives from 2 s before t0 on (``route_runs``), a lane change blended over
    ``LANE_CHANGE_BLEND_S`` of driving around where the expert crossed into the new lane, then
    extended ahead through successors (no U-turns); sampled every ``LANE_STEP_M`` from the
    simulator's own lane geometry and cut to ``radius`` around ``center``. The line never turns
    back (a point that would go backwards along the line is dropped)."""
    runs = route_runs(log, roads, f0 - HISTORY_FRAMES)
    if not runs:
        near = min(kept, key=lambda n: np.min(np.hypot(*(roads.lanes[n]["c"] - center).T)))
        runs = [[near, f0, f0]]
    names = [r[0] for r in runs]
    while len(names) < 12:  # extend ahead through successors so the centerline outlasts the window
        last = names[-1]
        nxt = [s for s in roads.successors.get(last, []) if s not in names and roads.continues(last, s)]
        if not nxt:
            break
        same = [s for s in nxt if s.split(">")[2] == last.split(">")[2]]
        names.append((same or nxt)[0])
        runs.append([names[-1], None, None])
    pts: list[np.ndarray] = []
    s_start = 0.0
    carry = None  # (offset [2] m, length m) to ease out at the start of the next lane
    for i, (name, _, _) in enumerate(runs):
        lane = _lane(log, name)
        s_end = float(lane.length)
        blend = None
        if i + 1 < len(runs) and runs[i + 1][1] is not None and roads.same_edge(name, runs[i + 1][0]):
            f_sw = runs[i + 1][1]  # the first frame in the new lane: the expert is about midway
            s_sw = float(lane.local_coordinates(log.ego[f_sw, :2])[0])
            half = 0.5 * float(np.clip(LANE_CHANGE_BLEND_S * log.ego[f_sw, 3], *LANE_CHANGE_BLEND_M))
            s_end = float(np.clip(max(s_sw - half, s_start), 0.0, lane.length))
            blend = (s_end, float(np.clip(max(s_sw + half, s_end), 0.0, lane.length)), _lane(log, runs[i + 1][0]))
        lo, hi = s_start, s_end
        if lane.length > 2 * radius + 40.0:  # a long (straight) lane: sample only near the ego
            s_c = float(lane.local_coordinates(center)[0])
            lo, hi = max(lo, s_c - radius - 10.0), min(hi, s_c + radius + 10.0)
        n = max(2, int(np.ceil((hi - lo) / LANE_STEP_M)) + 1)
        if hi > lo:
            ss = np.linspace(lo, hi, n)
            piece = np.array([lane.position(si, 0.0) for si in ss])
            if carry is not None:  # the previous lane ended beside this one's start: ease across
                offset, length = carry
                w = np.clip(ss / length, 0.0, 1.0)
                piece += (0.5 + 0.5 * np.cos(np.pi * w))[:, None] * offset
            pts.extend(piece)
        carry = None
        if blend is None and i + 1 < len(runs) and not roads.same_edge(name, runs[i + 1][0]):
            nxt = _lane(log, runs[i + 1][0])
            gap = np.asarray(lane.position(lane.length, 0.0)) - np.asarray(nxt.position(0.0, 0.0))
            if np.hypot(*gap) > 0.5:  # into another lane of the next edge (a roundabout entry)
                v = log.ego[runs[i + 1][1], 3] if runs[i + 1][1] is not None else 10.0
                carry = (gap, float(np.clip(LANE_CHANGE_BLEND_S * v, *LANE_CHANGE_BLEND_M)))
        if blend is not None:
            b0, b1, other = blend
            nb = max(2, int(np.ceil((b1 - b0) / LANE_STEP_M)) + 1)
            sb = np.linspace(b0, b1, nb)
            w = 0.5 - 0.5 * np.cos(np.pi * (sb - b0) / max(b1 - b0, 1e-9))  # smooth 0 -> 1
            for si, wi in zip(sb, w):
                pa = lane.position(si, 0.0)
                pb = other.position(other.local_coordinates(pa)[0], 0.0)
                pts.append((1 - wi) * pa + wi * pb)
            s_start = float(np.clip(other.local_coordinates(lane.position(b1, 0.0))[0], 0.0, other.length))
        else:
            s_start = 0.0
    line = _forward_only(np.asarray(pts, dtype=np.float64))
    inside = np.hypot(*(line - center).T) <= radius
    if inside.any():  # the contiguous stretch within the radius around the point nearest the ego
        k = int(np.argmin(np.hypot(*(line - center).T)))
        lo, hi = k, k
        while lo > 0 and inside[lo - 1]:
            lo -= 1
        while hi + 1 < len(line) and inside[hi + 1]:
            hi += 1
        line = line[lo:hi + 1]
    if len(line) < 2:
        line = np.asarray(pts[:2] if len(pts) >= 2 else [center, center + 1.0], dtype=np.float64)
    return names, line


def _forward_only(line: np.ndarray, min_step_m: float = 0.2) -> np.ndarray:
    """``line`` [P, 2] without the points that would go backwards along it: a point is kept when it
    is at least ``min_step_m`` ahead of the last kept one along the last kept direction (lane
    pieces overlap by a sample where they join; a blend's end can lie behind the next lane's start)."""
    if len(line) < 2:
        return line
    pts = line.tolist()  # plain floats: this loop runs once per route sample
    keep = [0]
    lx, ly = pts[0]
    dx = dy = None
    for i in range(1, len(pts)):
        x, y = pts[i]
        sx, sy = x - lx, y - ly
        n = (sx * sx + sy * sy) ** 0.5
        if n < 1e-6 or (dx is not None and sx * dx + sy * dy < min_step_m):
            continue
        dx, dy = sx / n, sy / n
        lx, ly = x, y
        keep.append(i)
    return line[keep]


def progress_along(line: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length [m] of each point's projection on the polyline ``line`` [P, 2], its distance
    [m] to it), for points ``xy`` [N, 2] (the nearest segment of the whole line)."""
    seg = np.diff(line, axis=0)
    L2 = np.maximum((seg ** 2).sum(1), 1e-12)
    s0 = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    prog, off = [], []
    for p in xy:
        u = np.clip(((p - line[:-1]) * seg).sum(1) / L2, 0, 1)
        d = np.hypot(*(p - (line[:-1] + u[:, None] * seg)).T)
        j = int(np.argmin(d))
        prog.append(s0[j] + u[j] * np.sqrt(L2[j]))
        off.append(d[j])
    return np.asarray(prog), np.asarray(off)


def backward_rate(x: np.ndarray, dt: float = DT) -> np.ndarray:
    """d x / d t [unit/s] per sample by a backward difference, (x[k] - x[k - 1]) / dt (the first
    sample repeats the second): what an estimator running on the log up to sample k would read,
    so no sample depends on a later one (a central difference at t0 would contain t0 + 0.1 s)."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return np.zeros_like(x)
    d = np.diff(x) / dt
    return np.concatenate([d[:1], d])


def window_scene(log: EpisodeLog, roads: RoadGeometry, f0: int, token: str, split_name: str,
                 with_reference: bool = True) -> Scene:
    """The scene whose current frame is frame ``f0`` of the episode."""
    fr = np.arange(f0 - HISTORY_FRAMES, f0 + FUTURE_FRAMES + 1)
    t = np.round((fr - f0) * DT, 10)
    e = log.ego[fr]
    heading = np.unwrap(e[:, 2])
    speed = e[:, 3]
    rear_x = e[:, 0] - EGO_REAR_AXLE_TO_CENTER * np.cos(heading)
    rear_y = e[:, 1] - EGO_REAR_AXLE_TO_CENTER * np.sin(heading)
    ax, yaw_rate = backward_rate(speed), backward_rate(heading)  # causal: sample k uses k - 1 and k only
    ay = speed * yaw_rate
    ego = EgoTrack(t=t, x=rear_x, y=rear_y, heading=np.arctan2(np.sin(heading), np.cos(heading)), vx=speed,
                   vy=np.zeros_like(t), ax=ax, ay=ay)
    center0 = log.ego[f0, :2]
    # agents seen within the map radius during the window
    agents = []
    for name, arr in log.agents.items():
        a = arr[fr]
        ok = np.isfinite(a[:, 0])
        if not ok.any():
            continue
        if np.min(np.hypot(a[ok, 0] - center0[0], a[ok, 1] - center0[1])) > MAP_RADIUS_M:
            continue
        a = a[ok]
        h = np.unwrap(a[:, 2])
        agents.append(AgentTrack(id=name, type=log.agent_types.get(name, "vehicle"), length=float(a[0, 4]), width=float(a[0, 5]), t=t[ok],
                                 x=a[:, 0], y=a[:, 1], heading=np.arctan2(np.sin(h), np.cos(h)),
                                 vx=a[:, 3] * np.cos(h), vy=a[:, 3] * np.sin(h)))
    # map around the ego
    crops = {name: roads.cropped(name, center0, MAP_RADIUS_M + 20.0) for name in roads.lanes}
    kept = {name for name, crop in crops.items() if crop is not None}
    lanes = []
    for name in roads.lanes:
        if name not in kept:
            continue
        c, poly = crops[name]
        d = roads.lanes[name]
        lanes.append(Lane(id=name, polygon=poly, centerline=c,
                          successors=tuple(s for s in roads.successors[name] if s in kept),
                          speed_limit=float(d["speed_limit"]) if d["speed_limit"] else None))
    drivable = roads.clip(roads.drivable, center0, MAP_RADIUS_M + 20.0)
    intersections = roads.clip(roads.junctions, center0, MAP_RADIUS_M + 20.0)
    # route: the lanes the expert drives through, from 2 s before t0 on, lane changes included
    seq, line = route_centerline(log, roads, f0, kept, center0, MAP_RADIUS_M + 20.0)
    on_route = [n for n in kept if roads.lanes[n]["edge"] in {roads.lanes[s]["edge"] for s in seq if s in roads.lanes}]
    crashed_window = bool(log.ego_crashed[f0:f0 + 41].any())
    scene = Scene(
        token=token, dt=DT, ego=ego, agents=tuple(agents),
        map=MapData(drivable_areas=tuple(drivable), intersections=tuple(intersections), lanes=tuple(lanes)),
        route=Route(lane_ids=tuple(sorted(on_route)), centerline=line),
        vehicle=VehicleParams(length=EGO_LENGTH, width=EGO_WIDTH, rear_axle_to_center=EGO_REAR_AXLE_TO_CENTER),
        log=f"{log.family}_{log.seed}",
        meta={"family": log.family, "episode_seed": int(log.seed), "frame": int(f0), "split": split_name,
              "expert_crashed": crashed_window, "crashed_before_t0": bool(log.ego_crashed[:f0 + 1].any())},
    )
    hard = hard_case_reasons(scene)
    meta = dict(scene.meta)
    meta["hard_reasons"] = hard
    meta["hard"] = bool(hard)
    if with_reference:
        from r2se.sim.scorer import MetricCache

        plan = expert_plan(scene)[None]
        cache = MetricCache(scene, presimulate=plan)  # one simulation batch: proposals + expert
        expert = cache.score(plan).records()[0]
        meta["expert_scores"] = {k: round(v, 6) for k, v in expert.items()}
        scene = replace(scene, reference=cache.reference, meta=meta)
    else:
        scene = replace(scene, meta=meta)
    return scene


def hard_case_reasons(scene: Scene) -> list[str]:
    """Why the expert's situation is critical (navsafe-like), from the logs alone, no planner.

    * ``ttc``: time to collision with an object ahead in the ego's path below 1.5 s in [0, 4] s;
    * ``cut_in``: an object in the path (lateral < 1.5 m) less than 25 m ahead in [0, 4] s that was
      beside it (lateral > 2.5 m) 1 s earlier;
    * ``hard_brake``: the expert brakes harder than 3 m/s^2 in [0, 4] s;
    * ``junction_conflict``: an object within 12 m while the expert is in a junction in [0, 4] s;
    * ``expert_crash``: the expert collides within the scored 4 s.
    """
    e = scene.ego
    reasons = []
    fut = (e.t >= -1e-6) & (e.t <= 4.0 + 1e-6)
    if np.min(e.ax[fut]) < -3.0:
        reasons.append("hard_brake")
    inters = [shapely.Polygon(p) for p in scene.map.intersections]
    in_junction = np.zeros(len(e.t), dtype=bool)
    for p in inters:
        in_junction |= shapely.contains_xy(p, e.x, e.y)
    ttc_hit = cut = junction = False
    parts = [(i, np.flatnonzero((a.t >= -1.0 - 1e-6) & (a.t <= 4.0 + 1e-6))) for i, a in enumerate(scene.agents)]
    parts = [(i, sel) for i, sel in parts if len(sel)]
    if parts:  # all agents' samples in [-1, 4] s at once
        ags = scene.agents
        aid = np.concatenate([np.full(len(sel), i) for i, sel in parts])
        cat = lambda f: np.concatenate([getattr(ags[i], f)[sel] for i, sel in parts])  # noqa: E731
        tk, ax_, ay_, avx, avy = cat("t"), cat("x"), cat("y"), cat("vx"), cat("vy")
        length = np.array([a.length for a in ags])[aid]
        width = np.array([a.width for a in ags])[aid]
        j = np.clip(np.searchsorted(e.t, tk - 1e-6), 0, len(e.t) - 1)  # ego sample at the same time
        c, s_ = np.cos(e.heading[j]), np.sin(e.heading[j])
        dx, dy = ax_ - e.x[j], ay_ - e.y[j]
        lon = c * dx + s_ * dy
        lat = -s_ * dx + c * dy
        now = tk >= -1e-6
        in_path = now & (lon > 0) & (lon < 60) & (np.abs(lat) < 1.5 + width / 2)
        v_rel = e.vx[j] - (c * avx + s_ * avy)
        gap = lon - EGO_REAL_FRONT - length / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc_hit = bool(np.any(in_path & (v_rel > 0.1) & (gap / v_rel < 1.5)))
        # cut-in: now in the path close ahead, 1 s (10 samples of the same agent) earlier beside it
        prev = np.arange(len(tk)) - 10
        ok = (prev >= 0) & (lon > 0) & (lon < 25) & (np.abs(lat) < 1.5)
        ok[ok] &= aid[prev[ok]] == aid[ok]
        cut = bool(np.any(np.abs(lat[prev[ok]]) > 2.5))
        junction = bool(np.any(now & (np.hypot(dx, dy) < 12.0) & in_junction[j]))
    reasons += [r for r, hit in (("ttc", ttc_hit), ("cut_in", cut), ("junction_conflict", junction)) if hit]
    if (scene.meta or {}).get("expert_crashed"):
        reasons.append("expert_crash")
    return reasons


EGO_REAL_FRONT = EGO_LENGTH - 1.127  # [m] rear axle to front bumper (Pacifica: 4.049)
