"""nuPlan maps (GeoPackage) read with pyogrio, into r2se's map layers.

A nuPlan map is ``<maps_root>/<location>/<version>/map.gpkg`` (``nuplan-maps-v1.0``). The layers
r2se reads, their fields, and how nuPlan reads them (nuplan-devkit ``nuplan/common/maps/nuplan_map/
{nuplan_map.py, lane.py, lane_connector.py, roadblock.py, roadblock_connector.py}`` and
``nuplan/database/maps_db/gpkg_mapsdb.py``):

=========================================== ==============================================================
layer                                        fields used
=========================================== ==============================================================
``lanes_polygons`` (LANE)                    FID, ``lane_group_fid``, ``speed_limit_mps``; Polygon
``lane_connectors`` (LANE_CONNECTOR)         FID, ``exit_lane_fid`` (the lane it leaves), ``entry_lane_fid``
                                             (the lane it enters), ``lane_group_connector_fid``,
                                             ``speed_limit_mps``
``gen_lane_connectors_scaled_width_polygons`` ``lane_connector_fid``; Polygon (a connector's polygon)
``baseline_paths``                           ``lane_fid`` or ``lane_connector_fid``; LineString (centerline)
``lane_groups_polygons`` (ROADBLOCK)         FID; Polygon
``lane_group_connectors`` (ROADBLOCK_CONN.)  FID, ``from_lane_group_fid``, ``to_lane_group_fid``; Polygon
``intersections``, ``carpark_areas``,        FID; Polygon
``crosswalks``
``meta``                                     ``key``, ``value``: ``projectedCoordSystem`` (the UTM CRS)
=========================================== ==============================================================

Object ids are the layers' FIDs as strings (nuPlan reads with ``fid_as_index=True`` and mirrors the
index to a string ``fid`` column). Geometries are transformed from the layer's CRS to the map's
``projectedCoordSystem`` (pyproj), as ``GPKGMapsDB.load_vector_layer`` does with ``to_crs``; a layer
already in that CRS is read as it is.

What r2se's scorer gets (as NAVSIM's ``PDMDrivableMap``: roadblocks, their lanes, the lanes of
roadblock connectors, intersections, car parks; roadblock-connector polygons themselves are not
drivable): ``drivable_areas`` = roadblock and car-park polygons, ``intersections``, and ``lanes`` =
lanes and lane connectors (polygon, baseline, successors through the connector graph, speed limit).

GIS library: pyogrio (GDAL bindings with wheels on the package registry; nuPlan itself reads its
maps with pyogrio) and pyproj for the CRS; no geopandas or pandas needed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

log = logging.getLogger("r2se.navsim")

LAYERS = {"lanes": "lanes_polygons", "lane_connectors": "lane_connectors",
          "connector_polygons": "gen_lane_connectors_scaled_width_polygons", "baseline_paths": "baseline_paths",
          "roadblocks": "lane_groups_polygons", "roadblock_connectors": "lane_group_connectors",
          "intersections": "intersections", "carparks": "carpark_areas", "crosswalks": "crosswalks"}
REQUIRED = ("lanes", "lane_connectors", "connector_polygons", "baseline_paths", "roadblocks")
LOCATIONS = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hill", "sg-one-north")


class MapFormatError(ValueError):
    """A map file that is missing, unreadable, or lacks a layer or field r2se needs."""


@dataclass
class LaneObject:
    id: str
    kind: str  # "lane" | "connector"
    roadblock: str  # lane_group_fid or lane_group_connector_fid
    polygon: shapely.Polygon
    baseline: np.ndarray  # [C, 2] m
    speed_limit: float | None  # m/s
    successors: list[str] = field(default_factory=list)


@dataclass
class NuPlanMap:
    """The layers of one map location, in its projected (UTM) CRS, metres."""

    path: Path
    crs: str
    lanes: dict[str, LaneObject]  # lanes and lane connectors by id
    roadblocks: dict[str, shapely.Polygon]  # lane groups
    roadblock_connectors: dict[str, shapely.Polygon]
    intersections: dict[str, shapely.Polygon]
    carparks: dict[str, shapely.Polygon]
    crosswalks: dict[str, shapely.Polygon]

    def __post_init__(self) -> None:
        ids = list(self.lanes)
        self._lane_ids = np.array(ids, dtype=object)
        self._lane_tree = shapely.STRtree([self.lanes[i].polygon for i in ids])

    def lanes_near(self, region: shapely.Geometry) -> list[str]:
        return [str(i) for i in self._lane_ids[self._lane_tree.query(region, predicate="intersects")]]


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _fid(v) -> str:
    """An id field as nuPlan compares it (string of the integer FID)."""
    if v is None:
        return ""
    f = _num(v)
    return str(int(f)) if f is not None and float(f).is_integer() else str(v)


def find_map(maps_root: str | Path, location: str) -> Path:
    """``<maps_root>/<location>/<version>/map.gpkg``; MapFormatError naming what is there otherwise."""
    root = Path(maps_root)
    loc = root / location
    found = sorted(loc.glob("*/map.gpkg"))
    if not found:
        have = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        shown = ", ".join(have[:6]) + (" ..." if len(have) > 6 else "") if have else "no folders"
        raise MapFormatError(f"{loc}: no <version>/map.gpkg for map location {location!r} ({root} has: {shown});"
                             " --maps must be the nuplan-maps-v1.0 folder (NUPLAN_MAPS_ROOT/nuplan-maps-v1.0)")
    if len(found) > 1:
        log.warning("%s: several map versions %s; using %s", loc, [p.parent.name for p in found], found[-1].parent.name)
    return found[-1]


def _read_layer(path: Path, layer: str, to_crs: str | None):
    """(fids [N] str, geometries [N] or None, {field: values [N]}) of a layer, geometries in ``to_crs``."""
    from pyogrio.errors import DataLayerError, DataSourceError
    from pyogrio.raw import read

    try:
        meta, fids, geom, values = read(path, layer=layer, return_fids=True)
    except (DataLayerError, DataSourceError) as exc:
        raise MapFormatError(f"{path}: layer {layer!r}: {exc}") from None
    fields = {str(n): v for n, v in zip(meta["fields"], values)}
    ids = np.array([_fid(f) for f in fids], dtype=object)
    if geom is None:
        return ids, None, fields
    g = shapely.from_wkb(geom)
    src = meta.get("crs")
    if to_crs and src and src != to_crs:
        from pyproj import CRS, Transformer

        if CRS.from_user_input(src) != CRS.from_user_input(to_crs):
            tr = Transformer.from_crs(src, to_crs, always_xy=True)
            g = shapely.transform(g, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
    return ids, g, fields


def _field(fields: dict, name: str, path: Path, layer: str) -> np.ndarray:
    if name not in fields:
        raise MapFormatError(f"{path}: layer {layer!r} has no field {name!r} (fields: {sorted(fields)}); "
                             "not a nuPlan map GeoPackage")
    return fields[name]


def _polygon(g) -> shapely.Polygon | None:
    if g is None or g.is_empty:
        return None
    if isinstance(g, shapely.MultiPolygon):
        return max(g.geoms, key=lambda p: p.area)
    return g if isinstance(g, shapely.Polygon) else None


def read_map(path: str | Path) -> NuPlanMap:
    """Every layer r2se uses from one ``map.gpkg`` (MapFormatError naming the file, layer and field)."""
    import pyogrio

    path = Path(path)
    if not path.is_file():
        raise MapFormatError(f"{path}: file not found")
    try:
        layers = {str(n) for n, _ in pyogrio.list_layers(path)}
    except Exception as exc:  # not a GeoPackage / truncated
        raise MapFormatError(f"{path}: not a readable GeoPackage ({type(exc).__name__}: {str(exc)[:200]})") from None
    missing = [LAYERS[k] for k in REQUIRED if LAYERS[k] not in layers]
    if missing:
        raise MapFormatError(f"{path}: layers {missing} missing (has {sorted(layers)}); not a nuPlan map GeoPackage")
    crs = None
    if "meta" in layers:
        _, _, mf = _read_layer(path, "meta", None)
        kv = dict(zip(map(str, _field(mf, "key", path, "meta")), map(str, _field(mf, "value", path, "meta"))))
        crs = kv.get("projectedCoordSystem")
    if crs is None:
        log.warning("%s: no meta.projectedCoordSystem; reading coordinates in the layers' own CRS", path)

    def polygons(key: str) -> tuple[np.ndarray, list, dict]:
        if LAYERS[key] not in layers:
            return np.array([], dtype=object), [], {}
        ids, g, f = _read_layer(path, LAYERS[key], crs)
        return ids, [_polygon(x) for x in g], f

    baselines: dict[tuple[str, str], np.ndarray] = {}
    _, bg, bf = _read_layer(path, LAYERS["baseline_paths"], crs)
    for key in ("lane_fid", "lane_connector_fid"):
        col = bf.get(key)
        if col is None:
            continue
        for v, g in zip(col, bg):
            if v is not None and _num(v) is not None and g is not None and not g.is_empty:
                baselines[(key, _fid(v))] = shapely.get_coordinates(g)[:, :2]

    lanes: dict[str, LaneObject] = {}
    ids, polys, f = polygons("lanes")
    group, speed = _field(f, "lane_group_fid", path, LAYERS["lanes"]), f.get("speed_limit_mps")
    for i, (fid, poly) in enumerate(zip(ids, polys)):
        bl = baselines.get(("lane_fid", fid))
        if poly is None or bl is None or len(bl) < 2:
            log.debug("%s: lane %s without polygon or baseline: skipped", path, fid)
            continue
        lanes[fid] = LaneObject(fid, "lane", _fid(group[i]), poly, bl, _num(speed[i]) if speed is not None else None)
    cp_ids, cp_polys, cp_f = polygons("connector_polygons")
    cp_of = dict(zip(map(_fid, _field(cp_f, "lane_connector_fid", path, LAYERS["connector_polygons"])), cp_polys))
    lc_ids, _, lc = _read_layer(path, LAYERS["lane_connectors"], crs)
    exit_, entry = (_field(lc, n, path, LAYERS["lane_connectors"]) for n in ("exit_lane_fid", "entry_lane_fid"))
    lgc, lspeed = _field(lc, "lane_group_connector_fid", path, LAYERS["lane_connectors"]), lc.get("speed_limit_mps")
    edges = []
    for i, fid in enumerate(lc_ids):
        if fid in lanes:
            raise MapFormatError(f"{path}: lane connector {fid} has the id of a lane; r2se needs ids unique over "
                                 "lanes and lane connectors (as NAVSIM's route lane ids are)")
        poly, bl = cp_of.get(fid), baselines.get(("lane_connector_fid", fid))
        if poly is None or bl is None or len(bl) < 2:
            log.debug("%s: lane connector %s without polygon or baseline: skipped", path, fid)
            continue
        lanes[fid] = LaneObject(fid, "connector", _fid(lgc[i]), poly, bl,
                                _num(lspeed[i]) if lspeed is not None else None, [_fid(entry[i])])
        edges.append((_fid(exit_[i]), fid))
    for a, c in edges:  # a lane's successors: the connectors that leave it
        if a in lanes:
            lanes[a].successors.append(c)
    for lo in lanes.values():
        lo.successors = [s for s in lo.successors if s in lanes]

    def layer_dict(key: str) -> dict[str, shapely.Polygon]:
        ids, polys, _ = polygons(key)
        return {i: p for i, p in zip(ids, polys) if p is not None}

    return NuPlanMap(path, crs or "", lanes, layer_dict("roadblocks"), layer_dict("roadblock_connectors"),
                     layer_dict("intersections"), layer_dict("carparks"), layer_dict("crosswalks"))
