"""The evaluation pipeline (thesis figure 3.3) and its verdict.

    M ──► planning ──► π*, π̃, β = E[R(π̃)] / E[R(π*)]                       (eq. 3.1)
    D ──► Deep MaxEnt IRL ──► R̂ ──► planning ──► π̂, α = E[R(π̂)] / E[R(π*)]   (eq. 3.2)
    verdict: adaptable iff π̂ completes the task and β ≤ α (≤ 1), for every π̂ the data allow

π̂ is not one policy where R̂'s optimal actions tie or the learner's seed decides: R̂ is learned
from ``seed_ensemble`` seeds in one batch, and α's interval [alpha_min, alpha_max] covers every
policy optimal under each seed's R̂ (``planning.greedy_set_extremes``); the verdict is
``depends`` where that interval straddles β (docs/results.md, identifiability).

R̂ comes from the participant's demonstrations (``learner: demonstrations``), its pairwise
comparisons (``comparisons``: a Bradley–Terry ensemble, prefeval.comparisons) or both at once
(``both``: one reward on the demonstration likelihood plus the comparison loss, as DemPref,
Palan et al. 2019, and Bıyık et al. 2022); everything after R̂ is the same for the three. R̂ is
r(s), r(s, a) or r(s, a, s′) (``reward_inputs``, prefeval.rewards); planning reads each as
one expected reward per step (``planning_reward``).

``solve`` computes the environment's side once; ``evaluate`` learns every participant of a
batch together and scores each one. All expectations are exact.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prefeval.comparisons import ComparisonConfig, learn_from_comparisons, return_weights
from prefeval.configuration import (
    DEFAULT_SEED_ENSEMBLE,
    LEARNERS,
    MAX_SEED_ENSEMBLE,
    SOLVERS,
    STUDY_FILE_KEYS,
    config_to_dict,
    read_yaml,
)
from prefeval.demonstrations import (
    DemonstrationSet,
    Trajectory,
    check_learner_input,
    true_return,
)
from prefeval.errors import ConfigError, EvaluationError, NonFiniteError, unknown_keys
from prefeval.irl import IRLConfig, TrainingCurve, learn_rewards
from prefeval.limits import largest_number
from prefeval.mdp import TabularMDP
from prefeval.planning import (
    TIE_TOLERANCE,
    PlanningResult,
    action_sequence,
    completion_probabilities,
    distinct_actions,
    evaluate_policy,
    greedy_set_extremes,
    state_occupancy,
    value_iteration,
)
from prefeval.qlearning import QLearningConfig, q_learning
from prefeval.record import Evaluation as Evaluation  # declared there, torch-free; imported from here too
from prefeval.rewards import check_reward_inputs, expected_reward, slot_reward
from prefeval.solution import EnvironmentSolution, solve_environment
from prefeval.threads import threads_for
from prefeval.verdict import Scoring, StudyOptions, preference_case_of, scoring, verdict_of_set


@dataclass(frozen=True)
class EvaluationConfig:
    """Everything an evaluation can be told; every field has a working default."""

    irl: IRLConfig = field(default_factory=IRLConfig)
    solver: str = "value_iteration"
    """Planner for π* and π̂: value_iteration (exact) | q_learning (thesis Algorithm 1)."""
    q_learning: QLearningConfig = field(default_factory=QLearningConfig)
    study: StudyOptions = field(default_factory=StudyOptions)
    learner: str = "demonstrations"
    """What R̂ is learned from: demonstrations (Deep MaxEnt IRL) | comparisons (Bradley–Terry
    ensemble) | both (one reward on the demonstration likelihood plus the comparison loss)."""
    comparisons: ComparisonConfig = field(default_factory=ComparisonConfig)
    """How R̂ is learned from comparisons (learner comparisons or both)."""
    seed_ensemble: int = DEFAULT_SEED_ENSEMBLE
    """R̂ is learned this many times, from the learner's seed and the next ones; α's interval and
    the verdict take every one into account (docs/results.md, identifiability). 1: the seed alone."""
    reward_inputs: str = "state"
    """What R̂ is a function of (prefeval.rewards): state r(s′) paid on arrival | state_action
    r(s, a) | transition r(s, a, s′); the same for every learner."""

    STUDY_KEYS = StudyOptions.KEYS
    KEYS = ("irl", "solver", "q_learning", "learner", "comparisons", "reward_inputs", "seed_ensemble", *STUDY_KEYS)
    """The keys of a configuration mapping (a study file has ``STUDY_FILE_KEYS`` besides)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, *, study_file: bool = False) -> EvaluationConfig:
        """Keys: ``irl``, ``solver``, ``q_learning``, ``learner``, ``comparisons``,
        ``reward_inputs`` and the study options at the top level; ``study_file``: the study
        file's own keys (``STUDY_FILE_KEYS``) are allowed too, and left to the study's reader."""
        data = dict(data or {})
        allowed = {*cls.KEYS, *(STUDY_FILE_KEYS if study_file else ())}
        unknown = sorted(set(data) - allowed, key=str)
        if unknown:
            raise ConfigError(f"{unknown_keys(unknown, allowed)}; allowed: {', '.join(sorted(allowed))}")
        data = {k: v for k, v in data.items() if k not in STUDY_FILE_KEYS}
        solver = data.get("solver", "value_iteration")
        if solver not in SOLVERS:
            raise ConfigError(f"'solver' must be one of {', '.join(SOLVERS)}, got {solver!r}")
        learner = data.get("learner", "demonstrations")
        if learner not in LEARNERS:
            raise ConfigError(f"'learner' must be one of {', '.join(LEARNERS)}, got {learner!r}")
        if "comparisons" in data and learner == "demonstrations":
            raise ConfigError(
                "'comparisons' settings are read only by learner comparisons or both; "
                "add 'learner: comparisons' (or both), or remove them"
            )
        comparisons = data.get("comparisons")
        if comparisons is not None and not isinstance(comparisons, dict):
            raise ConfigError(f"'comparisons' must be a mapping, got {comparisons!r}")
        seed_ensemble = data.get("seed_ensemble", DEFAULT_SEED_ENSEMBLE)
        whole = isinstance(seed_ensemble, int) and not isinstance(seed_ensemble, bool)
        if not whole or not 1 <= seed_ensemble <= MAX_SEED_ENSEMBLE:
            raise ConfigError(
                f"'seed_ensemble' must be a whole number from 1 to {MAX_SEED_ENSEMBLE}, got {seed_ensemble!r}"
            )
        options = StudyOptions(**{k: data[k] for k in cls.STUDY_KEYS if k in data})
        options.check()
        options = dataclasses.replace(
            options,
            beta=None if options.beta is None else float(options.beta),
            verdict_tolerance=float(options.verdict_tolerance),
            max_optimality_gap=float(options.max_optimality_gap),
            completion_probability=None if options.completion_probability is None
            else float(options.completion_probability),
        )
        return cls(
            irl=IRLConfig.from_dict(data.get("irl")),
            solver=solver,
            q_learning=QLearningConfig.from_dict(data.get("q_learning")),
            study=options,
            learner=learner,
            comparisons=ComparisonConfig.from_dict(comparisons),
            seed_ensemble=seed_ensemble,
            reward_inputs=check_reward_inputs(data.get("reward_inputs", "state")),
        )

    def check_environment(self, spec: dict[str, Any]) -> None:
        """Refuse, before anything runs, study options that do not fit the world (a ``known``
        that names terms the world does not have, or misses some)."""
        if self.study.reward_observability == "partial":
            from prefeval.observability import parse_knowledge

            parse_knowledge(known=self.study.known or {}, spec=spec)

    @classmethod
    def load(cls, path: str | Path) -> EvaluationConfig:
        """An evaluation configuration file, or a study file (its name, description and
        environment aside: the same file ``prefeval simulate --config`` and ``study create`` read)."""
        data = read_yaml(path, what="configuration")
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: a configuration must be a mapping")
        try:
            return cls.from_dict(data, study_file=True)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "irl": config_to_dict(self.irl), "solver": self.solver, "q_learning": config_to_dict(self.q_learning)
        }
        out.update(config_to_dict(self.study))
        out["seed_ensemble"] = self.seed_ensemble
        out["reward_inputs"] = self.reward_inputs  # both always: a missing key means what studies before them used
        if self.learner != "demonstrations":
            out["learner"] = self.learner
            out["comparisons"] = config_to_dict(self.comparisons)
        return out


