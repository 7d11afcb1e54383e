"""The verdict's rules outside the thesis map (issue 17): completion is part of the verdict, π*
is in π̃'s class in stochastic worlds, probabilities compare absolutely, a zero optimum is
refused, γ close to 1 is solved exactly and fast, NaN is undefined.

Each figure is checked against a brute force written here: every deterministic time-indexed
(or stationary) policy of a tiny world, with exact expectations by dense numpy dynamic
programming (tests/prefeval/test_least_ideal.py), not by prefeval.planning.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

import prefeval.evaluation as evaluation_module
from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.environments import build_environment
from prefeval.errors import ConfigError, EvaluationError
from prefeval.evaluation import EvaluationConfig, LearnedReward, evaluate, solve, thresholds
from prefeval.irl import TrainingCurve
from prefeval.planning import completion_probabilities, evaluate_policy
from prefeval.solution import solution_arrays, solution_from_arrays
from prefeval.verdict import StudyOptions, scoring, verdict_of

from .test_least_ideal import (
    default_least_ideal_by_brute_force,
    dense,
    random_world,
    stationary_brute_force,
    time_indexed_brute_force,
)


def tabular(name: str, n_states: int, actions: list[str], rows: list, **fields) -> dict:
    return {"kind": "tabular", "name": name, "n_states": n_states, "actions": actions, "transitions": rows, **fields}


def forced(monkeypatch, rewards: list[np.ndarray]) -> None:
    """``evaluate`` learns exactly these state rewards R̂ (one per set), so π̂ is what the test says."""

    def learn(*, mdp, demonstrations, config, progress=None, seeds=1):
        return [  # every seed of the ensemble learns the same R̂: results p·seeds + k
            LearnedReward(learned_reward=np.asarray(r, dtype=np.float64), curve=TrainingCurve(loss=[0.0]),
                          iterations=1, converged=True)
            for r, _ in zip(rewards, demonstrations)
            for _ in range(seeds)
        ]

    monkeypatch.setattr(evaluation_module, "learn", learn)


def one_set(mdp, states: list[int], actions: list[str]):
    raw = parse_demonstration_sets([{"participant": "P", "trajectories": [{"states": states, "actions": actions}]}])
    return resolve_batch(mdp=mdp, raw_sets=raw)


# -- 1. a π̂ that does not complete the task is never adaptable ---------------------------------
# Direct to the goal pays 10; the detour through 1 costs 5 a step and completes; staying costs
# nothing and never completes; from 1 a jump into the pit ends the episode without completing.
DETOUR = tabular(
    "detour", 4, ["stay", "direct", "detour"],
    [[0, "stay", 0, 1.0, 0.0], [0, "direct", 2, 1.0, 10.0], [0, "detour", 1, 1.0, -5.0],
     [1, "stay", 1, 1.0, 0.0], [1, "direct", 2, 1.0, -5.0], [1, "detour", 3, 1.0, 0.0]],
    terminal=[2, 3], goal=[2], start=0, horizon=3,
)
STAY = [1.0, 0.0, 0.0, 0.0]  # R̂ pays on arriving in state 0: π̂ = stay, stay, stay


def test_the_detour_world_by_brute_force():
    returns, completion = time_indexed_brute_force(DETOUR)
    least, required = default_least_ideal_by_brute_force(returns, completion)
    assert (returns.max(), required, least) == (10.0, 1.0, -10.0)  # β = −1
    # Staying put (0 return) is the best non-completing policy: α 0 ≥ β −1 by the ratio alone.
    assert returns[completion < 1e-9].max() == 0.0


@pytest.mark.parametrize("score", ["ratio", "normalized"])
def test_a_non_completing_learned_policy_is_unadaptable_whatever_alpha_says(monkeypatch, score):
    mdp = build_environment(DETOUR)
    returns, _ = time_indexed_brute_force(DETOUR)
    forced(monkeypatch, [np.array(STAY)])
    (e,) = evaluate(mdp=mdp, demonstrations=one_set(mdp, [0, 0, 0, 0], ["stay"] * 3),
                    config=EvaluationConfig.from_dict({"score": score}))
    assert e.learned_actions == ["stay", "stay", "stay"]
    assert e.learned_completion == 0.0 and e.required_completion == 1.0
    worst = returns.min() if score == "normalized" else 0.0
    assert e.alpha == pytest.approx((0.0 - worst) / (10.0 - worst))
    assert e.beta == pytest.approx((-10.0 - worst) / (10.0 - worst))
    assert e.alpha > e.beta  # β ≤ α ≤ 1 holds: only completion makes it unadaptable
    assert verdict_of(alpha=e.alpha, beta=e.beta, options=StudyOptions(score=score))[0] == "adaptable"
    assert e.verdict == "unadaptable"
    assert e.verdict_reason.startswith("π̂ completes the task with probability 0 < the required 1 (thesis 6.3")
    assert e.verdict_reason.endswith("; the participant's one demonstration does not reach a goal")
    assert e.summary()["learned_completion"] == 0.0 and e.summary()["required_completion"] == 1.0


def test_a_completing_learned_policy_keeps_its_verdict(monkeypatch):
    mdp = build_environment(DETOUR)
    forced(monkeypatch, [np.array([-1.0, 0.0, 1.0, 0.0])])  # R̂ pays on the goal, not for waiting: π̂ = direct
    (e,) = evaluate(mdp=mdp, demonstrations=one_set(mdp, [0, 2], ["direct"]))
    assert e.learned_actions == ["direct"] and e.learned_completion == 1.0
    assert (e.alpha, e.verdict, e.verdict_reason) == (1.0, "adaptable", None)


def test_the_reason_counts_the_demonstrations_that_reach_a_goal(monkeypatch):
    """Execution noise that never reaches the goal looks like quitting: the reason says the data
    never completed the task, so a researcher can tell it from a learner's failure."""
    mdp = build_environment(DETOUR)
    forced(monkeypatch, [np.array(STAY)] * 2)
    raw = parse_demonstration_sets([
        {"participant": "stays", "trajectories": [{"states": [0, 0, 0, 0], "actions": ["stay"] * 3}] * 2},
        {"participant": "tried", "trajectories": [
            {"states": [0, 0, 0, 0], "actions": ["stay"] * 3},
            {"states": [0, 1, 3], "actions": ["detour", "detour"]},  # ends in the pit
            {"states": [0, 2], "actions": ["direct"]},
        ]},
    ])
    stays, tried = evaluate(mdp=mdp, demonstrations=resolve_batch(mdp=mdp, raw_sets=raw))
    assert stays.verdict == tried.verdict == "unadaptable"
    assert stays.verdict_reason.endswith("; 0 of the participant's 2 demonstrations reach a goal")
    assert tried.verdict_reason.endswith("; 1 of the participant's 3 demonstrations reach a goal")
    assert verdict_of(alpha=0.5, beta=0.2, options=StudyOptions(), demonstrations_completing=(0, 2))[1] is None


