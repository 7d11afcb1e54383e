"""The evaluation pipeline (thesis figure 3.3) and its verdict.

    M ──► planning ──► π*, π̃, β = E[R(π̃)] / E[R(π*)]                       (eq. 3.1)
    D ──► Deep MaxEnt IRL ──► R̂ ──► planning ──► π̂, α = E[R(π̂)] / E[R(π*)]   (eq. 3.2)
    verdict: adaptable iff β ≤ α (≤ 1)

``solve`` computes the environment's side once; ``evaluate`` learns every participant of a
batch together and scores each one. All expectations are exact.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from prefeval.configuration import config_from_dict, config_to_dict, read_yaml
from prefeval.demonstrations import DemonstrationSet
from prefeval.errors import ConfigError, EvaluationError
from prefeval.irl import IRLConfig, TrainingCurve, learn_rewards
from prefeval.mdp import TabularMDP
from prefeval.planning import (
    EnvironmentSolution,
    action_sequence,
    arrival_reward,
    evaluate_policy,
    solve_environment,
    value_iteration,
)
from prefeval.qlearning import QLearningConfig, q_learning
from prefeval.threads import threads_for

OBSERVABILITY = ("full", "partial", "unknown")
SCORES = ("ratio", "normalized")
SOLVERS = ("value_iteration", "q_learning")
COMPARISON_TOLERANCE = 1e-9
"""α and β are compared with this slack, so that α = β counts as adaptable."""


@dataclass(frozen=True)
class StudyOptions:
    """What the study says about its participants and its threshold (thesis 3.1, 6.3)."""

    reward_observability: str = "full"
    """full | partial | unknown: what participants were told of R."""
    beta: float | None = None
    """A fixed β instead of eq. 3.1."""
    score: str = "ratio"
    """ratio (eq. 3.1 / 3.2) | normalized: (x − worst) / (best − worst)."""
    pad_with_stay: bool = False
    """Accept trajectories that stop early by padding them with Stay."""

    def check(self) -> None:
        if self.reward_observability not in OBSERVABILITY:
            raise ConfigError(
                f"'reward_observability' must be one of {', '.join(OBSERVABILITY)}, got {self.reward_observability!r}"
            )
        if self.score not in SCORES:
            raise ConfigError(f"'score' must be one of {', '.join(SCORES)}, got {self.score!r}")
        if self.beta is not None and (not isinstance(self.beta, (int, float)) or isinstance(self.beta, bool)):
            raise ConfigError(f"'beta' must be a number or null, got {self.beta!r}")


@dataclass(frozen=True)
class EvaluationConfig:
    """Everything an evaluation can be told; every field has a working default."""

    irl: IRLConfig = field(default_factory=IRLConfig)
    solver: str = "value_iteration"
    """Planner for π* and π̂: value_iteration (exact) | q_learning (thesis Algorithm 1)."""
    q_learning: QLearningConfig = field(default_factory=QLearningConfig)
    study: StudyOptions = field(default_factory=StudyOptions)

    STUDY_KEYS = ("reward_observability", "beta", "score", "pad_with_stay")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "EvaluationConfig":
        """Keys: ``irl``, ``solver``, ``q_learning`` and the study options at the top level."""
        data = dict(data or {})
        allowed = {"irl", "solver", "q_learning", *cls.STUDY_KEYS}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ConfigError(f"unknown configuration key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
        solver = data.get("solver", "value_iteration")
        if solver not in SOLVERS:
            raise ConfigError(f"'solver' must be one of {', '.join(SOLVERS)}, got {solver!r}")
        options = StudyOptions(**{k: data[k] for k in cls.STUDY_KEYS if k in data})
        options.check()
        if options.beta is not None:
            options = dataclasses.replace(options, beta=float(options.beta))
        return cls(
            irl=IRLConfig.from_dict(data.get("irl")),
            solver=solver,
            q_learning=QLearningConfig.from_dict(data.get("q_learning")),
            study=options,
        )

    @classmethod
    def load(cls, path: str | Path) -> "EvaluationConfig":
        data = read_yaml(path, what="configuration")
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        out = {"irl": config_to_dict(self.irl), "solver": self.solver, "q_learning": config_to_dict(self.q_learning)}
        out.update(config_to_dict(self.study))
        return out


@dataclass(frozen=True)
class Evaluation:
    """Every figure of the DESIGN.md evaluation rules for one participant."""

    participant: str
    metadata: dict[str, Any]
    optimal_return: float
    least_ideal_return: float
    beta: float
    learned_return: float
    alpha: float
    verdict: str
    """adaptable | unadaptable | undefined."""
    preference_case: str
    """no_preference | tie_breaking | new_ties | undefined (thesis 3.1)."""
    has_ties: bool
    ties: list[dict[str, Any]]
    """[{step, state, actions}] optimal-value ties of R in states optimal play reaches."""
    demonstration_returns: list[float]
    """Each trajectory's own return under R."""
    demonstrations_optimal: bool
    """Every demonstrated action is optimal under R where it was taken."""
    evd: float
    """Expected value difference of π̂ (Levine et al. 2011): E[R(π*)] − E[R(π̂)]."""
    learned_reward: np.ndarray
    """[S] R̂ per state."""
    learned_policy: np.ndarray
    """[T, S] int8 π̂, time-indexed (T = horizon) or stationary (T = 1)."""
    training_curve: TrainingCurve
    iterations: int
    converged: bool
    optimal_actions: list[str] | None
    learned_actions: list[str] | None
    score: str = "ratio"

    def summary(self) -> dict[str, Any]:
        """The figures as plain JSON values (no per-state arrays)."""
        return {
            "participant": self.participant,
            "metadata": self.metadata,
            "optimal_return": self.optimal_return,
            "least_ideal_return": self.least_ideal_return,
            "beta": self.beta,
            "learned_return": self.learned_return,
            "alpha": self.alpha,
            "verdict": self.verdict,
            "preference_case": self.preference_case,
            "has_ties": self.has_ties,
            "ties": self.ties,
            "demonstration_returns": self.demonstration_returns,
            "demonstrations_optimal": self.demonstrations_optimal,
            "evd": self.evd,
            "score": self.score,
            "iterations": self.iterations,
            "converged": self.converged,
            "final_loss": self.training_curve.loss[-1] if self.training_curve.loss else None,
            "final_visitation_gap": self.training_curve.visitation_gap[-1] if self.training_curve.visitation_gap else None,
            "optimal_actions": self.optimal_actions,
            "learned_actions": self.learned_actions,
        }


