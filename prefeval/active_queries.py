"""Active queries: the pairs worth showing a participant next (Christiano et al. 2017).

Candidates are rollouts of π* (every tie of R at random), π̃, π̂, each ensemble member's
optimal policy and the uniformly random policy (``simulation.candidate_pool``). Every pair of
distinct candidates the participant has not answered yet, and once there is an ensemble every
such pair with at least one rollout of π̂ or of a member's optimal policy (the trajectories
an agent would follow: where R̂ is wrong, such a policy exploits it, and only an answer on its
own trajectory corrects that, as in Christiano et al.'s queries from the current policy), is
scored by the ensemble's disagreement on it, the variance across members of

    P̂_k[a ≻ b] = (1 − ε) σ(Σ R̂_k(a) − Σ R̂_k(b)) + ε / 2,

and ranked by it, highest first. With ``query_ties_first`` the pairs whose two trajectories
have the same return under R come first: a participant's preference only shows where R ties
(thesis 3.1), so those are the questions that tell preferences apart. Without an evaluation
yet (no members: a cold start) every disagreement is 0 and the order is a seeded shuffle.
The same inputs and seed give the same suggestions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefeval.demonstrations import Comparison, Trajectory, true_return
from prefeval.mdp import TabularMDP
from prefeval.planning import TIE_TOLERANCE
from prefeval.rewards import inputs_of, step_entries
from prefeval.simulation import candidate_pool, trajectory_json
from prefeval.solution import EnvironmentSolution


@dataclass(frozen=True)
class Suggestion:
    """One pair to show, and why."""

    a: dict[str, Any]
    """Trajectory ``a`` in the submitted JSON form."""
    b: dict[str, Any]
    disagreement: float
    """Variance across the ensemble members of P̂[a ≻ b] (0 without members)."""
    tie: bool
    """The two trajectories have the same return under R (a tie of R)."""
    sources: tuple[str, str]
    """The policies the two trajectories are rollouts of (optimal, least_ideal, learned, member-k, random)."""
    true_returns: tuple[float, float]

    def to_json(self) -> dict[str, Any]:
        return {
            "a": self.a, "b": self.b, "disagreement": self.disagreement, "tie": self.tie,
            "sources": list(self.sources), "true_returns": list(self.true_returns),
        }


def _key(trajectory: Trajectory) -> bytes:
    return trajectory.states.tobytes() + b"|" + trajectory.actions.tobytes()


def suggest_pairs(
    *,
    mdp: TabularMDP,
    solution: EnvironmentSolution,
    member_rewards: np.ndarray | None = None,
    comparisons: Sequence[Comparison] = (),
    n: int = 5,
    query_ties_first: bool = False,
    seed: int = 0,
    random_answer_rate: float = 0.1,
    max_steps: int | None = None,
) -> list[Suggestion]:
    """The ``n`` pairs to ask next, best first.

    ``member_rewards`` [K, ...] ([K, S], [K, S, A] or [K, S, A, U] by the study's reward inputs)
    are the ensemble's scaled members from the participant's last
    evaluation (``Evaluation.member_rewards``), None before any; ``comparisons`` are the
    participant's answers so far, whose pairs (either order) are not suggested again.
    """
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    rng = np.random.default_rng(seed)
    rewards = None
    if member_rewards is not None:
        members = np.asarray(member_rewards, dtype=np.float64)
        rewards = {"learned": members.mean(axis=0), **{f"member-{k + 1}": m for k, m in enumerate(members)}}
    pool = candidate_pool(mdp=mdp, solution=solution, rng=rng, rewards=rewards, max_steps=max_steps)
    if len(pool) < 2:
        return []
    first, second = np.triu_indices(len(pool), k=1)
    asked = {frozenset((_key(c.a), _key(c.b))) for c in comparisons}
    keys = [_key(c.trajectory) for c in pool]
    if asked:
        fresh = np.array([frozenset((keys[i], keys[j])) not in asked for i, j in zip(first, second)], dtype=bool)
        first, second = first[fresh], second[fresh]
    if member_rewards is not None:
        on_policy = np.array([c.source == "learned" or c.source.startswith("member-") for c in pool])
        mine = on_policy[first] | on_policy[second]
        if mine.sum() >= n:  # else every fresh pair, so that n can still be met
            first, second = first[mine], second[mine]
    if len(first) == 0:
        return []

    true = np.array([true_return(mdp, c.trajectory) for c in pool])
    tie = np.abs(true[first] - true[second]) <= TIE_TOLERANCE * max(1.0, abs(solution.optimal_return))
    if member_rewards is None:
        disagreement = np.zeros(len(first))
    else:
        # Σ_t γ^t r_k(step t) for every candidate and member: discounted counts of the reward's
        # entries each step is paid by [C, R] @ the members flattened to [R, K].
        kind = inputs_of(mdp, members[0], batched=False)
        flat = members.reshape(len(members), -1)
        weights = np.zeros((len(pool), flat.shape[1]))
        for i, c in enumerate(pool):
            trajectory = c.trajectory
            entries = step_entries(mdp=mdp, states=trajectory.states, actions=trajectory.actions, reward_inputs=kind)
            np.add.at(weights[i], entries, mdp.discount ** np.arange(len(c.trajectory)))
        returns = weights @ flat.T  # [C, K]
        difference = returns[first] - returns[second]  # [pairs, K]
        probability = (1.0 - random_answer_rate) / (1.0 + np.exp(-difference)) + random_answer_rate / 2.0
        disagreement = probability.var(axis=1)
    shuffle = rng.permutation(len(first))  # a seeded order among equal scores (every one, at a cold start)
    # np.lexsort sorts by the last key first: ties of R (if asked for), then disagreement, then the shuffle.
    sort_keys = [shuffle, -disagreement] + ([~tie] if query_ties_first else [])
    order = np.lexsort(sort_keys)[:n]
    return [
        Suggestion(
            a=trajectory_json(mdp=mdp, trajectory=pool[first[i]].trajectory),
            b=trajectory_json(mdp=mdp, trajectory=pool[second[i]].trajectory),
            disagreement=float(disagreement[i]),
            tie=bool(tie[i]),
            sources=(pool[first[i]].source, pool[second[i]].source),
            true_returns=(float(true[first[i]]), float(true[second[i]])),
        )
        for i in order
    ]