def solve(*, mdp: TabularMDP, config: EvaluationConfig = EvaluationConfig()) -> EnvironmentSolution:
    """The environment's side of the pipeline: π*, π̃, their returns and the ties.

    A Q-learning π* is always compared with the exact optimum; one further from it than the
    study's ``max_optimality_gap`` (relative) is refused, saying what to change.
    """
    optimal_actions = None
    if config.solver == "q_learning":
        optimal_actions = q_learning(mdp=mdp, config=config.q_learning).actions[:, :, None]
    solution = solve_environment(
        mdp=mdp, optimal_actions=optimal_actions, completion_probability=config.study.completion_probability
    )
    exact = solution.optimal_return + solution.optimality_gap
    allowed = config.study.max_optimality_gap * max(abs(exact), 1e-12)
    if solution.optimality_gap > allowed:
        q = config.q_learning
        raise EvaluationError(
            f"Q-learning's π* returns {solution.optimal_return:.6g} where the optimum is {exact:.6g} "
            f"(optimality_gap {solution.optimality_gap:.6g}, {solution.optimality_gap / max(abs(exact), 1e-12):.2%} "
            f"> max_optimality_gap {config.study.max_optimality_gap:.2%}): "
            f"raise q_learning.episodes (now {q.episodes}), "
            f"tune q_learning.learning_rate (now {q.learning_rate:g}) or epsilon (now {q.epsilon:g}), "
            "or use solver: value_iteration"
        )
    return solution


