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
              offsets: tuple[int, ...], dt: float):
    """All (trajectory, object, step, offset) where the ego box, projected ``offset`` steps ahead
    at its current speed along its heading, overlaps the object's box in frame step + offset.

    Args:
        cx, cy, heading, speed: [M, T] ego box centre [m], heading [rad], speed [m/s].
        offsets: projection offsets in steps (NC: (0,); TTC: (0, 3, 6, 9)).

    Returns:
        m, a, t, k: int arrays of equal length (k indexes ``offsets``), sorted by (m, a, t, k).

    Broad phase per (step, offset): ego centres sorted by x (one small sort per step is faster
    than one sort of all steps); for each object the egos within
    x +- (r_ego + r_obj) are found by binary search, then filtered by the bounding circles; the
    survivors get the exact separating axis test.
    """
    m_all, t_all = cx.shape
    empty = np.zeros(0, dtype=np.int64)
    if obs.n == 0 or m_all == 0:
        return empty, empty, empty, empty
    if m_all * obs.n * t_all * len(offsets) <= DENSE_MAX_PAIRS:
        return _find_hits_dense(cx, cy, heading, speed, half_length, half_width, obs, offsets, dt)
    # time-major [T, M] copies: each step below reads contiguous rows
    hT = np.ascontiguousarray(heading.T)
    cxT, cyT = np.ascontiguousarray(cx.T), np.ascontiguousarray(cy.T)
    vxT, vyT = np.cos(hT) * speed.T, np.sin(hT) * speed.T
    r_e = float(np.hypot(half_length, half_width))
    r_a = obs.radius
    n_frames = obs.present.shape[1]
    out_m, out_a, out_t, out_k = [], [], [], []
    for ki, off in enumerate(offsets):
        d = off * dt
        px_all = cxT + vxT * d if off else cxT
        py_all = cyT + vyT * d if off else cyT
        for t in range(t_all):
            f = t + off
            if f >= n_frames:
                break
            objs = np.flatnonzero(obs.present[:, f])
            if len(objs) == 0:
                continue
            px, py = px_all[t], py_all[t]
            order = np.argsort(px)
            xs = px[order]
            ox, oy = obs.x[objs, f], obs.y[objs, f]
            reach = r_e + r_a[objs]
            lo = np.searchsorted(xs, ox - reach, side="left")
            hi = np.searchsorted(xs, ox + reach, side="right")
            cnt = hi - lo
            total = int(cnt.sum())
            if total == 0:
                continue
            which = np.repeat(np.arange(len(objs)), cnt)  # object slot of each candidate
            starts = np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
            ego = order[np.arange(total) + starts]
            dx = px[ego] - ox[which]
            dy = py[ego] - oy[which]
            near = dx * dx + dy * dy <= reach[which] ** 2
            if not np.any(near):
                continue
            ego, which = ego[near], which[near]
            aa = objs[which]
            hit = boxes_overlap(px[ego], py[ego], hT[t, ego], half_length, half_width,
                                obs.x[aa, f], obs.y[aa, f], obs.heading[aa, f], obs.half_length[aa],
                                obs.half_width[aa])
            n_hit = int(hit.sum())
            if n_hit:
                out_m.append(ego[hit])
                out_a.append(aa[hit])
                out_t.append(np.full(n_hit, t))
                out_k.append(np.full(n_hit, ki))
    if not out_m:
        return empty, empty, empty, empty
    m = np.concatenate(out_m)
    a = np.concatenate(out_a)
    t = np.concatenate(out_t)
    k = np.concatenate(out_k)
    order = np.lexsort((k, t, a, m))
    return m[order], a[order], t[order], k[order]


DENSE_MAX_PAIRS = 400_000  # below this many (trajectory, object, step, offset) cells, test all at once


def _find_hits_dense(cx, cy, heading, speed, half_length, half_width, obs, offsets, dt):
    """Same result as the sorted broad phase, for small batches: every cell in one vectorised pass."""
    m_all, t_all = cx.shape
    n_frames = obs.present.shape[1]
    off = np.asarray(offsets)
    frame = np.arange(t_all)[:, None] + off[None]  # [T, K]
    valid = frame < n_frames
    fr = np.minimum(frame, n_frames - 1)
    d = off * dt  # [K]
    px = cx[:, :, None] + (np.cos(heading) * speed)[:, :, None] * d  # [M, T, K]
    py = cy[:, :, None] + (np.sin(heading) * speed)[:, :, None] * d
    ox, oy = obs.x[:, fr], obs.y[:, fr]  # [N, T, K]
    ok = obs.present[:, fr] & valid[None]
    reach = np.hypot(half_length, half_width) + obs.radius  # [N]
    dx = px[:, None] - ox[None]  # [M, N, T, K]
    dy = py[:, None] - oy[None]
    near = ok[None] & (dx * dx + dy * dy <= (reach ** 2)[None, :, None, None])
    m, a, t, k = np.nonzero(near)
    if len(m) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    f = fr[t, k]
    hit = boxes_overlap(px[m, t, k], py[m, t, k], heading[m, t], half_length, half_width, obs.x[a, f], obs.y[a, f],
                        obs.heading[a, f], obs.half_length[a], obs.half_width[a])
    return m[hit], a[hit], t[hit], k[hit]  # np.nonzero order is (m, a, t, k) lexicographic


def first_per_pair(m: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Indices of the first entry of each (m, a) run in arrays sorted by (m, a, ...)."""
    if len(m) == 0:
        return np.zeros(0, dtype=np.int64)
    new = np.ones(len(m), dtype=bool)
    new[1:] = (m[1:] != m[:-1]) | (a[1:] != a[:-1])
    return np.flatnonzero(new)