def test_the_undefined_cases_come_before_completion():
    options = StudyOptions()
    assert verdict_of(alpha=0.5, beta=0.2, options=options, completes=False)[0] == "unadaptable"
    assert verdict_of(alpha=0.5, beta=1.5, options=options, completes=False)[0] == "undefined"
    assert verdict_of(alpha=1.5, beta=0.2, options=options, completes=False)[0] == "undefined"
    unknown = StudyOptions(reward_observability="unknown")
    assert verdict_of(alpha=0.5, beta=0.2, options=unknown, completes=False)[0] == "undefined"


# -- 2. π̃'s class with slip: π* is in it ----------------------------------------------------------
# From 0: "fast" reaches the goal with 0.9 (else a pit) for 10 (π*: 9), "gamble" the same for 1
# (0.9), "slow" goes to 1 and from there surely to the goal for 5 (p* = 1), "coin" reaches it with
# 0.5 for 0. The old class (completing with p*) left π* out: β 5/9; now β 0.9/9.
SLIP = tabular(
    "slip", 4, ["fast", "gamble", "slow", "coin"],
    [[0, "fast", 2, 0.9, 10.0], [0, "fast", 3, 0.1, 0.0], [0, "gamble", 2, 0.9, 1.0], [0, "gamble", 3, 0.1, 0.0],
     [0, "slow", 1, 1.0, 0.0], [0, "coin", 2, 0.5, 0.0], [0, "coin", 3, 0.5, 0.0],
     [1, "fast", 2, 1.0, 5.0], [1, "gamble", 2, 1.0, 5.0], [1, "slow", 2, 1.0, 5.0], [1, "coin", 1, 1.0, 0.0]],
    terminal=[2, 3], goal=[2], start=0, horizon=3,
)


