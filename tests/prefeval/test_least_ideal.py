"""π̃ is the lowest-return policy among those that complete the task with the required probability:
by default π*'s own (the lowest of every optimal policy's), or the study's (here p*, the highest).

Checked against brute force: every stationary deterministic policy (no horizon) or every
time-indexed deterministic policy (small horizons) of small tabular worlds, each evaluated
with dense numpy linear algebra built straight from the spec's rows, not from prefeval.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from prefeval.environments import build_environment
from prefeval.errors import EvaluationError
from prefeval.evaluation import EvaluationConfig, solve
from prefeval.least_ideal import least_ideal_policy
from prefeval.planning import evaluate_policy, value_iteration
from prefeval.threads import threads_for
from prefeval.verdict import StudyOptions, scoring

LOOPS = {
    "kind": "tabular", "name": "loops", "n_states": 4, "actions": ["a", "b"],
    "transitions": [[0, "a", 3, 1.0, 10.0], [0, "b", 1, 1.0, -1.0], [1, "a", 2, 1.0, -1.0],
                    [1, "b", 1, 1.0, -1.0], [2, "a", 3, 1.0, 10.0], [2, "b", 0, 1.0, -1.0]],
    "terminal": [3], "start": 0, "horizon": None, "discount": 0.9,
}


# -- brute force, independent of prefeval.planning -----------------------------------------------
def dense(spec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """P [S, A, S], expected reward [S, A], start [S], terminal and goal [S] bool, from the rows."""
    n, actions = spec["n_states"], spec["actions"]
    P = np.zeros((n, len(actions), n))
    R = np.zeros((n, len(actions)))
    for s, a, s2, p, r in spec["transitions"]:
        a = actions.index(a) if isinstance(a, str) else a
        P[s, a, s2] += p
        R[s, a] += p * r
    terminal = np.zeros(n, dtype=bool)
    terminal[spec.get("terminal", [])] = True
    goal = np.zeros(n, dtype=bool)
    goal[spec.get("goal", spec.get("terminal", []))] = True
    start = np.zeros(n)
    if isinstance(spec.get("start", 0), list):
        start[:] = spec["start"]
    else:
        start[spec.get("start", 0)] = 1.0
    return P, R, start, terminal, goal


def stationary_brute_force(spec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every stationary policy of the live states: (policies [N, S], returns [N], completion [N])."""
    P, R, start, terminal, goal = dense(spec)
    n, n_actions = R.shape
    live = np.flatnonzero(~terminal)
    policies = np.zeros((n_actions ** len(live), n), dtype=np.int64)
    policies[:, live] = np.array(list(itertools.product(range(n_actions), repeat=len(live))))
    rows = np.arange(n)
    P_pi = P[rows, policies]  # [N, S, S]; terminal rows are zero
    r_pi = R[rows, policies]  # [N, S]
    gamma = spec.get("discount", 0.9)
    values = np.linalg.solve(np.eye(n) - gamma * P_pi, r_pi[..., None])[..., 0]
    # Completion: p = g + Q p on the states that can reach a goal, p = 0 elsewhere (exact).
    to_goal = P_pi[:, :, goal].sum(axis=2)
    Q = P_pi * (~terminal)[None, None, :]
    can = to_goal > 0
    for _ in range(n):
        can = can | np.any((Q > 0) & can[:, None, :], axis=2)
    Q_can = Q * (can[:, :, None] & can[:, None, :])
    p = np.linalg.solve(np.eye(n) - Q_can, (to_goal * can)[..., None])[..., 0]
    return policies, values @ start, p @ start