def thresholds(*, solution: EnvironmentSolution, options: StudyOptions) -> Scoring:
    """α's scoring and β for the study's score mode (eq. 3.1, 3.2)."""
    return scoring(
        optimal_return=solution.optimal_return,
        least_ideal_return=solution.least_ideal_return,
        worst_return=solution.worst_return,
        options=options,
    )


def check_finite_solution(
    *, solution: EnvironmentSolution, scored: Scoring, spec: dict[str, Any] | None = None
) -> None:
    """Refuse a solution whose returns or β are not finite: a study on it could store nothing.

    Finite rewards can still overflow summed over a horizon (``stay_penalty: 1e308``); the
    message names the figure and the largest number of ``spec``, the likely culprit.
    """
    figures = (
        ("optimal_return", solution.optimal_return),
        ("least_ideal_return", solution.least_ideal_return),
        ("worst_return", solution.worst_return),
        ("optimality_gap", solution.optimality_gap),
        ("beta", scored.beta),
    )
    bad = [(name, value) for name, value in figures if not math.isfinite(value)]
    if not bad:
        return
    name, value = bad[0]
    culprit = largest_number(spec) if spec is not None else None
    if culprit is not None and abs(culprit[1]) >= 1e100:
        cause = f"{culprit[0]} {culprit[1]:g} overflows"
    else:
        cause = "the environment's rewards overflow summed over an episode"
    raise NonFiniteError(f"{name} is {value}: {cause}; no study can be solved in finite numbers")


def evaluate(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: EvaluationConfig = EvaluationConfig(),
    solution: EnvironmentSolution | None = None,
    progress: Callable[[int, int], None] | None = None,
    spec: dict[str, Any] | None = None,
    auto_device: str = "auto",
) -> list[Evaluation]:
    """Evaluate every demonstration set on ``mdp``; their IRL runs as one batch.

    ``spec`` (the environment's specification) is needed for ``reward_observability: partial``,
    whose ranges are taken over variants of the world. ``auto_device``: what ``irl.device:
    auto`` means here, cpu, cuda or auto (cuda when torch sees one); a worker passes its
    PREFEVAL_DEVICE.
    """
    config = dataclasses.replace(config, irl=config.irl.with_auto_device(auto_device))
    with threads_for(mdp.n_states * mdp.n_actions):  # by the world, never the batch (KERNEL_MIN_WORK)
        return _evaluate(mdp, demonstrations, config, solution, progress, spec)


def _demonstrated_steps(mdp: TabularMDP, demonstrations: list[DemonstrationSet]) -> tuple[np.ndarray, ...]:
    """Every demonstrated (participant, step, state, action), one row each, as [N] arrays."""
    stationary = not mdp.finite_horizon
    parts = [
        (
            np.full(len(t), p),
            np.zeros(len(t), dtype=np.int64) if stationary else np.arange(len(t)),
            t.states[:-1],
            t.actions,
        )
        for p, demo in enumerate(demonstrations)
        for t in demo.trajectories
    ]
    if not parts:
        return tuple(np.zeros(0, dtype=np.int64) for _ in range(4))
    return tuple(np.concatenate([part[i] for part in parts]).astype(np.int64) for i in range(4))


