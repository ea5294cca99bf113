"""Point-in-polygon queries for map layers, exact and fast.

NAVSIM tests points with ``shapely.vectorized.contains`` (strict interior: a point on the boundary
is outside). :class:`PolygonLayer` gives the same answers, polygon by polygon, as a bitmask per
point, and accelerates large queries with a cell grid (its boundary cells found once per scene,
the other cells answered lazily, the first time a query lands in them):

* a cell that no polygon boundary touches lies wholly inside or wholly outside each polygon, so
  the exact answer for its centre (shapely) holds for every point in it;
* a point in a cell that a boundary touches (or outside the grid) is tested exactly with shapely.

Boundary cells are found by sampling every edge at half the cell size and marking the sample's
cell and its 8 neighbours; every cell a segment passes through is then marked (a segment point
is within a quarter cell of a sample). The grid therefore never changes an answer, only the
time it takes (``tests/sim/test_map_layers.py`` checks it against shapely on random points).

All layers of a scene share one :class:`GridFrame` (a square window around the ego), so the cell
of a point is computed once and looked up in every layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

GRID_MIN_POINTS = 20_000  # below this, querying shapely directly is cheaper than building grids


@dataclass(frozen=True)
class GridFrame:
    """A square cell grid: cell (ix, iy) covers [x0 + ix h, x0 + (ix + 1) h) x [y0 + iy h, ...)."""

    x0: float
    y0: float
    cell: float  # [m]
    nx: int
    ny: int

    @classmethod
    def around(cls, cx: float, cy: float, radius: float = 100.0, cell: float = 0.25) -> "GridFrame":
        n = int(np.ceil(2 * radius / cell))
        return cls(cx - radius, cy - radius, cell, n, n)

    def cells(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Flat cell index [N] of each point, -1 outside the grid."""
        inv = 1.0 / self.cell
        fx = (px - self.x0) * inv
        fy = (py - self.y0) * inv
        inside = (fx >= 0) & (fx < self.nx) & (fy >= 0) & (fy < self.ny)
        flat = fy.astype(np.int64) * self.nx + fx.astype(np.int64)
        return np.where(inside, flat, -1)


