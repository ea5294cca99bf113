"""r2se scenes written as NAVSIM log frames and a nuPlan map GeoPackage (the reverse of
:mod:`r2se.navsim.logs` and :mod:`r2se.navsim.maps`, with the same fields and layers).

For a scene that came from NAVSIM (``meta.navsim`` present) the writer restores what the reader
took: the UTM origin, frame tokens, lane / lane-connector kinds and their roadblocks, the drivable
polygons' layers, so navsim -> r2se -> navsim -> r2se gives the same scene. Any other r2se scene is
mapped onto nuPlan's structure: every lane becomes a lane with its own roadblock (lane group),
every successor edge A -> B a lane connector (exit A, entry B) along the segment from A's last
centerline point to B's first, inside its own roadblock connector; ``drivable_areas`` become car
parks; frames are taken every 0.5 s from the scene's samples (the scene must have samples at those
times). Used by the script that writes the test fixtures and by the round-trip tests.
"""

from __future__ import annotations

import hashlib
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from r2se.data.scene import Scene
from r2se.navsim.logs import FRAME_DT_S, SceneFilter, yaw_quaternion


@dataclass
class MapLayers:
    """Rows of the nuPlan layers, in the map's projected CRS (metres)."""

    lanes: list[dict] = field(default_factory=list)  # fid, lane_group_fid, speed_limit_mps, polygon, baseline
    connectors: list[dict] = field(default_factory=list)  # + exit_lane_fid, entry_lane_fid, lane_group_connector_fid
    roadblocks: dict[int, shapely.Polygon] = field(default_factory=dict)
    roadblock_connectors: dict[int, tuple[shapely.Polygon, int, int]] = field(default_factory=dict)
    intersections: dict[int, shapely.Polygon] = field(default_factory=dict)
    carparks: dict[int, shapely.Polygon] = field(default_factory=dict)

    def merge(self, other: "MapLayers") -> None:
        """Add ``other``'s objects (same fid: the same object, kept once)."""
        seen = {r["fid"] for r in self.lanes}
        self.lanes += [r for r in other.lanes if r["fid"] not in seen]
        seen = {r["fid"] for r in self.connectors}
        self.connectors += [r for r in other.connectors if r["fid"] not in seen]
        for name in ("roadblocks", "roadblock_connectors", "intersections", "carparks"):
            for k, v in getattr(other, name).items():
                getattr(self, name).setdefault(k, v)


def _token(*parts) -> str:
    return hashlib.sha256("/".join(map(str, parts)).encode()).hexdigest()[:16]


def _poly(ring: np.ndarray, origin: np.ndarray) -> shapely.Polygon:
    return shapely.Polygon(np.asarray(ring) + origin)


def _sample(t: np.ndarray, want: float) -> int | None:
    i = int(np.argmin(np.abs(t - want)))
    return i if abs(t[i] - want) < 1e-6 else None


def scene_to_navsim(scene: Scene, filt: SceneFilter = SceneFilter(), origin=(0.0, 0.0),
                    map_location: str = "us-ma-boston") -> tuple[list[dict], MapLayers]:
    """(frames, map layers) of one scene: ``filt.num_frames`` frame dicts at 2 Hz around t0 and the
    map objects. ``origin`` [m] is added to every coordinate of a scene that did not come from NAVSIM."""
    nav = (scene.meta or {}).get("navsim")
    origin = np.asarray(nav["origin"] if nav else origin, dtype=np.float64)
    cur = filt.num_history_frames - 1
    e = scene.ego
    if nav:
        times = list(e.t)
        tokens = list(nav["frame_tokens"])
        if len(times) != filt.num_frames:
            raise ValueError(f"scene {scene.token}: {len(times)} frames, the filter asks for {filt.num_frames}")
    else:
        times = [(k - cur) * FRAME_DT_S for k in range(filt.num_frames)]
        tokens = [scene.token if k == cur else _token(scene.token, k) for k in range(filt.num_frames)]
    layers = _layers(scene, origin, nav)
    blocks = list(nav["roadblock_ids"]) if nav else _route_blocks(scene, layers)
    ts0 = int(nav["timestamp_us"]) if nav else 1_620_000_000_000_000
    frames = []
    for k, tk in enumerate(times):
        i = _sample(e.t, tk)
        if i is None:
            raise ValueError(f"scene {scene.token}: no ego sample at t = {tk:+.1f} s (NAVSIM frames are every 0.5 s "
                             f"from {-cur * FRAME_DT_S:.1f} s to {(filt.num_frames - 1 - cur) * FRAME_DT_S:.1f} s)")
        x, y, h = e.x[i] + origin[0], e.y[i] + origin[1], float(e.heading[i])
        c, s = math.cos(h), math.sin(h)
        boxes, names, vel, tracks = [], [], [], []
        for a in scene.agents:
            j = _sample(a.t, tk)
            if j is None:
                continue
            dx, dy = a.x[j] + origin[0] - x, a.y[j] + origin[1] - y
            boxes.append([c * dx + s * dy, -s * dx + c * dy, 0.0, a.length, a.width, 1.5,
                          float((a.heading[j] - h + np.pi) % (2 * np.pi) - np.pi)])
            vel.append([c * a.vx[j] + s * a.vy[j], -s * a.vx[j] + c * a.vy[j], 0.0])
            names.append(a.type)
            tracks.append(a.id)
        inst = (nav["instance_tokens"][k] if nav and "instance_tokens" in nav
                else [_token(scene.token, tid, k) for tid in tracks])
        cmd = nav["driving_command"] if nav else [0, 1, 0, 0]
        frames.append({
            "token": tokens[k], "timestamp": ts0 + int(round((tk - (times[cur] if nav else 0.0)) * 1e6)),
            "log_name": scene.log or f"r2se_{scene.token}", "scene_token": nav["scene_token"] if nav else _token(scene.token),
            "map_location": nav["map_location"] if nav else map_location,
            "ego2global_translation": np.array([x, y, 0.0]), "ego2global_rotation": yaw_quaternion(h),
            "ego_dynamic_state": np.array([e.vx[i], e.vy[i], e.ax[i], e.ay[i]]),
            "driving_command": np.asarray(cmd, dtype=np.int64),
            "anns": {"gt_boxes": np.asarray(boxes, dtype=np.float64).reshape(-1, 7), "gt_names": names,
                     "gt_velocity_3d": np.asarray(vel, dtype=np.float64).reshape(-1, 3), "instance_tokens": inst,
                     "track_tokens": tracks},
            "roadblock_ids": list(blocks),
            "traffic_lights": [tuple(x) for x in nav["traffic_lights"]] if nav and k == cur else [],
            "cams": {}, "lidar_path": None})
    return frames, layers


