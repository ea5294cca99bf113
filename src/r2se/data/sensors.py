"""What the planner may see: a noisy multi-channel BEV raster and ego status, built from a scene.

The sensor model is separate from the ground truth: it uses only samples at t <= 0 (never the
future), and it degrades them with range limits, occlusion (an agent hidden behind nearer ones
from the ego's viewpoint), detection noise, missed and false detections and a weather-like
degradation, each with its own severity drawn from ``seed`` and the scene token (deterministic).
Ground-truth targets for perception heads (agent boxes, BEV semantic map) come from
:func:`perception_targets`, without any of the degradations.

Raster geometry: ego-centric and heading-aligned; row 0 is the far front, the ego sits at
``ego_row_frac`` of the height, column increases to the ego's right. Channels:
0 drivable area, 1 lane boundaries, 2 on-route lanes, 3.. detected agents at ``history_s``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from r2se.data.geometry import absolute_to_relative, box_corners
from r2se.data.scene import Scene


@dataclass(frozen=True)
class SensorConfig:
    size_px: int = 64  # raster height = width
    resolution_m: float = 1.0  # [m] per pixel
    ego_row_frac: float = 0.75  # ego position along the height (more view ahead than behind)
    history_s: tuple[float, ...] = (-1.0, -0.5, 0.0)  # [s] agent frames (t <= 0 only)
    range_m: float = 50.0  # [m] detection range in clear weather
    pos_noise_m: float = 0.15  # [m] detection position noise (std, at 10 m; grows with distance)
    heading_noise_rad: float = 0.03
    p_miss: float = 0.03  # chance to miss a visible agent
    false_per_frame: float = 0.3  # expected false detections per frame
    occlusion: bool = True
    max_severity: float = 1.0  # weather severity is drawn in [0, max_severity]
    max_agents: int = 32  # perception targets per scene

    def __post_init__(self) -> None:
        if self.size_px < 8 or self.resolution_m <= 0:
            raise ValueError("SensorConfig: size_px >= 8 and resolution_m > 0 required")
        if any(t > 0 for t in self.history_s):
            raise ValueError("SensorConfig.history_s: the planner may not see the future (t <= 0 only)")
        if not 0 <= self.max_severity <= 1 or not 0 <= self.p_miss <= 1:
            raise ValueError("SensorConfig: max_severity and p_miss must lie in [0, 1]")

    @property
    def n_channels(self) -> int:
        return 3 + len(self.history_s)


@dataclass(frozen=True)
class Severity:
    """Per-scene severities in [0, max_severity], each drawn from the seed and the token."""

    noise: float  # scales detection position / heading noise by (1 + 2 s)
    miss: float  # adds 0.3 s to the miss probability
    false: float  # scales the false-detection rate by (1 + 2 s)
    weather: float  # shrinks the range by 0.5 s, fades lane markings / route pixels


@dataclass(frozen=True)
class SensorFrame:
    bev: np.ndarray  # [C, H, W] float32 in [0, 1]
    ego_status: np.ndarray  # [6] float32: speed [m/s], ax, ay [m/s^2], command one-hot (left, straight, right)
    severity: Severity


@dataclass(frozen=True)
class PerceptionTargets:
    boxes: np.ndarray  # [max_agents, 6] float32 (x, y, cos h, sin h, length, width), ego frame at t0
    mask: np.ndarray  # [max_agents] bool
    semantic: np.ndarray  # [3, H, W] float32: drivable, lane boundaries, agents at t0


def _rng(scene: Scene, seed: int) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"{scene.token}|{seed}".encode()).digest()[:8], "little")
    return np.random.default_rng(h)


def _to_px(cfg: SensorConfig, pts_ego: np.ndarray) -> np.ndarray:
    """Ego-frame points [..., 2] (x forward, y left) -> pixel coords (col, row) for PIL."""
    h = cfg.size_px
    row = cfg.ego_row_frac * h - pts_ego[..., 0] / cfg.resolution_m
    col = h / 2.0 - pts_ego[..., 1] / cfg.resolution_m
    return np.stack([col, row], axis=-1)


def _origin(scene: Scene) -> np.ndarray:
    e = scene.ego
    i = e.index_t0
    v = scene.vehicle
    h = e.heading[i]
    # the sensor sits at the box centre
    return np.array([e.x[i] + v.rear_axle_to_center * np.cos(h), e.y[i] + v.rear_axle_to_center * np.sin(h), h])


def _poly(draw: ImageDraw.ImageDraw, cfg: SensorConfig, origin: np.ndarray, poly: np.ndarray, fill=None,
          outline=None, width: int = 1) -> None:
    rel = absolute_to_relative(origin, np.column_stack([poly, np.zeros(len(poly))]))[:, :2]
    px = _to_px(cfg, rel)
    if np.all(np.abs(px - cfg.size_px / 2) > 4 * cfg.size_px):
        return
    pts = px.ravel().tolist()  # flat [x0, y0, x1, y1, ...]: PIL reads it as it reads (x, y) pairs, without a tuple per point
    if fill is not None:
        draw.polygon(pts, fill=fill)
    if outline is not None:
        draw.line(pts + pts[:2], fill=outline, width=width)


def _map_layers(scene: Scene, cfg: SensorConfig, origin: np.ndarray) -> np.ndarray:
    h = cfg.size_px
    out = np.zeros((3, h, h), dtype=np.float32)
    imgs = [Image.new("L", (h, h), 0) for _ in range(3)]
    draws = [ImageDraw.Draw(im) for im in imgs]
    for p in list(scene.map.drivable_areas) + list(scene.map.intersections):
        _poly(draws[0], cfg, origin, p, fill=255)
    route = set(scene.route.lane_ids)
    for lane in scene.map.lanes:
        _poly(draws[1], cfg, origin, lane.polygon, outline=255)
        if lane.id in route:
            _poly(draws[2], cfg, origin, lane.polygon, fill=255)
    for k, im in enumerate(imgs):
        out[k] = np.asarray(im, dtype=np.float32) / 255.0
    return out


def _agent_boxes_at(scene: Scene, t: float) -> list[tuple[str, np.ndarray]]:
    """(id, [x, y, heading, length, width]) of every object with a sample at time t (<= 0)."""
    out = []
    for a in scene.agents:
        k = int(np.argmin(np.abs(a.t - t)))
        if abs(a.t[k] - t) < 1e-6:
            out.append((a.id, np.array([a.x[k], a.y[k], a.heading[k], a.length, a.width])))
    return out


def _occluded(rel: np.ndarray) -> np.ndarray:
    """[N] True where an agent (ego-frame boxes [N, 5]) is fully hidden behind nearer ones."""
    n = len(rel)
    if n < 2:
        return np.zeros(n, dtype=bool)
    corners = box_corners(rel[:, 0], rel[:, 1], rel[:, 2], rel[:, 3] / 2, rel[:, 4] / 2)  # [N, 4, 2]
    ang = np.arctan2(corners[..., 1], corners[..., 0])
    mid = np.arctan2(rel[:, 1], rel[:, 0])
    d_ang = np.angle(np.exp(1j * (ang - mid[:, None])))
    lo, hi = mid + d_ang.min(axis=1), mid + d_ang.max(axis=1)
    dist = np.linalg.norm(corners, axis=-1).min(axis=1)
    out = np.zeros(n, dtype=bool)
    for i in range(n):
        rays = np.linspace(lo[i], hi[i], 7)
        nearer = np.flatnonzero(dist < dist[i] - 0.5)
        if len(nearer) == 0:
            continue
        blocked = np.zeros(len(rays), dtype=bool)
        for j in nearer:
            blocked |= np.abs(np.angle(np.exp(1j * (rays - (lo[j] + hi[j]) / 2)))) <= (hi[j] - lo[j]) / 2
        out[i] = blocked.all()
    return out


def detections(scene: Scene, t: float, cfg: SensorConfig, rng: np.random.Generator, sev: Severity) -> np.ndarray:
    """Detected boxes [K, 5] (x, y, heading, length, width) in the ego frame at t0, for time t <= 0."""
    origin = _origin(scene)
    boxes = _agent_boxes_at(scene, t)
    if boxes:
        arr = np.stack([b for _, b in boxes])
        rel = absolute_to_relative(origin, arr[:, :3])
        rel = np.column_stack([rel, arr[:, 3:]])
    else:
        rel = np.zeros((0, 5))
    rng_m = cfg.range_m * (1.0 - 0.5 * sev.weather)
    dist = np.hypot(rel[:, 0], rel[:, 1])
    keep = dist <= rng_m
    if cfg.occlusion and len(rel):
        keep &= ~_occluded(rel)
    keep &= rng.random(len(rel)) >= min(1.0, cfg.p_miss + 0.3 * sev.miss)
    det = rel[keep].copy()
    scale = (1.0 + 2.0 * sev.noise) * np.maximum(np.hypot(det[:, 0], det[:, 1]) / 10.0, 0.5)
    det[:, :2] += rng.normal(0.0, 1.0, (len(det), 2)) * (cfg.pos_noise_m * scale)[:, None]
    det[:, 2] += rng.normal(0.0, cfg.heading_noise_rad * (1 + sev.noise), len(det))
    n_false = rng.poisson(cfg.false_per_frame * (1.0 + 2.0 * sev.false))
    if n_false:
        r = rng.uniform(5.0, rng_m, n_false)
        a = rng.uniform(-np.pi, np.pi, n_false)
        fake = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-np.pi, np.pi, n_false),
                                rng.uniform(3.5, 5.5, n_false), rng.uniform(1.6, 2.2, n_false)])
        det = np.concatenate([det, fake])
    return det


def driving_command(scene: Scene) -> int:
    """0 left, 1 straight, 2 right: the route's heading change 10 ... 40 m ahead (as NAVSIM's command)."""
    e = scene.ego
    i = e.index_t0
    line = scene.route.centerline
    rel = absolute_to_relative(np.array([e.x[i], e.y[i], e.heading[i]]), np.column_stack([line, np.zeros(len(line))]))
    ahead = rel[(rel[:, 0] > 10.0) & (rel[:, 0] < 40.0) & (np.abs(rel[:, 1]) < 40.0)]
    if len(ahead) == 0:
        ahead = rel[np.hypot(rel[:, 0], rel[:, 1]) < 40.0]
    if len(ahead) == 0:
        return 1
    far = ahead[np.argmax(np.hypot(ahead[:, 0], ahead[:, 1]))]
    angle = np.arctan2(far[1], far[0])
    return 0 if angle > np.deg2rad(12) else (2 if angle < -np.deg2rad(12) else 1)


def sense(scene: Scene, cfg: SensorConfig = SensorConfig(), seed: int = 0) -> SensorFrame:
    """The planner's input for ``scene``: BEV raster [C, H, W] and ego status [6]."""
    rng = _rng(scene, seed)
    sev = Severity(*(float(v) for v in rng.uniform(0.0, cfg.max_severity, 4)))
    origin = _origin(scene)
    h = cfg.size_px
    bev = np.zeros((cfg.n_channels, h, h), dtype=np.float32)
    bev[:3] = _map_layers(scene, cfg, origin)
    if sev.weather > 0:  # weather: markings and route fade, pixel dropout
        drop = rng.random((2, h, h)) < 0.15 * sev.weather
        bev[1:3][drop] = 0.0
    for c, t in enumerate(cfg.history_s):
        det = detections(scene, t, cfg, rng, sev)
        if len(det) == 0:
            continue
        im = Image.new("L", (h, h), 0)
        draw = ImageDraw.Draw(im)
        cs = box_corners(det[:, 0], det[:, 1], det[:, 2], det[:, 3] / 2, det[:, 4] / 2)
        for corner in _to_px(cfg, cs):
            draw.polygon(corner.ravel().tolist(), fill=255)
        bev[3 + c] = np.asarray(im, dtype=np.float32) / 255.0
    e = scene.ego
    i = e.index_t0
    status = np.zeros(6, dtype=np.float32)
    status[:3] = e.vx[i], e.ax[i], e.ay[i]
    status[3 + driving_command(scene)] = 1.0
    return SensorFrame(bev=bev, ego_status=status, severity=sev)