def brute_least_ideal(spec: dict, required: float | None) -> tuple[float, float, float]:
    """(E[R(π*)], p_req, E[R(π̃)]) over every time-indexed policy, p_req the study's or the default."""
    returns, completion = time_indexed_brute_force(spec)
    if required is None:
        least, required = default_least_ideal_by_brute_force(returns, completion)
    else:
        least = float(returns[completion >= required - 1e-9].min())
    return float(returns.max()), float(required), least


@pytest.mark.parametrize("required, beta", [(None, 0.9 / 9), (1.0, 5 / 9), (0.5, 0.0)])
def test_pi_star_is_in_the_class_and_the_study_can_move_the_bar(required, beta):
    mdp = build_environment(SLIP)
    config = EvaluationConfig.from_dict({} if required is None else {"completion_probability": required})
    solution = solve(mdp=mdp, config=config)
    best, p_req, least = brute_least_ideal(SLIP, required)
    assert solution.optimal_return == pytest.approx(best) == pytest.approx(9.0)
    assert solution.completion_probability == pytest.approx(1.0)  # p*: slow
    assert solution.optimal_completion == pytest.approx(0.9)
    assert solution.required_completion == pytest.approx(p_req)
    assert solution.least_ideal_return == pytest.approx(least)
    assert solution.least_ideal_completion >= p_req - 1e-9
    assert thresholds(solution=solution, options=config.study).beta == pytest.approx(beta)
    assert least / best == pytest.approx(beta)


def test_a_required_probability_no_policy_reaches_is_refused():
    rows = [r for r in SLIP["transitions"] if r[:2] != [0, "slow"]]
    rows += [[0, "slow", 1, 0.95, 0.0], [0, "slow", 3, 0.05, 0.0]]  # p* = 0.95
    mdp = build_environment({**SLIP, "transitions": rows})
    assert solve(mdp=mdp).completion_probability == pytest.approx(0.95)
    with pytest.raises(EvaluationError, match=r"completion_probability is 0\.99, but no policy .* more than 0\.95"):
        solve(mdp=mdp, config=EvaluationConfig.from_dict({"completion_probability": 0.99}))


@pytest.mark.parametrize("value", [0, -0.1, 1.5, "high", True])
def test_completion_probability_is_checked_naming_the_key(value):
    with pytest.raises(ConfigError, match="'completion_probability' must be a number in"):
        EvaluationConfig.from_dict({"completion_probability": value})
    assert EvaluationConfig.from_dict({"completion_probability": 0.25}).study.completion_probability == 0.25


def slip_worlds() -> list[dict]:
    """Small stochastic worlds with a pit, so that some policies complete less than others."""
    return [random_world(seed, n_states=5, n_actions=2, stochastic=True, horizon=3) for seed in range(101, 141, 2)]


def test_the_least_ideal_policy_with_slip_matches_brute_force_where_pi_star_misses_p_star():
    lagrangian = 0
    for spec in slip_worlds():
        solution = solve(mdp=build_environment(spec))
        _, p_req, least = brute_least_ideal(spec, None)
        assert solution.required_completion == pytest.approx(p_req, abs=1e-9), spec["name"]
        assert solution.least_ideal_return == pytest.approx(least, abs=1e-9), spec["name"]
        assert solution.least_ideal_return <= solution.optimal_return + 1e-9  # β ≤ 1
        lagrangian += p_req < solution.completion_probability - 1e-6
    assert lagrangian >= 5  # the worlds do exercise a class below p*


def test_a_study_s_completion_probability_gives_a_policy_of_the_class_mostly_the_brute_force_one():
    # Below π*'s probability the class is wider than the Lagrangian's hull vertices; π̃ is then
    # the best the Lagrangian and the local search find (docs/results.md): always in the class,
    # never below the brute force's minimum, and equal to it in most worlds.
    exact = total = 0
    for spec in slip_worlds():
        _, completion = time_indexed_brute_force(spec)
        for fraction in (0.5, 0.8, 0.95):
            required = fraction * float(completion.max())
            if required <= 0:
                continue
            config = EvaluationConfig.from_dict({"completion_probability": required})
            solution = solve(mdp=build_environment(spec), config=config)
            _, _, least = brute_least_ideal(spec, required)
            assert solution.least_ideal_completion >= required - 1e-9, spec["name"]
            assert solution.least_ideal_return >= least - 1e-9, spec["name"]
            total += 1
            exact += abs(solution.least_ideal_return - least) <= 1e-9
    assert total >= 40 and exact >= 0.9 * total