def solve(*, mdp: TabularMDP, config: EvaluationConfig = EvaluationConfig()) -> EnvironmentSolution:
    """The environment's side of the pipeline: π*, π̃, their returns and the ties."""
    optimal_actions = None
    if config.solver == "q_learning":
        optimal_actions = q_learning(mdp=mdp, config=config.q_learning).actions[:, :, None]
    return solve_environment(mdp=mdp, optimal_actions=optimal_actions)


def thresholds(*, solution: EnvironmentSolution, options: StudyOptions) -> tuple[Callable[[float], float], float]:
    """The score of a return (α's formula) and β, by the study's score mode."""
    best, floor = solution.optimal_return, solution.worst_return
    if options.score == "ratio":
        if best <= 0:
            raise EvaluationError(
                f"optimal_return is {best:g} (≤ 0), so α = E[R(π̂)] / E[R(π*)] means nothing; "
                "use 'score: normalized' for this environment"
            )
        score = lambda value: value / best  # eq. 3.1, 3.2
    else:
        if best - floor <= COMPARISON_TOLERANCE * max(1.0, abs(best)):
            raise EvaluationError(f"every policy has the same expected return ({best:g}); nothing can be scored")
        score = lambda value: (value - floor) / (best - floor)
    beta = options.beta if options.beta is not None else score(solution.least_ideal_return)
    return score, float(beta)