def _where(mdp: TabularMDP, step: int, state: int) -> dict[str, Any]:
    out: dict[str, Any] = {"step": step, "state": state}
    if mdp.cells is not None:
        out["cell"] = [int(v) for v in mdp.cells[state]]
    return out


def _tie_analysis(
    mdp: TabularMDP, solution: EnvironmentSolution, demonstrations: list[DemonstrationSet], learned_reward: torch.Tensor
) -> tuple[list[list[dict[str, Any]]], list[list[dict[str, Any]]]]:
    """Per participant: the ties of R it reached with R̂'s ranking there, and the new ties.

    One value iteration under R̂ (all participants) and one under R give the Q-values at
    exactly the demonstrated points, through ``query``; nothing [T, S, A] is stored.
    """
    names = mdp.action_names
    participant, step, state, action = _demonstrated_steps(mdp, demonstrations)
    assert solution.optimal.best is not None  # solve_environment keeps it
    best = solution.optimal.best[..., 0].numpy()  # [T, S, A]
    rule = np.minimum(step, best.shape[0] - 1)
    # A tie is two or more distinct optimal actions where the participant was, on or off π*'s path.
    choices = best[rule, state] & distinct_actions(mdp)[state]  # [N, A]
    optimal_here = best[rule, state, action]
    at_tie = choices.sum(axis=1) >= 2

    learned_q = true_q = None
    if at_tie.any():
        learned_q = _queried(value_iteration(
            mdp=mdp, expected_reward=planning_reward(mdp=mdp, learned_reward=learned_reward),
            query=(step[at_tie], state[at_tie], participant[at_tie]),
        ))
    if (~optimal_here).any():
        lost = ~optimal_here
        true_q = _queried(value_iteration(
            mdp=mdp, expected_reward=mdp.tensors(torch.float64).expected_reward,
            query=(step[lost], state[lost], np.zeros(int(lost.sum()), dtype=np.int64)),
        ))

    preferences: list[dict[tuple[int, int], dict[str, Any]]] = [{} for _ in demonstrations]
    new_ties: list[dict[tuple[int, int, int], dict[str, Any]]] = [{} for _ in demonstrations]
    for row, i in enumerate(np.flatnonzero(at_tie)):  # one entry per demonstrated point, not per state
        p, t, s, a = (int(x[i]) for x in (participant, step, state, action))
        entry = preferences[p].get((t, s))
        if entry is None:
            assert learned_q is not None  # computed: at_tie has this point
            tied = np.flatnonzero(choices[i])
            values = learned_q[row, tied]
            entry = preferences[p][(t, s)] = {
                **_where(mdp, t, s),
                "tied": [names[c] for c in tied],
                "taken": [],
                "learned_values": {names[c]: float(v) for c, v in zip(tied, values)},
                "learned_first": names[int(tied[int(np.argmax(values))])],
            }
        if names[a] not in entry["taken"]:
            entry["taken"].append(names[a])
    for row, i in enumerate(np.flatnonzero(~optimal_here)):
        p, t, s, a = (int(x[i]) for x in (participant, step, state, action))
        if (t, s, a) not in new_ties[p]:
            assert true_q is not None  # computed: this point is off π*
            q = true_q[row]
            new_ties[p][(t, s, a)] = {
                **_where(mdp, t, s),
                "taken": names[a],
                "optimal": [names[c] for c in np.flatnonzero(best[min(t, best.shape[0] - 1), s])],
                "return_lost": float(np.max(q) - q[a]),
            }
    return [list(d.values()) for d in preferences], [list(d.values()) for d in new_ties]


