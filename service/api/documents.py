"""What the API answers: the response documents, declared as each route's ``response_model``,
so that ``docs/openapi.json`` describes every answer. The requests' models and checks are
``service.inputs``; the figures of an evaluation are the read model's (service.read.queries).
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from prefeval.configuration import LEARNERS
from prefeval.record import field_types, figures
from prefeval.verdict import PREFERENCE_CASES, VERDICTS
from service.inputs import Learner, RewardObservability, Scope, Score
from service.read.analysis import Group, GroupComparison
from service.read.queries import SERVED_FIGURES
from service.store.models import EvaluationRow
from service.vocabulary import JOB_STATES, STUDY_STATES

Verdict = StrEnum("Verdict", {v: v for v in VERDICTS})  # type: ignore[misc]
PreferenceCase = StrEnum("PreferenceCase", {v: v for v in PREFERENCE_CASES})  # type: ignore[misc]
JobState = StrEnum("JobState", {v: v for v in JOB_STATES})  # type: ignore[misc]
StudyState = StrEnum("StudyState", {v: v for v in STUDY_STATES})  # type: ignore[misc]


class _Open(BaseModel):
    """A response whose producer may add keys: they pass through, documented or not."""

    model_config = ConfigDict(extra="allow")


_JOB_COUNT_FIELDS: dict[str, Any] = {state: (int, Field(ge=0)) for state in JOB_STATES}
JobCounts = create_model("JobCounts", **_JOB_COUNT_FIELDS)  # one field per job state, so the document lists them


class Problem(BaseModel):
    reason: str
    participant: str | None = None
    trajectory: int | None = Field(default=None, description="1-based index of the trajectory in its set.")
    step: int | None = Field(default=None, description="1-based index of the step in its trajectory.")
    source: str | None = None
    comparison: int | None = Field(default=None, description="1-based index of the comparison in its set.")
    side: Literal["a", "b"] | None = Field(default=None, description="Which trajectory of the comparison.")


class ErrorDocument(BaseModel):
    """Every refusal: what is wrong, and where."""

    detail: str
    problems: list[Problem] = Field(default_factory=list)


class HealthDocument(BaseModel):
    """ok or degraded; with the admin token also each dependency (passwords hidden)."""

    status: Literal["ok", "degraded"]
    database: str | None = None
    broker: str | None = None
    tracking: str | None = None


class EnvironmentSummary(_Open):
    name: str
    kind: str
    spec_hash: str
    n_states: int
    horizon: int | None = None


class StudyDocument(_Open):
    """A study; a ``preparing`` one has no solution yet (its figures are null until it is ready)."""

    name: str
    description: str | None = None
    state: StudyState = StudyState("ready")
    state_reason: str | None = None
    environment: EnvironmentSummary
    reward_observability: RewardObservability
    score: Score
    beta: float | None = None
    beta_fixed: bool
    optimal_return: float | None = None
    least_ideal_return: float | None = None
    has_ties: bool | None = None
    ties: list[dict[str, Any]] | None = None
    config: dict[str, Any]
    mlflow_experiment_id: str | None = None
    jobs: JobCounts  # type: ignore[valid-type]
    verdicts: dict[Verdict, int]
    created_at: str


class RunningJob(BaseModel):
    job: int
    participant: str
    progress: float = Field(description="The share of its IRL iterations done, 0 to 1.")
    attempts: int
    worker: str | None = None
    lease_expires_at: str | None = None


class FailedJob(BaseModel):
    job: int
    participant: str
    attempts: int
    error: str | None = None


class StatusDocument(_Open):
    """How far a study's jobs are, as ``prefeval status --json`` prints it."""

    study: str
    jobs: JobCounts  # type: ignore[valid-type]
    done: int = Field(ge=0, description="Jobs finished: succeeded or failed.")
    failed: int = Field(ge=0)
    running: int = Field(ge=0)
    queued: int = Field(ge=0)
    total: int = Field(ge=0)
    jobs_per_minute: float | None = Field(
        description="Jobs finished a minute over the last 10 minutes; null: fewer than two finished in them."
    )
    eta_seconds: int | None = Field(
        description="Seconds until the running and queued jobs are done at that rate; 0: none left; null: no rate."
    )
    running_jobs: list[RunningJob]
    failed_jobs: list[FailedJob]
    not_in_mlflow: int = Field(ge=0, description="Evaluations not yet logged to MLflow.")
    being_logged: int = Field(
        ge=0, description="Of those, the ones of the last 2 minutes that their workers are still logging."
    )


class StudyListItem(_Open):
    name: str
    environment: str
    state: StudyState = StudyState("ready")
    reward_observability: RewardObservability
    beta: float | None = None
    jobs: int
    succeeded: int
    created_at: str


