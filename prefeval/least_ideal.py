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

from prefeval import stationary
from prefeval.errors import EvaluationError
from prefeval.mdp import TabularMDP
from prefeval.planning import (
    TIE_TOLERANCE,
    PlanningResult,
    completion_probabilities,
    distinct_actions,
    evaluate_policy,
    state_occupancy,
    value_iteration,
)
from prefeval.stationary import PROBABILITY_TOLERANCE
from prefeval.threads import threads_for

DEFAULT_MAX_NODES = 100_000
"""Nodes bounded before the search gives up (each bound is a warm-started min value iteration;
a few milliseconds on a small world, so the default gives up within minutes)."""
BOUND_RESOLUTION = 1e-6
"""Inner nodes stop raising their bound once it can rise by less than this (times the largest
possible |value|): any iterate is a valid lower bound, and a finer one prunes hardly more."""
BOUND_SWEEPS = 1_000
"""Min backups of one bound before it is finished exactly by policy iteration (sparse solves):
at γ close to 1 a backup contracts by only γ."""
LOCAL_ROUNDS = 1_000
"""Rounds of the local search (each keeps one change that lowers the return)."""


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
    mdp: TabularMDP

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
        for _ in range(min(max_iterations, BOUND_SWEEPS)):
            raised = np.maximum(self.q(values, blocked).min(axis=1), values)  # rounding never lowers it
            rise = float((raised - values).max())
            values = raised
            value = float(self.start @ values)
            if value >= stop_at:
                return values, value, False
            if rise * gamma <= resolution * (1.0 - gamma):  # a contraction: at most this much left
                return values, value, True
        # Slow contraction (γ close to 1): the restricted minimum itself, exactly; it is at
        # least every iterate, so still a lower bound of every completion of the node.
        exact, _ = stationary.policy_iteration(
            mdp=self.mdp, reward=self.reward, discount=gamma, actions=self.q(values, blocked).argmin(axis=1),
            allowed=allowed, maximize=False,
        )
        values = np.maximum(exact, values)
        value = float(self.start @ values)
        return values, value, value < stop_at


def least_ideal_policy(
    *,
    mdp: TabularMDP,
    allowed: torch.Tensor | None,
    required: float | None = None,
    incumbent: torch.Tensor | None = None,
    max_nodes: int = DEFAULT_MAX_NODES,
) -> PlanningResult:
    """π̃ for ``mdp``: the lowest-return policy among those that complete the task (see the
    module docstring).

    ``allowed`` ([T, S, A] bool) holds the actions that keep the highest achievable probability
    p* (the ``best`` of the completion value iteration), or None when the world has no goal
    states: then π̃ is the minimum over all policies. ``required``: None for the class of the
    policies that complete with p*; a probability below p* for those that complete with at
    least it (PROBABILITY_TOLERANCE below counts). ``incumbent`` (actions [T, S, 1]) is a policy
    known to be in the class (π*): π̃ never returns more than it. An infinite horizon returns a
    stationary policy, actions [1, S, 1] int8. Raises EvaluationError when the search needs more
    than ``max_nodes`` nodes.
    """
    with threads_for(mdp.n_states * mdp.n_actions):  # small value iterations
        return _least_ideal_policy(mdp, allowed, required, incumbent, max_nodes)