def time_indexed_brute_force(spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every time-indexed policy over the horizon: (returns [N], completion [N]), forward."""
    P, R, start, terminal, goal = dense(spec)
    n, n_actions = R.shape
    live = np.flatnonzero(~terminal)
    horizon = spec["horizon"]
    assert n_actions ** (len(live) * horizon) <= 20_000, "too many policies for brute force"
    choices = np.array(list(itertools.product(range(n_actions), repeat=len(live) * horizon)))
    policies = np.zeros((len(choices), horizon, n), dtype=np.int64)
    policies[:, :, live] = choices.reshape(len(choices), horizon, len(live))
    rows = np.arange(n)
    distribution = np.broadcast_to(start, (len(choices), n)).copy()
    returns = np.zeros(len(choices))
    completion = np.zeros(len(choices))
    for t in range(horizon):
        P_t = P[rows, policies[:, t]]  # [N, S, S]
        returns += (distribution * R[rows, policies[:, t]]).sum(axis=1)
        distribution = np.einsum("ns,nsk->nk", distribution, P_t)
        completion += distribution[:, goal].sum(axis=1)
        distribution[:, terminal] = 0.0  # absorbed
    return returns, completion


def least_ideal_by_brute_force(returns: np.ndarray, completion: np.ndarray) -> tuple[float, float]:
    """(π̃'s return, p*) with the class of the policies that complete with p* (the study's rule
    completion_probability: p*)."""
    best = completion.max()
    return float(returns[completion >= best - 1e-12].min()), float(best)


def default_least_ideal_by_brute_force(returns: np.ndarray, completion: np.ndarray) -> tuple[float, float]:
    """(π̃'s return, p_req) with the default class: completing at least as likely as every optimal
    policy (as likely as possible where no optimal policy completes at all)."""
    required = completion[returns >= returns.max() - 1e-9].min()
    if required <= 1e-9:
        required = completion.max()
    return float(returns[completion >= required - 1e-9].min()), float(required)


def stationary_policy_figures(spec: dict, actions: np.ndarray) -> tuple[float, float]:
    """(return, completion) of one stationary policy [S], by the brute force above."""
    policies, returns, completion = stationary_brute_force(spec)
    live = ~dense(spec)[3]
    match = np.all(policies[:, live] == actions[live], axis=1)
    return float(returns[match][0]), float(completion[match][0])


# -- worlds --------------------------------------------------------------------------------------
def random_world(seed: int, *, n_states: int, n_actions: int, stochastic: bool, horizon: int | None) -> dict:
    """A random tabular world: a goal, for odd seeds a pit (a terminal that is not a goal),
    self-loops with rewards down to −3 that tempt the min, and (stochastic) two outcomes per
    action, so that with a pit the goal may only be reached with some probability below 1."""
    rng = np.random.default_rng(seed)
    goal, pit = n_states - 1, n_states - 2
    terminal = [goal, pit] if seed % 2 else [goal]
    live = [s for s in range(n_states) if s not in terminal]
    onward = dict(zip(live, [*live[1:], goal]))  # action 1 can always make progress
    rows = []
    for s in live:
        for a in range(n_actions):
            targets = rng.choice(n_states, size=2 if stochastic else 1, replace=False)
            if a == 0 and rng.random() < 0.5:
                targets[0] = s  # a loop
            if a == 1:
                targets[0] = onward[s]
            weights = rng.dirichlet(np.ones(len(targets))) if stochastic else np.ones(1)
            if stochastic and pit in terminal and s == 0:
                targets, weights = np.append(targets, pit), np.append(0.9 * weights, 0.1)  # p* < 1
            for s2, w in zip(targets, weights):
                reward = 10.0 if s2 == goal else float(rng.integers(-3, 3))
                rows.append([s, a, int(s2), float(w), reward])
    spec = {
        "kind": "tabular", "name": f"random-{seed}", "n_states": n_states,
        "actions": [f"a{i}" for i in range(n_actions)], "transitions": rows,
        "terminal": terminal, "goal": [goal], "start": 0, "horizon": horizon,
    }
    if horizon is None:
        spec["discount"] = 0.95 if seed % 3 else 0.9
    return spec


def ladder(n: int) -> dict:
    """A chain to the goal where every state can also loop or step back, each for −1: the
    cheapest completing policy wanders as long as it can, and the min tempts loops everywhere."""
    rows = []
    for s in range(n):
        rows += [[s, "on", s + 1, 1.0, 10.0 if s + 1 == n else -1.0], [s, "stay", s, 1.0, -1.0],
                 [s, "back", max(s - 1, 0), 1.0, -1.0]]
    return {"kind": "tabular", "name": "ladder", "n_states": n + 1, "actions": ["on", "stay", "back"],
            "transitions": rows, "terminal": [n], "start": 0, "horizon": None, "discount": 0.9}


# Waiting completes the task with probability 1, but its completion converges as 1 − 0.999^k:
# value iteration stops long before it looks like 1, a graph check does not need to.
SLOW_LEAK = {
    "kind": "tabular", "name": "slow-leak", "n_states": 2, "actions": ["go", "wait"],
    "transitions": [[0, "go", 1, 1.0, 10.0], [0, "wait", 0, 0.999, -1.0], [0, "wait", 1, 0.001, 0.0]],
    "terminal": [1], "start": 0, "horizon": None, "discount": 0.9,
}

STATIONARY = [
    LOOPS,
    {**LOOPS, "name": "loops-two-starts", "start": [0.5, 0.0, 0.5, 0.0]},
    SLOW_LEAK,
    ladder(5),
    *[random_world(seed, n_states=7, n_actions=2, stochastic=False, horizon=None) for seed in range(8)],
    *[random_world(seed, n_states=6, n_actions=3, stochastic=False, horizon=None) for seed in range(8, 12)],
    *[random_world(seed, n_states=7, n_actions=2, stochastic=True, horizon=None) for seed in range(12, 20)],
]
TIME_INDEXED = [
    {**LOOPS, "horizon": 4, "discount": 1.0},
    *[random_world(seed, n_states=5, n_actions=2, stochastic=False, horizon=3) for seed in range(20, 24)],
    *[random_world(seed, n_states=6, n_actions=2, stochastic=True, horizon=2) for seed in range(24, 28)],
]


def plain_restricted_min(mdp) -> float:
    """The old π̃: min value iteration over the actions that keep the completion value."""
    tensors = mdp.tensors(torch.float64)
    with threads_for(mdp.n_states * mdp.n_actions):  # as solve_environment does: tiny problems
        success = value_iteration(
            mdp=mdp, expected_reward=tensors.expected_next(tensors.goal[:, None]), keep_best=True, discount=1.0
        )
        old = value_iteration(
            mdp=mdp, expected_reward=tensors.expected_reward, maximize=False, allowed=success.best[..., 0]
        )
        return float(evaluate_policy(mdp=mdp, actions=old.actions)[0])


# -- tests ---------------------------------------------------------------------------------------
def test_a_loop_that_never_reaches_the_goal_is_not_the_least_ideal_policy():
    mdp = build_environment(LOOPS)
    solution = solve(mdp=mdp)
    assert solution.completion_probability == pytest.approx(1.0, abs=1e-12)
    assert solution.optimal_return == pytest.approx(10.0, abs=1e-9)
    assert solution.least_ideal_return == pytest.approx(-1 - 0.9 + 0.81 * 10, abs=1e-9)  # b, a, a = 6.2
    figures = scoring(
        optimal_return=solution.optimal_return, least_ideal_return=solution.least_ideal_return,
        worst_return=solution.worst_return, options=StudyOptions(),
    )
    assert figures.beta == pytest.approx(0.62, abs=1e-9)
    assert solution.worst_return == pytest.approx(-10.0, abs=1e-9)  # the loop is still the floor

    assert solution.least_ideal.actions.shape == (1, mdp.n_states, 1)
    assert solution.least_ideal.actions.dtype == torch.int8
    policy = solution.least_ideal.actions[0, :, 0]
    state, taken = 0, []
    while not mdp.terminal[state] and len(taken) < 10:
        action = int(policy[state])
        taken.append(mdp.action_names[action])
        state = int(mdp.successors[state, np.argmax(mdp.probabilities[state, action])])
    assert taken == ["b", "a", "a"]


def highest_completion_config(spec: dict, completion: np.ndarray) -> EvaluationConfig:
    """The study that requires p* (nothing to require where p* is 0: every policy is in the class)."""
    best = float(min(1.0, completion.max()))
    return EvaluationConfig.from_dict({"completion_probability": best} if best > 0 else {})


def solved_as_brute_force_says(spec: dict, rule: str, returns: np.ndarray, completion: np.ndarray):
    """(solution, π̃'s return, p_req) of the study rule (default, or requiring p*), checked
    against the brute force's returns and probabilities of completing of every policy."""
    if rule == "default":
        solution = solve(mdp=build_environment(spec))
        expected, required = default_least_ideal_by_brute_force(returns, completion)
    else:
        solution = solve(mdp=build_environment(spec), config=highest_completion_config(spec, completion))
        expected, required = least_ideal_by_brute_force(returns, completion)
    assert solution.completion_probability == pytest.approx(completion.max(), abs=1e-9)
    assert solution.required_completion == pytest.approx(required, abs=1e-9)
    assert solution.least_ideal_return == pytest.approx(expected, abs=1e-9)
    return solution, expected, required


@pytest.mark.parametrize("rule", ["default", "highest"])
@pytest.mark.parametrize("spec", STATIONARY, ids=lambda spec: spec["name"])
def test_stationary_least_ideal_matches_brute_force(spec, rule):
    _, returns, completion = stationary_brute_force(spec)
    solution, expected, required = solved_as_brute_force_says(spec, rule, returns, completion)
    # And the policy itself is one of those: it completes with the required probability.
    value, reach = stationary_policy_figures(spec, solution.least_ideal.actions[0, :, 0].numpy())
    assert reach >= required - 1e-9
    assert solution.least_ideal_completion == pytest.approx(reach, abs=1e-9)
    assert value == pytest.approx(expected, abs=1e-9)


def test_the_brute_force_worlds_include_ones_where_the_old_rule_was_wrong():
    # Otherwise the comparison above would only ever exercise step 1.
    wrong = 0
    for spec in STATIONARY:
        _, returns, completion = stationary_brute_force(spec)
        expected, _ = least_ideal_by_brute_force(returns, completion)
        wrong += abs(plain_restricted_min(build_environment(spec)) - expected) > 1e-6
    assert wrong >= 4


@pytest.mark.parametrize("rule", ["default", "highest"])
@pytest.mark.parametrize("spec", TIME_INDEXED, ids=lambda spec: f"{spec['name']}-horizon{spec['horizon']}")
def test_time_indexed_least_ideal_matches_brute_force(spec, rule):
    returns, completion = time_indexed_brute_force(spec)
    solved_as_brute_force_says(spec, rule, returns, completion)


def test_a_world_without_goals_keeps_the_minimum_over_all_policies():
    spec = {**LOOPS, "goal": []}
    solution = solve(mdp=build_environment(spec))
    _, returns, _ = stationary_brute_force(spec)
    assert solution.completion_probability == 1.0
    assert solution.least_ideal_return == pytest.approx(returns.min(), abs=1e-9)  # b forever: −10


def test_the_node_cap_refuses_with_advice():
    mdp = build_environment(ladder(6))
    tensors = mdp.tensors(torch.float64)
    with threads_for(mdp.n_states * mdp.n_actions):
        success = value_iteration(
            mdp=mdp, expected_reward=tensors.expected_next(tensors.goal[:, None]), keep_best=True, discount=1.0
        )
    arguments = dict(mdp=mdp, allowed=success.best[..., 0])
    advice = r"cannot be found exactly without a horizon.*give the world a horizon, or fix 'beta' in the study"
    with pytest.raises(EvaluationError, match=advice):
        least_ideal_policy(**arguments, max_nodes=5)
    _, returns, completion = stationary_brute_force(ladder(6))
    expected, _ = least_ideal_by_brute_force(returns, completion)
    result = least_ideal_policy(**arguments)
    assert float(evaluate_policy(mdp=mdp, actions=result.actions)[0]) == pytest.approx(expected, abs=1e-9)
