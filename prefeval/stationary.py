"""Exact figures of stationary policies without a horizon, by sparse linear solves (scipy).

Forward propagation and value iteration converge like γ^t: at γ = 0.99999 that is millions of
steps, and a chain that leaks slowly towards the goal makes a probability of completing the
task converge as slowly at any γ. A stationary policy's figures are instead the solution of one
sparse linear system each:

- its discounted value: (I − γ P_π) v = r_π, non-singular for γ < 1;
- its probability of ever arriving in a goal state: p = g_π + Q_π p on the states from which
  π can reach a goal (p = 0 on the others), where g_π(s) is the one-step probability of arriving
  in a goal and Q_π the transitions among live states. On that set the system is non-singular:
  from each of its states π leaves it (reaches a terminal state) with positive probability.

The optimal probabilities of completing (over stationary policies, among ``allowed`` actions)
come from policy iteration on top of those exact evaluations: for the highest, any fixed point of
the max backup is at least the least one, which is the optimum, so policy iteration that stops
when no action is better by more than rounding is exact; for the lowest, the states from which
some policy avoids the goal forever are found on the graph first (they have probability 0), and
on the rest the min backup has a single fixed point (no loop there can avoid the goal).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from prefeval.mdp import TabularMDP
from prefeval.verdict import PROBABILITY_TOLERANCE as PROBABILITY_TOLERANCE  # defined once, where verdicts read it

ROUNDING = 1e-12
"""Policy iteration changes an action only where it is better by more than this (rounding of
an exact solve), so it never cycles between equal actions."""
MAX_POLICY_ITERATIONS = 10_000


def policy_weights(*, mdp: TabularMDP, actions: np.ndarray) -> np.ndarray:
    """[S, U] P_π(s, successors[s, u]) of a deterministic stationary policy ``actions`` [S]."""
    return np.asarray(mdp.probabilities[np.arange(mdp.n_states), np.asarray(actions, dtype=np.int64)])


def transition_matrix(*, mdp: TabularMDP, weights: np.ndarray) -> sp.csr_matrix:
    """[S, S] sparse P_π from per-slot weights [S, U] (terminal rows are zero: absorbing, gone)."""
    n_states, n_slots = mdp.successors.shape
    matrix = sp.csr_matrix(
        (np.asarray(weights, dtype=np.float64).ravel(), mdp.successors.ravel(),
         np.arange(0, n_states * n_slots + 1, n_slots)),
        shape=(n_states, n_states),
    )
    matrix.sum_duplicates()
    matrix.eliminate_zeros()
    return matrix


def discounted_values(*, mdp: TabularMDP, weights: np.ndarray, reward: np.ndarray, discount: float) -> np.ndarray:
    """V_π [S] or [S, K]: (I − γ P_π) V = r_π for the reward ``reward`` [S] or [S, K] (γ < 1)."""
    if not 0.0 <= discount < 1.0:
        raise ValueError(f"a discounted value needs a discount in [0, 1), got {discount}")
    matrix = sp.identity(mdp.n_states, format="csc") - discount * transition_matrix(mdp=mdp, weights=weights).tocsc()
    values: np.ndarray = splu(matrix.tocsc()).solve(np.asarray(reward, dtype=np.float64))
    return values


def reach_probabilities(*, mdp: TabularMDP, weights: np.ndarray) -> np.ndarray:
    """[S] exact probability that the stationary policy of ``weights`` [S, U] ever arrives in a goal
    state from each state (0 in terminal states: nothing follows them)."""
    matrix = transition_matrix(mdp=mdp, weights=weights)
    goal = mdp.goal.astype(np.float64)
    to_goal = np.asarray(matrix @ goal)  # g_π
    live = ~mdp.terminal
    among_live = (matrix @ sp.diags(live.astype(np.float64))).tocsr()  # Q_π: moves between live states
    among_live.eliminate_zeros()
    can = _ancestors(among_live, (to_goal > 0) & live) & live
    out = np.zeros(mdp.n_states)
    index = np.flatnonzero(can)
    if len(index):
        q = among_live[index][:, index]
        system = (sp.identity(len(index), format="csc") - q.tocsc()).tocsc()
        out[index] = np.clip(splu(system).solve(to_goal[index]), 0.0, 1.0)
    return out


def _ancestors(adjacency: sp.csr_matrix, seeds: np.ndarray) -> np.ndarray:
    """[S] bool: ``seeds`` and every state with a path to one along ``adjacency`` (s → s')."""
    n = adjacency.shape[0]
    if not seeds.any():
        return np.zeros(n, dtype=bool)
    # One breadth-first search backwards from a virtual node that points at every seed.
    reverse = sp.vstack([adjacency.T.tocsr(), sp.csr_matrix(seeds[None, :].astype(np.float64))])
    reverse = sp.hstack([reverse, sp.csr_matrix((n + 1, 1))]).tocsr()
    order = csgraph.breadth_first_order(reverse, n, directed=True, return_predecessors=False)
    out = np.zeros(n + 1, dtype=bool)
    out[order] = True
    return out[:n]


def completion_q(*, mdp: TabularMDP, values: np.ndarray) -> np.ndarray:
    """[S, A] the probability of completing by taking a, then following the policy whose
    probabilities of completing are ``values`` [S]."""
    q: np.ndarray = _successor_q(mdp, mdp.goal.astype(np.float64)) + _successor_q(mdp, values * ~mdp.terminal)
    return q


def _successor_q(mdp: TabularMDP, values: np.ndarray) -> np.ndarray:
    """[S, A] E_{s' ~ T(s, a)}[values(s')] (zero for terminal states, which have no outgoing mass)."""
    return np.asarray((mdp.probabilities * values[mdp.successors][:, None, :]).sum(axis=2))


def optimal_reach(
    *, mdp: TabularMDP, allowed: np.ndarray | None = None, maximize: bool = True, actions: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(values [S], actions [S]): the highest (or lowest) probability of ever completing the task
    over stationary policies restricted to ``allowed`` [S, A] (None: every action), exactly (see
    the module docstring); ``actions`` [S] warm-starts policy iteration."""
    n_states, n_actions = mdp.n_states, mdp.n_actions
    allowed = np.ones((n_states, n_actions), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
    live = ~mdp.terminal
    sign = 1.0 if maximize else -1.0
    fixed = np.zeros(n_states, dtype=bool)
    policy = np.argmax(allowed, axis=1) if actions is None else np.asarray(actions, dtype=np.int64).copy()
    if not maximize:
        # Probability 0 where some policy avoids the goal forever: the complement of the states
        # from which every allowed action reaches the goal or such a state with positive probability.
        positive = mdp.probabilities > 0  # [S, A, U]
        sure = np.zeros(n_states, dtype=bool)
        while True:
            towards = np.any(positive & (mdp.goal | sure)[mdp.successors][:, None, :], axis=2)  # [S, A]
            grown = live & np.all(towards | ~allowed, axis=1)
            if np.array_equal(grown, sure):
                break
            sure = grown
        avoid = allowed & ~towards
        fixed = live & ~sure
        policy[fixed] = np.argmax(avoid[fixed], axis=1)
    for _ in range(MAX_POLICY_ITERATIONS):
        values = reach_probabilities(mdp=mdp, weights=policy_weights(mdp=mdp, actions=policy))
        q = np.where(allowed, sign * completion_q(mdp=mdp, values=values), -np.inf)
        current = q[np.arange(n_states), policy]
        better = live & ~fixed & (q.max(axis=1) > current + ROUNDING)
        if not better.any():
            return values, policy
        policy[better] = np.argmax(q[better], axis=1)
    raise RuntimeError("policy iteration for the probability of completing the task did not converge")


def policy_iteration(
    *,
    mdp: TabularMDP,
    reward: np.ndarray,
    discount: float,
    actions: np.ndarray,
    allowed: np.ndarray | None = None,
    maximize: bool = True,
    tolerance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(values [S], actions [S]): the optimal discounted values under ``reward`` [S, A] over
    stationary policies restricted to ``allowed`` [S, A], by policy iteration from ``actions`` [S]
    with exact (sparse LU) evaluations; an action is changed only where another is better by more
    than ``tolerance`` (and rounding), so equal actions never cycle."""
    sign = 1.0 if maximize else -1.0
    n_states = mdp.n_states
    rows = np.arange(n_states)
    policy = np.asarray(actions, dtype=np.int64).copy()
    live = ~mdp.terminal
    threshold = max(tolerance, ROUNDING * max(1.0, float(np.abs(reward).max()) / (1.0 - discount)))
    for _ in range(MAX_POLICY_ITERATIONS):
        values = discounted_values(
            mdp=mdp, weights=policy_weights(mdp=mdp, actions=policy), reward=reward[rows, policy], discount=discount
        )
        q = reward + discount * _successor_q(mdp, values)
        if allowed is not None:
            q = np.where(allowed, q, -sign * np.inf)
        signed = sign * q
        better = live & (signed.max(axis=1) > signed[rows, policy] + threshold)
        if not better.any():
            return values, policy
        policy[better] = np.argmax(signed[better], axis=1)
    raise RuntimeError("policy iteration did not converge")