def _least_ideal_policy(
    mdp: TabularMDP,
    allowed: torch.Tensor | None,
    required: float | None,
    incumbent: torch.Tensor | None,
    max_nodes: int,
) -> PlanningResult:
    tensors = mdp.tensors(torch.float64)
    if allowed is None:
        return value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, maximize=False)
    if mdp.finite_horizon:
        if required is not None:
            return _constrained_time_indexed(mdp, required, allowed, incumbent)
        first = value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, maximize=False, allowed=allowed)
        return _no_worse_than(mdp, first, incumbent)
    keep_best = required is None  # the class: completing with p*, or with at least ``required``
    first = value_iteration(
        mdp=mdp, expected_reward=tensors.expected_reward, maximize=False, allowed=allowed if keep_best else None
    )
    stationary_allowed = allowed[0].numpy() if keep_best else np.ones((mdp.n_states, mdp.n_actions), dtype=bool)
    live = ~mdp.terminal
    step = mdp.probabilities > 0  # [S, A, U]
    can_complete = _can_reach(mdp.successors, np.asarray(step.any(axis=1)), mdp.goal)  # p* > 0

    def completes(policy: np.ndarray) -> bool:
        """Whether stationary ``policy`` [S] is in the class (see the module docstring)."""
        if not keep_best:
            assert required is not None
            reach = stationary.reach_probabilities(mdp=mdp, weights=stationary.policy_weights(mdp=mdp, actions=policy))
            return float(mdp.start @ reach) >= required - PROBABILITY_TOLERANCE
        edges = step[np.arange(mdp.n_states), policy]  # [S, U]
        reached = _reached(mdp.successors, edges, mdp.start > 0)
        leaves = _can_reach(mdp.successors, edges, mdp.terminal)
        return not np.any(reached & live & can_complete & ~leaves)

    greedy = first.actions[0, :, 0].numpy().astype(np.int64)
    if completes(greedy):
        return _no_worse_than(mdp, first, incumbent)  # step 1: the minimum over a superset, and it completes

    # Step 2: branch and bound. Bounds closer than value_iteration's tie tolerance are equal.
    backups = _MinBackups(
        successors=mdp.successors,
        probabilities=mdp.probabilities,
        reward=tensors.expected_reward.numpy(),
        start=mdp.start,
        discount=mdp.discount,
        mdp=mdp,
    )
    scale = max(1.0, float(np.abs(backups.reward).max()) / (1.0 - mdp.discount))
    tolerance = TIE_TOLERANCE * scale
    exact = 1e-10  # what value_iteration resolves: a leaf's bound is its return
    candidates = stationary_allowed & distinct_actions(mdp)  # identical actions: one subtree
    n_bounds = 0
    best: PlanningResult | None = None
    best_value = math.inf
    if incumbent is not None:  # π*, in the class: the search only looks for something cheaper
        best = _policy_result(mdp, incumbent)
        best_value = float(mdp.start @ best.values[:, 0].numpy())

    roots = tuple(int(s) for s in np.flatnonzero((mdp.start > 0) & live))
    root_values = first.values[:, 0].numpy()
    stack = [_Node(states=roots, actions=(), values=root_values, bound=float(mdp.start @ root_values))]
    while stack:
        node = stack.pop()
        if node.bound >= best_value - tolerance:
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
                stop_at=best_value - tolerance,
                resolution=exact if is_leaf else BOUND_RESOLUTION * scale,
            )
            if not kept:
                continue
            if not is_leaf:
                children.append(_Node(states=states, actions=actions, values=values, bound=value))
                continue
            policy = backups.q(values, ~mask).argmin(axis=1)  # the states a leaf never reaches do not matter
            if completes(policy):  # a whole policy: its bound is its return
                best_value = value
                best = PlanningResult(
                    values=torch.as_tensor(values)[:, None],
                    actions=torch.as_tensor(policy, dtype=torch.int8)[None, :, None],
                    best=None,
                )
        # Best-first: the lowest bound is popped next, so the first leaf is a good incumbent.
        stack.extend(sorted(children, key=lambda c: c.bound, reverse=True))
    if best is None:  # cannot happen with exact arithmetic: a policy that completes exists
        raise EvaluationError(
            f"no stationary policy of {mdp.name!r} completes the task with the required "
            "probability within the numerical tolerance; give the world a horizon, or fix 'beta' in the study"
        )
    return best


def _policy_result(mdp: TabularMDP, actions: torch.Tensor) -> PlanningResult:
    """A deterministic policy (actions [T, S, 1]) with its exact values under R at step 0."""
    tensors = mdp.tensors(torch.float64)
    reward = tensors.expected_reward
    if mdp.horizon is None:
        rule = actions[-1, :, 0].numpy().astype(np.int64)
        values = stationary.discounted_values(
            mdp=mdp, weights=stationary.policy_weights(mdp=mdp, actions=rule),
            reward=reward.numpy()[np.arange(mdp.n_states), rule], discount=mdp.discount,
        )
        return PlanningResult(values=torch.as_tensor(values)[:, None], actions=actions, best=None)
    value = torch.zeros(mdp.n_states, 1, dtype=torch.float64)
    for t in reversed(range(mdp.horizon)):
        q = reward[:, :, None] + mdp.discount * tensors.expected_next(value)  # [S, A, 1]
        value = q.gather(1, actions[min(t, actions.shape[0] - 1)].long()[:, None, :])[:, 0, :]
    return PlanningResult(values=value, actions=actions, best=None)


