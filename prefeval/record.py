"""One record of an evaluation: the ``Evaluation`` dataclass, each field declaring what it is.

A field's ``metadata=figure(...)`` (``Figure``) says whether it is in the summary, kept in a
column of the evaluation row, logged to MLflow (and how) and served by the API;
service.store.records, service.read.queries, service.tracking and service.api.documents read
that and nothing else. Free of torch, so that the commands and the API that only read rows stay
quick to start (the training curve's class, prefeval.irl's, is imported for type checking only).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from prefeval.configuration import LEARNERS
from prefeval.verdict import PREFERENCE_CASES, VERDICTS

if TYPE_CHECKING:
    from prefeval.irl import TrainingCurve


@dataclass(frozen=True)
class Figure:
    """What one ``Evaluation`` field is to the code that keeps, logs and serves it
    (service.store.records, service.read.queries, service.tracking, service.api.documents):
    declared once, in the field's ``metadata["figure"]``. A field without one is a summary figure
    kept in a column of its name, and nothing else."""

    summary: bool = True
    """In ``summary()`` (the CLI's JSON, the run's evaluation.json): plain JSON values only."""
    column: bool = True
    """Kept in the evaluation row's column of the same name (service.store.models.EvaluationRow)."""
    mlflow: str | None = None
    """How the run logs it (MLFLOW_KINDS): metric (when not None), range (``<name>_min`` and
    ``<name>_max``), count (``<name>_count``, its length), tag (text; None or empty: none)."""
    api: bool = False
    """In the API's EvaluationFigures: results, jobs, the CSV and Parquet export."""
    choices: tuple[str, ...] | None = None
    """The values a text figure takes: the API's enum of them."""
    api_type: Any = None
    """The API's type where it is not the field's."""
    description: str | None = None
    """The API's description of it."""


MLFLOW_KINDS = ("metric", "range", "count", "tag")
PLAIN_FIGURE = Figure()


def figure(**kinds: Any) -> dict[str, Figure]:
    """A field's metadata saying what it is (``Figure``'s keywords): ``field(metadata=figure(...))``."""
    declared = Figure(**kinds)
    if declared.mlflow is not None and declared.mlflow not in MLFLOW_KINDS:
        raise ValueError(f"mlflow must be one of {MLFLOW_KINDS}, got {declared.mlflow!r}")
    return {"figure": declared}