def _kept_departures(
    mdp: TabularMDP, solution: EnvironmentSolution, new_ties: list[list[dict[str, Any]]], learned_actions: torch.Tensor
) -> list[bool]:
    """Per participant: at the step and state of one of its ``new_ties``, π̂ (``learned_actions``
    [T, S, B]) gets there and takes an action that is not optimal under R either, i.e. R̂ learned
    that departure as preferred (case 2b). Departures π̂ does not repeat, or only where it never
    goes, are execution noise."""
    points = [(p, e["step"], e["state"]) for p, entries in enumerate(new_ties) for e in entries]
    if not points:
        return [False] * len(new_ties)
    participant, step, state = (np.array(column, dtype=np.int64) for column in zip(*points))
    assert solution.optimal.best is not None  # solve_environment keeps it
    best = solution.optimal.best[..., 0].numpy()  # [T, S, A]
    actions = learned_actions.numpy()
    chosen = actions[np.minimum(step, actions.shape[0] - 1), state, participant]
    departs = ~best[np.minimum(step, best.shape[0] - 1), state, chosen]
    kept = departs & _reached(mdp, learned_actions, step, state, participant)
    return [bool(kept[participant == p].any()) for p in range(len(new_ties))]


def _reached(
    mdp: TabularMDP, learned_actions: torch.Tensor, step: np.ndarray, state: np.ndarray, participant: np.ndarray
) -> np.ndarray:
    """[N] bool: π̂ of ``participant`` reaches ``state`` at ``step`` with positive probability
    (without a horizon: at any time; the demonstrated steps are all 0 there)."""
    if mdp.finite_horizon:
        occupancy = state_occupancy(mdp=mdp, actions=learned_actions, n_steps=int(step.max()) + 1)
        return (occupancy[step, state, participant] > 0).numpy()
    # Stationary π̂: the states any number of its steps reaches, breadth first.
    tensors = mdp.tensors(torch.float64)
    policy = torch.nn.functional.one_hot(learned_actions[0].long(), mdp.n_actions).to(torch.float64).permute(0, 2, 1)
    reached = tensors.start[:, None].expand(mdp.n_states, learned_actions.shape[-1]) > 0
    frontier = reached.clone()
    while frontier.any():
        new = (tensors.propagate(frontier.to(torch.float64)[:, None, :] * policy) > 0) & ~reached
        reached |= new
        frontier = new
    return reached[state, participant].numpy()


def _queried(result: PlanningResult) -> np.ndarray:
    """The Q-values a value iteration kept for its ``query``."""
    assert result.queried is not None  # value_iteration fills it whenever a query is given
    return result.queried.numpy()


