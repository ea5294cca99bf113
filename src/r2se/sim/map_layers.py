"""Point-in-polygon queries for map layers, exact and fast.

NAVSIM tests points with ``shapely.vectorized.contains`` (strict interior: a point on the boundary
is outside). :class:`PolygonLayer` gives the same answers, polygon by polygon, as a bitmask per
point, and accelerates large queries with a cell grid built once per scene:

* a cell that no polygon boundary touches lies wholly inside or wholly outside each polygon, so
  the exact answer for its centre (shapely) holds for every point in it;
* a point in a cell that a boundary touches (or outside the grid) is tested exactly with shapely.

Boundary cells are found by sampling every edge at half the cell size and marking the sample's
cell and its 8 neighbours; every cell a segment passes through is then marked (a segment point
is within a quarter cell of a sample). The grid therefore never changes an answer, only the
time it takes (``tests/sim/test_map_layers.py`` checks it against shapely on random points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

GRID_MIN_POINTS = 20_000  # below this, querying shapely directly is cheaper than building the grid


@dataclass
class _Grid:
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    boundary: np.ndarray  # [ny, nx] bool
    bits: np.ndarray  # [ny * nx, W] uint64, valid where not boundary


class PolygonLayer:
    """A set of polygons; answers which of them strictly contain given points."""

    def __init__(self, polygons: list[np.ndarray], cell_size: float = 0.5,
                 window_center: tuple[float, float] | None = None, window_radius: float = 150.0):
        self.polygons = [shapely.Polygon(np.asarray(p, dtype=np.float64)) for p in polygons]
        for p in self.polygons:
            shapely.prepare(p)
        self.n = len(self.polygons)
        self.words = max(1, (self.n + 63) // 64)
        self.bounds = np.array([p.bounds for p in self.polygons]) if self.n else np.zeros((0, 4))
        self.cell = float(cell_size)
        self.window_center = window_center
        self.window_radius = float(window_radius)
        self._grid: _Grid | None = None

    # ------------------------------------------------------------------ exact
    def _exact_bits(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        out = np.zeros((len(px), self.words), dtype=np.uint64)
        for i, (poly, (bx0, by0, bx1, by1)) in enumerate(zip(self.polygons, self.bounds)):
            cand = np.flatnonzero((px > bx0) & (px < bx1) & (py > by0) & (py < by1))
            if len(cand) == 0:
                continue
            inside = shapely.contains_xy(poly, px[cand], py[cand])
            out[cand[inside], i // 64] |= np.uint64(1) << np.uint64(i % 64)
        return out

    # ------------------------------------------------------------------ grid
    def _build_grid(self) -> _Grid | None:
        if self.n == 0:
            return None
        bx0, by0 = self.bounds[:, 0].min(), self.bounds[:, 1].min()
        bx1, by1 = self.bounds[:, 2].max(), self.bounds[:, 3].max()
        if self.window_center is not None:
            cx, cy = self.window_center
            r = self.window_radius
            bx0, by0, bx1, by1 = max(bx0, cx - r), max(by0, cy - r), min(bx1, cx + r), min(by1, cy + r)
        if bx1 <= bx0 or by1 <= by0:
            return None
        h = self.cell
        x0, y0 = bx0 - h, by0 - h
        nx = int(np.ceil((bx1 - x0) / h)) + 2
        ny = int(np.ceil((by1 - y0) / h)) + 2
        boundary = np.zeros((ny, nx), dtype=bool)
        for poly in self.polygons:
            for ring in [poly.exterior, *poly.interiors]:
                pts = np.asarray(ring.coords)
                a, b = pts[:-1], pts[1:]
                seg_len = np.hypot(*(b - a).T)
                n_s = np.maximum(1, np.ceil(seg_len / (h / 2.0)).astype(int))
                seg_id = np.repeat(np.arange(len(a)), n_s + 1)
                frac = np.concatenate([np.arange(k + 1) / k for k in n_s])
                sx = a[seg_id, 0] + (b[seg_id, 0] - a[seg_id, 0]) * frac
                sy = a[seg_id, 1] + (b[seg_id, 1] - a[seg_id, 1]) * frac
                ix = np.floor((sx - x0) / h).astype(int)
                iy = np.floor((sy - y0) / h).astype(int)
                ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
                boundary[iy[ok], ix[ok]] = True
        dil = boundary.copy()
        dil[1:, :] |= boundary[:-1, :]
        dil[:-1, :] |= boundary[1:, :]
        b2 = dil.copy()
        b2[:, 1:] |= dil[:, :-1]
        b2[:, :-1] |= dil[:, 1:]
        b2[0, :] = b2[-1, :] = True  # grid rim: always exact
        b2[:, 0] = b2[:, -1] = True
        bits = np.zeros((ny * nx, self.words), dtype=np.uint64)
        free = np.flatnonzero(~b2.reshape(-1))
        cx = x0 + (free % nx + 0.5) * h
        cy = y0 + (free // nx + 0.5) * h
        bits[free] = self._exact_bits(cx, cy)
        return _Grid(x0, y0, h, nx, ny, b2, bits)

    # ------------------------------------------------------------------ queries
    def bits(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """[N, W] uint64 bitmask: bit i set iff polygon i strictly contains the point."""
        px = np.ascontiguousarray(px, dtype=np.float64).reshape(-1)
        py = np.ascontiguousarray(py, dtype=np.float64).reshape(-1)
        if self.n == 0:
            return np.zeros((len(px), 1), dtype=np.uint64)
        if len(px) < GRID_MIN_POINTS:
            return self._exact_bits(px, py)
        if self._grid is None:
            self._grid = self._build_grid()
        g = self._grid
        if g is None:
            return self._exact_bits(px, py)
        ix = np.floor((px - g.x0) / g.cell).astype(np.int64)
        iy = np.floor((py - g.y0) / g.cell).astype(np.int64)
        inside = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
        flat = np.where(inside, iy * g.nx + ix, 0)
        fast = inside & ~g.boundary.reshape(-1)[flat]
        out = np.empty((len(px), self.words), dtype=np.uint64)
        out[fast] = g.bits[flat[fast]]
        slow = np.flatnonzero(~fast)
        if len(slow):
            out[slow] = self._exact_bits(px[slow], py[slow])
        return out

    def any(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """[N] bool: some polygon strictly contains the point."""
        return np.any(self.bits(px, py) != 0, axis=1)
