"""Pictures of scenes: map, route, agents with history, expert future, optional candidates by PDMS."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from r2se.data.geometry import box_corners, relative_to_absolute
from r2se.data.scene import Scene


def draw_scene(scene: Scene, out: str | Path, candidates: np.ndarray | None = None,
               pdms: np.ndarray | None = None, radius_m: float = 60.0, title: str | None = None,
               dpi: int = 110, labels: list[str] | None = None) -> Path:
    """Write a BEV picture of ``scene`` to ``out`` (PNG). Candidates [M, 8, 3] are ego-frame plans,
    coloured by ``pdms``; ``labels`` (one per candidate) name them in the legend, each with its own
    line style and end marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as Patch

    i0 = scene.ego.index_t0
    ox, oy = scene.ego.x[i0], scene.ego.y[i0]
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=dpi)
    for p in scene.map.drivable_areas:
        ax.add_patch(Patch(p, closed=True, facecolor="#d9d9d9", edgecolor="none", zorder=0))
    for p in scene.map.intersections:
        ax.add_patch(Patch(p, closed=True, facecolor="#c6dbef", edgecolor="none", alpha=0.7, zorder=1))
    route = set(scene.route.lane_ids)
    for lane in scene.map.lanes:
        ax.add_patch(Patch(lane.polygon, closed=True, facecolor="none", edgecolor="#ffffff", lw=0.8, zorder=2))
        ax.plot(*lane.centerline.T, color="#9ecae1" if lane.id in route else "#bdbdbd", lw=0.6, ls="--", zorder=2)
    ax.plot(*scene.route.centerline.T, color="#3182bd", lw=1.5, alpha=0.6, zorder=3, label="route")
    for a in scene.agents:
        past = a.t <= 1e-6
        if past.any():
            ax.plot(a.x[past], a.y[past], color="#e6550d", lw=1.0, alpha=0.6, zorder=4)
        k = int(np.argmin(np.abs(a.t)))
        if abs(a.t[k]) < 1e-6:
            c = box_corners(a.x[k], a.y[k], a.heading[k], a.length / 2, a.width / 2)
            ax.add_patch(Patch(c, closed=True, facecolor="#fdae6b", edgecolor="#a63603", lw=0.8, zorder=5))
    e = scene.ego
    ax.plot(e.x[: i0 + 1], e.y[: i0 + 1], color="#31a354", lw=1.2, zorder=6)
    ax.plot(e.x[i0:], e.y[i0:], color="#006d2c", lw=2.0, ls=":", zorder=6, label="expert future")
    v = scene.vehicle
    h = e.heading[i0]
    cx, cy = e.x[i0] + v.rear_axle_to_center * np.cos(h), e.y[i0] + v.rear_axle_to_center * np.sin(h)
    ax.add_patch(Patch(box_corners(cx, cy, h, v.half_length, v.half_width), closed=True, facecolor="#74c476",
                       edgecolor="#00441b", lw=1.0, zorder=7))
    if scene.reference is not None:
        ax.plot(scene.reference.x, scene.reference.y, color="#756bb1", lw=1.0, zorder=6, label="reference")
    if candidates is not None and len(candidates):
        glob = relative_to_absolute(np.array([ox, oy, h]), np.asarray(candidates, dtype=float))
        cmap = plt.get_cmap("RdYlGn")
        vals = np.zeros(len(glob)) if pdms is None else np.asarray(pdms, dtype=float)
        styles = [("-", "o"), ("--", "s"), ("-.", "^"), (":", "D")]
        for k, (g, val) in enumerate(zip(glob, vals)):
            if labels is not None and k < len(labels):
                ls, mk = styles[k % len(styles)]
                lab = labels[k] + (f" (PDMS {val:.2f})" if pdms is not None else "")
                ax.plot(np.r_[e.x[i0], g[:, 0]], np.r_[e.y[i0], g[:, 1]], color=cmap(val), lw=2.0, ls=ls, alpha=0.95,
                        zorder=8, label=lab)
                ax.plot(g[-1, 0], g[-1, 1], mk, color=cmap(val), ms=6, mec="black", mew=0.6, zorder=9)
            else:
                ax.plot(np.r_[e.x[i0], g[:, 0]], np.r_[e.y[i0], g[:, 1]], color=cmap(val), lw=1.0, alpha=0.9,
                        zorder=8)
        if pdms is not None:
            sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
            fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="PDMS")
    ax.set_xlim(ox - radius_m, ox + radius_m)
    ax.set_ylim(oy - radius_m, oy + radius_m)
    ax.set_aspect("equal")
    ax.set_facecolor("#7f7f7f")
    ax.legend(loc="upper right", fontsize=7)
    meta = scene.meta or {}
    ax.set_title(title or f"{scene.token}  ({meta.get('family', '')})", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(out)
    return out
