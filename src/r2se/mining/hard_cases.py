"""Hard-case allocation (R2SE Eq. 6-8) and the RL set (Algorithm 1, step 3), as pure numpy functions.

    F_X = (1 - PDMS) + beta_per F_per + beta_ent F_ent

* PDMS: the generalist's chosen plan scored by non-reactive log replay (NAVSIM PDM score);
* F_per = L_per / max over the data of L_per (the perception loss, normalised to [0, 1]);
* F_ent = H(pi) / log M, the normalised Shannon entropy of the planning distribution, in [0, 1].
  Sign convention: the paper writes F_ent = sum pi log pi (the negative entropy), which added with
  beta_ent > 0 would make an uncertain plan look *easier*. The text motivates the term by failures
  "where ADS exhibits increasing planning uncertainty", so here more entropy = harder.

D_hard is the top ``eps`` percent of F_X (the hardest cases), optionally among the *fixable* scenes
only: those where some vocabulary candidate scores at least ``min_ceiling`` (best-of-M PDMS). The RL set holds each hard case's
clip (the windows of the same episode within +- ``clip_halfwidth`` windows) plus ``L`` normal clips
retrieved from the same log (episode) by default, or from anywhere in the training split.
"""

from __future__ import annotations

import numpy as np


def normalized_entropy(log_probs: np.ndarray) -> np.ndarray:
    """H(pi) / log M for log-probabilities [N, M] -> [N] in [0, 1]."""
    p = np.exp(log_probs)
    h = -(p * np.where(p > 0, log_probs, 0.0)).sum(axis=1)
    return h / np.log(log_probs.shape[1])


def case_difficulty(pdms: np.ndarray, perception_loss: np.ndarray, entropy: np.ndarray, beta_per: float = 0.1,
                    beta_ent: float = 0.01) -> dict[str, np.ndarray]:
    """Every component of F_X per scene: {'F', 'F_plan', 'F_per', 'F_ent'} (arrays [N])."""
    pdms = np.asarray(pdms, dtype=np.float64)
    per = np.asarray(perception_loss, dtype=np.float64)
    f_per = per / per.max() if per.max() > 0 else np.zeros_like(per)
    f_ent = np.asarray(entropy, dtype=np.float64)
    f = (1.0 - pdms) + beta_per * f_per + beta_ent * f_ent
    return {"F": f, "F_plan": pdms, "F_per": f_per, "F_ent": f_ent}


def select_hard(f: np.ndarray, eps_percent: float = 1.0, eligible: np.ndarray | None = None) -> np.ndarray:
    """Indices of the hardest ``eps_percent`` % of all N scenes (at least one), hardest first; ties by index.

    ``eligible`` [N] bool restricts the choice (e.g. to fixable scenes: some candidate scores well);
    the count stays eps % of N, or fewer when fewer scenes are eligible."""
    n = len(f)
    k = max(1, int(np.ceil(n * eps_percent / 100.0)))
    order = np.lexsort((np.arange(n), -np.asarray(f)))  # by F descending, then index
    if eligible is not None:
        order = order[np.asarray(eligible, dtype=bool)[order]]
    return order[:k]


def ceiling(candidate_pdms: np.ndarray) -> np.ndarray:
    """Best-of-M PDMS per scene, candidate_pdms [N, M] -> [N]: what choosing among the candidates can reach."""
    return np.asarray(candidate_pdms).max(axis=1)


def rl_set(hard: np.ndarray, episode: np.ndarray, frame: np.ndarray, family: np.ndarray, clip_halfwidth: int = 2,
           n_normal: int = 2, retrieval: str = "same_log", seed: int = 0) -> dict[str, np.ndarray]:
    """The RL tuning set: {'index': unique scene indices (sorted), 'role': 'hard' | 'clip' | 'normal'}."""
    rng = np.random.default_rng(seed)
    n = len(episode)
    log_id = np.array([f"{fa}:{e}" for fa, e in zip(family, episode)])
    hard_set = set(int(i) for i in hard)
    role: dict[int, str] = {}

    def clip_of(i: int) -> np.ndarray:
        same = np.flatnonzero(log_id == log_id[i])
        order = same[np.argsort(frame[same], kind="stable")]
        pos = int(np.flatnonzero(order == i)[0])
        return order[max(0, pos - clip_halfwidth): pos + clip_halfwidth + 1]

    for i in sorted(hard_set):
        role[i] = "hard"
    for i in hard:
        for j in clip_of(int(i)):
            role.setdefault(int(j), "clip")
        pool = np.flatnonzero(log_id == log_id[i]) if retrieval == "same_log" else np.arange(n)
        pool = np.array([j for j in pool if int(j) not in role and int(j) not in hard_set])
        if len(pool) == 0:
            continue
        for c in rng.choice(pool, size=min(n_normal, len(pool)), replace=False):
            for j in clip_of(int(c)):
                role.setdefault(int(j), "normal")
    idx = np.array(sorted(role), dtype=np.int64)
    return {"index": idx, "role": np.array([role[int(i)] for i in idx])}
