import numpy as np
import pytest
import torch

from r2se.planner.base import Observation


def make_obs(b: int = 3, seed: int = 0, privileged: bool = True) -> Observation:
    g = torch.Generator().manual_seed(seed)
    bev = (torch.rand(b, 6, 64, 64, generator=g) > 0.8).float()
    ego = torch.zeros(b, 6)
    ego[:, 0] = torch.linspace(3.0, 15.0, b)
    ego[:, 4] = 1.0
    priv = {}
    if privileged:
        plan = torch.zeros(b, 8, 3)
        plan[..., 0] = torch.arange(1, 9) * 0.5 * ego[:, :1]
        priv = {"expert": plan, "reference": plan.clone()}
    return Observation(bev, ego, priv)


def make_vocab(m: int = 16, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    v = rng.uniform(0, 15, m)[:, None]
    lat = rng.uniform(-0.5, 0.5, m)[:, None]
    return np.stack([v * t, lat * t ** 2, lat * t * 0.2], axis=-1)


@pytest.fixture
def obs():
    return make_obs()


@pytest.fixture
def vocab():
    return make_vocab()


@pytest.fixture(scope="module")
def smoke_train(smoke_data):
    """(vocabulary of M = 32, train features, train score cache) of the smoke preset."""
    from r2se import pipeline

    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    scores = pipeline.score_cache(smoke_data, voc, "train", fs.tokens, progress=False)
    return voc, fs, scores
