"""What crosses the HTTP boundary: request and response documents, and the checks on them.

The API validates every body against these models and declares them as its ``response_model``,
so ``docs/openapi.json`` describes each request and each answer. The checks that JSON alone
cannot express live here too, for the API and the command line alike: finite numbers,
integers within 64 bits, strings without NUL, control characters or lone surrogates, bounded
nesting, and metadata that fits its limits and maps one-to-one onto MLflow param names.
"""

from __future__ import annotations

import json
import math
import posixpath
import re
from collections.abc import Sequence
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    ValidationError,
    create_model,
    model_validator,
)

from prefeval.configuration import LEARNERS, MAX_SEED_ENSEMBLE, REWARD_INPUTS, SOLVERS
from prefeval.demonstrations import PREFERENCES, DemonstrationError, DemonstrationProblem, RawDemonstrationSet
from prefeval.errors import PrefevalError
from prefeval.record import field_types, figures
from prefeval.verdict import (
    DEFAULT_MAX_OPTIMALITY_GAP,
    DEFAULT_VERDICT_TOLERANCE,
    OBSERVABILITY,
    PREFERENCE_CASES,
    SCORES,
    VERDICTS,
)
from service.read.analysis import Group, GroupComparison
from service.read.queries import SERVED_FIGURES
from service.settings import Settings
from service.store.models import EvaluationRow
from service.vocabulary import JOB_STATES, NAME_LENGTH, PARAM_KEY, PARAM_KEY_LENGTH, SCOPES, STUDY_STATES

Verdict = StrEnum("Verdict", {v: v for v in VERDICTS})  # type: ignore[misc]
PreferenceCase = StrEnum("PreferenceCase", {v: v for v in PREFERENCE_CASES})  # type: ignore[misc]
JobState = StrEnum("JobState", {v: v for v in JOB_STATES})  # type: ignore[misc]
StudyState = StrEnum("StudyState", {v: v for v in STUDY_STATES})  # type: ignore[misc]
Scope = StrEnum("Scope", {v: v for v in SCOPES})  # type: ignore[misc]
RewardObservability = StrEnum("RewardObservability", {v: v for v in OBSERVABILITY})  # type: ignore[misc]
Score = StrEnum("Score", {v: v for v in SCORES})  # type: ignore[misc]
Solver = StrEnum("Solver", {v: v for v in SOLVERS})  # type: ignore[misc]
Preferred = StrEnum("Preferred", {v: v for v in PREFERENCES})  # type: ignore[misc]
Learner = StrEnum("Learner", {v: v for v in LEARNERS})  # type: ignore[misc]
RewardInputs = StrEnum("RewardInputs", {v: v for v in REWARD_INPUTS})  # type: ignore[misc]

MAX_JSON_DEPTH = 32
"""Nesting of a request body: study files and demonstration sets need under ten levels; the
bound keeps the JSON decoder's recursion far from Python's limit."""
INT64 = 2**63 - 1
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")
"""Control characters refused in any string (tab, newline and carriage return are text)."""
_LAYOUT = re.compile(r"[\t\n\r]")
_SURROGATE = re.compile(r"[\ud800-\udfff]")


class BodyError(PrefevalError):
    """A request body that is not JSON this API takes (422): the message names the field."""

    def __init__(self, message: str, path: tuple[str | int, ...] = ()):
        super().__init__(message)
        self.path = path
        """Where in the document the problem is (keys and list indices)."""


# -- bodies: parse and check what JSON alone allows ---------------------------------------------


class _HugeInteger:
    """Stands for an integer literal too long to convert (Python refuses over 4300 digits)."""

    def __init__(self, digits: int):
        self.digits = digits


def _parse_int(text: str) -> int | _HugeInteger:
    return _HugeInteger(len(text)) if len(text) > 20 else int(text)