class PolygonLayer:
    """A set of polygons; answers which of them strictly contain given points."""

    def __init__(self, polygons: list, frame: GridFrame | None = None):
        # shapely geometries are reused as they are; coordinate arrays [P, 2] become polygons, all
        # in one vectorised call (flat coordinates + ring indices)
        arrays = [i for i, p in enumerate(polygons) if not isinstance(p, shapely.Geometry)]
        geoms = list(polygons)
        if arrays:
            coords = [np.asarray(polygons[i], dtype=np.float64) for i in arrays]
            coords = [np.concatenate([c, c[:1]]) if not np.array_equal(c[0], c[-1]) else c for c in coords]
            rings = shapely.linearrings(np.concatenate(coords), indices=np.repeat(np.arange(len(coords)),
                                                                                  [len(c) for c in coords]))
            for i, g in zip(arrays, shapely.polygons(rings)):
                geoms[i] = g
        self.polygons = geoms
        shapely.prepare(self.polygons)
        self.n = len(self.polygons)
        self.words = max(1, (self.n + 63) // 64)
        self.bounds = shapely.bounds(np.asarray(self.polygons, dtype=object)) if self.n else np.zeros((0, 4))
        self.frame = frame
        self._boundary: np.ndarray | None = None  # [cells] bool; True = answer exactly
        self._bits: np.ndarray | None = None  # [cells, W] uint64 (valid where not boundary)
        self._any: np.ndarray | None = None  # [cells] bool

    # ------------------------------------------------------------------ exact
    def _exact_bits(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        out = np.zeros((len(px), self.words), dtype=np.uint64)
        if len(px) == 0:
            return out
        b = self.bounds
        # polygons whose box meets the points' box at all
        live = np.flatnonzero((b[:, 0] < px.max()) & (b[:, 2] > px.min()) & (b[:, 1] < py.max()) & (b[:, 3] > py.min()))
        for i in live:
            bx0, by0, bx1, by1 = b[i]
            cand = np.flatnonzero((px > bx0) & (px < bx1) & (py > by0) & (py < by1))
            if len(cand) == 0:
                continue
            inside = shapely.contains_xy(self.polygons[i], px[cand], py[cand])
            out[cand[inside], i // 64] |= np.uint64(1) << np.uint64(i % 64)
        return out

    # ------------------------------------------------------------------ grid
    def _build(self) -> None:
        g = self.frame
        assert g is not None
        h = g.cell
        boundary = np.zeros((g.ny, g.nx), dtype=bool)
        for poly in self.polygons:
            for ring in [poly.exterior, *poly.interiors]:
                pts = np.asarray(ring.coords)
                a, b = pts[:-1], pts[1:]
                seg_len = np.hypot(*(b - a).T)
                n_s = np.maximum(1, np.ceil(seg_len / (h / 2.0)).astype(np.int64))
                seg_id = np.repeat(np.arange(len(a)), n_s + 1)
                first = np.repeat(np.concatenate([[0], np.cumsum(n_s + 1)[:-1]]), n_s + 1)
                frac = (np.arange(len(seg_id)) - first) / n_s[seg_id]
                sx = a[seg_id, 0] + (b[seg_id, 0] - a[seg_id, 0]) * frac
                sy = a[seg_id, 1] + (b[seg_id, 1] - a[seg_id, 1]) * frac
                ix = np.floor((sx - g.x0) / h).astype(np.int64)
                iy = np.floor((sy - g.y0) / h).astype(np.int64)
                ok = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
                boundary[iy[ok], ix[ok]] = True
        dil = boundary.copy()
        dil[1:, :] |= boundary[:-1, :]
        dil[:-1, :] |= boundary[1:, :]
        b2 = dil.copy()
        b2[:, 1:] |= dil[:, :-1]
        b2[:, :-1] |= dil[:, 1:]
        b2[0, :] = b2[-1, :] = True  # grid rim: always exact
        b2[:, 0] = b2[:, -1] = True
        self._boundary = b2.reshape(-1)
        self._bits = np.zeros((g.nx * g.ny, self.words), dtype=np.uint64)
        self._any = np.zeros(g.nx * g.ny, dtype=bool)
        self._known = np.zeros(g.nx * g.ny, dtype=bool)

    def _fill(self, cells: np.ndarray) -> None:
        """Answer the (non-boundary) ``cells`` not answered yet, from their centres (exact, shapely)."""
        mark = np.zeros(len(self._known), dtype=bool)
        mark[cells] = True
        need = np.flatnonzero(mark & ~self._known)  # sorted, unique
        if len(need) == 0:
            return
        g = self.frame
        cx = g.x0 + (need % g.nx + 0.5) * g.cell
        cy = g.y0 + (need // g.nx + 0.5) * g.cell
        bits = self._exact_bits(cx, cy)
        self._bits[need] = bits
        self._any[need] = np.any(bits != 0, axis=1)
        self._known[need] = True

    def _ready(self) -> bool:
        if self.frame is None or self.n == 0:
            return False
        if self._boundary is None:
            self._build()
        return True

    # ------------------------------------------------------------------ queries
    def bits(self, px: np.ndarray, py: np.ndarray, cells: np.ndarray | None = None) -> np.ndarray:
        """[N, W] uint64 bitmask: bit i set iff polygon i strictly contains the point.

        ``cells`` (from ``frame.cells``) may be passed to share the cell computation across layers.
        """
        px = np.asarray(px, dtype=np.float64).reshape(-1)
        py = np.asarray(py, dtype=np.float64).reshape(-1)
        if self.n == 0:
            return np.zeros((len(px), 1), dtype=np.uint64)
        if len(px) < GRID_MIN_POINTS or not self._ready():
            return self._exact_bits(px, py)
        if cells is None:
            cells = self.frame.cells(px, py)
        safe = np.maximum(cells, 0)
        slow = (cells < 0) | self._boundary[safe]
        self._fill(safe[~slow])
        out = self._bits[safe]
        idx = np.flatnonzero(slow)
        if len(idx):
            out[idx] = self._exact_bits(px[idx], py[idx])
        return out

    def any(self, px: np.ndarray, py: np.ndarray, cells: np.ndarray | None = None) -> np.ndarray:
        """[N] bool: some polygon strictly contains the point."""
        px = np.asarray(px, dtype=np.float64).reshape(-1)
        py = np.asarray(py, dtype=np.float64).reshape(-1)
        if self.n == 0:
            return np.zeros(len(px), dtype=bool)
        if len(px) < GRID_MIN_POINTS or not self._ready():
            return np.any(self._exact_bits(px, py) != 0, axis=1)
        if cells is None:
            cells = self.frame.cells(px, py)
        safe = np.maximum(cells, 0)
        slow = (cells < 0) | self._boundary[safe]
        self._fill(safe[~slow])
        out = self._any[safe]
        idx = np.flatnonzero(slow)
        if len(idx):
            out[idx] = np.any(self._exact_bits(px[idx], py[idx]) != 0, axis=1)
        return out
