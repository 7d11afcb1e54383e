"""Exact planning on a TabularMDP: value iteration (max and min), soft value iteration, and
exact policy evaluation by forward propagation. π* and π̃ of an environment are combined from
these in prefeval.solution; this module imports neither it nor prefeval.least_ideal.

Every function works on a batch of B reward functions at once (the last tensor axis), so the
same code plans under the true reward (B = 1) and under every participant's learned reward.
Finite-horizon problems are solved by backward induction and give time-indexed policies
[H, S, B]; infinite-horizon problems iterate to a tolerance and give stationary ones [1, S, B].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import cast, overload

import numpy as np
import torch

from prefeval import stationary
from prefeval.mdp import MDPTensors, TabularMDP

KERNEL_MIN_WORK = 1 << 14
"""S·A from which backups and propagations use the compiled kernels (prefeval.kernels); below
it the torch ops are as fast and no compilation is worth it. The world's size alone decides,
never the batch: the two paths round differently, and a participant's R̂ and α must not depend
on who else is in its batch (docs/results.md, one answer on every path)."""

KEPT_POLICY_BYTES = 128 << 20
"""The most a finite horizon's soft policies, [T, A, S, B], may take to be kept from the backups
(``StoredPolicies``); above it the propagation computes each π_t again (``ValuePolicies``):
at 10^6 states and horizon 50 they would be 1 GB, written and read back every iteration,
while at 16,384 states reading them halves the propagation (bench/irl_iteration.py)."""

TIE_TOLERANCE = 1e-9
"""Relative tolerance (times the largest possible |return|) for two values to be equal."""
VALUE_ITERATION_STEPS = 1_000
"""Sweeps of discounted value iteration without a horizon before it hands over to policy
iteration (about γ = 0.97 and above need more to reach the tolerance)."""


@dataclass(frozen=True)
class PlanningResult:
    """The solution of value iteration (max or min) for B reward functions."""

    values: torch.Tensor
    """[S, B] value at step 0 (or the stationary value)."""
    actions: torch.Tensor
    """[T, S, B] int8: greedy action, ties broken by the lowest action index."""
    best: torch.Tensor | None
    """[T, S, A, B] bool: every action whose value equals the best, when asked for."""
    queried: torch.Tensor | None = None
    """[N, A] Q_t(s, a) at the N (step, state, column) points asked for with ``query``."""

    def start_values(self, mdp: MDPTensors) -> torch.Tensor:
        """[B] expected value from the start distribution."""
        return mdp.start @ self.values


@dataclass(frozen=True)
class Ties:
    """States where two or more distinct actions are optimal, reachable under optimal play."""

    steps: np.ndarray
    """[N] time step of each tie (0 for stationary policies)."""
    states: np.ndarray
    """[N] state index."""
    actions: np.ndarray
    """[N, A] bool: the tied optimal actions."""

    def __len__(self) -> int:
        return len(self.states)


def _value_scale(mdp: TabularMDP, expected_reward: torch.Tensor) -> float:
    steps = mdp.horizon if mdp.horizon is not None else 1.0 / (1.0 - mdp.discount)
    return max(1.0, float(expected_reward.abs().max()) * steps)


def value_iteration(
    *,
    mdp: TabularMDP,
    expected_reward: torch.Tensor,
    maximize: bool = True,
    allowed: torch.Tensor | None = None,
    keep_best: bool = False,
    discount: float | None = None,
    tolerance: float = 1e-10,
    max_iterations: int = 100_000,
    query: tuple[torch.Tensor | np.ndarray, torch.Tensor | np.ndarray, torch.Tensor | np.ndarray] | None = None,
    tie_tolerance: float | None = None,
) -> PlanningResult:
    """Bellman optimality backups; ``expected_reward`` is [S, A, B] (or [S, A]).

    ``allowed`` ([T, S, A] bool) restricts the actions; the least ideal policy uses it to keep
    to the actions that complete the task with the highest achievable probability.
    ``query`` = (steps, states, columns), each [N] int: the Q-values at those points are kept
    as they pass (``queried``), so no [T, S, A] array is ever stored (stationary: step ignored).
    ``tie_tolerance``: the absolute slack of "equals the best" (default TIE_TOLERANCE times the
    largest possible |return|; probabilities pass stationary.PROBABILITY_TOLERANCE).

    Without a horizon and with γ < 1, value iteration that has not converged after
    VALUE_ITERATION_STEPS sweeps (γ close to 1: it contracts by γ per sweep) finishes by policy
    iteration with exact sparse solves (prefeval.stationary), column by column; the greedy
    actions and ``best`` then come from one last backup of those exact values, as they would
    from converged value iteration.
    """
    tensors = mdp.tensors(expected_reward.dtype, expected_reward.device)
    device = expected_reward.device
    if expected_reward.dim() == 2:
        expected_reward = expected_reward[:, :, None]
    sign = 1.0 if maximize else -1.0
    gamma = mdp.discount if discount is None else discount
    tie_tol = TIE_TOLERANCE * _value_scale(mdp, expected_reward) if tie_tolerance is None else tie_tolerance
    n_states, n_actions, n_batch = expected_reward.shape

    queried = None
    if query is not None:
        q_steps, q_states, q_columns = (torch.as_tensor(x, dtype=torch.long, device=device) for x in query)
        queried = torch.full((len(q_states), n_actions), math.nan, dtype=expected_reward.dtype, device=device)

    compiled = None if query is not None else _kernels(expected_reward, tensors, mdp)
    blocked = None if allowed is None or compiled is not None else ~allowed[:, :, :, None]
    if compiled is not None:  # the kernel's layouts: reward [S, A, B] and successors [S, E]
        assert tensors.mix is not None  # _kernels checked
        by_state = expected_reward.contiguous()
        successors = tensors.executed_by_state
    best_out: torch.Tensor | None = None  # where the kernel writes step t's best actions
    if compiled is not None:  # the kernel's outputs, reused step after step: two values in turn
        buffers = [torch.empty((n_batch, n_states), dtype=expected_reward.dtype) for _ in range(2)]
        greedy_out = torch.empty((n_batch, n_states), dtype=torch.int8)
        best_scratch = torch.empty((n_states, n_actions, n_batch), dtype=torch.bool)

    def backup(
        values_next: torch.Tensor, t: int, record: bool = False, actions_out: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``actions_out``: step t's [S, B] slot of the actions, which the kernel writes straight
        into where it has the kernel's layout (one column); what is returned is then that slot."""
        if compiled is not None:  # one fused pass over the states
            # The buffer values_next is not in (it is a view of one of them, or neither).
            out = buffers[1] if values_next.data_ptr() == buffers[0].data_ptr() else buffers[0]
            direct = actions_out is not None and n_batch == 1  # [S, 1] is [1, S] in memory
            return cast(
                tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                compiled.max_backup(
                    by_state, values_next, gamma, successors, tensors.mix, tensors.live,
                    None if allowed is None else allowed[min(t, allowed.shape[0] - 1)], sign, tie_tol,
                    best_scratch if best_out is None else best_out, values=out,
                    actions=actions_out.view(1, n_states) if direct and actions_out is not None else greedy_out,
                ),
            )
        q = sign * (expected_reward + gamma * tensors.expected_next(values_next))
        if blocked is not None:
            q = q.masked_fill(blocked[min(t, blocked.shape[0] - 1)], -math.inf)
        if record:
            assert queried is not None  # record is asked for only with a query
            at = (q_steps == t) if mdp.finite_horizon else torch.ones_like(q_steps, dtype=torch.bool)
            queried[at] = sign * q[q_states[at], :, q_columns[at]]
        best_q, _ = q.max(dim=1)
        is_best = q >= best_q[:, None, :] - tie_tol
        # argmax over a bool picks the first True: the lowest optimal action index.
        return sign * best_q, is_best.to(torch.int8).argmax(dim=1).to(torch.int8), is_best

    if mdp.horizon is not None:
        values = torch.zeros(n_states, n_batch, dtype=expected_reward.dtype, device=device)
        actions = torch.empty(mdp.horizon, n_states, n_batch, dtype=torch.int8, device=device)
        best = (
            torch.empty(mdp.horizon, n_states, n_actions, n_batch, dtype=torch.bool, device=device)
            if keep_best else None
        )
        for t in reversed(range(mdp.horizon)):  # backward induction over the horizon
            best_out = best[t] if best is not None and compiled is not None else None
            values, greedy, is_best = backup(values, t, record=queried is not None, actions_out=actions[t])
            if greedy.data_ptr() != actions[t].data_ptr():  # not written in place (a copy of 1 MB is 5 ms)
                actions[t] = greedy
            if best is not None and best_out is None:  # keep_best (the kernel wrote it in place)
                best[t] = is_best
        return PlanningResult(values=values, actions=actions, best=best, queried=queried)

    values = torch.zeros(n_states, n_batch, dtype=expected_reward.dtype, device=device)
    threshold = tolerance * (1.0 - gamma) / gamma if 0.0 < gamma < 1.0 else tolerance
    discounted = 0.0 < gamma < 1.0
    converged = False
    for _ in range(min(max_iterations, VALUE_ITERATION_STEPS) if discounted else max_iterations):
        new_values, greedy, is_best = backup(values, 0)
        delta = float((new_values - values).abs().max())
        values = new_values
        if delta <= threshold:
            converged = True
            break
    if discounted and not converged:
        values = _policy_iteration_values(
            mdp, expected_reward, gamma, greedy, None if allowed is None else allowed[0], maximize, tie_tol
        )
    new_values, greedy, is_best = backup(values, 0, record=queried is not None)
    return PlanningResult(
        values=new_values, actions=greedy[None], best=is_best[None] if keep_best else None, queried=queried
    )