def figure_of(f: dataclasses.Field[Any]) -> Figure:
    figure_: Figure = f.metadata.get("figure", PLAIN_FIGURE)
    return figure_


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    """Every figure of the evaluation rules (docs/design.md) for one participant.

    The fields are in ``summary()``'s order; each says what it is (``figure``, ``Figure``), and
    the row, the MLflow run and the API take it from there. A new figure is a field here, its
    column in service/store/models.py with a migration, and the docs (docs/development.md)."""

    # The participant's own row keeps these two; run_tags tags metadata as metadata.<key>.
    participant: str = field(metadata=figure(column=False, mlflow="tag"))
    metadata: dict[str, Any] = field(metadata=figure(column=False))
    optimal_return: float = field(metadata=figure(mlflow="metric", api=True))
    least_ideal_return: float = field(metadata=figure(mlflow="metric", api=True))
    beta: float = field(metadata=figure(mlflow="metric", api=True))
    horizon: int | None = field(default=None, metadata=figure(api=True))
    """Steps of the world (None: discounted infinite horizon); β depends on it."""
    learned_return: float = field(metadata=figure(mlflow="metric", api=True))
    alpha: float = field(metadata=figure(mlflow="metric", api=True))
    verdict: str = field(metadata=figure(mlflow="tag", api=True, choices=VERDICTS))
    """adaptable | unadaptable | depends | undefined: over every policy optimal under R̂, for every
    seed of the ensemble (``alpha_min``, ``alpha_max``)."""
    verdict_reason: str | None = field(default=None, metadata=figure(mlflow="tag", api=True))
    """Why the verdict is ``undefined`` or ``depends``, or why π̂ is unadaptable for not completing
    the task; None otherwise."""
    preference_case: str = field(metadata=figure(mlflow="tag", api=True, choices=PREFERENCE_CASES))
    """no_preference | tie_breaking | new_ties | undefined (thesis 3.1), from the ties reached
    and the departures from R that R̂ kept (``preference_case_of``)."""
    optimality_gap: float = field(default=0.0, metadata=figure(mlflow="metric", api=True))
    """Exact E[R(π*)] minus the solver's (non-zero only for a Q-learning π*)."""
    alpha_range: list[float] | None = field(default=None, metadata=figure(mlflow="range", api=True))
    """With partial observability: [min, max] of α over the rewards participants could believe."""
    beta_range: list[float] | None = field(default=None, metadata=figure(mlflow="range", api=True))
    robust_verdict: str | None = field(default=None, metadata=figure(mlflow="tag", api=True))
    """adaptable | unadaptable (for every such reward) | depends; None unless partial."""
    has_ties: bool
    """R has ties in states optimal play reaches (the world's, not the participant's)."""
    ties: list[dict[str, Any]]
    """[{step, state, actions}] optimal-value ties of R in states optimal play reaches."""
    tie_preferences: list[dict[str, Any]] = field(default_factory=list, metadata=figure(mlflow="count"))
    """At each tie of R the participant reached: {step, state, tied, taken, learned_values,
    learned_first}: the tied actions, the one taken, R̂'s Q-values of the tied actions and the
    one R̂ ranks first (thesis 3.1: the preference shows as the tie-breaker)."""
    new_ties: list[dict[str, Any]] = field(default_factory=list, metadata=figure(mlflow="count"))
    """Where the participant's action is not optimal under R: {step, state, taken, optimal,
    return_lost}: the participant's reward made a tie (or a preference) that R does not have
    (thesis 3.1, case 2b); ``return_lost`` = V*_t(s) − Q*_t(s, taken)."""
    demonstration_returns: list[float]
    """Each trajectory's own return under R."""
    demonstrations_optimal: bool
    """Every demonstrated action is optimal under R where it was taken."""
    evd: float = field(metadata=figure(mlflow="metric", api=True))
    """Expected value difference of π̂ (Levine et al. 2011): E[R(π*)] − E[R(π̂)]."""
    score: str = "ratio"
    iterations: int = field(metadata=figure(mlflow="metric", api=True))
    converged: bool = field(metadata=figure(mlflow="tag", api=True))
    final_loss: float | None = field(init=False, default=None, metadata=figure(column=False))
    """The training curve's last loss (set from ``training_curve``)."""
    final_visitation_gap: float | None = field(init=False, default=None, metadata=figure(column=False))
    optimal_actions: list[str] | None
    learned_actions: list[str] | None = field(metadata=figure(api=True, api_type=list[str | int]))
    learner: str = field(default="demonstrations", metadata=figure(mlflow="tag", api=True, choices=LEARNERS))
    """What R̂ was learned from: demonstrations | comparisons | both."""
    reward_inputs: str = field(default="state", metadata=figure(
        api=True,
        description="What the learned reward reads: state, state_action or transition.",
    ))
    """What R̂ is a function of: state | state_action | transition (the shape of ``learned_reward``)."""
    comparison_accuracy: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="Share of the participant's strict answers that R̂ orders the same way.",
    ))
    """Share of the participant's strict answers (not ``equal``) that R̂ orders the same way;
    None without comparisons or without a strict answer."""
    ensemble_disagreement: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="Mean variance across the ensemble of P̂[a ≻ b] on the participant's pairs.",
    ))
    """Mean over the participant's pairs of the variance of P̂[a ≻ b] across the ensemble."""
    learned_completion: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="The probability that π̂ completes the task.",
    ))
    """π̂'s exact probability of completing the task (reaching a goal; 1.0 in a world without
    goal states)."""
    required_completion: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="The probability of completing the task the study requires (default: π*'s).",
    ))
    """The probability of completing that adaptable requires (the solution's p_req: π*'s own by
    default, or the study's ``completion_probability``)."""
    final_comparison_loss: float | None = field(init=False, default=None, metadata=figure(column=False))
    alpha_min: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="The lowest α over every policy optimal under R̂, for every seed of the ensemble.",
    ))
    """The lowest α of any policy optimal under R̂ (every tie of R̂ broken every way), over every
    seed of the ensemble; ``alpha`` is one of them (seed ``irl.seed``, ties to the lowest index)."""
    alpha_max: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="The highest such α; the verdict is `depends` where the two straddle β.",
    ))
    """The highest such α. Where ``alpha_min`` < β ≤ ``alpha_max`` the data do not decide the
    verdict: it is ``depends``."""
    seed_alphas: list[float] | None = field(default=None, metadata=figure(
        api=True,
        description="α of π̂ for each seed, the learner's first.",
    ))
    """α of π̂ (ties to the lowest index) for each seed of the ensemble, the learner's seed first."""
    relative_alpha: float | None = field(default=None, metadata=figure(
        mlflow="metric", api=True,
        description="(E[R(π̂)] − E[R(π̃)]) / (E[R(π*)] − E[R(π̃)]): 1 at π*, 0 at π̃, unmoved by shifting R.",
    ))
    """(E[R(π̂)] − E[R(π̃)]) / (E[R(π*)] − E[R(π̃)]): 1 at π*, 0 at π̃; unchanged by scaling R or
    by a constant added to the terminal reward, where α and β move (docs/results.md, units).
    None when π* and π̃ return the same."""
    # -- kept out of the summary: per-state arrays and the curve ---------------------------
    learned_reward: np.ndarray = field(metadata=figure(summary=False))
    """R̂, by ``reward_inputs``: [S] r(s′) paid on arrival (state), [S, A] r(s, a) (state_action)
    or [S, A, U] r(s, a, s′) (transition, aligned with ``mdp.successors``)."""
    learned_policy: np.ndarray = field(metadata=figure(summary=False))
    """[T, S] int8 π̂, time-indexed (T = horizon) or stationary (T = 1)."""
    training_curve: TrainingCurve = field(metadata=figure(summary=False))
    """Per iteration; its column keeps it as a mapping of its fields."""
    member_rewards: np.ndarray | None = field(default=None, metadata=figure(summary=False))
    """[K, ...] the ensemble members' rewards, each scaled to unit standard deviation, the shape of
    ``learned_reward`` after the member axis (what suggestions rank pairs by); None for learner
    demonstrations."""

    def __post_init__(self) -> None:
        curve = self.training_curve  # the summary's last values of it, fields so that they have a place
        for name, values in (
            ("final_loss", curve.loss), ("final_visitation_gap", curve.visitation_gap),
            ("final_comparison_loss", curve.comparison_loss),
        ):
            object.__setattr__(self, name, values[-1] if values else None)

    def summary(self) -> dict[str, Any]:
        """The figures as plain JSON values (no per-state arrays), in the fields' order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if figure_of(f).summary}


def figures() -> tuple[tuple[dataclasses.Field[Any], Figure], ...]:
    """Every field of Evaluation with what it is, in the fields' order."""
    return tuple((f, figure_of(f)) for f in dataclasses.fields(Evaluation))


def field_types() -> dict[str, Any]:
    """Each field's type, resolved; ``training_curve``'s as Any (its class imports torch)."""
    return typing.get_type_hints(Evaluation, localns={"TrainingCurve": Any})


def non_finite_figures(evaluation: Evaluation) -> list[tuple[str, Any]]:
    """(figure, a value of it) for each figure of ``evaluation`` holding an infinity or NaN:
    stored, it would be refused by SQLite (NULL in a NOT NULL column) or poison averages."""
    found = []
    for f in dataclasses.fields(evaluation):
        value = getattr(evaluation, f.name)
        bad = None if f.name == "metadata" else _non_finite(value)
        if bad is not None:
            found.append((f.name, bad))
    return found


def _non_finite(value: Any) -> Any:
    """The first infinity or NaN in ``value`` (numbers, arrays, lists, mappings), or None."""
    if isinstance(value, (float, np.floating)):
        return None if math.isfinite(value) else float(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f" or np.isfinite(value).all():
            return None
        return float(value[~np.isfinite(value)].flat[0])
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    items = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else ()
    return next((bad for item in items if (bad := _non_finite(item)) is not None), None)
