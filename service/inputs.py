"""The input contract: what the API and the command line take in, and the checks on it.

The strict JSON parser (finite numbers, integers within 64 bits, strings without NUL, control
characters or lone surrogates, bounded nesting), the request models (``*In``, ``TokenRequest``)
that the API validates every body against and declares in ``docs/openapi.json``, the metadata
rules (limits, and keys that map one-to-one onto MLflow param names) and a batch's limits.
The checks run for the API and the command line alike; the answers' documents are
``service.api.documents``.
"""

from __future__ import annotations

import json
import math
import posixpath
import re
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from enum import StrEnum
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    ValidationError,
    model_validator,
)

from prefeval import json_text
from prefeval.configuration import LEARNERS, MAX_SEED_ENSEMBLE, REWARD_INPUTS, SOLVERS
from prefeval.demonstrations import PREFERENCES, DemonstrationError, DemonstrationProblem, RawDemonstrationSet
from prefeval.errors import PrefevalError
from prefeval.verdict import (
    DEFAULT_MAX_OPTIMALITY_GAP,
    DEFAULT_VERDICT_TOLERANCE,
    OBSERVABILITY,
    SCORES,
)
from service.errors import LimitExceeded
from service.settings import Settings
from service.vocabulary import NAME_LENGTH, PARAM_KEY, PARAM_KEY_LENGTH, SCOPES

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


class Budget:
    """The CPU seconds one request's parse and checks may spend, summed over the threads that
    run them (``PREFEVAL_MAX_REQUEST_SECONDS``); the checks call ``spend`` as they go."""

    def __init__(self, seconds: float, setting: str = "PREFEVAL_MAX_REQUEST_SECONDS"):
        self.seconds, self.setting, self.spent = seconds, setting, 0.0
        self._since: float | None = None

    @contextmanager
    def running(self) -> Iterator[Budget]:
        """Count this thread's CPU time against the budget while the block runs."""
        self._since, token = time.thread_time(), _budget.set(self)
        try:
            yield self
        finally:
            self.spent += time.thread_time() - self._since
            self._since = None
            _budget.reset(token)

    def check(self) -> None:
        used = self.spent + (time.thread_time() - self._since if self._since is not None else 0.0)
        if used > self.seconds:
            raise LimitExceeded(
                f"checking the request body took over {self.seconds:g} CPU seconds ({self.setting}); "
                "send it in smaller parts"
            )


_budget: ContextVar[Budget | None] = ContextVar("prefeval_request_budget", default=None)


def spend() -> None:
    """Refuse the request if its budget (when one runs) is spent."""
    budget = _budget.get()
    if budget is not None:
        budget.check()


def parse_json(body: bytes, *, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Decode a request body; refuse deep nesting, NaN, infinities, huge integers and bad strings."""
    if not body.strip():
        raise BodyError("the request needs a JSON body")
    if (nul := body.find(b"\x00")) >= 0:  # never in UTF-8 JSON; UTF-16 and 32 hold them
        raise BodyError(f"the body is not UTF-8 JSON text (a NUL byte at byte {nul}); send UTF-8 (RFC 8259)")
    structure = json_text.scan(body)
    if structure.max_depth > max_depth:
        raise BodyError(f"the JSON body is nested {structure.max_depth} levels deep; the limit is {max_depth}")
    spend()
    try:
        # parse_constant/parse_int keep NaN and long integers as markers for check_json to name;
        # in pieces, so that no one call holds the interpreter (every route waits on it).
        data = json_text.loads(
            body, structure=structure, between=spend, parse_int=_parse_int, parse_constant=float
        )
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BodyError(f"the body is not valid JSON ({exc})") from None
    except RecursionError:  # the depth count above makes this unreachable; never a 500
        raise BodyError(f"the JSON body is nested deeper than {max_depth} levels") from None
    spend()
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
        if len(path) < 3:  # per set and trajectory, and every 2¹⁶ items: a cheap enough clock
            spend()
        for index, item in enumerate(value):
            if index & 0xFFFF == 0xFFFF:
                spend()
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
    participation: dict[Name, Any] | None = Field(
        default=None, description="The study's app for participants (participation.md); absent: no app."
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


Reason = Annotated[str, Field(min_length=1, max_length=2000, description="Why: kept in the audit log.")]


class WithdrawalRequest(_Closed):
    """A participant who withdraws: everything of theirs is deleted, an audit row kept."""

    participant: Name
    reason: Reason


class ExclusionRequest(_Closed):
    """A participant or a batch left out of the analysis (nothing deleted); one of the two."""

    participant: Name | None = None
    batch: Name | None = Field(None, description="A batch id, or the start of only one.")
    reason: Reason


class InclusionRequest(_Closed):
    """An excluded participant or batch taken back into the analysis; one of the two."""

    participant: Name | None = None
    batch: Name | None = Field(None, description="A batch id, or the start of only one.")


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
        spend()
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


# -- a batch's limits -----------------------------------------------------------------------------


def check_batch_size(sets: int, *, settings: Settings) -> None:
    """Refuse a batch of more sets than ``PREFEVAL_MAX_SETS_PER_BATCH`` (before any is read)."""
    if sets > settings.max_sets_per_batch:
        raise LimitExceeded(
            f"the batch has {sets} demonstration sets; the limit is {settings.max_sets_per_batch} "
            f"({settings.ENVIRONMENT['max_sets_per_batch']})"
        )


def check_limits(raw_sets: Sequence[RawDemonstrationSet], *, settings: Settings) -> None:
    """The API's input limits on a parsed batch (the horizon bounds finite worlds' trajectories)."""
    check_batch_size(len(raw_sets), settings=settings)
    problems = []

    def too_long(steps_of: Any, raw: RawDemonstrationSet, **where: Any) -> int:
        lists = steps_of.values() if isinstance(steps_of, dict) else ()  # a bad shape is the schema's to refuse
        steps = max((len(v) for v in lists if isinstance(v, list)), default=0)
        if steps > settings.max_trajectory_length:
            problems.append(DemonstrationProblem(
                f"{steps} entries; the limit is {settings.max_trajectory_length} "
                f"({settings.ENVIRONMENT['max_trajectory_length']})", raw.participant, source=raw.source, **where,
            ))
        return steps

    for raw in raw_sets:
        spend()
        for what, count, limit in (
            ("trajectories", len(raw.trajectories), "max_trajectories_per_set"),
            ("comparisons", len(raw.comparisons), "max_comparisons_per_set"),
        ):
            if count > getattr(settings, limit):
                problems.append(DemonstrationProblem(
                    f"{count} {what}; the limit is {getattr(settings, limit)} ({settings.ENVIRONMENT[limit]})",
                    raw.participant, source=raw.source,
                ))
        steps = sum(too_long(trajectory, raw, trajectory=index) for index, trajectory in enumerate(raw.trajectories, 1))
        for index, comparison in enumerate(raw.comparisons, start=1):
            for side in ("a", "b"):
                steps += too_long(comparison.get(side), raw, comparison=index, side=side)
        if steps > settings.max_steps_per_set:  # comparisons × length: what one participant's learning walks
            problems.append(DemonstrationProblem(
                f"{steps} steps in all (trajectories and both sides of each comparison); the limit is "
                f"{settings.max_steps_per_set} ({settings.ENVIRONMENT['max_steps_per_set']})",
                raw.participant, source=raw.source,
            ))
    if problems:
        raise DemonstrationError(problems)
