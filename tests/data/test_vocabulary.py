"""Trajectory vocabulary: k-means++ recovers known clusters, is deterministic, and round-trips."""

import numpy as np
import pytest

from r2se.data.vocabulary import Vocabulary, build_vocabulary, expert_plans, kmeans
from tests.scenes import road_scene


def test_kmeans_recovers_separated_clusters(rng):
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = np.concatenate([c + rng.normal(0, 0.1, (200, 2)) for c in centres])
    got = kmeans(x, 3, seed=1)
    # each true centre has a fitted centre within 0.05
    d = np.linalg.norm(got[:, None] - centres[None], axis=-1)
    assert np.all(d.min(axis=0) < 0.05)
    np.testing.assert_array_equal(kmeans(x, 3, seed=1), got)  # deterministic
    with pytest.raises(ValueError, match="at least k samples"):
        kmeans(x[:2], 3)


def test_kmeans_by_hand():
    # four points, two obvious pairs: centres are the pair means
    x = np.array([[0.0, 0.0], [0.0, 2.0], [10.0, 0.0], [10.0, 2.0]])
    got = kmeans(x, 2, seed=0)
    assert sorted(map(tuple, np.round(got, 9))) == [(0.0, 1.0), (10.0, 1.0)]


def test_expert_plans_and_vocabulary(tmp_path):
    scenes = [road_scene(v0=v, token=f"s{v}") for v in (4.0, 8.0, 12.0)]
    plans = expert_plans(scenes, starts_s=(0.0, 0.5, 1.0))
    assert plans.shape == (9, 8, 3)
    # straight road at constant speed v: x = v t, y = heading = 0
    np.testing.assert_allclose(plans[0, :, 0], 4.0 * np.arange(1, 9) * 0.5, atol=1e-9)
    voc = build_vocabulary(scenes, m=3, seed=0)
    assert voc.poses.shape == (3, 8, 3)
    np.testing.assert_allclose(sorted(voc.poses[:, -1, 0]), [16.0, 32.0, 48.0], atol=1e-6)
    voc.save(tmp_path / "v.npz")
    back = Vocabulary.load(tmp_path / "v.npz")
    np.testing.assert_array_equal(back.poses, voc.poses)
    assert back.data_fingerprint == voc.data_fingerprint