def test_an_optimal_policy_completes_as_required_in_the_slip_corridor():
    # The L-shaped corridor of docs/results.md: π* detours for a dime and completes less than p*.
    spec = {"kind": "coinworld", "name": "corridor", "grid": ["B..Q", "D###"], "n_coins": 1, "slip": 0.1,
            "horizon": 8, "coins": {"Q": {"name": "quarter", "value": 25}, "D": {"name": "dime", "value": 10}}}
    mdp = build_environment(spec)
    solution = solve(mdp=mdp)
    assert solution.optimal_completion < solution.completion_probability - 1e-3  # π* misses p*
    assert solution.required_completion == pytest.approx(solution.optimal_completion)
    assert solution.least_ideal_completion >= solution.required_completion - 1e-9
    assert solution.least_ideal_return <= solution.optimal_return
    strict = solve(mdp=mdp, config=EvaluationConfig.from_dict({"completion_probability": p_star(solution)}))
    assert strict.least_ideal_return > solution.least_ideal_return  # the old class: β pinned higher
    assert float(completion_probabilities(mdp=mdp, actions=solution.optimal.actions)[0]) == pytest.approx(
        solution.optimal_completion
    )


def p_star(solution) -> float:
    return min(1.0, solution.completion_probability)


def test_the_solution_keeps_its_completion_figures_when_stored():
    solution = solve(mdp=build_environment(SLIP))
    back = solution_from_arrays(solution_arrays(solution))
    assert (back.optimal_completion, back.required_completion, back.least_ideal_completion) == (
        solution.optimal_completion, solution.required_completion, solution.least_ideal_completion
    )
    old = solution_arrays(solution)
    old["returns"] = old["returns"][:5]  # stored before the rule
    assert solution_from_arrays(old).required_completion is None
    assert solution_from_arrays(old).completion_threshold == solution.completion_probability


# -- 3. probabilities compare absolutely, and γ close to 1 is exact and fast ------------------------
# "risky" loses 5e-5 into a −1000 trap: it does not complete the task with probability 1, whatever
# the discount. "wait" loops for −1 a step: the worst policy, −1/(1 − γ) = −100,000.
TRAP = tabular(
    "trap", 3, ["safe", "plain", "risky", "wait"],
    [[0, "safe", 2, 1.0, 1.0], [0, "plain", 2, 1.0, 0.0], [0, "risky", 2, 1 - 5e-5, 0.0],
     [0, "risky", 1, 5e-5, -1000.0], [0, "wait", 0, 1.0, -1.0]],
    terminal=[1, 2], goal=[2], start=0, horizon=None, discount=0.99999,
)


def test_an_action_that_loses_a_little_probability_does_not_complete_at_gamma_near_one():
    _, returns, completion = stationary_brute_force(TRAP)
    least, required = default_least_ideal_by_brute_force(returns, completion)
    assert (required, least) == (1.0, 0.0)  # plain: β 0 (risky would give −0.05)
    started = time.perf_counter()
    solution = solve(mdp=build_environment(TRAP))
    assert time.perf_counter() - started < 10.0  # was 16 CPU-minutes without finishing
    assert solution.optimal_return == pytest.approx(1.0)
    assert solution.least_ideal_return == pytest.approx(least, abs=1e-9)
    assert solution.worst_return == pytest.approx(returns.min(), rel=1e-9)
    assert solution.worst_return == pytest.approx(-1 / (1 - 0.99999), rel=1e-9)
    assert thresholds(solution=solution, options=StudyOptions()).beta == pytest.approx(0.0, abs=1e-12)


# The loops world (tests/prefeval/test_least_ideal.py) at γ = 0.99999: its π̃ needs the search over
# stationary policies (the restricted minimum loops), whose bounds now finish by policy iteration.
SLOW_LOOPS = tabular(
    "slow-loops", 4, ["a", "b"],
    [[0, "a", 3, 1.0, 10.0], [0, "b", 1, 1.0, -1.0], [1, "a", 2, 1.0, -1.0],
     [1, "b", 1, 1.0, -1.0], [2, "a", 3, 1.0, 10.0], [2, "b", 0, 1.0, -1.0]],
    terminal=[3], start=0, horizon=None, discount=0.99999,
)


def test_the_stationary_search_at_gamma_near_one_matches_brute_force_in_seconds():
    _, returns, completion = stationary_brute_force(SLOW_LOOPS)
    least, _ = default_least_ideal_by_brute_force(returns, completion)
    started = time.perf_counter()
    solution = solve(mdp=build_environment(SLOW_LOOPS))
    assert time.perf_counter() - started < 10.0
    assert solution.least_ideal_return == pytest.approx(least, abs=1e-6)
    assert solution.worst_return == pytest.approx(returns.min(), rel=1e-9)
    assert solution.optimal_return == pytest.approx(returns.max(), abs=1e-9)