def _layers(scene: Scene, origin: np.ndarray, nav: dict | None) -> MapLayers:
    L = MapLayers()
    m = scene.map
    if nav:  # restore the nuPlan structure the reader recorded
        kinds = nav["lanes"]
        for lane in m.lanes:
            kind, block = kinds[lane.id]
            row = {"fid": int(lane.id), "group": int(block), "speed": lane.speed_limit,
                   "polygon": _poly(lane.polygon, origin), "baseline": np.asarray(lane.centerline) + origin}
            if kind == "lane":
                L.lanes.append(row)
            else:
                L.connectors.append({**row, "entry": int(lane.successors[0]) if lane.successors else -1, "exit": -1})
        conn = {c["fid"]: c for c in L.connectors}
        for lane in m.lanes:  # a connector's exit lane: the lane whose successors hold it
            for s in lane.successors:
                if kinds[lane.id][0] == "lane" and s in kinds and kinds[s][0] == "connector":
                    conn[int(s)]["exit"] = int(lane.id)
        for (kind, fid), ring in zip(nav["drivable_ids"], m.drivable_areas):
            (L.roadblocks if kind == "roadblock" else L.carparks)[int(fid)] = _poly(ring, origin)
        for fid, ring in zip(nav["intersection_ids"], m.intersections):
            L.intersections[int(fid)] = _poly(ring, origin)
        for c in L.connectors:  # roadblock connectors: the union of their connectors' polygons
            prev = L.roadblock_connectors.get(c["group"])
            poly = c["polygon"] if prev is None else prev[0].union(c["polygon"])
            L.roadblock_connectors[c["group"]] = (poly, -1, -1)
        return L
    fid = {lane.id: 1000 + i for i, lane in enumerate(m.lanes)}
    for lane in m.lanes:
        f = fid[lane.id]
        L.lanes.append({"fid": f, "group": f + 5000, "speed": lane.speed_limit, "polygon": _poly(lane.polygon, origin),
                        "baseline": np.asarray(lane.centerline) + origin})
        L.roadblocks[f + 5000] = _poly(lane.polygon, origin)
    n = 0
    for lane in m.lanes:
        for s in lane.successors:
            if s not in fid:
                continue
            a, b = np.asarray(lane.centerline)[-1] + origin, np.asarray(m.lane(s).centerline)[0] + origin
            line = shapely.LineString([a, b]) if np.linalg.norm(b - a) > 1e-6 else shapely.Point(a)
            poly = line.buffer(1.0)
            c = 20000 + n
            n += 1
            L.connectors.append({"fid": c, "group": c + 5000, "speed": m.lane(s).speed_limit, "polygon": poly,
                                 "baseline": np.array([a, b]), "exit": fid[lane.id], "entry": fid[s]})
            L.roadblock_connectors[c + 5000] = (poly, fid[lane.id] + 5000, fid[s] + 5000)
    for i, ring in enumerate(m.drivable_areas):
        L.carparks[30000 + i] = _poly(ring, origin)
    for i, ring in enumerate(m.intersections):
        L.intersections[40000 + i] = _poly(ring, origin)
    return L