def _evaluate(
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: EvaluationConfig,
    solution: EnvironmentSolution | None,
    progress: Callable[[int, int], None] | None,
    spec: dict[str, Any] | None,
) -> list[Evaluation]:
    options = config.study
    knowledge = None
    if options.reward_observability == "partial":
        from prefeval.observability import parse_knowledge

        if spec is None:
            raise EvaluationError("reward_observability: partial needs the environment's specification")
        knowledge = parse_knowledge(known=options.known, spec=spec)
    unknown = options.reward_observability == "unknown" or (knowledge is not None and knowledge.unknown)
    solution = solution if solution is not None else solve(mdp=mdp, config=config)
    scored = thresholds(solution=solution, options=options)
    beta = scored.beta
    ensemble = learn_ensemble(mdp=mdp, demonstrations=demonstrations, config=config, progress=progress)
    results = ensemble[0]
    if not results:
        return []
    n_sets, n_seeds = len(results), len(ensemble)
    # Every seed's R̂ as one batch, the learner's seed first: columns k·P + p.
    every_reward = torch.as_tensor(np.stack([r.learned_reward for run in ensemble for r in run], axis=-1))
    learned_reward = every_reward[..., :n_sets]
    if config.solver == "q_learning":
        every_actions = torch.stack(
            [
                q_learning(
                    mdp=mdp, config=config.q_learning, reward=slot_reward(mdp=mdp, reward=r.learned_reward)
                ).actions
                for run in ensemble for r in run
            ],
            dim=-1,
        )
    else:  # greedy and time-indexed under R̂, ties to the lowest action index
        every_actions = value_iteration(
            mdp=mdp, expected_reward=planning_reward(mdp=mdp, learned_reward=every_reward)
        ).actions
    every_return = evaluate_policy(mdp=mdp, actions=every_actions)
    every_completion = completion_probabilities(mdp=mdp, actions=every_actions)
    learned_actions, learned_returns = every_actions[:, :, :n_sets], every_return[:n_sets]
    learned_completion = every_completion[:n_sets]
    spread = _optimal_set_spread(mdp, config, every_reward, every_return, every_completion, n_seeds)
    ranges = None
    if knowledge is not None and not unknown:
        from prefeval.observability import reward_ranges

        assert spec is not None  # partial: checked above
        ranges = reward_ranges(spec=spec, knowledge=knowledge, learned_actions=learned_actions, options=options)
    tie_preferences, new_ties = _tie_analysis(mdp, solution, demonstrations, learned_reward)
    kept = _kept_departures(mdp, solution, new_ties, learned_actions)

    ties = [
        {"step": int(t), "state": int(s), "actions": [mdp.action_names[a] for a in np.flatnonzero(acts)]}
        for t, s, acts in zip(solution.ties.steps, solution.ties.states, solution.ties.actions)
    ]
    optimal_actions = action_sequence(mdp=mdp, actions=solution.optimal.actions)
    evaluations = []
    required_completion = solution.completion_threshold
    for p, (demo, result) in enumerate(zip(demonstrations, results)):
        learned_return = float(learned_returns[p])
        alpha = float(scored.score(learned_return))  # a non-finite α gets the verdict undefined, with the reason
        seed_alphas = [float(scored.score(float(v))) for v in spread.returns[:, p]]
        alpha_min = alpha_max = alpha
        if math.isfinite(alpha):  # π̂ is one of the R̂-optimal policies: its α lies in their range (up to rounding)
            alpha_min = min(alpha, float(scored.score(float(spread.low[:, p].min()))))
            alpha_max = max(alpha, float(scored.score(float(spread.high[:, p].max()))))
        departs = learned_return < solution.optimal_return - TIE_TOLERANCE * max(1.0, abs(solution.optimal_return))
        contradicted, answers_kept, shown_at_ties = _answers_against_r(
            mdp, demo, solution.optimal_return, result.learned_reward, departs, config.reward_inputs
        )
        optimal = not new_ties[p] and not contradicted
        verdict, reason = verdict_of_set(
            alpha_min=alpha_min, alpha_max=alpha_max, beta=beta, options=options, unknown=unknown,
            completion_min=float(spread.completion_low[:, p].min()),
            completion_max=float(spread.completion_high[:, p].max()),
            required_completion=required_completion, seeds=n_seeds,
            demonstrations_completing=(demo.reaching_a_goal(mdp.goal), len(demo.trajectories)),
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
                verdict=verdict,
                verdict_reason=reason,
                preference_case=preference_case_of(
                    preference_kept=kept[p] or answers_kept,
                    reached_ties=bool(tie_preferences[p]) or shown_at_ties, unknown=unknown,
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
                score=options.score,
                horizon=mdp.horizon,
                optimality_gap=solution.optimality_gap,
                tie_preferences=tie_preferences[p],
                new_ties=new_ties[p],
                alpha_range=None if ranges is None else list(ranges[p].alpha_range),
                beta_range=None if ranges is None else list(ranges[p].beta_range),
                robust_verdict=None if ranges is None else ranges[p].robust_verdict,
                learner=config.learner,
                comparison_accuracy=result.accuracy,
                ensemble_disagreement=result.disagreement,
                member_rewards=result.member_rewards,
                alpha_min=alpha_min,
                alpha_max=alpha_max,
                seed_alphas=seed_alphas,
                relative_alpha=relative_alpha(solution=solution, learned_return=learned_return),
                learned_completion=float(learned_completion[p]),
                required_completion=required_completion,
                reward_inputs=config.reward_inputs,
            )
        )
    return evaluations


def relative_alpha(*, solution: EnvironmentSolution, learned_return: float) -> float | None:
    """(E[R(π̂)] − E[R(π̃)]) / (E[R(π*)] − E[R(π̃)]), or None where π* and π̃ return the same."""
    span = solution.optimal_return - solution.least_ideal_return
    scale = max(abs(solution.optimal_return), abs(solution.least_ideal_return), 1.0)
    if abs(span) <= TIE_TOLERANCE * scale:
        return None
    return (learned_return - solution.least_ideal_return) / span


@dataclass(frozen=True)
class _SetSpread:
    """What every policy optimal under each seed's R̂ returns, for [K, P] seeds × participants."""

    returns: torch.Tensor
    """[K, P] E[R] of each seed's π̂ (ties to the lowest action index)."""
    low: torch.Tensor
    """[K, P] the lowest E[R] of any policy optimal under that R̂."""
    high: torch.Tensor
    completion_low: torch.Tensor
    """[K, P] the lowest probability of completing the task among those policies."""
    completion_high: torch.Tensor


