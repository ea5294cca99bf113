"""The grid-accelerated point-in-polygon equals shapely's strict-interior test, point by point."""

import numpy as np
import shapely

from r2se.sim.map_layers import GridFrame, PolygonLayer


def test_grid_equals_shapely(rng):
    polys = []
    for _ in range(30):
        c = rng.uniform(-80, 80, 2)
        k = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        r = rng.uniform(2, 20, k)
        polys.append(np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1))
    polys.append(np.array([[0, 0], [30, 0], [30, 3.5], [0, 3.5]]))  # axis-aligned lane
    layer = PolygonLayer(polys, GridFrame.around(0.0, 0.0, radius=100.0, cell=0.25))
    pts = rng.uniform(-120, 120, (60_000, 2))
    # add points exactly on edges and vertices (boundary = outside)
    edge = np.array([[0, 1.0], [30, 2.0], [10, 0.0], [10, 3.5], [0, 0], [30, 3.5]])
    pts = np.concatenate([pts, np.repeat(edge, 5000, axis=0)])
    got = layer.bits(pts[:, 0], pts[:, 1])
    for i, p in enumerate(polys):
        want = shapely.contains_xy(shapely.Polygon(p), pts[:, 0], pts[:, 1])
        have = (got[:, i // 64] >> np.uint64(i % 64)) & np.uint64(1)
        assert np.array_equal(have.astype(bool), want), i
    np.testing.assert_array_equal(layer.any(pts[:, 0], pts[:, 1]), np.any(got != 0, axis=1))


def test_more_than_64_polygons_use_more_words(rng):
    polys = [np.array([[i, 0], [i + 0.9, 0], [i + 0.9, 1], [i, 1]], dtype=float) for i in range(70)]
    layer = PolygonLayer(polys, GridFrame.around(35.0, 0.0, radius=50.0))
    pts = np.stack([np.linspace(0.05, 69.95, 30_000), np.full(30_000, 0.5)], 1)
    bits = layer.bits(pts[:, 0], pts[:, 1])
    assert bits.shape[1] == 2
    idx = np.floor(pts[:, 0]).astype(int)
    inside = (pts[:, 0] - idx) < 0.9
    have = (bits[np.arange(len(pts)), idx // 64] >> (idx % 64).astype(np.uint64)) & np.uint64(1)
    np.testing.assert_array_equal(have.astype(bool), inside)


def test_small_queries_equal_shapely_including_edges(rng):
    # small point sets take the ray-casting path; points on edges and vertices must be outside
    polys = [np.array([[0, 0], [10, 0], [10, 3.5], [0, 3.5]], dtype=float),
             np.stack([5 + 4 * np.cos(np.linspace(0, 2 * np.pi, 40, endpoint=False)),
                       20 + 4 * np.sin(np.linspace(0, 2 * np.pi, 40, endpoint=False))], 1),
             np.array([[0, 0], [4, 8], [8, 0], [4, 4]], dtype=float)]  # concave
    layer = PolygonLayer(polys)
    pts = np.concatenate([rng.uniform(-2, 12, (3000, 2)) * [1, 2.2],
                          np.array([[0, 1.0], [10, 2.0], [5, 0.0], [5, 3.5], [0, 0], [10, 3.5], [4, 4], [2, 4]])])
    bits = layer.bits(pts[:, 0], pts[:, 1])
    for i, p in enumerate(polys):
        want = shapely.contains_xy(shapely.Polygon(p), pts[:, 0], pts[:, 1])
        have = ((bits[:, 0] >> np.uint64(i)) & np.uint64(1)).astype(bool)
        assert np.array_equal(have, want), i


def test_cells_answered_by_an_earlier_query_give_the_same_answers(rng):
    # the grid answers cells lazily: a second query mixing cells the first answered with new ones
    # must equal shapely (and a fresh layer) point for point
    polys = [np.array([[0, 0], [40, 0], [40, 3.5], [0, 3.5]], dtype=float),
             np.array([[-20, -20], [20, -20], [0, 25]], dtype=float)]
    layer = PolygonLayer(polys, GridFrame.around(0.0, 0.0, radius=50.0, cell=0.25))
    first = rng.uniform(-10, 10, (25_000, 2))
    layer.bits(first[:, 0], first[:, 1])
    assert 0 < layer._known.sum() < layer._known.size
    second = np.concatenate([first[:12_000], rng.uniform(-30, 45, (25_000, 2))])
    got = layer.bits(second[:, 0], second[:, 1])
    fresh = PolygonLayer(polys, GridFrame.around(0.0, 0.0, radius=50.0, cell=0.25)).bits(second[:, 0], second[:, 1])
    np.testing.assert_array_equal(got, fresh)
    for i, p in enumerate(polys):
        want = shapely.contains_xy(shapely.Polygon(p), second[:, 0], second[:, 1])
        np.testing.assert_array_equal(((got[:, 0] >> np.uint64(i)) & np.uint64(1)).astype(bool), want)
    np.testing.assert_array_equal(layer.any(second[:, 0], second[:, 1]), np.any(got != 0, axis=1))