def verdict_of(*, alpha: float, beta: float, options: StudyOptions) -> str:
    if options.reward_observability == "unknown":
        return "undefined"  # thesis 3.1.3: no preference can be read without R
    return "adaptable" if alpha >= beta - COMPARISON_TOLERANCE else "unadaptable"


def preference_case_of(*, demonstrations_optimal: bool, has_ties: bool, options: StudyOptions) -> str:
    if options.reward_observability == "unknown":
        return "undefined"
    if not demonstrations_optimal:
        return "new_ties"  # case 2b: the participant's R̄ made ties R does not have
    return "tie_breaking" if has_ties else "no_preference"  # case 2a / definition 1


def evaluate(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: EvaluationConfig = EvaluationConfig(),
    solution: EnvironmentSolution | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Evaluation]:
    """Evaluate every demonstration set on ``mdp``; their IRL runs as one batch."""
    with threads_for(mdp.n_states * mdp.n_actions * max(1, len(demonstrations))):
        return _evaluate(mdp, demonstrations, config, solution, progress)


def _evaluate(mdp, demonstrations, config, solution, progress) -> list[Evaluation]:
    solution = solution if solution is not None else solve(mdp=mdp, config=config)
    score, beta = thresholds(solution=solution, options=config.study)
    results = learn_rewards(mdp=mdp, demonstrations=demonstrations, config=config.irl, progress=progress)
    if not results:
        return []
    learned_reward = torch.as_tensor(np.stack([r.learned_reward for r in results], axis=1))
    if config.solver == "q_learning":
        learned_actions = torch.stack(
            [q_learning(mdp=mdp, config=config.q_learning, state_reward=r.learned_reward).actions for r in results],
            dim=-1,
        )
    else:  # greedy and time-indexed under R̂, ties to the lowest action index
        learned_actions = value_iteration(mdp=mdp, expected_reward=arrival_reward(mdp, learned_reward)).actions
    learned_returns = evaluate_policy(mdp=mdp, actions=learned_actions)

    best = solution.optimal.best[..., 0].numpy()  # [T, S, A]
    ties = [
        {"step": int(t), "state": int(s), "actions": [mdp.action_names[a] for a in np.flatnonzero(acts)]}
        for t, s, acts in zip(solution.ties.steps, solution.ties.states, solution.ties.actions)
    ]
    optimal_actions = action_sequence(mdp=mdp, actions=solution.optimal.actions)
    evaluations = []
    for p, (demo, result) in enumerate(zip(demonstrations, results)):
        learned_return = float(learned_returns[p])
        alpha = float(score(learned_return))
        if not math.isfinite(alpha):
            raise EvaluationError(f"participant {demo.participant}: α is not finite")
        optimal = all(
            bool(best[np.minimum(np.arange(len(t)), best.shape[0] - 1), t.states[:-1], t.actions].all())
            for t in demo.trajectories
        )
        policy = learned_actions[:, :, p]
        evaluations.append(
            Evaluation(
                participant=demo.participant,
                metadata=dict(demo.metadata),
                optimal_return=solution.optimal_return,
                least_ideal_return=solution.least_ideal_return,
                beta=beta,
                learned_return=learned_return,
                alpha=alpha,
                verdict=verdict_of(alpha=alpha, beta=beta, options=config.study),
                preference_case=preference_case_of(
                    demonstrations_optimal=optimal, has_ties=solution.has_ties, options=config.study
                ),
                has_ties=solution.has_ties,
                ties=ties,
                demonstration_returns=[float(v) for v in demo.true_returns(mdp)],
                demonstrations_optimal=optimal,
                evd=solution.optimal_return - learned_return,
                learned_reward=result.learned_reward,
                learned_policy=policy.numpy().astype(np.int8),
                training_curve=result.curve,
                iterations=result.iterations,
                converged=result.converged,
                optimal_actions=optimal_actions,
                learned_actions=action_sequence(mdp=mdp, actions=policy),
                score=config.study.score,
            )
        )
    return evaluations