def _optimal_set_spread(
    mdp: TabularMDP, config: EvaluationConfig, every_reward: torch.Tensor, every_return: torch.Tensor,
    every_completion: torch.Tensor, n_seeds: int,
) -> _SetSpread:
    """Over every seed's R̂ ([S, ..., K·P]): the range of E[R] and of completing over its optimal
    policies, from each π̂'s own return and completion ([K·P]).

    A Q-learning π̂ is one policy per R̂, not a set: its range is its own figures."""
    def by_seed(values: torch.Tensor) -> torch.Tensor:
        return values.reshape(n_seeds, -1)

    if config.solver == "q_learning":
        return _SetSpread(*(by_seed(x) for x in (
            every_return, every_return, every_return, every_completion, every_completion
        )))
    tensors = mdp.tensors(torch.float64)
    learned = planning_reward(mdp=mdp, learned_reward=every_reward)
    low, high = greedy_set_extremes(mdp=mdp, learned_reward=learned, scored_reward=tensors.expected_reward)
    completion_low = completion_high = every_completion  # 1 for every policy of a world without goals
    if mdp.goal.any():
        completion_low, completion_high = greedy_set_extremes(
            mdp=mdp, learned_reward=learned, scored_reward=tensors.goal_reward[:, :, 0], scored_discount=1.0
        )
    return _SetSpread(*(by_seed(x) for x in (every_return, low, high, completion_low, completion_high)))


def planning_reward(*, mdp: TabularMDP, learned_reward: torch.Tensor) -> torch.Tensor:
    """The expected reward [S, A, B] π̂ is planned under, from B learned rewards of any shape
    ([S, B], [S, A, B] or [S, A, U, B]; ``Evaluation.learned_reward`` stacked on a last axis):
    the one place where R̂ becomes an expected reward (prefeval.rewards.expected_reward)."""
    return expected_reward(mdp=mdp, reward=learned_reward)


# -- what R̂ is learned from -------------------------------------------------------------------
CONVERGED_CHANGE = 1e-3
"""A comparison learner (fixed Adam steps, no stopping rule) counts as converged when its loss
moved by less than this, relative, over the last tenth of the iterations."""


@dataclass(frozen=True)
class LearnedReward:
    """R̂ of one participant, whatever it was learned from."""

    learned_reward: np.ndarray
    """float64 [S], [S, A] or [S, A, U] by ``reward_inputs`` (``Evaluation.learned_reward``)."""
    curve: TrainingCurve
    iterations: int
    converged: bool
    accuracy: float | None = None
    disagreement: float | None = None
    member_rewards: np.ndarray | None = None
    """[K, ...] the ensemble's scaled members (comparison learners)."""