def _no_worse_than(mdp: TabularMDP, found: PlanningResult, incumbent: torch.Tensor | None) -> PlanningResult:
    """``found``, or the incumbent where that returns less by more than the tie tolerance."""
    if incumbent is None:
        return found
    found_return = float(evaluate_policy(mdp=mdp, actions=found.actions)[0])
    incumbent_return = float(evaluate_policy(mdp=mdp, actions=incumbent)[0])
    steps = mdp.horizon if mdp.horizon is not None else 1.0 / (1.0 - mdp.discount)
    scale = max(1.0, float(mdp.tensors(torch.float64).expected_reward.abs().max()) * steps)
    return _policy_result(mdp, incumbent) if incumbent_return < found_return - TIE_TOLERANCE * scale else found


# -- finite horizon, a required probability below p*: the Lagrangian search ----------------------
@dataclass(frozen=True)
class _Candidate:
    """A deterministic time-indexed policy with its exact figures."""

    actions: torch.Tensor
    """[H, S, 1] int8."""
    value: float
    """E[R] from the start."""
    probability: float
    """Probability of completing the task from the start."""


def _lagrangian(mdp: TabularMDP, lam: float) -> _Candidate:
    """argmin over time-indexed deterministic policies of E[R] − λ·P(complete), by backward
    induction on both figures at once; among the actions tied for that minimum the one with
    the highest probability of completing (then the lowest index): the right end of the hull
    edge at λ."""
    assert mdp.horizon is not None
    tensors = mdp.tensors(torch.float64)
    reward = tensors.expected_reward
    goal_next = tensors.goal_reward[:, :, 0]
    scale = max(1.0, float(reward.abs().max()) * mdp.horizon)
    tie = TIE_TOLERANCE * (scale + lam)
    value = torch.zeros(mdp.n_states, 1, dtype=torch.float64)
    probability = torch.zeros_like(value)
    actions = torch.empty(mdp.horizon, mdp.n_states, 1, dtype=torch.int8)
    for t in reversed(range(mdp.horizon)):
        q_value = reward + mdp.discount * tensors.expected_next(value)[:, :, 0]
        q_probability = goal_next + tensors.expected_next(probability)[:, :, 0]
        # What is decided at step t weighs γ^t in the return and 1 in the probability.
        objective = mdp.discount**t * q_value - lam * q_probability
        tied = objective <= objective.min(dim=1, keepdim=True).values + tie
        choice = torch.where(tied, q_probability, -math.inf).argmax(dim=1, keepdim=True)
        actions[t, :, 0] = choice[:, 0].to(torch.int8)
        value, probability = q_value.gather(1, choice), q_probability.gather(1, choice)
    start = tensors.start
    return _Candidate(actions=actions, value=float(start @ value[:, 0]), probability=float(start @ probability[:, 0]))


def _figures(mdp: TabularMDP, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """([K] returns, [K] probabilities of completing) of K policies [H, S, K]."""
    return evaluate_policy(mdp=mdp, actions=actions), completion_probabilities(mdp=mdp, actions=actions)


def _constrained_time_indexed(
    mdp: TabularMDP, required: float, allowed: torch.Tensor, incumbent: torch.Tensor | None
) -> PlanningResult:
    """min E[R(π)] over time-indexed deterministic π with P(complete) ≥ ``required`` (< p*).

    A constrained MDP; over deterministic policies it is NP-hard in general (a knapsack), so:
    1. The Lagrangian min E[R] − λ·P over λ ≥ 0, by parametric search: the policies it gives are
       the vertices of the lower convex hull of the (P, E[R]) points of all policies. Starting
       from λ = 0 (the unconstrained minimum; taken if it completes) and λ = ∞ (the minimum over
       the actions that keep p*: completing with p*), each step takes the λ of the line through
       the two current vertices, which either finds a vertex below that line (it replaces the
       feasible or the infeasible end) or proves the two adjacent. It ends at the hull edge that
       spans ``required``; its right end is the best *vertex* in the class.
    2. The optimum need not be a vertex: a policy above the hull with a probability just over
       ``required`` can return less than the edge's right end. So a local search (``_improve``)
       starts from every feasible vertex the search passed and from ``incumbent`` (π*, in the
       class), changing one (step, state) decision at a time while the policy stays in the
       class and its return falls.
    3. π̃ is the lowest-return policy those searches end at.
    The line also bounds every policy of the class from below, deterministic or not, at
    R_right − λ·(P_right − required): where the result meets it, it is exactly optimal.
    """
    assert mdp.horizon is not None
    tensors = mdp.tensors(torch.float64)
    scale = max(1.0, float(tensors.expected_reward.abs().max()) * mdp.horizon)
    tolerance = TIE_TOLERANCE * scale
    feasible = required - PROBABILITY_TOLERANCE
    low = _lagrangian(mdp, 0.0)
    candidates: list[_Candidate] = []
    if low.probability >= feasible:
        candidates.append(low)  # the unconstrained minimum completes: nothing is cheaper
    else:
        restricted = value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, maximize=False, allowed=allowed)
        returns, probabilities = _figures(mdp, restricted.actions)
        high = _Candidate(restricted.actions, float(returns[0]), float(probabilities[0]))
        for _ in range(10_000):  # one step per hull vertex
            if high.probability - low.probability <= PROBABILITY_TOLERANCE or high.value <= low.value + tolerance:
                break
            lam = (high.value - low.value) / (high.probability - low.probability)
            middle = _lagrangian(mdp, lam)
            line = high.value - lam * high.probability
            if middle.value - lam * middle.probability >= line - TIE_TOLERANCE * (scale + lam):
                break  # adjacent: no vertex below the line through the two
            if middle.probability >= feasible:
                candidates.append(high)  # every feasible vertex on the way starts a local search too
                high = middle
            else:
                low = middle
        candidates.append(high)
        if incumbent is not None:
            returns, probabilities = _figures(mdp, incumbent)
            candidates.append(_Candidate(incumbent, float(returns[0]), float(probabilities[0])))
        candidates = [_improve(mdp, c, feasible, tolerance) for c in candidates if c.probability >= feasible]
    chosen = min(candidates, key=lambda c: c.value)
    return _policy_result(mdp, chosen.actions)