def greedy_set_extremes(
    *,
    mdp: TabularMDP,
    learned_reward: torch.Tensor,
    scored_reward: torch.Tensor,
    scored_discount: float | None = None,
    tolerance: float = 1e-10,
    max_iterations: int = 100_000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """([B] lowest, [B] highest) expected return under ``scored_reward`` ([S, A]) over every
    deterministic policy that is greedy under ``learned_reward`` ([S, A, B]): all of R̂'s optimal
    actions kept, as ``value_iteration`` marks them (the same tie tolerance), so the policy it
    picks by the lowest action index is one of them.

    Exact, by value iteration under the scored reward restricted to those actions. With a
    horizon, R̂'s backup and the two restricted ones run in one backward pass, so no [T, S, A, B]
    mask is kept. ``scored_discount`` (default the MDP's) is 1 to score the goal's arrival as a
    probability of completing.
    """
    tensors = mdp.tensors(learned_reward.dtype, learned_reward.device)
    n_states, _, n_batch = learned_reward.shape
    gamma = mdp.discount
    scored_gamma = gamma if scored_discount is None else scored_discount
    tie_tol = TIE_TOLERANCE * _value_scale(mdp, learned_reward)
    scored = scored_reward.to(learned_reward.dtype)[:, :, None]

    def restricted(values: torch.Tensor, best: torch.Tensor, sign: float) -> torch.Tensor:
        q = sign * (scored + scored_gamma * tensors.expected_next(values))
        return sign * q.masked_fill(~best, -math.inf).amax(dim=1)

    def greedy(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = learned_reward + gamma * tensors.expected_next(values)
        best_q = q.amax(dim=1)
        return best_q, q >= best_q[:, None, :] - tie_tol

    zeros = torch.zeros(n_states, n_batch, dtype=learned_reward.dtype, device=learned_reward.device)
    low, high = zeros, zeros.clone()
    if mdp.horizon is not None:
        learned = zeros.clone()
        for _ in range(mdp.horizon):  # backward induction: R̂'s best actions at t, then R's values over them
            learned, best = greedy(learned)
            low, high = restricted(low, best, -1.0), restricted(high, best, 1.0)
    else:
        kept = value_iteration(mdp=mdp, expected_reward=learned_reward, keep_best=True, tolerance=tolerance).best
        assert kept is not None  # keep_best
        stationary = kept[0]
        threshold = tolerance * (1.0 - scored_gamma) / scored_gamma if 0.0 < scored_gamma < 1.0 else tolerance
        for _ in range(max_iterations):
            new_low, new_high = restricted(low, stationary, -1.0), restricted(high, stationary, 1.0)
            delta = float(torch.maximum((new_low - low).abs().max(), (new_high - high).abs().max()))
            low, high = new_low, new_high
            if delta <= threshold:
                break
    return tensors.start @ low, tensors.start @ high


def _policy_iteration_values(
    mdp: TabularMDP,
    expected_reward: torch.Tensor,
    gamma: float,
    greedy: torch.Tensor,
    allowed: torch.Tensor | None,
    maximize: bool,
    tie_tol: float,
) -> torch.Tensor:
    """[S, B] the exact optimal values, by policy iteration from value iteration's ``greedy``."""
    reward = expected_reward.detach().to(torch.float64).cpu().numpy()
    mask = None if allowed is None else allowed.cpu().numpy()
    columns = [
        stationary.policy_iteration(
            mdp=mdp, reward=reward[:, :, b], discount=gamma, actions=greedy[:, b].cpu().numpy(),
            allowed=mask, maximize=maximize, tolerance=tie_tol,
        )[0]
        for b in range(reward.shape[2])
    ]
    return torch.as_tensor(np.stack(columns, axis=1), dtype=expected_reward.dtype, device=expected_reward.device)


def arrival_reward(mdp: TabularMDP, state_reward: torch.Tensor) -> torch.Tensor:
    """Expected reward [S, A, B] of a state reward r(s') [S, B] paid on arrival in s'."""
    return mdp.tensors(state_reward.dtype).expected_next(state_reward)


def evaluate_policy(
    *,
    mdp: TabularMDP,
    actions: torch.Tensor | None = None,
    policy: torch.Tensor | None = None,
    expected_reward: torch.Tensor | None = None,
    tolerance: float = 1e-12,
    discount: float | None = None,
) -> torch.Tensor:
    """Exact expected return [B] of B policies: deterministic ``actions`` ([T, S, B] or [T, S])
    or stochastic ``policy`` (π_t(a | s) as [T, S, A, B] or [T, S, A]); give one of the two.

    With a horizon the state distribution is propagated forward from the start and the expected
    reward of each step is summed; nothing is sampled. Without one, the T − 1 time-indexed rules
    are propagated the same way and the last, stationary, rule is evaluated exactly by a sparse
    linear solve per distinct policy, (I − γ P_π) v = r_π (prefeval.stationary): instant where a
    forward sum at γ = 0.99999 needs millions of steps. ``discount`` replaces the world's γ (it
    must be below 1 without a horizon). ``tolerance`` is kept for callers; the solve is exact.
    """
    return _evaluate(mdp, actions, policy, expected_reward, mdp.discount if discount is None else discount, False)


def completion_probabilities(
    *, mdp: TabularMDP, actions: torch.Tensor | None = None, policy: torch.Tensor | None = None
) -> torch.Tensor:
    """[B] float64: the exact probability that each deterministic policy (``actions`` [T, S, B] or
    [T, S], time-indexed or stationary) arrives in a goal state; 1.0 for every policy of a world
    without goal states (there is no task to fail).

    With a horizon it is the policy's expected return under a reward of 1 on arrival in a goal,
    undiscounted; without one the stationary rule's probability of *ever* arriving is one sparse
    linear solve on the states from which it can reach a goal (prefeval.stationary), never a
    truncated sum (a chain that leaks slowly to the goal converges arbitrarily slowly).
    """
    if actions is not None:
        n_batch = 1 if actions.dim() == 2 else actions.shape[2]
    else:
        assert policy is not None, "completion_probabilities takes actions or policy"
        n_batch = 1 if policy.dim() == 3 else policy.shape[3]
    if not mdp.goal.any():
        return torch.ones(n_batch, dtype=torch.float64)
    return _evaluate(mdp, actions, policy, mdp.tensors(torch.float64).goal_reward, 1.0, True)


def _evaluate(
    mdp: TabularMDP,
    actions: torch.Tensor | None,
    policy: torch.Tensor | None,
    expected_reward: torch.Tensor | None,
    gamma: float,
    reach: bool,
) -> torch.Tensor:
    """evaluate_policy; ``reach``: the reward is the arrival in a goal and γ = 1 (completion)."""
    if (actions is None) == (policy is None):
        raise ValueError("evaluate_policy takes either actions or policy")
    if mdp.horizon is None and gamma >= 1.0 and not reach:
        raise ValueError("without a horizon a return needs a discount below 1")
    dtype = torch.float64 if expected_reward is None else expected_reward.dtype
    rule: Callable[[int], torch.Tensor]
    if actions is not None:
        if actions.dim() == 2:
            actions = actions[:, :, None]
        n_batch, n_rules = actions.shape[2], actions.shape[0]
        rule = lambda t: _one_hot(actions[min(t, n_rules - 1)], mdp.n_actions, dtype)  # noqa: E731
    else:
        assert policy is not None  # checked above: exactly one of the two
        if policy.dim() == 3:
            policy = policy[..., None]
        policy = policy.to(dtype)
        n_batch, n_rules = policy.shape[3], policy.shape[0]
        rule = lambda t: policy[min(t, n_rules - 1)]  # noqa: E731
    device = actions.device if actions is not None else cast(torch.Tensor, policy).device
    tensors = mdp.tensors(dtype, device)
    reward = tensors.expected_reward if expected_reward is None else expected_reward
    if reward.dim() == 2:
        reward = reward[:, :, None]
    distribution = tensors.start[:, None].expand(-1, n_batch).clone()
    total = torch.zeros(n_batch, dtype=dtype, device=device)
    # A finite horizon may be discounted too: score what value iteration optimises. Without one,
    # the time-indexed rules before the stationary one are summed here, the rest solved below.
    n_steps = mdp.horizon if mdp.horizon is not None else n_rules - 1
    compiled = None if actions is None else _kernels(reward, tensors, mdp)
    weight = 1.0
    if compiled is not None:  # deterministic actions: follow them state by state, no one-hot [S, A, B]
        assert tensors.mix is not None and actions is not None
        by_action = reward.expand(-1, -1, n_batch).permute(1, 2, 0).contiguous()
        successors = tensors.executed_rows
        for t in range(n_steps):
            earned = torch.zeros(n_batch, dtype=dtype)
            distribution = compiled.follow_actions(
                distribution, actions[min(t, n_rules - 1)], by_action, successors, tensors.mix, tensors.live, earned
            )
            total += weight * earned
            weight *= gamma
    else:
        for t in range(n_steps):
            flow = distribution[:, None, :] * rule(t)
            # each column's sum over one contiguous row: the same order whatever the batch's width
            total += weight * (flow * reward).permute(2, 0, 1).reshape(n_batch, -1).sum(dim=1)
            distribution = tensors.propagate(flow)
            weight *= gamma
    if mdp.horizon is not None:
        return total
    last = actions[-1] if actions is not None else cast(torch.Tensor, policy)[-1]
    tail = _stationary_tail(mdp, last, reward, gamma, reach).to(device)  # [S, B]: the stationary rule
    return total + weight * (distribution.to(torch.float64) * tail).T.contiguous().sum(dim=1).to(dtype)


def _stationary_tail(
    mdp: TabularMDP, rule: torch.Tensor, reward: torch.Tensor, gamma: float, reach: bool
) -> torch.Tensor:
    """[S, B] float64 exact values of a stationary rule (actions [S, B] or π(a | s) [S, A, B]):
    one sparse factorisation per distinct policy (participants often share one)."""
    reward_np = reward.detach().to(torch.float64).cpu().numpy()  # [S, A, 1 or B]
    rows = np.arange(mdp.n_states)
    n_batch = rule.shape[-1]
    out = np.zeros((mdp.n_states, n_batch))
    if rule.dim() == 2:  # deterministic
        chosen = rule.detach().cpu().numpy().astype(np.int64)
        distinct, inverse = np.unique(chosen, axis=1, return_inverse=True)
        groups = [(distinct[:, k], np.flatnonzero(inverse.reshape(-1) == k)) for k in range(distinct.shape[1])]
        for column, members in groups:
            weights = stationary.policy_weights(mdp=mdp, actions=column)
            if reach:
                out[:, members] = stationary.reach_probabilities(mdp=mdp, weights=weights)[:, None]
                continue
            r = reward_np[rows, column]  # [S, 1 or B]
            r = r[:, members] if r.shape[1] > 1 else r
            out[:, members] = stationary.discounted_values(mdp=mdp, weights=weights, reward=r, discount=gamma)
        return torch.as_tensor(out)
    pi = rule.detach().to(torch.float64).cpu().numpy()  # [S, A, B]
    for b in range(n_batch):
        weights = np.einsum("sa,sau->su", pi[:, :, b], mdp.probabilities)
        if reach:
            out[:, b] = stationary.reach_probabilities(mdp=mdp, weights=weights)
            continue
        r = (pi[:, :, b] * reward_np[:, :, min(b, reward_np.shape[2] - 1)]).sum(axis=1)
        out[:, b] = stationary.discounted_values(mdp=mdp, weights=weights, reward=r, discount=gamma)
    return torch.as_tensor(out)


def _one_hot(actions: torch.Tensor, n_actions: int, dtype: torch.dtype) -> torch.Tensor:
    """[S, B] action indices -> [S, A, B]."""
    return torch.nn.functional.one_hot(actions.long(), n_actions).to(dtype).permute(0, 2, 1)


def state_occupancy(*, mdp: TabularMDP, actions: torch.Tensor, n_steps: int | None = None) -> torch.Tensor:
    """[T, S, B] the probability of being in each live state at each step t < ``n_steps`` (default
    the horizon) under deterministic ``actions`` ([T′, S, B], time-indexed or stationary)."""
    tensors = mdp.tensors(torch.float64)
    n_steps = mdp.horizon if n_steps is None else n_steps
    assert n_steps is not None, "a world without a horizon needs n_steps"
    n_batch = actions.shape[2]
    distribution = tensors.start[:, None].expand(mdp.n_states, n_batch).clone()
    out = torch.zeros(n_steps, mdp.n_states, n_batch, dtype=torch.float64)
    for t in range(n_steps):
        out[t] = distribution * tensors.live[:, None]
        policy = _one_hot(actions[min(t, actions.shape[0] - 1)], mdp.n_actions, torch.float64)
        distribution = tensors.propagate(distribution[:, None, :] * policy)
    return out


def distinct_actions(mdp: TabularMDP) -> np.ndarray:
    """[S, A] bool: True for the first action of each group with identical outcomes.

    A move into a wall and Stay lead to the same place for the same reward: they are one
    choice, not a tie.
    """
    n_actions = mdp.n_actions
    if mdp.n_states * n_actions >= KERNEL_MIN_WORK:  # a compiled pass over each state's block
        from prefeval import kernels

        return kernels.distinct_actions(mdp.probabilities, mdp.rewards)
    first = np.ones((mdp.n_states, n_actions), dtype=bool)
    for a in range(1, n_actions):
        for b in range(a):
            same = np.all(mdp.probabilities[:, a] == mdp.probabilities[:, b], axis=1) & np.all(
                mdp.rewards[:, a] == mdp.rewards[:, b], axis=1
            )
            first[:, a] &= ~same
    return first


def find_ties(*, mdp: TabularMDP, best: torch.Tensor) -> Ties:
    """Ties of the optimal values ``best`` ([T, S, A] bool) in states optimal play can reach."""
    tensors = mdp.tensors(torch.float64)
    distinct = torch.as_tensor(distinct_actions(mdp))
    compiled = _kernels(tensors.start, tensors, mdp)

    def step(mass: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(mass [S] one step on under play uniform over step t's optimal choices, the number
        of those choices [S])."""
        choices = best[t] & distinct
        count = choices.sum(dim=1, dtype=torch.int8)
        if compiled is not None:  # the uniform policy laid out [A, 1, S], as the kernel reads it
            assert tensors.mix is not None  # _kernels checked
            uniform = choices.T.to(torch.float64).div_(count.clamp(min=1))[:, None, :]
            successors = tensors.executed_rows
            return compiled.propagate(
                mass[:, None], uniform.permute(2, 0, 1), successors, tensors.mix, tensors.live
            )[:, 0], count
        uniform = choices.to(torch.float64) / count.clamp(min=1)[:, None]
        return tensors.propagate((mass[:, None] * uniform)[:, :, None])[:, 0], count

    tied: list[torch.Tensor] = []  # [S] bool per step: reachable with two or more optimal choices
    if mdp.finite_horizon and compiled is not None:  # one pass over the states optimal play reaches
        assert tensors.mix is not None  # _kernels checked
        successors = tensors.executed_rows
        distribution = tensors.start.clone()
        for t in range(best.shape[0]):
            distribution, tied_now = compiled.tie_step(
                distribution, best[t], distinct, successors, tensors.mix, tensors.live
            )
            tied.append(tied_now)
    elif mdp.finite_horizon:
        distribution = tensors.start.clone()
        for t in range(best.shape[0]):
            reachable = (distribution > 0) & tensors.live
            distribution, count = step(distribution, t)
            tied.append(reachable & (count >= 2))
    else:
        # Stationary: a state counts if optimal play reaches it at any time.
        reached = (tensors.start > 0) & tensors.live
        frontier = reached.clone()
        count = (best[0] & distinct).sum(dim=1, dtype=torch.int8)
        while frontier.any():
            mass, count = step(frontier.to(torch.float64), 0)
            new = (mass > 0) & ~reached & tensors.live
            reached |= new
            frontier = new
        tied.append(reached & (count >= 2))
    steps, states = torch.nonzero(torch.stack(tied), as_tuple=True)
    return Ties(steps=steps.numpy(), states=states.numpy(), actions=(best[steps, states] & distinct[states]).numpy())


def policy_path(*, mdp: TabularMDP, actions: torch.Tensor | np.ndarray) -> tuple[list[int], list[int]]:
    """(states, actions) a deterministic policy ([T, S] action indices, or [T, S, 1]) visits and
    takes from the most likely start state, following each action's most likely successor.

    Stops at a terminal state or the horizon (without one: where a stationary policy comes back
    to a state it left, since from there it loops for ever; that state is included).
    """
    table = np.asarray(actions).reshape(actions.shape[0], mdp.n_states)
    state = int(np.argmax(mdp.start))
    n_steps = mdp.horizon if mdp.horizon is not None else mdp.n_states
    states, taken, visited = [state], [], set()
    for t in range(n_steps):
        if mdp.terminal[state] or (mdp.horizon is None and state in visited):
            break
        visited.add(state)
        a = int(table[min(t, table.shape[0] - 1), state])
        taken.append(a)
        state = int(mdp.successors[state, np.argmax(mdp.probabilities[state, a])])
        states.append(state)
    return states, taken


def action_sequence(*, mdp: TabularMDP, actions: torch.Tensor) -> list[str] | None:
    """The action names a deterministic policy takes from the start, in a deterministic world
    (``policy_path``'s actions); None for stochastic worlds or start distributions."""
    if not mdp.deterministic or np.count_nonzero(mdp.start) != 1:
        return None
    return [mdp.action_names[a] for a in policy_path(mdp=mdp, actions=actions)[1]]


def _kernels(tensor: torch.Tensor, tensors: MDPTensors, mdp: TabularMDP) -> ModuleType | None:
    """prefeval.kernels where they apply: the executed-action form, a CPU float tensor outside
    autograd and a large enough world; imported only then (numba takes a while to import)."""
    if (
        tensors.mix is None
        or mdp.n_states * mdp.n_actions < KERNEL_MIN_WORK
        or tensor.device.type != "cpu"
        or tensor.dtype not in (torch.float32, torch.float64)
        or (torch.is_grad_enabled() and tensor.requires_grad)
    ):
        return None
    from prefeval import kernels

    return kernels


class ValuePolicies(Sequence[torch.Tensor]):
    """The time-indexed soft policies of a finite horizon, read from the soft values on demand:
    π_t(a | s) = softmax_a Q_t(s, a), Q_t from r + γV_{t+1}. Where the [T, A, S, B] policy
    array would pass KEPT_POLICY_BYTES (1 GB at 10^6 states and horizon 50, written and read
    back every IRL iteration) the compiled kernels keep none; ``expected_visitation``
    recomputes each step's policy inside its kernel, and an item asked for here is computed by
    the same kernel code: the same numbers (``StoredPolicies`` holds them where they are kept)."""

    def __init__(self, mdp: TabularMDP, reward_rows: torch.Tensor, value_rows: torch.Tensor) -> None:
        self.mdp = mdp
        self.reward_rows = reward_rows
        """[B, S] contiguous: the state reward."""
        self.value_rows = value_rows
        """[T + 1, B, S] contiguous: V_t, as the kernels wrote it."""

    def __len__(self) -> int:
        return self.value_rows.shape[0] - 1

    def columns(self, index: torch.Tensor) -> ValuePolicies:
        """The policies of batch columns ``index`` (for the propagation of several rows per column)."""
        return ValuePolicies(self.mdp, self.reward_rows.index_select(0, index), self.value_rows.index_select(1, index))

    @overload
    def __getitem__(self, t: int) -> torch.Tensor: ...

    @overload
    def __getitem__(self, t: slice) -> list[torch.Tensor]: ...

    def __getitem__(self, t: int | slice) -> torch.Tensor | list[torch.Tensor]:
        if isinstance(t, slice):
            return [self[i] for i in range(len(self))[t]]
        if not -len(self) <= t < len(self):
            raise IndexError(t)
        from prefeval import kernels  # only the kernels make a ValuePolicies

        tensors = self.mdp.tensors(self.reward_rows.dtype, self.reward_rows.device)
        assert tensors.mix is not None
        policy, _ = kernels.soft_backup(
            self.target(t % len(self)).T, tensors.executed_rows, tensors.mix,
            tensors.live, tensors.any_terminal,
        )
        return policy

    def target(self, t: int, out: torch.Tensor | None = None) -> torch.Tensor:
        """[B, S] r + γV_{t+1}, what π_t is computed from (into ``out`` when given)."""
        return torch.add(self.reward_rows, self.value_rows[t + 1], alpha=self.mdp.discount, out=out)


class StoredPolicies(tuple[torch.Tensor, ...]):
    """The time-indexed soft policies as the backup kernel wrote them: views [S, A, B] of one
    [T, A, B, S] array (``storage``), kept where it takes at most KEPT_POLICY_BYTES, so that the
    propagation reads π_t instead of computing it again (``ValuePolicies``). The same numbers
    either way: the kernels compute π_t with the same operations in both, so a participant's R̂
    does not depend on which its batch takes."""

    storage: torch.Tensor

    def __new__(cls, storage: torch.Tensor) -> StoredPolicies:
        self = super().__new__(cls, (storage[t].permute(2, 0, 1) for t in range(storage.shape[0])))
        self.storage = storage
        return self


@dataclass(frozen=True)
class SoftSolution:
    """Soft (maximum entropy) value iteration under B state rewards paid on arrival."""

    policies: Sequence[torch.Tensor]
    """T tensors [S, A, B]: π_t(a | s); one stationary tensor for infinite horizon (from the
    compiled kernels a ``ValuePolicies``, which builds each on demand)."""
    step_values: torch.Tensor
    """[T + 1, S, B] soft values V_t, detached (V_T = 0). For infinite horizon [2, S, B]: the
    converged V and the V its last backup started from."""

    @property
    def values(self) -> torch.Tensor:
        """[S, B] soft value at step 0."""
        return self.step_values[0]

    @property
    def log_policies(self) -> list[torch.Tensor]:
        return [p.log() for p in self.policies]


def soft_value_iteration(
    *,
    mdp: TabularMDP,
    state_reward: torch.Tensor | None = None,
    tolerance: float = 1e-6,
    max_iterations: int = 10_000,
    initial_values: torch.Tensor | None = None,
    reuse: SoftSolution | None = None,
    action_reward: torch.Tensor | None = None,
) -> SoftSolution:
    """V_t(s) = log Σ_a exp Q_t(s, a), Q_t(s, a) = E_{s'}[r(s') + γ V_{t+1}(s')] (Ziebart 2010).

    ``state_reward`` is [S, B], paid on arrival. ``action_reward`` [S, A, B] is r̄(s, a), paid
    for acting (prefeval.rewards: an action or transition reward's expectation), added to Q:
    Q_t(s, a) = r̄(s, a) + E_{s'}[r(s') + γ V_{t+1}(s')]; give either or both (a missing state
    reward is 0). With an action reward the torch ops run (the compiled kernels take a state
    reward only). Terminal states have value 0: nothing follows them. The
    infinite-horizon iteration stops when no value moves by more than ``tolerance`` times the
    largest |V| (at least 1). Written in plain differentiable torch ops, so the SVF losses can
    backpropagate through it; without a gradient it works in place. ``initial_values`` warm-starts
    the infinite-horizon iteration (IRL passes the previous iteration's values: the reward has
    moved only a little). ``reuse``: a finite-horizon solution nobody needs any more, whose
    values array the compiled kernels may overwrite (IRL passes the previous iteration's).
    """
    if state_reward is None:
        if action_reward is None:
            raise ValueError("soft_value_iteration takes a state_reward, an action_reward or both")
        state_reward = action_reward.new_zeros(action_reward.shape[0], action_reward.shape[2])
    tensors = mdp.tensors(state_reward.dtype, state_reward.device)
    live = tensors.live[:, None]
    grad = torch.is_grad_enabled()
    in_place = not (
        grad and (state_reward.requires_grad or (action_reward is not None and action_reward.requires_grad))
    )
    compiled = _kernels(state_reward, tensors, mdp) if action_reward is None else None
    by_action = None if action_reward is None else action_reward.permute(1, 0, 2)  # [A, S, B], as q is laid out

    def backup(values_next: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        target = torch.add(state_reward, values_next, alpha=mdp.discount)
        if compiled is not None:  # one fused pass: gather, mix, log-sum-exp and policy
            assert tensors.mix is not None  # _kernels checked
            policy, values = compiled.soft_backup(
                target, tensors.executed_rows, tensors.mix, tensors.live,
                tensors.any_terminal,
            )
            return values, policy
        # Reduce over the action axis of an [A, S, B] array (the executed-action form's Q is
        # laid out so): contiguous, vectorised passes; the policy is a [S, A, B] view of it.
        q = tensors.expected_next(target).permute(1, 0, 2)
        if by_action is not None:
            q = q + by_action
        # log-sum-exp and the policy from one exponential: π = e / Σe, V = m + log Σe.
        m = q.amax(dim=0, keepdim=True)
        e = q.sub_(m).exp_() if in_place and q.is_contiguous() else (q - m).exp()
        z = _sum_over_actions(e)
        policy = e.div_(z) if in_place else e / z
        values = (m + z.log()).squeeze(0)
        if tensors.any_terminal:
            values = torch.where(live, values, 0.0)
        return values, policy.permute(1, 0, 2)

    values = torch.zeros_like(state_reward)
    if mdp.horizon is not None and compiled is not None:
        # V_t written by the kernel straight into a [T + 1, B, S] array (step_values is its
        # [T + 1, S, B] view), reused from ``reuse``: a fresh 200 MB array at 10^6 states and
        # horizon 50 costs its page faults every iteration. The policies are kept only where
        # they are small (StoredPolicies, KEPT_POLICY_BYTES); else computed again (ValuePolicies).
        assert tensors.mix is not None  # _kernels checked
        shape = (mdp.horizon + 1, state_reward.shape[1], state_reward.shape[0])
        storage = reuse.step_values.permute(0, 2, 1) if reuse is not None else None
        fits = storage is not None and (storage.shape, storage.dtype) == (shape, state_reward.dtype)
        if storage is None or not (fits and storage.is_contiguous()):  # else: the kernel's own array, again
            storage = torch.empty(shape, dtype=state_reward.dtype)
        storage[mdp.horizon].zero_()
        successors = tensors.executed_rows
        kept = ValuePolicies(mdp, state_reward.detach().T.contiguous(), storage)
        target = torch.empty_like(kept.reward_rows)
        n_batch, n_states = kept.reward_rows.shape
        policy_shape = (mdp.horizon, mdp.n_actions, n_batch, n_states)
        stored = None
        if math.prod(policy_shape) * state_reward.element_size() <= KEPT_POLICY_BYTES:
            old = reuse.policies if reuse is not None else None
            if isinstance(old, StoredPolicies) and (old.storage.shape, old.storage.dtype) == (
                policy_shape, state_reward.dtype
            ):
                stored = old  # ``reuse``'s: nobody needs it any more
            else:
                stored = StoredPolicies(torch.empty(policy_shape, dtype=state_reward.dtype))
        for t in reversed(range(mdp.horizon)):
            # r + γV_{t+1} in one vectorised pass: gathering it is then one load per successor
            compiled.soft_values(
                kept.target(t, out=target), successors, tensors.mix, tensors.live, tensors.any_terminal,
                out=storage[t], policy=None if stored is None else stored.storage[t],
            )
        return SoftSolution(policies=kept if stored is None else stored, step_values=storage.permute(0, 2, 1))
    if mdp.horizon is not None:
        policies: list[torch.Tensor | None] = [None] * mdp.horizon
        step_values = torch.zeros(
            (mdp.horizon + 1, *state_reward.shape), dtype=state_reward.dtype, device=state_reward.device
        )
        for t in reversed(range(mdp.horizon)):
            values, policies[t] = backup(values)
            step_values[t] = values.detach()
        # The loop has filled every step.
        return SoftSolution(policies=cast(list[torch.Tensor], policies), step_values=step_values)
    if initial_values is not None:
        values = initial_values.to(dtype=state_reward.dtype, device=state_reward.device)
    # Relative, and no finer than the dtype resolves: in float32 an absolute 1e-6 is below the
    # spacing of floats once |V| passes about 10, and the loop would never stop.
    relative = max(tolerance, 8 * torch.finfo(state_reward.dtype).eps)
    for _ in range(max_iterations):
        previous = values
        values, policy = backup(previous)
        change = (values - previous).detach().abs().max()
        if float(change) <= relative * max(1.0, float(values.detach().abs().max())):
            break
    # The policy is the backup of ``previous``: keep both, so log π = Q − V holds exactly.
    return SoftSolution(policies=[policy], step_values=torch.stack([values.detach(), previous.detach()]))


def _sum_over_actions(e: torch.Tensor) -> torch.Tensor:
    """[A, S, B] -> [1, S, B], added action by action: a vectorised sum over the first axis
    adds in an order that depends on an element's position, and so on the batch's width."""
    total = e[0].clone()
    for a in range(1, e.shape[0]):
        total += e[a]
    return total[None]


def log_likelihood_terms(
    *,
    mdp: TabularMDP,
    solution: SoftSolution,
    state_reward: torch.Tensor | None,
    steps: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    columns: torch.Tensor,
    action_reward: torch.Tensor | None = None,
) -> torch.Tensor:
    """log π_t(a | s) = Q_t(s, a) − V_t(s) at N demonstrated steps (time, state, action, column).

    Computed from the stored values, so no [T, S, A] policy array is ever gathered. The rewards
    are those ``solution`` was solved under (``soft_value_iteration``): ``state_reward`` [S, B]
    or None, ``action_reward`` [S, A, B] or None.
    """
    reference = state_reward if state_reward is not None else action_reward
    assert reference is not None  # soft_value_iteration had one of them
    tensors = mdp.tensors(reference.dtype, reference.device)
    finite = mdp.finite_horizon
    now = steps if finite else torch.zeros_like(steps)
    later = now + 1
    successors = tensors.successors[states]  # [N, U]
    probabilities = tensors.probabilities[states, actions]  # [N, U]
    column = columns[:, None]
    later_values = solution.step_values[later[:, None], successors, column]
    future = mdp.discount * later_values
    if state_reward is not None:
        future = state_reward.detach()[successors, column] + future
    q = (probabilities * future).sum(dim=1)
    if action_reward is not None:
        q = q + action_reward.detach()[states, actions, columns]
    return q - solution.step_values[now, states, columns]


@dataclass(frozen=True)
class Injections:
    """Signed mass added to a propagation before its steps: entries ``bounds[t]:bounds[t + 1]``
    of ``index`` (flat state · B + column) and ``mass`` go in before step t."""

    index: torch.Tensor
    mass: torch.Tensor
    bounds: tuple[int, ...]

    def add(self, distribution: torch.Tensor, t: int) -> torch.Tensor:
        """``distribution`` [S, B] with step t's mass added (a new tensor; the same one if none)."""
        begin, end = self.bounds[t], self.bounds[t + 1]
        if begin == end:
            return distribution
        flat = distribution.reshape(-1).index_add(0, self.index[begin:end], self.mass[begin:end])
        return flat.view(distribution.shape)


def expected_visitation(
    *,
    mdp: TabularMDP,
    policies: Sequence[torch.Tensor],
    start: torch.Tensor,
    n_steps: int,
    active_steps: torch.Tensor | None = None,
    injections: Injections | None = None,
) -> torch.Tensor:
    """Expected arrival-state visitation E[μ] [S, B] by policy propagation (thesis Algorithm 3).

    ``start`` is [S, B]. Mass that reaches a terminal state is counted on arrival and then
    leaves (line 3 of Algorithm 3). ``active_steps`` ([B] int) stops a column after that many
    steps, for demonstration sets whose trajectories are shorter than ``n_steps``.
    ``injections``: signed mass added before each step (the IRL's exact gradient with slip).
    """
    tensors = mdp.tensors(start.dtype, start.device)
    compiled = _kernels(start, tensors, mdp)
    # Policies the kernels keep as values: π_k recomputed in the kernel, as the backup computed it.
    from_values = (
        policies if isinstance(policies, ValuePolicies) and policies.mdp is mdp
        and policies.reward_rows.dtype == start.dtype and compiled is not None else None
    )
    if compiled is not None and from_values is None and any(
        torch.is_grad_enabled() and p.requires_grad for p in policies
    ):
        compiled = None
    distribution = start
    visitation = torch.zeros_like(start)
    target = None if from_values is None else torch.empty_like(from_values.reward_rows)
    for t in range(n_steps):
        k = min(t, len(policies) - 1)
        if injections is not None:
            distribution = injections.add(distribution, t)
        if compiled is not None:
            assert tensors.mix is not None  # _kernels checked
            if from_values is not None:
                distribution = compiled.soft_propagate(
                    distribution, from_values.target(k, out=target), tensors.executed_rows, tensors.mix,
                    tensors.live, tensors.any_terminal,
                )
            else:
                distribution = compiled.propagate(
                    distribution, policies[k], tensors.executed_rows, tensors.mix, tensors.live
                )
        else:
            distribution = tensors.propagate(distribution[:, None, :] * policies[k])
        if active_steps is not None and bool((active_steps <= t).any()):
            distribution = distribution * (active_steps > t).to(start.dtype)
        visitation += distribution
    return visitation


def expected_action_visitation(
    *,
    mdp: TabularMDP,
    policies: Sequence[torch.Tensor],
    start: torch.Tensor,
    n_steps: int,
    active_steps: torch.Tensor | None = None,
    injections: Injections | None = None,
) -> torch.Tensor:
    """Expected state-action visitation E[μ(s, a)] [S, A, B] = Σ_t P(s_t = s) π_t(a | s) over
    the steps t < ``n_steps`` taken from live states (terminal states do not act): the
    visitation an action reward is paid by. ``start`` [S, B] and ``active_steps`` as for
    ``expected_visitation``; torch ops (the compiled kernels propagate state mass only)."""
    tensors = mdp.tensors(start.dtype, start.device)
    live = tensors.live[:, None, None].to(start.dtype) if tensors.any_terminal else None
    distribution = start
    visitation = torch.zeros(start.shape[0], mdp.n_actions, start.shape[1], dtype=start.dtype, device=start.device)
    for t in range(n_steps):
        if injections is not None:
            distribution = injections.add(distribution, t)
        if active_steps is not None and bool((active_steps <= t).any()):
            distribution = distribution * (active_steps > t).to(start.dtype)
        flow = distribution[:, None, :] * policies[min(t, len(policies) - 1)]
        if live is not None:
            flow = flow * live
        visitation += flow
        distribution = tensors.propagate(flow)
    return visitation