def perception_targets(scene: Scene, cfg: SensorConfig = SensorConfig()) -> PerceptionTargets:
    """Ground truth for the perception heads: all agent boxes at t0 in range, BEV semantics."""
    origin = _origin(scene)
    boxes = _agent_boxes_at(scene, 0.0)
    out = np.zeros((cfg.max_agents, 6), dtype=np.float32)
    mask = np.zeros(cfg.max_agents, dtype=bool)
    h = cfg.size_px
    semantic = np.zeros((3, h, h), dtype=np.float32)
    semantic[:2] = _map_layers(scene, cfg, origin)[:2]
    if boxes:
        arr = np.stack([b for _, b in boxes])
        rel = absolute_to_relative(origin, arr[:, :3])
        d = np.hypot(rel[:, 0], rel[:, 1])
        order = np.argsort(d)
        order = order[d[order] <= cfg.range_m][: cfg.max_agents]
        n = len(order)
        out[:n, 0], out[:n, 1] = rel[order, 0], rel[order, 1]
        out[:n, 2], out[:n, 3] = np.cos(rel[order, 2]), np.sin(rel[order, 2])
        out[:n, 4], out[:n, 5] = arr[order, 3], arr[order, 4]
        mask[:n] = True
        im = Image.new("L", (h, h), 0)
        draw = ImageDraw.Draw(im)
        cs = box_corners(rel[:, 0], rel[:, 1], rel[:, 2], arr[:, 3] / 2, arr[:, 4] / 2)
        for corner in _to_px(cfg, cs):
            draw.polygon(corner.ravel().tolist(), fill=255)
        semantic[2] = np.asarray(im, dtype=np.float32) / 255.0
    return PerceptionTargets(boxes=out, mask=mask, semantic=semantic)