class TokenDocument(BaseModel):
    id: int
    study: str
    scope: Scope
    prefix: str
    label: str | None = None
    created_at: str
    revoked_at: str | None = None


class NewTokenDocument(TokenDocument):
    token: str = Field(description="The token itself, shown in this response only.")


class ResubmittedSet(BaseModel):
    """A set of the batch that the study had before: whose evaluation is the participant's current one."""

    participant: str
    job: int = Field(description="The set's job, the one it got when it was first submitted.")
    submitted_at: str = Field(description="When the set was first submitted.")
    current: bool = Field(
        description="This set's evaluation is the participant's current one (its latest evaluated set)."
    )
    current_job: int | None = Field(description="The job of the participant's current evaluation; null: none yet.")
    current_submitted_at: str | None = Field(description="When the set of the current evaluation was submitted.")
    note: str = Field(description="The same in a sentence, as `prefeval submit` prints it.")


class SubmittedDocument(BaseModel):
    batch_id: str
    study: str
    job_ids: list[int]
    new_job_ids: list[int]
    published: bool = Field(
        description=(
            "False when the broker could not be reached: the jobs are stored and the workers' sweep publishes them."
        )
    )
    resubmitted: list[ResubmittedSet] = Field(
        default_factory=list,
        description="The sets the study had before (one each), and whose evaluation is current; empty when none.",
    )


class BatchDocument(_Open):
    batch: str
    study: str
    study_id: int
    n_sets: int
    created_at: str
    job_ids: list[int]
    jobs: JobCounts  # type: ignore[valid-type]
    done: bool


FIGURE_ENUMS: dict[tuple[str, ...], type[StrEnum]] = {
    VERDICTS: Verdict, PREFERENCE_CASES: PreferenceCase, LEARNERS: Learner,
}
"""The API's enum of a text figure's ``choices``."""


def _figure_fields() -> dict[str, Any]:
    """EvaluationFigures' fields: each API figure (prefeval.record), in the read model's order,
    as its row column serves it: a nullable column may be null (default None), one with a server
    default has that default, any other is required. Then the row's own MLflow state."""
    types = field_types()
    declared = {f.name: figure for f, figure in figures() if figure.api}
    out: dict[str, Any] = {}
    for name in SERVED_FIGURES:
        figure = declared[name]
        column = EvaluationRow.__table__.columns[name]
        kind = FIGURE_ENUMS[figure.choices] if figure.choices else figure.api_type or types[name]
        if kind is float or column.nullable:
            kind = kind | None  # a float's NaN (α where the verdict is undefined) is sent as null
        default: Any = ...
        if column.nullable:
            default = None
        elif column.server_default is not None:
            default = kind(column.server_default.arg) if figure.choices else column.server_default.arg
        out[name] = (kind, Field(default, description=figure.description))
    out["mlflow_run_id"] = (str | None, None)
    out["in_mlflow"] = (bool, ...)
    return out


if TYPE_CHECKING:
    EvaluationFigures = _Open
else:
    EvaluationFigures = create_model(
        "EvaluationFigures", __base__=_Open, __module__=__name__,
        __doc__="The figures of one evaluation: what results, jobs, the CLI and the CSV export carry\n"
        "(service.read.queries.evaluation_figures reads these fields from the row).",
        **_figure_fields(),
    )


class TiePreference(_Open):
    """A tie of R the participant reached, and R̂'s ranking of the tied actions (docs/results.md)."""

    step: int
    state: int
    cell: list[int] | None = Field(default=None, description="The state's grid cell, in worlds with a grid.")
    tied: list[str] = Field(description="The actions optimal under R there.")
    taken: list[str] = Field(description="The action(s) the participant took there.")
    learned_values: dict[str, float] = Field(description="R̂'s Q-value of each tied action.")
    learned_first: str = Field(description="The tied action R̂ ranks first: the preference, as the tie-breaker.")


class NewTie(_Open):
    """Where the participant's action is not optimal under R (docs/results.md)."""

    step: int
    state: int
    cell: list[int] | None = Field(default=None, description="The state's grid cell, in worlds with a grid.")
    taken: str
    optimal: list[str] = Field(description="The actions optimal under R there.")
    return_lost: float = Field(description="V*ₜ(s) − Q*ₜ(s, taken).")


class JobEvaluation(EvaluationFigures):
    tie_preferences: list[TiePreference] = Field(default_factory=list)
    new_ties: list[NewTie] = Field(default_factory=list)


