"""An r2se planner as a CARLA leaderboard 2.0 / Bench2Drive agent.

Run it with Bench2Drive's evaluator (a CARLA 0.9.15 server, Bench2Drive's ``leaderboard`` and
``scenario_runner`` on PYTHONPATH, a ``carla`` client of the server's version)::

    python leaderboard/leaderboard/leaderboard_evaluator.py --routes leaderboard/data/bench2drive220.xml \\
        --agent $(r2se carla agent --path) --agent-config r2se_agent.yaml --track MAP ...

``r2se_agent.yaml`` (``examples/r2se_agent.yaml`` in the repository)::

    run: runs/default-s0        # a finished r2se run ...
    planner: r2se               # ... and which of its planners: generalist, r2se, r2se_online, ft_margin, pick, ego_mlp
    # checkpoint: path/model.safetensors   (instead of run/planner: one planner checkpoint)
    sensor_seed: 0

The agent is privileged: every tick it reads the hero and the actors within 100 m from the world
(``CarlaDataProvider``), keeps 2 s of history at 10 Hz, and every 0.5 s cuts an r2se scene
(lanes from the map around the route, the route from the leaderboard's global plan), passes it
through r2se's sensor model and the planner (``contract_planner``) and follows the plan with
``PlanningLoop`` (pure pursuit, TransFuser's speed PID). Its track is MAP: it uses no cameras.

Without ``leaderboard`` on the path the class still imports (for ``r2se carla check`` and the
tests); ``run_step`` needs a live CARLA world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from r2se.closedloop.leaderboard.convert import (ActorState, PlanningLoop, WaypointSample, actor_state, map_from_waypoints,
                                                 xy_from_carla)
from r2se.config import AgentConfig, ConfigError, load_config
from r2se.data.scene import VehicleParams

try:  # the leaderboard's base class when it is installed
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track  # type: ignore
except ImportError:  # pragma: no cover - exercised without the leaderboard
    AutonomousAgent, Track = object, None

ACTOR_RADIUS_M = 100.0  # [m] actors read around the hero
MAP_CORRIDOR_M = 80.0  # [m] map lanes kept around the route
MAP_SAMPLING_M = 2.0  # [m] between map waypoints


def get_entry_point() -> str:
    return "R2SEAgent"


def load_agent_config(path: str | Path) -> AgentConfig:
    """The agent's YAML config (``r2se.config.AgentConfig``), validated; errors name the file and field."""
    return load_config(AgentConfig, path)


def planner_from_config(conf: AgentConfig):
    """scene -> plan [8, 3] for the configured planner."""
    from r2se.closedloop.runner import contract_planner

    if conf.checkpoint is not None:
        from r2se.planner.imitation import load_planner

        module = load_planner(conf.checkpoint)[0]
    else:
        from r2se.closedloop.planners import run_planners

        found = run_planners(conf.run)
        if conf.planner not in found:
            raise ConfigError(f"planner {conf.planner!r} not in {conf.run} (has {', '.join(found)}); "
                              f"r2se_online needs `r2se refine --online --run {conf.run}` first, ft_margin and "
                              "pick a run with the finetune stage (finetune.enabled = true)")
        module = found[conf.planner]
    return contract_planner(module, sensor_seed=conf.sensor_seed)


# --------------------------------------------------------------------------- carla objects -> plain states
def state_of(actor_id, type_id: str, transform, bounding_box, velocity) -> ActorState:
    """An actor's state from CARLA objects (``carla.Transform``, ``carla.BoundingBox``, ``carla.Vector3D``)."""
    centre = transform.transform(bounding_box.location)  # the box centre in the world
    return actor_state(actor_id, type_id, (centre.x, centre.y, centre.z), transform.rotation.yaw,
                       (velocity.x, velocity.y, velocity.z),
                       (bounding_box.extent.x, bounding_box.extent.y, bounding_box.extent.z))