def json_depth(body: bytes) -> int:
    """How deep the brackets of a JSON text nest, counted outside strings without recursion."""
    structure = re.sub(rb'"[^"\\]*(?:\\.[^"\\]*)*"', b"", body)
    codes = np.frombuffer(structure, dtype=np.uint8)
    step = np.isin(codes, (ord("["), ord("{"))).astype(np.int64) - np.isin(codes, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def parse_json(body: bytes, *, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Decode a request body; refuse deep nesting, NaN, infinities, huge integers and bad strings."""
    if not body.strip():
        raise BodyError("the request needs a JSON body")
    depth = json_depth(body)
    if depth > max_depth:
        raise BodyError(f"the JSON body is nested {depth} levels deep; the limit is {max_depth}")
    try:
        # parse_constant/parse_int keep NaN and long integers as markers for check_json to name.
        data = json.loads(body, parse_int=_parse_int, parse_constant=float)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BodyError(f"the body is not valid JSON ({exc})") from None
    except RecursionError:  # the depth count above makes this unreachable; never a 500
        raise BodyError(f"the JSON body is nested deeper than {max_depth} levels") from None
    check_json(data)
    return data


def _where(path: Sequence[str | int]) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "the body"


def string_problem(text: str) -> str | None:
    """What makes ``text`` unfit to store (NUL, a control character, a lone surrogate), or None."""
    if _SURROGATE.search(text):
        return "contains a lone surrogate (not valid Unicode text)"
    found = _CONTROL.search(text)
    if found:
        return f"contains the control character {found.group()!r}"
    return None


def check_json(value: Any, path: tuple[str | int, ...] = ()) -> None:
    """Refuse non-finite numbers, integers over 64 bits and unfit strings anywhere in ``value``."""
    problem = None
    if isinstance(value, _HugeInteger):
        problem = f"an integer of {value.digits} digits is outside the 64-bit range"
    elif isinstance(value, bool) or value is None:
        return
    elif isinstance(value, int):
        if not -INT64 - 1 <= value <= INT64:
            problem = "an integer outside the 64-bit range"
    elif isinstance(value, float):
        if not math.isfinite(value):
            problem = f"{value} is not allowed: numbers must be finite"
    elif isinstance(value, str):
        problem = string_problem(value)
    elif isinstance(value, dict):
        for key, item in value.items():
            key_problem = string_problem(str(key))
            if key_problem:
                raise BodyError(f"{_where(path)}: the key {key!r} {key_problem}", path)
            check_json(item, (*path, str(key)))
        return
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            check_json(item, (*path, index))
        return
    if problem:
        raise BodyError(f"{_where(path)}: {problem}", path)


# -- field types -----------------------------------------------------------------------------------


def _identifier(text: str) -> str:
    if _LAYOUT.search(text) or string_problem(text):
        raise ValueError("must not contain control characters, tabs or line breaks")
    return text


Name = Annotated[str, Field(min_length=1, max_length=NAME_LENGTH), AfterValidator(_identifier)]
"""A participant id, study name or label: one line of at most NAME_LENGTH characters."""
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Int64 = Annotated[StrictInt, Field(ge=-INT64 - 1, le=INT64)]
Count = Annotated[StrictInt, Field(ge=0, le=INT64)]
Cell = tuple[Int64, Int64]


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Open(BaseModel):
    """A response whose producer may add keys: they pass through, documented or not."""

    model_config = ConfigDict(extra="allow")


# -- requests --------------------------------------------------------------------------------------


class EnvironmentIn(BaseModel):
    """An environment specification (environments.md); its keys beyond ``kind`` depend on the kind."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    kind: Name


class StudyIn(_Closed):
    """A study file's content, the environment inline (``prefeval study create`` reads the same)."""

    name: Name
    description: Annotated[str, Field(max_length=10_000)] | None = None
    environment: EnvironmentIn
    reward_observability: RewardObservability
    known: dict[Name, Any] | None = Field(
        default=None, description="With partial: per coin type or reward term, true, false or {range: [low, high]}."
    )
    beta: FiniteFloat | None = Field(default=None, description="A fixed β instead of eq. 3.1.")
    score: Score = Score("ratio")
    pad_with_stay: StrictBool = False
    verdict_tolerance: Annotated[FiniteFloat, Field(ge=0)] = DEFAULT_VERDICT_TOLERANCE
    max_optimality_gap: Annotated[FiniteFloat, Field(ge=0)] = DEFAULT_MAX_OPTIMALITY_GAP
    solver: Solver = Solver("value_iteration")
    irl: dict[Name, Any] | None = Field(default=None, description="Deep MaxEnt IRL settings (configuration.md).")
    q_learning: dict[Name, Any] | None = Field(default=None, description="Q-learning solver settings.")
    learner: Learner = Field(
        default=Learner("demonstrations"),
        description="What each participant's reward is learned from: demonstrations, comparisons or both.",
    )
    comparisons: dict[Name, Any] | None = Field(
        default=None,
        description="The comparison learner's settings (ensemble, random_answer_rate, ...; configuration.md).",
    )
    reward_inputs: RewardInputs | None = Field(
        default=None, description="What the learned reward reads: state r(s′), state_action r(s, a), transition."
    )
    seed_ensemble: Annotated[StrictInt, Field(ge=1, le=MAX_SEED_ENSEMBLE)] | None = Field(
        default=None, description="How many seeds R̂ is learned from; α's interval and the verdict use every one."
    )
    completion_probability: Annotated[FiniteFloat, Field(gt=0, le=1)] | None = Field(
        default=None, description="The probability of completing the task π̂ and π̃ need (default: π*'s own)."
    )


class TrajectoryIn(_Closed):
    """One demonstration: action names (or indices) from the start, grid cells visited, or state indices."""

    actions: list[Name | Int64] | None = None
    cells: list[Cell] | None = None
    states: list[Int64] | None = None
    start: Int64 | Cell | None = Field(
        default=None, description="A state index or [row, col], where several starts exist."
    )

    @model_validator(mode="after")
    def _one_form(self) -> TrajectoryIn:
        if self.actions is None and self.cells is None and self.states is None:
            raise ValueError("a trajectory needs 'actions', 'cells' or 'states'")
        return self


class ComparisonIn(_Closed):
    """One pairwise answer: two trajectories and which one the participant preferred (``equal``: a tie)."""

    a: TrajectoryIn
    b: TrajectoryIn
    preferred: Preferred


class DemonstrationSetIn(_Closed):
    """One participant's demonstrations and comparisons (either may be left out), as the command line reads them."""

    participant: Name = Field(description="The study's pseudonymous participant id (a number is taken as its text).")
    metadata: dict[str, Any] = Field(
        default_factory=dict,
        description="Such as the condition; limited by PREFEVAL_MAX_METADATA_KEYS and PREFEVAL_MAX_METADATA_BYTES.",
    )
    trajectories: list[TrajectoryIn] = Field(default_factory=list, description="Demonstrations.")
    comparisons: list[ComparisonIn] = Field(
        default_factory=list, description="Pairwise answers; at most PREFEVAL_MAX_COMPARISONS_PER_SET."
    )

    @model_validator(mode="after")
    def _not_empty(self) -> DemonstrationSetIn:
        if not self.trajectories and not self.comparisons:
            raise ValueError("'trajectories' or 'comparisons' must be a non-empty list")
        return self


BatchIn = DemonstrationSetIn | Annotated[list[DemonstrationSetIn], Field(min_length=1)]
"""A batch: one demonstration set or a list of them."""


class TokenRequest(_Closed):
    scope: Scope
    label: Name | None = None


# -- checks on demonstration sets ------------------------------------------------------------------


def _count_keys(value: Any) -> int:
    if isinstance(value, dict):
        return len(value) + sum(_count_keys(v) for v in value.values())
    if isinstance(value, list):
        return sum(_count_keys(v) for v in value)
    return 0


def _flat_keys(value: dict[str, Any], prefix: str) -> list[str]:
    """The param names ``service.vocabulary.flatten`` makes of the metadata, a repeated one twice."""
    keys = []
    for key, item in value.items():
        if isinstance(item, dict) and item:
            keys.extend(_flat_keys(item, f"{prefix}{key}."))
        else:
            keys.append(f"{prefix}{key}")
    return keys


def metadata_problems(metadata: dict[str, Any], *, settings: Settings) -> list[str]:
    """What is wrong with one set's metadata: size, key count, and keys MLflow cannot take as they are."""
    problems = []
    keys = _count_keys(metadata)
    if keys > settings.max_metadata_keys:
        problems.append(
            f"metadata has {keys} keys (nested keys counted); the limit is {settings.max_metadata_keys} "
            f"({settings.ENVIRONMENT['max_metadata_keys']})"
        )
    size = len(json.dumps(metadata, separators=(",", ":"), ensure_ascii=False, default=str).encode("utf-8", "replace"))
    if size > settings.max_metadata_bytes:
        problems.append(
            f"metadata is {size} bytes as compact JSON; the limit is {settings.max_metadata_bytes} "
            f"({settings.ENVIRONMENT['max_metadata_bytes']})"
        )
    if problems:
        return problems  # the keys of an oversized document are not worth listing
    seen: set[str] = set()
    for name in _flat_keys(metadata, "metadata."):
        key = name[len("metadata.") :]
        if not PARAM_KEY.fullmatch(name):
            problems.append(
                f"metadata key {key!r}: MLflow param names take only letters, digits, and _ - . / : and space"
            )
        elif len(name) > PARAM_KEY_LENGTH:
            problems.append(
                f"metadata key {key!r}: 'metadata.' and the key are over MLflow's {PARAM_KEY_LENGTH} characters"
            )
        elif posixpath.normpath(name) != name:
            problems.append(
                f"metadata key {key!r}: MLflow param names must be plain paths "
                "(no empty, '.' or '..' parts between slashes)"
            )
        elif name in seen:
            problems.append(f"metadata key {key!r} is given twice (a nested key and a dotted one name the same param)")
        seen.add(name)
    return problems


def _pydantic_problem(error: Any, participant: str | None, source: str | None) -> DemonstrationProblem:
    loc = list(error["loc"])
    return DemonstrationProblem(f"{_where(loc)}: {error['msg']}", participant, source=source, **_place(loc))


def _place(loc: Sequence[str | int]) -> dict[str, Any]:
    """The trajectory, or the comparison and its side, and the step (all from 1) a path in a set points at."""
    where: dict[str, Any] = {}
    steps: Sequence[str | int] = ()
    if len(loc) >= 2 and isinstance(loc[1], int):
        if loc[0] == "trajectories":
            where["trajectory"], steps = loc[1] + 1, loc[2:]
        elif loc[0] == "comparisons":
            where["comparison"] = loc[1] + 1
            if len(loc) >= 3 and loc[2] in ("a", "b"):
                where["side"], steps = loc[2], loc[3:]
    # Action j is step j + 1; state j (j ≥ 1) is reached at step j, state 0 is the start.
    if len(steps) >= 2 and isinstance(steps[1], int):
        if steps[0] == "actions":
            where["step"] = steps[1] + 1
        elif steps[0] == "states" and steps[1] > 0:
            where["step"] = steps[1]
    return where


def check_demonstration_sets(raw_sets: Sequence[RawDemonstrationSet], *, settings: Settings) -> None:
    """Check every set against the schema and the metadata limits; raise listing every problem."""
    problems: list[DemonstrationProblem] = []
    for raw in raw_sets:
        document = raw.to_json()
        try:
            check_json(document)
        except BodyError as exc:
            problems.append(
                DemonstrationProblem(str(exc), _printable(raw.participant), source=raw.source, **_place(exc.path))
            )
            continue
        try:
            DemonstrationSetIn.model_validate(document)
        except ValidationError as exc:
            problems.extend(_pydantic_problem(e, _printable(raw.participant), raw.source) for e in exc.errors())
            continue
        problems.extend(
            DemonstrationProblem(p, raw.participant, source=raw.source)
            for p in metadata_problems(raw.metadata, settings=settings)
        )
    if problems:
        raise DemonstrationError(problems)


def body_place(path: Sequence[str | int]) -> dict[str, Any]:
    """Where a problem at ``path`` of a batch body lies: the set (as ``source``), trajectory or
    comparison and side, and step."""
    if path and isinstance(path[0], int):
        return {"source": f"request item {path[0] + 1}", **_place(path[1:])}
    return _place(path)


def _printable(text: str) -> str:
    """A participant id fit to echo in an error (the bad one itself is the problem)."""
    shown = text if not string_problem(text) and len(text) <= NAME_LENGTH else ascii(text[:NAME_LENGTH])
    return shown


def validation_errors(exc: ValidationError) -> list[dict[str, Any]]:
    """A pydantic error as the API's problems, each naming its field."""
    return [{"reason": f"{_where(list(e['loc']))}: {e['msg']}"} for e in exc.errors()]


# -- responses -------------------------------------------------------------------------------------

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


class JobEvaluation(EvaluationFigures):
    tie_preferences: list[dict[str, Any]] = Field(default_factory=list)
    new_ties: list[dict[str, Any]] = Field(default_factory=list)


class ResultRow(EvaluationFigures):
    participant: str
    metadata: dict[str, Any]
    batch: str
    job: int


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
    """One row per participant: its current evaluation (the latest set's)."""
    groups: list[Group]
    comparisons: list[GroupComparison]