def _route_blocks(scene: Scene, L: MapLayers) -> list[str]:
    """Roadblock ids of the route lanes in order, with the roadblock connectors between consecutive ones."""
    group = {r["fid"]: r["group"] for r in L.lanes}
    fid = {lane.id: 1000 + i for i, lane in enumerate(scene.map.lanes)}
    conn = {(c["exit"], c["entry"]): c["group"] for c in L.connectors}
    out: list[str] = []
    ids = [fid[i] for i in scene.route.lane_ids]
    for k, f in enumerate(ids):
        if k and (ids[k - 1], f) in conn:
            out.append(str(conn[(ids[k - 1], f)]))
        out.append(str(group[f]))
    return list(dict.fromkeys(out))


def write_gpkg(path: str | Path, layers: MapLayers, crs: str = "EPSG:32619", layer_crs: str | None = None) -> None:
    """The nuPlan layers r2se reads (:mod:`r2se.navsim.maps`) as a GeoPackage; geometries given in ``crs``
    are written in ``layer_crs`` (default: ``crs``; nuPlan's own files may store another, e.g. WGS84)."""
    from pyogrio.raw import write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.gpkg")
    tmp.unlink(missing_ok=True)
    out_crs = layer_crs or crs
    tr = None
    if out_crs != crs:
        from pyproj import Transformer

        t = Transformer.from_crs(crs, out_crs, always_xy=True)
        tr = lambda g: shapely.transform(g, lambda xy: np.column_stack(t.transform(xy[:, 0], xy[:, 1])))  # noqa: E731

    def put(layer: str, geoms: list, fields: dict[str, list], gtype: str, append: bool) -> None:
        g = np.array(geoms, dtype=object)
        if tr is not None and len(g):
            g = tr(g)
        write(tmp, shapely.to_wkb(g) if len(g) else np.array([], dtype=object), [_column(v) for v in fields.values()],
              fields=list(fields), layer=layer, driver="GPKG", geometry_type=gtype, crs=out_crs, append=append)

    lanes, conns = layers.lanes, layers.connectors
    put("lanes_polygons", [r["polygon"] for r in lanes],
        {"fid": [r["fid"] for r in lanes], "lane_group_fid": [r["group"] for r in lanes],
         "lane_index": [0 for _ in lanes], "speed_limit_mps": [np.nan if r["speed"] is None else r["speed"] for r in lanes]},
        "Polygon", False)
    put("lane_connectors", [shapely.LineString(r["baseline"]) for r in conns],
        {"fid": [r["fid"] for r in conns], "exit_lane_fid": [r["exit"] for r in conns],
         "entry_lane_fid": [r["entry"] for r in conns], "lane_group_connector_fid": [r["group"] for r in conns],
         "speed_limit_mps": [np.nan if r["speed"] is None else r["speed"] for r in conns]}, "LineString", True)
    put("gen_lane_connectors_scaled_width_polygons", [r["polygon"] for r in conns],
        {"fid": list(range(1, len(conns) + 1)), "lane_connector_fid": [r["fid"] for r in conns]}, "Polygon", True)
    bl = [("lane", r) for r in lanes] + [("connector", r) for r in conns]
    put("baseline_paths", [shapely.LineString(r["baseline"]) for _, r in bl],
        {"fid": list(range(1, len(bl) + 1)),
         "lane_fid": [r["fid"] if k == "lane" else None for k, r in bl],
         "lane_connector_fid": [r["fid"] if k == "connector" else None for k, r in bl]}, "LineString", True)
    put("lane_groups_polygons", list(layers.roadblocks.values()), {"fid": list(layers.roadblocks)}, "Polygon", True)
    rc = layers.roadblock_connectors
    put("lane_group_connectors", [v[0] for v in rc.values()],
        {"fid": list(rc), "from_lane_group_fid": [v[1] for v in rc.values()],
         "to_lane_group_fid": [v[2] for v in rc.values()]}, "Polygon", True)
    for name, d in (("intersections", layers.intersections), ("carpark_areas", layers.carparks)):
        put(name, list(d.values()), {"fid": list(d)}, "Polygon", True)
    write(tmp, None, [np.array(["projectedCoordSystem"], dtype=object), np.array([crs], dtype=object)],
          fields=["key", "value"], layer="meta", driver="GPKG", append=True)
    tmp.replace(path)


def _column(values: list) -> np.ndarray:
    """A GeoPackage column: integers as int64 (ids), strings as text, other numbers (None -> NaN) as float64."""
    if values and all(isinstance(v, str) for v in values):
        return np.asarray(values, dtype=object)
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=np.int64)
    return np.asarray([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def write_log(path: str | Path, frames: list[dict]) -> None:
    """A NAVSIM log pickle (a plain pickle of the frame list, protocol 4), written atomically."""
    from r2se.data.io import atomic_write_bytes

    atomic_write_bytes(Path(path), pickle.dumps(frames, protocol=4))
