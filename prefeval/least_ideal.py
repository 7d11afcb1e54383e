"""The least ideal policy π̃ of an infinite-horizon world with goal states (docs/design.md, evaluation rules).

The rule: π̃ is, among the stationary deterministic policies that reach a goal state with the
highest achievable probability p*, the one with the lowest expected discounted return. A loop
that never reaches the goal does not complete the task, however cheap it is.

Finite horizons do not need this module: there π̃ is time-indexed, and min value iteration over
the actions that keep p* (backward induction) is exact, because every time-indexed policy that
uses only those actions completes with p* (the horizon ends every loop). Without a horizon that
is no longer true: a loop can keep p* as a *value* at every step while never reaching the goal.

Minimising the discounted return over the stationary policies that complete the task is NP-hard
in general: in a deterministic world with a cost of 1 per step and γ close to 1 it asks for the
longest simple path to the goal (the min-weight simple path problem). So π̃ is found in two steps.

1. Min value iteration restricted to the actions that keep p* (``allowed``). Its value is the
   minimum over *all* stationary policies that use those actions, a superset of the completing
   ones; so if its greedy policy happens to complete the task with p*, it is the minimum over
   the completing policies too, and it is the answer (the common case: nothing tempts the min
   into a loop).
2. Otherwise an exact branch and bound over stationary deterministic policies. A node fixes the
   actions of the states that its partial policy reaches from the start, in order of discovery;
   a leaf is a node that reaches no unassigned state, that is one whole policy (the actions of
   the states it never reaches do not change its return or its completion). The lower bound of
   a node is min value iteration with its assigned states held to their action and every other
   state free among ``allowed``. It is admissible: every completion of the node is one policy
   of that restricted MDP, so its return is at least the restricted minimum. Only ``allowed``
   actions are ever branched on, and that loses nothing: a policy that completes with p* from
   the start keeps p* in every state it reaches, so there it only takes actions that keep p*.
   A leaf is kept only if it completes with p*.

Whether a policy π that takes only actions keeping p* completes with p* is decided exactly, on
the graph of its transitions, not by iterating probabilities (which converge arbitrarily slowly
in a chain that leaks slowly). h = p* − p_π is harmonic on the states π reaches and 0 on terminal
states, so h(start) is the mass that ends in closed sets of live states (which π never leaves)
weighted by p* there. Hence p_π(start) = p*(start) exactly when every live state that π reaches
and from which some policy can reach a goal (p* > 0) can still reach a terminal state under π.

The search is over decisions (one state at a time); each bound is a min value iteration
vectorised over all states, started from its parent's values. Those are at most the parent's
minimum, which is at most the child's (fewer policies), and min backups are monotone: so every
iterate is already a lower bound, a bound can stop as soon as it passes the incumbent, and an
inner node's bound need not be resolved finely. A leaf's is resolved as finely as value
iteration: it is that policy's return. A node cap stops worlds where the search blows up, with
advice instead of an answer that would be wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from prefeval.errors import EvaluationError
from prefeval.mdp import TabularMDP
from prefeval.planning import TIE_TOLERANCE, PlanningResult, distinct_actions, value_iteration
from prefeval.threads import threads_for

DEFAULT_MAX_NODES = 100_000
"""Nodes bounded before the search gives up (each bound is a warm-started min value iteration;
a few milliseconds on a small world, so the default gives up within minutes)."""
BOUND_RESOLUTION = 1e-6
"""Inner nodes stop raising their bound once it can rise by less than this (times the largest
possible |value|): any iterate is a valid lower bound, and a finer one prunes hardly more."""


@dataclass(frozen=True, eq=False)
class _Node:
    """A partial stationary policy: the first ``len(actions)`` of ``states`` have an action."""

    states: tuple[int, ...]
    """Live states the partial policy reaches from the start, in order of discovery."""
    actions: tuple[int, ...]
    """The action of each assigned state, in the same order."""
    values: np.ndarray
    """[S] restricted min values, each at most the true restricted minimum (a lower bound)."""
    bound: float
    """``values`` from the start: no completion of this node returns less."""


@dataclass(frozen=True)
class _MinBackups:
    """Min Bellman backups over the sparse successor lists, in numpy: the bounds are many small
    value iterations, where numpy's per-call overhead is a fraction of torch's."""

    successors: np.ndarray
    """[S, U]."""
    probabilities: np.ndarray
    """[S, A, U] (zero rows for terminal states, whose value stays 0)."""
    reward: np.ndarray
    """[S, A] expected reward."""
    start: np.ndarray
    """[S]."""
    discount: float

    def q(self, values: np.ndarray, blocked: np.ndarray) -> np.ndarray:
        """[S, A] r + γ E[values(s')], +inf where ``blocked``."""
        expected_next = (self.probabilities * values[self.successors][:, None, :]).sum(axis=2)
        q: np.ndarray = self.reward + self.discount * expected_next
        np.putmask(q, blocked, np.inf)
        return q

    def raise_bound(
        self,
        *,
        allowed: np.ndarray,
        values: np.ndarray,
        stop_at: float,
        resolution: float,
        max_iterations: int = 100_000,
    ) -> tuple[np.ndarray, float, bool]:
        """Backups restricted to ``allowed`` [S, A] from ``values`` at most their fixed point.

        Then every iterate is at most the fixed point too (the backup is monotone), so each is a
        lower bound and the search may stop early: once the start value reaches ``stop_at``
        (the node is pruned: False) or once what is left to rise is below ``resolution`` (True).
        """
        blocked = ~allowed
        gamma = self.discount
        value = float(self.start @ values)
        for _ in range(max_iterations):
            raised = np.maximum(self.q(values, blocked).min(axis=1), values)  # rounding never lowers it
            rise = float((raised - values).max())
            values = raised
            value = float(self.start @ values)
            if value >= stop_at:
                return values, value, False
            if rise * gamma <= resolution * (1.0 - gamma):  # a contraction: at most this much left
                break
        return values, value, True


def least_ideal_policy(
    *,
    mdp: TabularMDP,
    allowed: torch.Tensor | None,
    max_nodes: int = DEFAULT_MAX_NODES,
) -> PlanningResult:
    """π̃ for ``mdp``: the lowest-return policy among those that complete the task with the
    highest achievable probability (see the module docstring).

    ``allowed`` ([T, S, A] bool) holds the actions that keep that probability (the ``best`` of
    the completion value iteration), or None when the world has no goal states: then π̃ is the
    minimum over all policies. Finite horizons and worlds without goals return min value
    iteration over ``allowed`` (exact there); an infinite horizon returns a stationary policy,
    actions [1, S, 1] int8. Raises EvaluationError when the search needs more than
    ``max_nodes`` nodes.
    """
    with threads_for(mdp.n_states * mdp.n_actions):  # small value iterations
        return _least_ideal_policy(mdp, allowed, max_nodes)


def _least_ideal_policy(mdp: TabularMDP, allowed: torch.Tensor | None, max_nodes: int) -> PlanningResult:
    tensors = mdp.tensors(torch.float64)
    first = value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, maximize=False, allowed=allowed)
    if mdp.finite_horizon or allowed is None:
        return first
    stationary_allowed = allowed[0].numpy()  # [S, A]
    live = ~mdp.terminal
    step = mdp.probabilities > 0  # [S, A, U]
    can_complete = _can_reach(mdp.successors, np.asarray(step.any(axis=1)), mdp.goal)  # p* > 0

    def completes(policy: np.ndarray) -> bool:
        """Whether stationary ``policy`` [S] (actions that keep p*) completes with p* (see above)."""
        edges = step[np.arange(mdp.n_states), policy]  # [S, U]
        reached = _reached(mdp.successors, edges, mdp.start > 0)
        leaves = _can_reach(mdp.successors, edges, mdp.terminal)
        return not np.any(reached & live & can_complete & ~leaves)

    greedy = first.actions[0, :, 0].numpy().astype(np.int64)
    if completes(greedy):
        return first  # step 1: the minimum over a superset, and it completes

    # Step 2: branch and bound. Bounds closer than value_iteration's tie tolerance are equal.
    backups = _MinBackups(
        successors=mdp.successors,
        probabilities=mdp.probabilities,
        reward=tensors.expected_reward.numpy(),
        start=mdp.start,
        discount=mdp.discount,
    )
    scale = max(1.0, float(np.abs(backups.reward).max()) / (1.0 - mdp.discount))
    tolerance = TIE_TOLERANCE * scale
    exact = 1e-10  # what value_iteration resolves: a leaf's bound is its return
    candidates = stationary_allowed & distinct_actions(mdp)  # identical actions: one subtree
    n_bounds = 0
    incumbent: PlanningResult | None = None
    incumbent_value = math.inf

    roots = tuple(int(s) for s in np.flatnonzero((mdp.start > 0) & live))
    root_values = first.values[:, 0].numpy()
    stack = [_Node(states=roots, actions=(), values=root_values, bound=float(mdp.start @ root_values))]
    while stack:
        node = stack.pop()
        if node.bound >= incumbent_value - tolerance:
            continue  # the incumbent moved since this node was pushed
        state = node.states[len(node.actions)]
        known = set(node.states)
        children = []
        for action in np.flatnonzero(candidates[state]):
            n_bounds += 1
            if n_bounds > max_nodes:
                raise EvaluationError(
                    f"the least ideal policy π̃ of {mdp.name!r} cannot be found exactly without a horizon: the "
                    f"search over stationary policies that complete the task needed more than {max_nodes} nodes "
                    "(the problem is NP-hard in general); give the world a horizon, or fix 'beta' in the study"
                )
            reached = mdp.successors[state][step[state, action]]
            new = tuple(int(s) for s in np.unique(reached) if live[s] and s not in known)
            states, actions = node.states + new, (*node.actions, int(action))
            is_leaf = len(actions) == len(states)  # no reached state is left without an action
            mask = stationary_allowed.copy()
            assigned = np.asarray(states[: len(actions)])
            mask[assigned] = False
            mask[assigned, actions] = True
            # The parent's values are below its minimum, which is below this more restricted one.
            values, value, kept = backups.raise_bound(
                allowed=mask,
                values=node.values,
                stop_at=incumbent_value - tolerance,
                resolution=exact if is_leaf else BOUND_RESOLUTION * scale,
            )
            if not kept:
                continue
            if not is_leaf:
                children.append(_Node(states=states, actions=actions, values=values, bound=value))
                continue
            policy = backups.q(values, ~mask).argmin(axis=1)  # the states a leaf never reaches do not matter
            if completes(policy):  # a whole policy: its bound is its return
                incumbent_value = value
                incumbent = PlanningResult(
                    values=torch.as_tensor(values)[:, None],
                    actions=torch.as_tensor(policy, dtype=torch.int8)[None, :, None],
                    best=None,
                )
        # Best-first: the lowest bound is popped next, so the first leaf is a good incumbent.
        stack.extend(sorted(children, key=lambda c: c.bound, reverse=True))
    if incumbent is None:  # cannot happen with exact arithmetic: a policy that completes with p* exists
        raise EvaluationError(
            f"no stationary policy of {mdp.name!r} completes the task with the highest achievable "
            "probability within the numerical tolerance; give the world a horizon, or fix 'beta' in the study"
        )
    return incumbent


def _reached(successors: np.ndarray, edges: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """[S] bool: the states reachable from ``seeds`` along ``edges`` ([S, U] bool per successor slot)."""
    reached = seeds.copy()
    frontier = seeds
    while frontier.any():
        after = np.zeros_like(reached)
        after[successors[frontier][edges[frontier]]] = True
        frontier = after & ~reached
        reached |= frontier
    return reached


def _can_reach(successors: np.ndarray, edges: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """[S] bool: the states from which ``targets`` can be reached along ``edges`` ([S, U] bool)."""
    can = targets.copy()
    while True:
        grown = can | np.any(edges & can[successors], axis=1)
        if np.array_equal(grown, can):
            return can
        can = grown
