"""Bench2Drive / CARLA leaderboard 2.0 route files and Bench2Drive's ability groups.

A route file is XML::

    <routes>
      <route id="1711" town="Town12">
        <waypoints> <position x="..." y="..." z="..."/> ... </waypoints>
        <scenarios>
          <scenario name="ParkingCutIn_1" type="ParkingCutIn">
            <direction value="left"/>
            <trigger_point x="..." y="..." z="..." yaw="..."/>
          </scenario>
        </scenarios>
        <weathers> <weather route_percentage="0" cloudiness="..." .../> ... </weathers>
      </route>
    </routes>

Coordinates are CARLA's (left-handed, metres, yaw in degrees); ``r2se.closedloop.leaderboard.convert``
turns them into r2se's frame. Bench2Drive scores five abilities from the scenario type of each
route (``ABILITY_SCENARIOS``, as its ``tools/ability_benchmark.py`` groups them; a type may count
for two abilities): a route succeeds for an ability when it completes without infractions
(minimum-speed infractions excepted). Traffic_Signs also counts the junction routes whose ego passed
the junction without running a light or a stop sign.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BENCH2DRIVE_ABILITIES = ("Merging", "Overtaking", "Emergency_Brake", "Give_Way", "Traffic_Signs")
ABILITY_SCENARIOS: dict[str, frozenset[str]] = {
    "Overtaking": frozenset({
        "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays", "HazardAtSideLaneTwoWays",
        "HazardAtSideLane", "ParkedObstacleTwoWays", "ParkedObstacle", "VehicleOpenDoorTwoWays"}),
    "Merging": frozenset({
        "CrossingBicycleFlow", "EnterActorFlow", "HighwayExit", "InterurbanActorFlow", "HighwayCutIn",
        "InterurbanAdvancedActorFlow", "MergerIntoSlowTrafficV2", "MergeIntoSlowTraffic", "NonSignalizedJunctionLeftTurn",
        "NonSignalizedJunctionRightTurn", "NonSignalizedJunctionLeftTurnEnterFlow", "ParkingExit", "SequentialLaneChange",
        "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn", "SignalizedJunctionLeftTurnEnterFlow"}),
    "Emergency_Brake": frozenset({
        "BlockedIntersection", "DynamicObjectCrossing", "HardBreakRoute", "OppositeVehicleTakingPriority",
        "OppositeVehicleRunningRedLight", "ParkingCutIn", "PedestrianCrossing", "ParkingCrossingPedestrain", "StaticCutIn",
        "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "ControlLoss"}),
    "Give_Way": frozenset({"InvadingTurn", "YieldToEmergencyVehicle"}),
    "Traffic_Signs": frozenset({
        "BlockedIntersection", "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight", "PedestrianCrossing",
        "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "EnterActorFlow", "CrossingBicycleFlow",
        "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn", "NonSignalizedJunctionLeftTurnEnterFlow",
        "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn", "SignalizedJunctionLeftTurnEnterFlow", "T_Junction",
        "VanillaNonSignalizedTurn", "VanillaSignalizedTurnEncounterGreenLight", "VanillaSignalizedTurnEncounterRedLight",
        "VanillaNonSignalizedTurnEncouterStopsign"}),
}
# r2se's embedded closed-loop abilities (r2se.closedloop.routes) and the Bench2Drive ability each stands in for
EMBEDDED_TO_BENCH2DRIVE = {"merging": "Merging", "overtaking": "Overtaking", "emergency_brake": "Emergency_Brake",
                           "give_way": "Give_Way", "lane_keeping": None}  # Bench2Drive has no lane-keeping group


class RouteFileError(ValueError):
    """A route file violates the leaderboard format; the message names the file, the route and the field."""


def abilities_of(scenario_type: str) -> tuple[str, ...]:
    """The Bench2Drive abilities a scenario type counts for (empty for a type Bench2Drive does not group)."""
    return tuple(a for a in BENCH2DRIVE_ABILITIES if scenario_type in ABILITY_SCENARIOS[a])


@dataclass(frozen=True)
class Scenario:
    name: str
    type: str
    trigger_xyz: np.ndarray  # [3] CARLA frame [m]
    trigger_yaw_deg: float  # CARLA yaw [deg]
    params: dict[str, str] = field(default_factory=dict)  # <distance value="40"/> ... -> {"distance": "40"}


@dataclass(frozen=True)
class CarlaRoute:
    id: str
    town: str
    waypoints_xyz: np.ndarray  # [N, 3] CARLA frame [m]
    scenarios: tuple[Scenario, ...]
    weathers: tuple[dict[str, float], ...]

    @property
    def abilities(self) -> tuple[str, ...]:
        """Bench2Drive's rule: a route counts for the abilities of its first scenario's type."""
        return abilities_of(self.scenarios[0].type) if self.scenarios else ()

    @property
    def length_m(self) -> float:
        return float(np.hypot(*np.diff(self.waypoints_xyz[:, :2], axis=0).T).sum())


def _floats(el: ET.Element, names: tuple[str, ...], where: str) -> list[float]:
    out = []
    for n in names:
        v = el.get(n)
        if v is None:
            raise RouteFileError(f"{where}: attribute '{n}' is missing; write it as {n}=\"<metres or degrees>\"")
        try:
            out.append(float(v))
        except ValueError:
            raise RouteFileError(f"{where}: attribute '{n}'={v!r} is not a number") from None
    return out


def read_routes(path: str | Path) -> list[CarlaRoute]:
    """Every route of a leaderboard-2.0 / Bench2Drive route file, in file order."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise RouteFileError(f"{path}: no such route file") from None
    except ET.ParseError as exc:
        raise RouteFileError(f"{path}: not well-formed XML ({exc})") from None
    if root.tag != "routes":
        raise RouteFileError(f"{path}: the root element is <{root.tag}>; a route file's root is <routes>")
    routes, seen = [], set()
    for k, r in enumerate(root.findall("route")):
        rid = r.get("id")
        where = f"{path}: route {rid!r}" if rid else f"{path}: route #{k}"
        if rid is None:
            raise RouteFileError(f"{where}: attribute 'id' is missing; give every <route> a unique id")
        if rid in seen:
            raise RouteFileError(f"{where}: duplicate route id; ids must be unique in a file")
        seen.add(rid)
        town = r.get("town")
        if not town:
            raise RouteFileError(f"{where}: attribute 'town' is missing; name the CARLA map, e.g. town=\"Town12\"")
        wps = r.find("waypoints")
        positions = [] if wps is None else wps.findall("position")
        if len(positions) < 2:
            raise RouteFileError(f"{where}: field 'waypoints': needs at least 2 <position x= y= z=/> elements, "
                                 f"got {len(positions)}")
        xyz = np.array([_floats(p, ("x", "y", "z"), f"{where}: waypoints/position[{i}]")
                        for i, p in enumerate(positions)])
        scenarios = []
        sc_el = r.find("scenarios")
        for j, s in enumerate([] if sc_el is None else sc_el.findall("scenario")):
            sw = f"{where}: scenarios/scenario[{j}]"
            name, typ = s.get("name"), s.get("type")
            if not name or not typ:
                raise RouteFileError(f"{sw}: attributes 'name' and 'type' are required, e.g. "
                                     f"name=\"HardBreakRoute_1\" type=\"HardBreakRoute\"")
            trig = s.find("trigger_point")
            if trig is None:
                raise RouteFileError(f"{sw} ({name}): field 'trigger_point' is missing; add <trigger_point x= y= z= yaw=/>")
            tx, ty, tz, tyaw = _floats(trig, ("x", "y", "z", "yaw"), f"{sw} ({name}): trigger_point")
            params = {c.tag: c.get("value", "") for c in s if c.tag != "trigger_point"}
            scenarios.append(Scenario(name, typ, np.array([tx, ty, tz]), tyaw, params))
        weathers = []
        w_el = r.find("weathers")
        for j, w in enumerate([] if w_el is None else w_el.findall("weather")):
            try:
                weathers.append({k2: float(v) for k2, v in w.attrib.items()})
            except ValueError:
                raise RouteFileError(f"{where}: weathers/weather[{j}]: every attribute must be a number") from None
        routes.append(CarlaRoute(rid, town, xyz, tuple(scenarios), tuple(weathers)))
    if not routes:
        raise RouteFileError(f"{path}: no <route> elements")
    return routes


def ability_counts(routes: list[CarlaRoute]) -> dict[str, int]:
    """How many routes count for each Bench2Drive ability."""
    return {a: sum(a in r.abilities for r in routes) for a in BENCH2DRIVE_ABILITIES}
