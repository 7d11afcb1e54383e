"""The solution of an environment: everything about M that does not depend on a participant,
π* and π̃ with their exact returns, the ties of R and the probabilities of completing the task
(docs/design.md, evaluation rules), solved once per MDP and stored as arrays.

The algorithms are in prefeval.planning and prefeval.least_ideal; this module only combines
them, so neither of those imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from prefeval import stationary
from prefeval.errors import EvaluationError
from prefeval.least_ideal import least_ideal_policy
from prefeval.mdp import TabularMDP
from prefeval.planning import (
    PlanningResult,
    Ties,
    completion_probabilities,
    evaluate_policy,
    find_ties,
    value_iteration,
)
from prefeval.stationary import PROBABILITY_TOLERANCE
from prefeval.threads import threads_for


@dataclass(frozen=True)
class EnvironmentSolution:
    """Everything about M that does not depend on a participant (computed once per MDP)."""

    optimal: PlanningResult
    optimal_return: float
    least_ideal: PlanningResult
    least_ideal_return: float
    worst_return: float
    """The lowest expected return of any policy (the floor of ``score: normalized``)."""
    completion_probability: float
    """The highest achievable probability of completing the task, p* (1.0 without goal states)."""
    ties: Ties
    exact_optimal_return: float | None = None
    """E[R] of the exact optimum; differs from ``optimal_return`` only for a non-exact π*."""
    optimal_completion: float | None = None
    """π*'s own probability of completing the task (None: a solution stored before it was kept)."""
    required_completion: float | None = None
    """p_req: the probability of completing that puts a policy in π̃'s class and that π̂ must
    reach for a verdict of adaptable; by default the lowest of π*'s and of every other optimal
    policy's (p* where that is 0), else the study's ``completion_probability``. None: a solution stored before the
    rule, whose π̃ kept p* (``completion_probability``). Of the exact optimum's policies even for
    a Q-learning π*, which may complete less."""
    least_ideal_completion: float | None = None
    """π̃'s probability of completing the task (at least ``required_completion``)."""

    @property
    def optimality_gap(self) -> float:
        """Exact E[R(π*)] minus the solver's (0 for value iteration)."""
        exact = self.optimal_return if self.exact_optimal_return is None else self.exact_optimal_return
        return exact - self.optimal_return

    @property
    def has_ties(self) -> bool:
        return len(self.ties) > 0

    @property
    def completion_threshold(self) -> float:
        """``required_completion``, or p* for a solution stored before it."""
        return self.completion_probability if self.required_completion is None else self.required_completion


def solve_environment(
    *, mdp: TabularMDP, optimal_actions: torch.Tensor | None = None, completion_probability: float | None = None
) -> EnvironmentSolution:
    """π*, π̃ and their exact returns (docs/design.md and docs/results.md, evaluation rules).

    ``optimal_actions`` replaces π* by another solver's policy (Q-learning); the ties and the
    least ideal policy always come from exact dynamic programming. ``completion_probability``
    (the study's) is the probability of completing the task that puts a policy in π̃'s class;
    None: the exact π*'s own, or where R's ties let optimal policies complete with different
    probabilities the lowest of them, so every optimal policy, π* included, is in the class (a
    Q-learning π* may fall outside it). Where that is 0 (no optimal policy ever reaches a goal:
    R does not reward the task) it is p*, the highest achievable, as before the rule: the task
    is still to complete, and a deterministic world keeps exactly its π̃ and β. Probabilities
    compare with the absolute PROBABILITY_TOLERANCE. Raises EvaluationError for a
    ``completion_probability`` above what any policy achieves.
    """
    with threads_for(mdp.n_states * mdp.n_actions):
        return _solve_environment(mdp, optimal_actions, completion_probability)


def _solve_environment(
    mdp: TabularMDP, optimal_actions: torch.Tensor | None, completion_probability: float | None
) -> EnvironmentSolution:
    tensors = mdp.tensors(torch.float64)
    optimal = value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, keep_best=True)
    assert optimal.best is not None  # keep_best
    exact_best = optimal.best
    exact_optimal_return = float(evaluate_policy(mdp=mdp, actions=optimal.actions)[0])
    optimal_return = exact_optimal_return
    if optimal_actions is not None:
        optimal = PlanningResult(values=optimal.values, actions=optimal_actions, best=optimal.best)
        optimal_return = float(evaluate_policy(mdp=mdp, actions=optimal.actions)[0])
    optimal_completion = float(completion_probabilities(mdp=mdp, actions=optimal.actions)[0])

    if not mdp.goal.any():  # every policy completes: π̃ is the minimum over all of them
        completion = required = 1.0
        least_ideal = least_ideal_policy(mdp=mdp, allowed=None)
    else:
        completion, allowed = _highest_completion(mdp)
        # Of the exact optimum's policies: a Q-learning π* that fails the task must not lower the bar.
        default = _lowest_optimal_completion(mdp, exact_best[..., 0])
        if default <= PROBABILITY_TOLERANCE:  # R does not reward the task at all: it is still the task
            default = completion
        required = default if completion_probability is None else float(completion_probability)
        if required > completion + PROBABILITY_TOLERANCE:
            raise EvaluationError(
                f"completion_probability is {required:.10g}, but no policy of {mdp.name!r} completes the task "
                f"with more than {completion:.10g}; lower it, or leave it out (π*'s own, {default:.10g})"
            )
        least_ideal = least_ideal_policy(
            mdp=mdp,
            allowed=allowed,
            required=None if required >= completion - PROBABILITY_TOLERANCE else required,
            incumbent=optimal.actions if optimal_completion >= required - PROBABILITY_TOLERANCE else None,
        )
        del allowed  # [T, S, A] bool, 0.3 GB at 10^6 states: not held through the rest of the solve
    least_ideal_return = float(evaluate_policy(mdp=mdp, actions=least_ideal.actions)[0])
    least_ideal_completion = float(completion_probabilities(mdp=mdp, actions=least_ideal.actions)[0])
    worst = value_iteration(mdp=mdp, expected_reward=tensors.expected_reward, maximize=False)
    worst_return = float(evaluate_policy(mdp=mdp, actions=worst.actions)[0])
    return EnvironmentSolution(
        optimal=optimal,
        optimal_return=optimal_return,
        least_ideal=least_ideal,
        least_ideal_return=least_ideal_return,
        worst_return=worst_return,
        completion_probability=completion,
        ties=find_ties(mdp=mdp, best=exact_best[..., 0]),
        exact_optimal_return=exact_optimal_return,
        optimal_completion=optimal_completion,
        required_completion=required,
        least_ideal_completion=least_ideal_completion,
    )