def test_policy_evaluation_without_a_horizon_is_exact():
    # Against dense linear algebra, for every stationary policy of a stochastic world at γ 0.999.
    spec = {**random_world(3, n_states=6, n_actions=2, stochastic=True, horizon=None), "discount": 0.999}
    mdp = build_environment(spec)
    policies, returns, completion = stationary_brute_force(spec)
    actions = torch.as_tensor(policies.T[None], dtype=torch.int8)  # [1, S, N]
    assert evaluate_policy(mdp=mdp, actions=actions).numpy() == pytest.approx(returns, abs=1e-8)
    assert completion_probabilities(mdp=mdp, actions=actions).numpy() == pytest.approx(completion, abs=1e-12)
    # A stochastic policy: the uniform one, against the dense solve of its mean transitions.
    P, R, start, _, _ = dense(spec)
    values = np.linalg.solve(np.eye(len(start)) - spec["discount"] * P.mean(axis=1), R.mean(axis=1))
    uniform = torch.full((1, mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions, dtype=torch.float64)
    assert float(evaluate_policy(mdp=mdp, policy=uniform)[0]) == pytest.approx(float(start @ values), abs=1e-9)


def test_a_world_without_goals_completes_with_every_policy():
    spec = {**SLOW_LOOPS, "goal": [], "discount": 0.9}
    mdp = build_environment(spec)
    actions = torch.zeros(1, mdp.n_states, 3, dtype=torch.int8)
    assert completion_probabilities(mdp=mdp, actions=actions).tolist() == [1.0, 1.0, 1.0]
    solution = solve(mdp=mdp)
    assert (solution.required_completion, solution.completion_probability) == (1.0, 1.0)


# -- 4. numbers ----------------------------------------------------------------------------------
ROUNDED_ZERO = tabular(
    # The only way to the goal earns 0.1, 0.2 and −0.3: exactly 0, 5.55e-17 in floating point.
    "rounded-zero", 4, ["on", "stay"],
    [[0, "on", 1, 1.0, 0.1], [0, "stay", 0, 1.0, -0.7], [1, "on", 2, 1.0, 0.2], [1, "stay", 1, 1.0, -0.7],
     [2, "on", 3, 1.0, -0.3], [2, "stay", 2, 1.0, -0.7]],
    terminal=[3], start=0, horizon=3,
)


def test_an_optimum_that_is_zero_up_to_rounding_is_refused_naming_it():
    solution = solve(mdp=build_environment(ROUNDED_ZERO))
    assert 0 < solution.optimal_return < 1e-15  # 0.1 + 0.2 − 0.3 in floating point
    with pytest.raises(EvaluationError, match=r"optimal_return is 5\.55\d*e-17.*score: normalized"):
        thresholds(solution=solution, options=StudyOptions())
    with pytest.raises(EvaluationError, match="optimal_return"):
        scoring(optimal_return=0.1 + 0.2 - 0.3, least_ideal_return=0.0, worst_return=-0.7, options=StudyOptions())
    # Rewards that are all tiny are still scored: the tolerance is relative to the returns.
    tiny = scoring(optimal_return=3e-12, least_ideal_return=1e-12, worst_return=-2e-12, options=StudyOptions())
    assert tiny.beta == pytest.approx(1 / 3)
    assert thresholds(solution=solution, options=StudyOptions(score="normalized")).optimal_return == (
        solution.optimal_return
    )


@pytest.mark.parametrize("alpha, beta", [(math.nan, 0.5), (0.5, math.nan), (math.nan, math.nan), (-math.inf, 0.5)])
def test_a_non_finite_alpha_or_beta_is_undefined_with_the_reason(alpha, beta):
    verdict, reason = verdict_of(alpha=alpha, beta=beta, options=StudyOptions())
    assert verdict == "undefined"
    assert ("β" in reason) if not math.isfinite(beta) else ("α" in reason)
    assert "not finite" in reason


def test_the_alpha_above_one_reason_shows_the_digits():
    verdict, reason = verdict_of(alpha=1.000002, beta=0.5, options=StudyOptions())
    assert verdict == "undefined" and "α = 1.000002 > 1" in reason
    verdict, reason = verdict_of(alpha=0.5, beta=1.0000031, options=StudyOptions())
    assert verdict == "undefined" and "β = 1.0000031 > 1" in reason