def vehicle_params(extent_xy, wheel_positions_cm, centre_xy, yaw_deg: float) -> VehicleParams:
    """The hero's box and axles: ``extent_xy`` half-size [m]; ``wheel_positions_cm`` [4, >= 2] the
    wheels' world positions in cm (CARLA's physics control: front left, front right, rear left,
    rear right); ``centre_xy`` the box centre [m]. Everything in CARLA's frame."""
    w = np.asarray(wheel_positions_cm, dtype=np.float64)[:, :2] / 100.0
    front, rear = w[:2].mean(axis=0), w[2:].mean(axis=0)
    fwd = np.array([np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))])
    return VehicleParams(length=2 * float(extent_xy[0]), width=2 * float(extent_xy[1]),
                         rear_axle_to_center=float((np.asarray(centre_xy, dtype=np.float64)[:2] - rear) @ fwd),
                         wheel_base=float(np.hypot(*(front - rear))))


def waypoint_samples(carla_map, route_carla_xy: np.ndarray, corridor_m: float = MAP_CORRIDOR_M) -> list[WaypointSample]:
    """The map's driving-lane waypoints within ``corridor_m`` of the route (CARLA's frame)."""
    out = []
    for w in carla_map.generate_waypoints(MAP_SAMPLING_M):
        loc = w.transform.location
        if np.hypot(route_carla_xy[:, 0] - loc.x, route_carla_xy[:, 1] - loc.y).min() > corridor_m:
            continue
        out.append(WaypointSample(w.road_id, w.section_id, w.lane_id, w.s, loc.x, loc.y, w.transform.rotation.yaw,
                                  w.lane_width, w.is_junction))
    return out


class R2SEAgent(AutonomousAgent):
    """The leaderboard agent (see the module docstring)."""

    def setup(self, path_to_conf_file):
        self.conf = load_agent_config(path_to_conf_file)
        self.planner = planner_from_config(self.conf)
        if Track is not None:
            self.track = Track.MAP
        self.loop: PlanningLoop | None = None
        self._route_carla: np.ndarray | None = None

    def sensors(self):
        return [{"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"}]

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        if AutonomousAgent is not object:
            super().set_global_plan(global_plan_gps, global_plan_world_coord)
        self._route_carla = np.array([[t.location.x, t.location.y] for t, _ in global_plan_world_coord])

    def run_step(self, input_data, timestamp):
        import carla
        from srunner.scenariomanager.carla_data_provider import CarlaDataProvider

        hero, world = CarlaDataProvider.get_hero_actor(), CarlaDataProvider.get_world()
        tr = hero.get_transform()
        ego = state_of(hero.id, hero.type_id, tr, hero.bounding_box, hero.get_velocity())
        if self.loop is None:
            if self._route_carla is None:
                raise RuntimeError("R2SEAgent.run_step: no global plan (the leaderboard calls set_global_plan first)")
            physics = hero.get_physics_control()
            centre = tr.transform(hero.bounding_box.location)
            vehicle = vehicle_params((hero.bounding_box.extent.x, hero.bounding_box.extent.y),
                                     [(w.position.x, w.position.y) for w in physics.wheels], (centre.x, centre.y),
                                     tr.rotation.yaw)
            lanes = map_from_waypoints(waypoint_samples(world.get_map(), self._route_carla))
            self.loop = PlanningLoop(self.planner, vehicle, lanes, xy_from_carla(self._route_carla),
                                     max_steer_rad=np.deg2rad(physics.wheels[0].max_steer_angle))
        others = []
        here = tr.location
        for a in world.get_actors():
            if a.id == hero.id or not a.type_id.startswith(("vehicle.", "walker.", "static.prop")):
                continue
            at = a.get_transform()
            if at.location.distance(here) > ACTOR_RADIUS_M:
                continue
            others.append(state_of(a.id, a.type_id, at, a.bounding_box, a.get_velocity()))
        c = self.loop.step(float(timestamp), ego, others)
        return carla.VehicleControl(throttle=c["throttle"], steer=c["steer"], brake=c["brake"])