def _highest_completion(mdp: TabularMDP) -> tuple[float, torch.Tensor]:
    """(p*, [T, S, A] bool: the actions that keep the highest achievable probability of
    completing, within the absolute PROBABILITY_TOLERANCE), exactly: backward induction with a
    horizon, policy iteration on sparse solves without one."""
    tensors = mdp.tensors(torch.float64)
    if mdp.finite_horizon:
        success = value_iteration(  # the probability of completing: the value of tensors.goal_reward
            mdp=mdp, expected_reward=tensors.goal_reward, keep_best=True, discount=1.0,
            tie_tolerance=PROBABILITY_TOLERANCE,
        )
        assert success.best is not None  # keep_best
        return float(success.start_values(tensors)[0]), success.best[..., 0]
    values, _ = stationary.optimal_reach(mdp=mdp)
    q = stationary.completion_q(mdp=mdp, values=values)
    allowed = q >= values[:, None] - PROBABILITY_TOLERANCE
    return float(mdp.start @ values), torch.as_tensor(allowed)[None]


def _lowest_optimal_completion(mdp: TabularMDP, best: torch.Tensor) -> float:
    """The lowest probability of completing over the policies optimal under R (``best`` [T, S, A])."""
    tensors = mdp.tensors(torch.float64)
    if mdp.finite_horizon:
        lowest = value_iteration(
            mdp=mdp, expected_reward=tensors.goal_reward, maximize=False, allowed=best, discount=1.0
        )
        return float(lowest.start_values(tensors)[0])
    values, _ = stationary.optimal_reach(mdp=mdp, allowed=best[0].numpy(), maximize=False)
    return float(mdp.start @ values)


def solution_arrays(solution: EnvironmentSolution) -> dict[str, np.ndarray]:
    """Every array and figure of a solution, for storing it (``solution_from_arrays`` reads it back)."""
    assert solution.optimal.best is not None  # solve_environment keeps it
    return {
        "optimal_values": solution.optimal.values.numpy(),
        "optimal_actions": solution.optimal.actions.numpy(),
        "optimal_best": solution.optimal.best.numpy(),
        "least_ideal_values": solution.least_ideal.values.numpy(),
        "least_ideal_actions": solution.least_ideal.actions.numpy(),
        "returns": np.array(
            [
                solution.optimal_return, solution.least_ideal_return, solution.worst_return,
                solution.completion_probability, solution.optimal_return + solution.optimality_gap,
                *(
                    math.nan if x is None else x
                    for x in (
                        solution.optimal_completion, solution.required_completion, solution.least_ideal_completion
                    )
                ),
            ]
        ),
        "tie_steps": solution.ties.steps,
        "tie_states": solution.ties.states,
        "tie_actions": solution.ties.actions,
    }


def solution_from_arrays(arrays: dict[str, np.ndarray]) -> EnvironmentSolution:
    returns = [float(v) for v in arrays["returns"]]
    optimal_return, least_ideal_return, worst_return, completion = returns[:4]
    exact_optimal_return = returns[4] if len(returns) > 4 else optimal_return  # stored before the gap was kept
    # Stored before the completion rule: None (the verdict then requires p*, as π̃ did).
    optimal_completion, required_completion, least_ideal_completion = (
        None if len(returns) <= i or math.isnan(returns[i]) else returns[i] for i in (5, 6, 7)
    )
    return EnvironmentSolution(
        optimal=PlanningResult(
            values=torch.as_tensor(arrays["optimal_values"]),
            actions=torch.as_tensor(arrays["optimal_actions"]),
            best=torch.as_tensor(arrays["optimal_best"]),
        ),
        optimal_return=optimal_return,
        least_ideal=PlanningResult(
            values=torch.as_tensor(arrays["least_ideal_values"]),
            actions=torch.as_tensor(arrays["least_ideal_actions"]),
            best=None,
        ),
        least_ideal_return=least_ideal_return,
        worst_return=worst_return,
        completion_probability=completion,
        ties=Ties(steps=arrays["tie_steps"], states=arrays["tie_states"], actions=arrays["tie_actions"]),
        exact_optimal_return=exact_optimal_return,
        optimal_completion=optimal_completion,
        required_completion=required_completion,
        least_ideal_completion=least_ideal_completion,
    )