def learn_ensemble(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: EvaluationConfig = EvaluationConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> list[list[LearnedReward]]:
    """R̂ of every set for each of ``config.seed_ensemble`` seeds: [K][P], the learner's own seed
    first (so ``[0]`` is what ``learn`` gives). Deep MaxEnt learns every seed in the one batch
    (seed k starts from irl.seed + k); a comparison ensemble runs once per seed, its members'
    seeds shifted by k times its size so that no two runs share a network's start."""
    n_seeds = config.seed_ensemble
    if config.learner == "demonstrations":
        flat = learn(mdp=mdp, demonstrations=demonstrations, config=config, progress=progress, seeds=n_seeds)
        return [flat[k::n_seeds] for k in range(n_seeds)]
    runs = []
    for k in range(n_seeds):
        seeded = dataclasses.replace(
            config, comparisons=dataclasses.replace(
                config.comparisons, seed=config.comparisons.seed + k * config.comparisons.ensemble
            ),
        )
        report = None if progress is None else _share_of(progress, k, n_seeds, config.comparisons.iterations)
        runs.append(learn(mdp=mdp, demonstrations=demonstrations, config=seeded, progress=report))
    return runs


def _share_of(progress: Callable[[int, int], None], k: int, n_seeds: int, cap: int) -> Callable[[int, int], None]:
    """Run k of n's iterations as a part of one run's cap, so that progress still ends at the cap."""

    def report(iteration: int, active: int) -> None:
        progress((k * cap + iteration) // n_seeds, active)

    return report


def learn(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: EvaluationConfig = EvaluationConfig(),
    progress: Callable[[int, int], None] | None = None,
    seeds: int = 1,
) -> list[LearnedReward]:
    """R̂ for every set, by the study's learner, as one batch. ``seeds`` (Deep MaxEnt only): each
    set from irl.seed and the next seeds too, results p·seeds + k."""
    check_learner_input(learner=config.learner, sets=demonstrations)
    if config.learner == "demonstrations":
        return [
            LearnedReward(
                learned_reward=r.learned_reward, curve=r.curve, iterations=r.iterations, converged=r.converged
            )
            for r in learn_rewards(
                mdp=mdp, demonstrations=demonstrations, config=config.irl, progress=progress,
                reward_inputs=config.reward_inputs, seeds=seeds,
            )
        ]
    if seeds != 1:
        raise ValueError("a comparison learner runs once per seed (learn_ensemble)")
    both = config.learner == "both"
    settings = config.comparisons
    results = learn_from_comparisons(
        mdp=mdp, comparison_sets=demonstrations, config=settings, hidden_sizes=config.irl.hidden_sizes,
        standardize_features=config.irl.standardize_features, dtype=config.irl.torch_dtype, progress=progress,
        demonstrations=demonstrations if both else None, irl=config.irl, device=config.irl.torch_device,
        reward_inputs=config.reward_inputs,
    )
    out = []
    for r in results:
        loss = (
            [nll + settings.comparison_weight * ce for nll, ce in zip(r.demonstration_loss, r.loss)] if both else r.loss
        )
        back = max(1, len(loss) // 10)
        converged = len(loss) > back and abs(loss[-1] - loss[-1 - back]) <= CONVERGED_CHANGE * max(abs(loss[-1]), 1e-12)
        out.append(LearnedReward(
            learned_reward=r.learned_reward,
            curve=TrainingCurve(loss=loss, visitation_gap=r.visitation_gap, comparison_loss=r.loss),
            iterations=settings.iterations, converged=converged, accuracy=r.accuracy, disagreement=r.disagreement,
            member_rewards=r.member_rewards,
        ))
    return out


def _answers_against_r(
    mdp: TabularMDP, demo: DemonstrationSet, optimal_return: float, learned_reward: np.ndarray, learned_departs: bool,
    reward_inputs: str,
) -> tuple[bool, bool, bool]:
    """(an answer R contradicts, one of them R̂ keeps, a strict answer where R ties) over the
    participant's comparisons.

    Thesis 3.1 read for answers: ``equal`` where R differs, or a strict answer against R's
    order, is a tie or preference R does not have (case 2b); a strict answer between two
    trajectories R rates equal is the preference showing as a tie-breaker (case 2a). R̂
    keeps a strict answer against R when it orders that pair the answer's way (a mistake the
    participant's other answers outvote is not kept); an ``equal`` has no direction for R̂ to
    follow, so it is kept when π̂ departs from R (``learned_departs``).
    """
    if not demo.comparisons:
        return False, False, False
    returns = np.array([[true_return(mdp, c.a), true_return(mdp, c.b)] for c in demo.comparisons])
    labels = np.array([c.label for c in demo.comparisons])
    difference = returns[:, 0] - returns[:, 1]
    tied = np.abs(difference) <= TIE_TOLERANCE * max(1.0, abs(optimal_return))
    strict = labels != 0.5
    reversed_ = strict & ~tied & ((difference > 0) != (labels > 0.5))
    levelled = ~strict & ~tied
    learned = np.array(
        [[_learned_return(mdp, t, learned_reward, reward_inputs) for t in (c.a, c.b)] for c in demo.comparisons]
    )
    learned_difference = learned[:, 0] - learned[:, 1]
    followed = np.where(labels > 0.5, learned_difference > 0, learned_difference < 0)
    kept = (reversed_ & followed).any() or (levelled.any() and learned_departs)
    return bool((reversed_ | levelled).any()), bool(kept), bool((strict & tied).any())


def _learned_return(mdp: TabularMDP, trajectory: Trajectory, learned_reward: np.ndarray, reward_inputs: str) -> float:
    """A trajectory's return under R̂ of any of its shapes, as the learners read it."""
    entries, weights = return_weights(mdp, trajectory, reward_inputs)
    return float(weights @ learned_reward.reshape(-1)[entries])
