"""Online scoring (r2se.eval.online): a planner's own plans get the scores the score cache gives the same
plans, pooled or scene by scene, and bad tokens are named."""

import numpy as np
import pytest

from r2se import pipeline
from r2se.eval.online import OnlineScorer, score_candidates


@pytest.fixture(scope="module")
def smoke_cache(smoke_data):
    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "val", 0, progress=False)
    scores = pipeline.score_cache(smoke_data, voc, "val", fs.tokens, progress=False)
    return voc.poses, [str(t) for t in fs.tokens], scores


def test_online_scores_equal_the_score_cache(smoke_data, smoke_cache):
    voc, tokens, scores = smoke_cache
    pick = [0, 3, 7]
    subsets = {tokens[i]: voc[[i, 5, 20 + i]] for i in pick}  # a different set of 3 plans per scene
    pooled = score_candidates(smoke_data, "val", subsets, workers=2)
    scorer = OnlineScorer.for_tokens(smoke_data, "val", subsets)
    for i in pick:
        want = scores[i][[i, 5, 20 + i]]
        assert pooled[tokens[i]].shape == (3, 7)
        np.testing.assert_array_equal(pooled[tokens[i]], want)
        np.testing.assert_array_equal(scorer.score(tokens[i], subsets[tokens[i]]), want)
    both = scorer.score_batch([tokens[0], tokens[3]], np.stack([subsets[tokens[0]], subsets[tokens[3]]]))
    np.testing.assert_array_equal(both[1], scores[3][[3, 5, 23]])
    assert scorer.plans_scored == 3 * 3 + 6


def test_missing_tokens_are_named(smoke_data, smoke_cache):
    voc, tokens, _ = smoke_cache
    with pytest.raises(ValueError, match="no scene 'nope'"):
        score_candidates(smoke_data, "val", {tokens[0]: voc[:2], "nope": voc[:2]}, workers=1)
    with pytest.raises(ValueError, match="no scene 'nope'"):
        OnlineScorer.for_tokens(smoke_data, "train", ["nope"])


def test_a_pool_of_workers_scores_the_same(smoke_data, smoke_cache):
    voc, tokens, scores = smoke_cache
    rows = [tokens[i] for i in (0, 1, 2, 1, 4)]
    plans = np.stack([voc[:4]] * len(rows))
    one = OnlineScorer.for_tokens(smoke_data, "val", set(rows))
    with OnlineScorer.for_tokens(smoke_data, "val", set(rows), workers=2) as pool:
        got = pool.score_batch(rows, plans)
        assert pool.plans_scored == len(rows) * 4
    np.testing.assert_array_equal(got, one.score_batch(rows, plans))
    np.testing.assert_array_equal(got[2], scores[2][:4])


def test_score_choices_reads_like_the_score_cache(smoke_data, smoke_cache):
    voc, tokens, scores = smoke_cache
    from r2se.eval.online import score_choices

    rng = np.random.default_rng(0)
    choice = rng.integers(0, len(voc), size=(len(tokens), 3))
    choice[:, 2] = choice[:, 0]  # a repeated entry is scored once and read twice
    got = score_choices(smoke_data, "val", tokens, voc, choice, workers=2)
    assert got.shape == (len(tokens), 3, 7)
    np.testing.assert_array_equal(got, np.take_along_axis(scores, choice[..., None], 1))
    with pytest.raises(ValueError, match=r"choice must be \[N, A\]"):
        score_choices(smoke_data, "val", tokens, voc, choice[:2])
    with pytest.raises(ValueError, match="tokens repeat"):
        score_choices(smoke_data, "val", [tokens[0], tokens[0]], voc, choice[:2])