class ResultRow(EvaluationFigures):
    participant: str
    metadata: dict[str, Any]
    batch: str
    job: int
    submitted_at: str = Field(description="When the evaluated set was submitted.")
    current: bool = Field(
        description="The set is the participant's current one: its latest evaluated set, the one the report counts."
    )
    tie_preferences: list[TiePreference]
    new_ties: list[NewTie]
    excluded: str | None = Field(
        None, description="Why the participant or its batch is left out of the analysis; null when it is in it."
    )


class JobDocument(_Open):
    job: int
    study: str
    study_id: int
    batch: str
    participant: str
    state: JobState
    progress: float
    attempts: int
    error: str | None = None
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    evaluation: JobEvaluation | None = None


class SuggestedPair(BaseModel):
    """A pair to show the participant, in the trajectory form a set takes (submit the answer as a comparison)."""

    a: dict[str, Any]
    b: dict[str, Any]
    disagreement: float = Field(description="Variance across the ensemble's members of P̂[a ≻ b]; 0 at a cold start.")
    tie: bool = Field(description="The two trajectories have the same return under R: where a preference shows.")
    sources: list[str] = Field(description="The policies a and b are rollouts of (optimal, least_ideal, learned, ...).")
    true_returns: list[float]


class SuggestionsDocument(BaseModel):
    """The next pairs to ask a participant, best first, and what ranked them."""

    study: str
    participant: str
    answered: int = Field(description="Comparisons the participant has answered in its sets (never suggested again).")
    evaluation_job: int | None = Field(
        description="The job of the current evaluation whose ensemble ranked the pairs; null: none yet."
    )
    learner: Learner | None
    ensemble: int = Field(description="Members that ranked the pairs; 0 is a cold start (a seeded order).")
    query_ties_first: bool
    suggestions: list[SuggestedPair]


class ResultsPage(BaseModel):
    study: str
    total: int
    limit: int
    offset: int
    results: list[ResultRow]
    next_cursor: int | None = Field(
        default=None,
        description="Give it as ?cursor= for the next page (the last row's job); null on the last page.",
    )


class AlphaStatistics(BaseModel):
    mean: float
    median: float
    std: float
    min: float
    max: float


class SummaryDocument(_Open):
    study: str
    participants: int
    excluded: int = Field(0, description="Participants left out of these counts (excluded, with a reason).")
    evaluations: int
    verdicts: dict[Verdict, int]
    preference_cases: dict[PreferenceCase, int]
    alpha: AlphaStatistics | None = None
    beta: float | None = None
    beta_fixed: bool
    optimal_return: float | None = None
    least_ideal_return: float | None = None
    jobs: JobCounts  # type: ignore[valid-type]


class ReportDocument(_Open):
    study: str
    description: str | None = None
    environment: dict[str, Any]
    reward_observability: RewardObservability
    beta: float | None = None
    beta_fixed: bool
    by: list[str]
    seed: int
    prefeval_version: str
    participants: list[ResultRow]
    """One row per participant: its current evaluation (the latest set's); the excluded left out."""
    excluded: int = Field(0, description="Participants left out of the groups and statistics (excluded).")
    groups: list[Group]
    comparisons: list[GroupComparison]


class AuditDocument(BaseModel):
    """One entry of the audit log: a withdrawal, exclusion, inclusion, archiving or deletion.
    It holds no personal data: the participant is an opaque hash of its id."""

    id: int | None = None
    """None where nothing was changed, so nothing was recorded (including what was not excluded)."""
    action: str
    study: str
    participant_hash: str | None = None
    batch: str | None = None
    operator: str | None = None
    reason: str | None = None
    removed: dict[str, Any] = Field(default_factory=dict)
    """What went: counts of sets, jobs, evaluations, MLflow runs (and participants, for a study)."""
    mlflow_state: str
    """none | pending (MLflow still has runs to delete: 'prefeval sync' finishes it) | done."""
    created_at: str | None = None
    finished_at: str | None = None
    again: bool = False
    """The same action had been done already (a retry): nothing more changed in SQL."""
    warning: str | None = None


class ExportCounts(BaseModel):
    """Rows of each file of an export."""

    participants: int
    batches: int
    sets: int
    jobs: int
    evaluations: int
    audit: int


class ImportDocument(BaseModel):
    """An imported study: what came, under which name, and from which study and prefeval."""

    model_config = ConfigDict(populate_by_name=True)

    study: str
    exported_study: str = Field(alias="from")
    """The name it was exported under."""
    prefeval_version: str
    """The prefeval that exported it."""
    counts: ExportCounts
    new_batch_ids: bool
    """Its batches got new ids: theirs were taken in this database (by the exported study, or an
    earlier import of it)."""
    state: StudyState
    in_mlflow: bool = False
    """Never, yet: ``prefeval sync`` (or a worker's sweep) logs the evaluations."""
