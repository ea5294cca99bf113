"""Pure parts of the refinement baselines, by hand."""

import numpy as np

from r2se.refine.baselines import dynamic_clusters, nearest


def test_nearest_centroid_by_hand():
    cent = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    z = np.array([[1.0, 1.0], [9.0, -1.0], [2.0, 7.0], [5.1, 0.0]])
    np.testing.assert_array_equal(nearest(z, cent), [0, 1, 2, 1])


def test_dynamic_clusters_separate_two_groups_and_add_the_normal_centroid():
    rng = np.random.default_rng(0)
    emb = np.concatenate([rng.normal(0, 0.1, (20, 3)), rng.normal(5, 0.1, (20, 3)), rng.normal(-5, 0.1, (60, 3))])
    hard = np.arange(40)  # two tight groups of hard cases; the rest normal
    cent, scale = dynamic_clusters(emb, hard, n_clusters=2, seed=0)
    assert cent.shape == (3, 3)
    groups = nearest(emb[:40] / scale, cent[:2])
    assert len(set(groups[:20])) == 1 and len(set(groups[20:])) == 1 and groups[0] != groups[20]
    np.testing.assert_allclose(cent[2], (emb[40:] / scale).mean(0))
    assert set(nearest(emb[40:] / scale, cent)) == {2}  # the normal scenes go to the generalist
