"""Hard-case allocation against hand-computed values."""

import math

import numpy as np

from r2se.mining.hard_cases import case_difficulty, ceiling, normalized_entropy, rl_set, select_hard


def test_difficulty_hand_values():
    d = case_difficulty(pdms=np.array([1.0, 0.5, 0.0]), perception_loss=np.array([1.0, 4.0, 2.0]),
                        entropy=np.array([0.0, 1.0, 0.5]), beta_per=0.1, beta_ent=0.01)
    # F = (1 - PDMS) + 0.1 * L / max L + 0.01 * H_norm
    assert np.allclose(d["F"], [0.0 + 0.025, 0.5 + 0.1 + 0.01, 1.0 + 0.05 + 0.005])
    assert np.allclose(d["F_per"], [0.25, 1.0, 0.5])


def test_normalized_entropy():
    assert np.allclose(normalized_entropy(np.log(np.full((1, 4), 0.25))), [1.0])
    lp = np.log(np.array([[1.0, 1e-300, 1e-300, 1e-300]]))
    assert normalized_entropy(lp)[0] < 1e-6
    p = np.array([[0.5, 0.5, 0.0, 0.0]])
    with np.errstate(divide="ignore"):
        assert np.allclose(normalized_entropy(np.log(p)), [math.log(2) / math.log(4)])


def test_select_hard_top_percent():
    f = np.array([0.1, 0.9, 0.5, 0.9, 0.2] * 20)  # 100 scenes
    hard = select_hard(f, eps_percent=3)
    assert len(hard) == 3 and all(f[hard] == 0.9) and list(hard) == sorted(hard)  # ties by index
    assert len(select_hard(f[:10], 1)) == 1  # at least one


def test_rl_set_clips_and_retrieval():
    episode = np.repeat([0, 1], 10)
    frame = np.tile(np.arange(10) * 5, 2)
    family = np.array(["highway"] * 20)
    rs = rl_set(np.array([4]), episode, frame, family, clip_halfwidth=1, n_normal=1, seed=0)
    roles = dict(zip(rs["index"].tolist(), rs["role"].tolist()))
    assert roles[4] == "hard" and roles[3] == "clip" and roles[5] == "clip"
    normal = [i for i, r in roles.items() if r == "normal"]
    assert normal and all(episode[i] == 0 for i in normal)  # same log by default
    assert all(i < 10 for i in roles)


def test_select_hard_among_eligible_and_ceiling():
    f = np.array([1.05, 1.04, 0.6, 0.3, 0.1] * 4)  # 20 scenes
    cand = np.zeros((20, 3))
    cand[:, 2] = np.tile([0.2, 0.9, 0.95, 1.0, 1.0], 4)  # scene 0 of every 5 has no good candidate
    ceil = ceiling(cand)
    assert np.allclose(ceil[:5], [0.2, 0.9, 0.95, 1.0, 1.0])
    hard = select_hard(f, eps_percent=20, eligible=ceil >= 0.8)  # 20 % of 20 = 4 scenes
    assert list(hard) == [1, 6, 11, 16]  # the unfixable F = 1.05 scenes are skipped
    assert len(select_hard(f, 100, eligible=ceil >= 0.99)) == 8  # fewer when fewer are eligible
