"""Oriented-box overlap (separating axis test) and the ego-vs-objects hit search.

``shapely`` polygon construction for 8192 x 41 ego boxes alone costs more than the whole check,
so boxes stay in centre / half-extent form and are tested with the separating axis theorem
(touching counts as overlapping, as shapely's ``intersects``). A broad phase prunes (trajectory,
object) pairs whose swept bounding boxes never meet, then a circle test prunes time steps.
"""

from __future__ import annotations

import numpy as np

from r2se.sim.observation import Observation


def boxes_overlap(x1, y1, h1, hl1, hw1, x2, y2, h2, hl2, hw2) -> np.ndarray:
    """True where oriented boxes overlap or touch. All arguments broadcast.

    Box: centre (x, y) [m], heading h [rad], half-length hl along the heading, half-width hw.
    A segment is a box with one half-extent 0.
    """
    dx, dy = x2 - x1, y2 - y1
    c1, s1 = np.cos(h1), np.sin(h1)
    c2, s2 = np.cos(h2), np.sin(h2)
    cd = np.abs(c1 * c2 + s1 * s2)  # |cos(h2 - h1)|
    sd = np.abs(s2 * c1 - c2 * s1)  # |sin(h2 - h1)|
    sep = np.abs(dx * c1 + dy * s1) > hl1 + hl2 * cd + hw2 * sd
    sep |= np.abs(-dx * s1 + dy * c1) > hw1 + hl2 * sd + hw2 * cd
    sep |= np.abs(dx * c2 + dy * s2) > hl2 + hl1 * cd + hw1 * sd
    sep |= np.abs(-dx * s2 + dy * c2) > hw2 + hl1 * sd + hw1 * cd
    return ~sep


def find_hits(cx: np.ndarray, cy: np.ndarray, heading: np.ndarray, speed: np.ndarray,
              half_length: float, half_width: float, obs: Observation,
              offsets: tuple[int, ...], dt: float, chunk: int = 16384):
    """All (trajectory, object, step, offset) where the ego box, projected ``offset`` steps ahead
    at its current speed along its heading, overlaps the object's box in frame step + offset.

    Args:
        cx, cy, heading, speed: [M, T] ego box centre [m], heading [rad], speed [m/s].
        offsets: projection offsets in steps (NC: (0,); TTC: (0, 3, 6, 9)).

    Returns:
        m, a, t, k: int arrays of equal length (k indexes ``offsets``), sorted by (m, a, t, k).
    """
    m_all, t_all = cx.shape
    if obs.n == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    ux, uy = np.cos(heading), np.sin(heading)
    r_e = float(np.hypot(half_length, half_width))
    max_off = max(offsets) * dt
    # Broad phase: swept boxes of every trajectory (with its projections) and every object.
    reach = np.abs(speed) * max_off
    ex0 = np.min(np.minimum(cx, cx + ux * reach), axis=1) - r_e
    ex1 = np.max(np.maximum(cx, cx + ux * reach), axis=1) + r_e
    ey0 = np.min(np.minimum(cy, cy + uy * reach), axis=1) - r_e
    ey1 = np.max(np.maximum(cy, cy + uy * reach), axis=1) + r_e
    n_frames = obs.present.shape[1]
    last_frame = min(n_frames, t_all + max(offsets))
    pres = obs.present[:, :last_frame]
    big = 1e18
    r_a = obs.radius
    ax0 = np.where(pres, obs.x[:, :last_frame], big).min(axis=1) - r_a
    ax1 = np.where(pres, obs.x[:, :last_frame], -big).max(axis=1) + r_a
    ay0 = np.where(pres, obs.y[:, :last_frame], big).min(axis=1) - r_a
    ay1 = np.where(pres, obs.y[:, :last_frame], -big).max(axis=1) + r_a
    pair = (ex0[:, None] <= ax1[None]) & (ex1[:, None] >= ax0[None]) & (ey0[:, None] <= ay1[None]) & (
        ey1[:, None] >= ay0[None]
    )
    pm, pa = np.nonzero(pair)
    out_m, out_a, out_t, out_k = [], [], [], []
    t_idx = np.arange(t_all)
    for start in range(0, len(pm), chunk):
        cm, ca = pm[start:start + chunk], pa[start:start + chunk]
        for ki, off in enumerate(offsets):
            frame = t_idx + off  # [T]
            valid_t = frame < n_frames
            fr = np.minimum(frame, n_frames - 1)
            d = off * dt
            px = cx[cm] + ux[cm] * speed[cm] * d  # [P, T]
            py = cy[cm] + uy[cm] * speed[cm] * d
            ox = obs.x[ca][:, fr]
            oy = obs.y[ca][:, fr]
            ok = obs.present[ca][:, fr] & valid_t[None]
            rr = (r_e + r_a[ca])[:, None]
            ok &= (px - ox) ** 2 + (py - oy) ** 2 <= rr * rr
            ii, tt = np.nonzero(ok)
            if len(ii) == 0:
                continue
            aa = ca[ii]
            hit = boxes_overlap(px[ii, tt], py[ii, tt], heading[cm[ii], tt], half_length, half_width,
                                ox[ii, tt], oy[ii, tt], obs.heading[aa, fr[tt]], obs.half_length[aa],
                                obs.half_width[aa])
            out_m.append(cm[ii][hit])
            out_a.append(aa[hit])
            out_t.append(tt[hit])
            out_k.append(np.full(int(hit.sum()), ki))
    if not out_m:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    m = np.concatenate(out_m)
    a = np.concatenate(out_a)
    t = np.concatenate(out_t)
    k = np.concatenate(out_k)
    order = np.lexsort((k, t, a, m))
    return m[order], a[order], t[order], k[order]


def first_per_pair(m: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Indices of the first entry of each (m, a) run in arrays sorted by (m, a, ...)."""
    if len(m) == 0:
        return np.zeros(0, dtype=np.int64)
    new = np.ones(len(m), dtype=bool)
    new[1:] = (m[1:] != m[:-1]) | (a[1:] != a[:-1])
    return np.flatnonzero(new)