def _improve(mdp: TabularMDP, start: _Candidate, feasible: float, tolerance: float) -> _Candidate:
    """Step 2 of ``_constrained_time_indexed``: local search from ``start``. Each round weighs
    every single change of one (step, state) decision to another action and keeps the one that
    lowers the return most while the policy stays in the class, until none does.

    A change at (t, s) alone moves the return by γ^t d_t(s) (Q_t(s, a) − V_t(s)) exactly (before t
    nothing changed, after t the policy is the same), and the probability of completing by the
    same with the goal's Q: one backward and one forward pass per round weigh every change."""
    assert mdp.horizon is not None
    tensors = mdp.tensors(torch.float64)
    goal = tensors.goal_reward[:, :, 0]
    current = start.actions[:, :, 0].clone()
    distinct = torch.as_tensor(distinct_actions(mdp))  # [S, A]: identical actions are one change
    rows = torch.arange(mdp.n_states)
    weights = mdp.discount ** torch.arange(mdp.horizon, dtype=torch.float64)
    for _ in range(LOCAL_ROUNDS):
        visited = state_occupancy(mdp=mdp, actions=current[:, :, None])[..., 0] * weights[:, None]  # γ^t d_t(s)
        gain = torch.empty(mdp.horizon, mdp.n_states, mdp.n_actions, dtype=torch.float64)
        lift = torch.empty_like(gain)
        v_return = torch.zeros(mdp.n_states, dtype=torch.float64)
        v_goal = torch.zeros_like(v_return)
        for t in reversed(range(mdp.horizon)):  # Q^π of the return and of completing, backwards
            q_return = tensors.expected_reward + mdp.discount * tensors.expected_next(v_return[:, None])[:, :, 0]
            q_goal = goal + tensors.expected_next(v_goal[:, None])[:, :, 0]
            chosen = current[t].long()
            v_return, v_goal = q_return[rows, chosen], q_goal[rows, chosen]
            gain[t] = q_return - v_return[:, None]
            lift[t] = q_goal - v_goal[:, None]
        moved = visited[:, :, None] * gain  # [H, S, A] the return's change
        probability = float(tensors.start @ v_goal)
        allowed = (visited > 0)[:, :, None] & distinct[None] & (moved < -tolerance)
        allowed &= probability + visited[:, :, None] * lift >= feasible
        if not allowed.any():
            break
        step, state, action = (int(i) for i in np.unravel_index(int(torch.where(allowed, moved, math.inf).argmin()),
                                                                 moved.shape))
        current[step, state] = action
    returns, probabilities = _figures(mdp, current[:, :, None])  # exact, as every other figure is
    return _Candidate(current[:, :, None], float(returns[0]), float(probabilities[0]))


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
