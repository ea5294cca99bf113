"""Image strips and animated GIFs of closed-loop episodes: the road, the route, the traffic, the ego and its plan."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from r2se.bench.episode import DT, EGO_LENGTH, EGO_WIDTH, EpisodeLog
from r2se.bench.scenes import HISTORY_FRAMES, RoadGeometry
from r2se.data.geometry import box_corners


def _draw(ax, log: EpisodeLog, roads: RoadGeometry, f: int, radius_m: float, plans: list | None,
          route_xy: np.ndarray | None) -> None:
    """One ego-centred BEV panel of ``log`` at frame ``f`` (see ``strip`` for the colours)."""
    from matplotlib.patches import Polygon as Patch

    cx, cy = log.ego[f, :2]
    for geom in roads.drivable + roads.junctions:  # shapely polygons
        for g in getattr(geom, "geoms", [geom]):
            if not g.is_empty and hasattr(g, "exterior"):
                ax.add_patch(Patch(np.asarray(g.exterior.coords), closed=True, fc="0.85", ec="0.6", lw=0.5))
    if route_xy is not None:
        ax.plot(*np.asarray(route_xy)[:, :2].T, "--", color="0.35", lw=0.8)
    ax.plot(*log.ego[HISTORY_FRAMES:f + 1, :2].T, "-", color="tab:blue", lw=1.5)
    current = [p for g, p in (plans or []) if g <= f]
    if current:
        ax.plot(*current[-1][:, :2].T, ".-", color="tab:green", lw=1.0, ms=4)
    for arr in log.agents.values():
        if np.isfinite(arr[f, 0]) and np.hypot(arr[f, 0] - cx, arr[f, 1] - cy) < radius_m * 1.5:
            c = box_corners(arr[f, 0], arr[f, 1], arr[f, 2], arr[f, 4] / 2, arr[f, 5] / 2)
            ax.add_patch(Patch(c, closed=True, fc="tab:orange", ec="k", lw=0.5))
    c = box_corners(cx, cy, log.ego[f, 2], EGO_LENGTH / 2, EGO_WIDTH / 2)
    ax.add_patch(Patch(c, closed=True, fc="tab:red" if log.ego_crashed[f] else "tab:blue", ec="k", lw=0.8))
    ax.set_xlim(cx - radius_m, cx + radius_m)
    ax.set_ylim(cy - radius_m, cy + radius_m)
    ax.set_aspect("equal")
    ax.set_title(f"t = {(f - HISTORY_FRAMES) * DT:.1f} s, v = {log.ego[f, 3]:.1f} m/s", fontsize=8)
    ax.tick_params(labelsize=6)


def legend_handles() -> list:
    """What the colours of ``_draw`` mean."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [Patch(fc="0.85", ec="0.6", label="drivable road"), Line2D([], [], ls="--", color="0.35", label="route"),
            Line2D([], [], color="tab:blue", lw=1.5, label="path driven"),
            Line2D([], [], marker=".", color="tab:green", lw=1.0, label="plan in force (0.5 s dots)"),
            Patch(fc="tab:orange", ec="k", label="other vehicles"),
            Patch(fc="tab:blue", ec="k", label="ego (red: after a collision)")]


def strip(log: EpisodeLog, out: str | Path, title: str = "", panels: int = 4, radius_m: float = 45.0,
          plans: list | None = None, route_xy: np.ndarray | None = None) -> Path:
    """PNG with ``panels`` BEV snapshots (ego-centred) from the takeover to the end of ``log``:
    the map, the route (``route_xy``, dashed: the expert's path), the path driven (blue), the
    other vehicles (orange), the ego (red once it has collided) and the plan in force at that
    moment (``plans``: (frame, [9, 3] world poses) per replan; green dots, 0.5 s apart)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    roads = RoadGeometry(log)
    frames = np.linspace(HISTORY_FRAMES, len(log.t) - 1, panels).astype(int)
    fig, axes = plt.subplots(1, panels, figsize=(3.2 * panels, 3.4), dpi=100)
    for ax, f in zip(np.atleast_1d(axes), frames):
        _draw(ax, log, roads, int(f), radius_m, plans, route_xy)
    fig.suptitle(title, fontsize=9)
    fig.legend(handles=legend_handles(), loc="lower center", ncol=6, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, out)
    return out


def gif(log: EpisodeLog, out: str | Path, title: str = "", every_frames: int = 5, fps: float = 4.0,
        radius_m: float = 45.0, plans: list | None = None, route_xy: np.ndarray | None = None) -> Path:
    """Animated GIF of ``log`` from the takeover on, one BEV frame every ``every_frames`` sim frames
    (default 0.5 s: each replan), played at ``fps``; same drawing as ``strip``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    roads = RoadGeometry(log)
    frames = list(range(HISTORY_FRAMES, len(log.t), every_frames))
    fig, ax = plt.subplots(figsize=(4.0, 4.2), dpi=80)

    def update(f):
        ax.clear()
        _draw(ax, log, roads, f, radius_m, plans, route_xy)
        fig.suptitle(title, fontsize=9)

    logging.getLogger("matplotlib.animation").setLevel(logging.WARNING)  # no "Animation.save using ..." per file
    anim = FuncAnimation(fig, update, frames=frames)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
    anim.save(str(tmp), writer=PillowWriter(fps=fps))
    plt.close(fig)
    os.replace(tmp, out)
    return out
