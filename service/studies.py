"""Studies: reading a study file, creating the study with its environment's solution, listing.

A study file needs no more than a name, an environment (a path relative to the file, or the
spec inline) and what participants knew of the reward:

    name: pilot
    environment: environment.yaml
    reward_observability: full

and may add ``description``, a fixed ``beta``, ``score``, ``pad_with_stay``, ``solver``,
``q_learning`` and ``irl`` settings (the keys of ``prefeval evaluate --config``).

Every study is checked against the settings' resource limits before its environment is
built. One of up to ``inline_solve_states`` states is solved while it is created; a larger one
is stored ``preparing`` and solved by a job of its own (``prepare_study``, the
``prefeval.prepare_study`` task), while jobs submitted to it wait unpublished until it is
``ready``.

The science core (torch, through the environments, planning and evaluation modules) is
imported by the functions that build or solve, not here: ``prefeval status``, ``results`` and
``study show`` read studies without it.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import ColumnElement, and_, bindparam, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from prefeval.configuration import STUDY_FILE_KEYS, read_yaml
from prefeval.demonstrations import (
    DemonstrationError,
    DemonstrationSet,
    RawDemonstrationSet,
    check_learner_input,
    resolve_batch,
)
from prefeval.errors import ConfigError, LimitExceeded, PrefevalError, SpecError, unknown_keys
from prefeval.hashing import canonical_hash
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.participation import check_playable, parse_participation
from prefeval.verdict import StudyOptions, scoring
from service.errors import Conflict, NotFound, StudyFileError
from service.queue import app, configure
from service.settings import Settings
from service.store.db import Database
from service.store.models import Batch, Environment, EvaluationRow, Job, Participant, Solution, Study, utcnow
from service.store.resolved import resolution_key
from service.vocabulary import JOB_STATES, NAME_LENGTH

if TYPE_CHECKING:
    from prefeval.evaluation import EvaluationConfig
    from prefeval.mdp import TabularMDP
    from prefeval.solution import EnvironmentSolution

log = logging.getLogger("prefeval.studies")

PREPARE_TASK = "prefeval.prepare_study"
"""Solve a ``preparing`` study's environment and publish its waiting jobs: args [study_id]."""

REQUIRED_KEYS = ("name", "environment", "reward_observability")
"""What a study file must give; the rest has defaults."""


@dataclass(frozen=True)
class StudyDefinition:
    """A study as its file defines it, checked."""

    name: str
    environment_spec: dict[str, Any]
    config: EvaluationConfig
    description: str | None = None
    participation: dict[str, Any] | None = None
    """The ``participation:`` section, checked (service.participation): the study's app; None: none."""

    @property
    def config_hash(self) -> str:
        return canonical_hash(self.config.to_dict())


def resource_limits(settings: Settings) -> ResourceLimits:
    """The science core's limits from the settings; refusals name the PREFEVAL_ variable."""
    # Each limit of the science core is the setting of the same name (PREFEVAL_ + its upper case).
    names = [f.name for f in dataclasses.fields(ResourceLimits) if f.name.startswith("max_")]
    return ResourceLimits(**{name: getattr(settings, name) for name in names}, setting_prefix="PREFEVAL_")


def parse_study(
    data: Any, *, base_dir: Path | None = None, source: str = "study", limits: ResourceLimits | None = None
) -> StudyDefinition:
    """Check a study mapping; ``environment`` may be a path relative to ``base_dir``.

    ``limits`` default to those of the settings in the environment, for a script or a test; the
    command line and the API pass their context's (``resource_limits(context.settings)``).
    Refusals are ``StudyFileError`` (422), or ``LimitExceeded`` naming the limit's setting.
    """
    from prefeval.environments import load_spec  # torch: lazy, so that reading studies never loads it
    from prefeval.evaluation import EvaluationConfig

    limits = resource_limits(Settings.from_env()) if limits is None else limits
    if not isinstance(data, dict):
        raise StudyFileError(
            f"{source}: a study must be a mapping with 'name', 'environment' and 'reward_observability'"
        )
    check_study_keys(data, source=source)
    name = data["name"]
    if not isinstance(name, str) or not name.strip() or len(name) > NAME_LENGTH or name != name.strip():
        raise StudyFileError(
            f"{source}: 'name' must be a non-empty string of at most {NAME_LENGTH} characters, got {name!r}"
        )
    description = data.get("description")
    if description is not None and not isinstance(description, str):
        raise StudyFileError(f"{source}: 'description' must be a string")

    environment = data["environment"]
    try:
        if isinstance(environment, str):
            path = Path(environment)
            if not path.is_absolute():
                path = (base_dir or Path.cwd()) / path
            spec = load_spec(path)
        elif isinstance(environment, dict):
            spec = environment
        else:
            raise StudyFileError(f"{source}: 'environment' must be a path or an inline specification")
        config = EvaluationConfig.from_dict(data, study_file=True)
        limits.check_config(config)  # iterations, episodes, a network too big on any input
        mdp = build_mdp(spec, limits=limits)  # refuse a bad environment before anything is stored
        limits.check_network(config.irl.hidden_sizes, n_features=mdp.n_features)
        config.check_environment(spec)
        participation = None
        if "participation" in data:
            section = parse_participation(data["participation"])
            check_playable(mdp, learner=config.learner, config=section)
            participation = section.to_dict()
    except LimitExceeded as exc:
        raise LimitExceeded(f"{source}: {exc}") from None
    except (SpecError, ConfigError) as exc:
        raise StudyFileError(f"{source}: {exc}") from None
    return StudyDefinition(
        name=name, environment_spec=spec, config=config, description=description, participation=participation
    )


def check_study_keys(data: dict[str, Any], *, source: str) -> None:
    """Refuse unknown keys (each with the allowed key it is closest to) and missing ones, both
    at once: a misspelled required key is one unknown key and one missing."""
    from prefeval.evaluation import EvaluationConfig  # torch: lazy, so that reading studies never loads it

    allowed = (*STUDY_FILE_KEYS, *EvaluationConfig.KEYS)
    unknown = set(data) - set(allowed)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if unknown or missing:
        problems = [unknown_keys(unknown, allowed)] if unknown else []
        problems += [f"missing {', '.join(repr(k) for k in missing)}"] if missing else []
        listed = f"; a study file takes {', '.join(sorted(allowed))}" if unknown else ""
        raise StudyFileError(f"{source}: {'; '.join(problems)}{listed}")


def load_study_file(path: str | Path, *, limits: ResourceLimits | None = None) -> StudyDefinition:
    path = Path(path)
    data = read_yaml(path, what="study file", error=StudyFileError)
    return parse_study(data, base_dir=path.parent, source=str(path), limits=limits)


@lru_cache(maxsize=16)
def _mdp(spec_json: str, limits: ResourceLimits) -> TabularMDP:
    from prefeval.environments import build_environment  # torch: lazy, so that reading studies never loads it

    return build_environment(json.loads(spec_json), limits=limits)


def build_mdp(spec: dict[str, Any], *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """The MDP of a specification, built once per process and limits (parse, then create)."""
    return _mdp(json.dumps(spec, sort_keys=True), limits)


def mdp_of(environment: Environment) -> TabularMDP:
    """The environment's MDP, built once per process (it passed the limits when stored)."""
    return build_mdp(environment.spec)


@lru_cache(maxsize=16)
def _solution(solution_id: int, arrays: bytes) -> EnvironmentSolution:
    from prefeval.solution import solution_from_arrays  # torch: lazy, so that reading studies never loads it

    with np.load(io.BytesIO(arrays), allow_pickle=False) as stored:
        return solution_from_arrays(dict(stored))


def solution_of(solution: Solution) -> EnvironmentSolution:
    """The stored solution as the science core's object, read once per process."""
    return _solution(solution.id, solution.arrays)


def config_of(study: Study) -> EvaluationConfig:
    from prefeval.evaluation import EvaluationConfig  # torch: lazy, so that reading studies never loads it

    return EvaluationConfig.from_dict(study.config)


def set_key_of(study: Study) -> str:
    """What the study's sets are resolved for: its environment and its padding rule."""
    return resolution_key(
        environment_hash=study.environment.spec_hash, pad_with_stay=study_options_of(study.config).pad_with_stay
    )


def study_options_of(config: dict[str, Any]) -> StudyOptions:
    """The study options of a stored configuration (``EvaluationConfig.to_dict()``: checked and
    normalised when the study was created), without the science core."""
    return StudyOptions(**{key: config[key] for key in StudyOptions.KEYS if key in config})


SOLUTION_RULES = 3
"""Raised when the rules of a solution change (2: stationary π̃ completes the task; time-indexed
Q-learning; 3: π̃'s class is the policies that complete with π*'s own probability, or the
study's completion_probability), so a stored solution of older rules is never reused."""


def _solver_settings(config: EvaluationConfig) -> dict[str, Any]:
    settings: dict[str, Any] = {"solver": config.solver, "rules": SOLUTION_RULES}
    if config.solver == "q_learning":
        settings["q_learning"] = config.to_dict()["q_learning"]
    if config.study.completion_probability is not None:  # it changes π̃
        settings["completion_probability"] = config.study.completion_probability
    return settings


def create_study(db: Database, definition: StudyDefinition) -> tuple[Study, bool]:
    """Store a study (and its environment and solution, once); returns (study, created).

    Creating the same definition again returns the stored study; a different definition
    under a taken name is a conflict. Under the settings' limits (``db.settings``). An
    environment of up to ``inline_solve_states`` states is solved here; a larger one is stored
    ``preparing`` and solved by ``prepare_study`` (a job of its own; in the embedded mode run
    right after the commit, in this process). Blocking: the API calls it in a thread.
    """
    with db.reading() as session:
        existing = session.scalar(select(Study).where(Study.name == definition.name))
        if existing is not None:
            study = _same_or_conflict(session, existing, definition)
    if existing is not None:
        if study.state == "preparing":  # its prepare job may have been lost: ask again (idempotent)
            return start_preparing(db, study), False
        return study, False

    solved = solve_definition(db, definition)
    try:
        with db.transaction() as session:
            study = insert_study(session, definition, solved)
    except IntegrityError:  # created at the same moment by someone else
        with db.reading() as session:
            existing = session.scalar(select(Study).where(Study.name == definition.name))
            if existing is None:
                raise
            return _same_or_conflict(session, existing, definition), False
    if study.state == "preparing":
        study = start_preparing(db, study)
    return study, True


@dataclass(frozen=True)
class SolvedDefinition:
    """What storing a study needs besides its definition: its world and, where one of up to
    ``inline_solve_states`` states or one stored already, its solution (None: solved later)."""

    mdp: TabularMDP
    environment_hash: str
    solver: dict[str, Any]
    solver_hash: str
    solution: EnvironmentSolution | None


def solve_definition(db: Database, definition: StudyDefinition) -> SolvedDefinition:
    """The definition under the settings' limits, its environment built and solved (or the stored
    solution of the same world and solver); outside any transaction: solving can take a while."""
    from prefeval.environments import spec_hash  # torch: lazy, so that reading studies never loads it
    from prefeval.evaluation import check_finite_solution, solve, thresholds

    settings = db.settings
    limits = resource_limits(settings)
    limits.check_config(definition.config)  # the definition may come from elsewhere than parse_study
    mdp = build_mdp(definition.environment_spec, limits=limits)
    limits.check_network(definition.config.irl.hidden_sizes, n_features=mdp.n_features)
    env_hash = spec_hash(definition.environment_spec)
    solver = _solver_settings(definition.config)
    solver_hash = canonical_hash(solver)
    solution = None
    with db.reading() as session:
        environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
        if environment is not None:
            solution = session.scalar(
                select(Solution).where(Solution.environment_id == environment.id, Solution.solver_hash == solver_hash)
            )
    solved = None
    if solution is not None:
        solved = solution_of(solution)
    elif mdp.n_states <= settings.inline_solve_states:
        solved = solve(mdp=mdp, config=definition.config)
    if solved is not None:  # refuse ratio scoring when E[R(π*)] ≤ 0, and returns or β that overflow
        scored = thresholds(solution=solved, options=definition.config.study)
        check_finite_solution(solution=solved, scored=scored, spec=definition.environment_spec)
    return SolvedDefinition(
        mdp=mdp, environment_hash=env_hash, solver=solver, solver_hash=solver_hash, solution=solved
    )


def insert_study(session: Session, definition: StudyDefinition, solved: SolvedDefinition, **columns: Any) -> Study:
    """The study's row (and its environment's and solution's, once) in ``session``'s transaction:
    ``ready`` with a solution, else ``preparing``; ``columns`` set more of the row."""
    environment = _environment_row(session, definition.environment_spec, solved.environment_hash, solved.mdp)
    solution = None
    if solved.solution is not None:
        solution = _stored_solution(
            session, environment, solved.mdp, solved.solution, solved.solver, solved.solver_hash
        )
    config = definition.config
    values: dict[str, Any] = {
        "name": definition.name, "description": definition.description, "environment_id": environment.id,
        "solution_id": None if solution is None else solution.id,
        "state": "ready" if solution is not None else "preparing",
        "reward_observability": config.study.reward_observability,
        "beta": config.study.beta, "score": config.study.score, "config": config.to_dict(),
        "config_hash": definition.config_hash, "participation": definition.participation,
    }
    study = Study(**(values | columns))
    session.add(study)
    session.flush()
    return study


def _environment_row(session: Session, spec: dict[str, Any], env_hash: str, mdp: TabularMDP) -> Environment:
    environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
    if environment is None:
        environment = Environment(
            spec_hash=env_hash, name=mdp.name, kind=spec["kind"], spec=spec, n_states=mdp.n_states,
            n_actions=mdp.n_actions, horizon=mdp.horizon,
        )
        session.add(environment)
        session.flush()
    return environment


def _stored_solution(session: Session, environment: Environment, mdp, solved, solver, solver_hash) -> Solution:
    solution = session.scalar(
        select(Solution).where(Solution.environment_id == environment.id, Solution.solver_hash == solver_hash)
    )
    if solution is None:
        solution = _solution_row(environment, mdp, solved, solver, solver_hash)
        session.add(solution)
        session.flush()
    return solution


def start_preparing(db: Database, study: Study) -> Study:
    """Hand a ``preparing`` study to its job: in this process in the embedded mode, else the queue."""
    if db.settings.embedded:
        prepare_study(db, study_id=study.id)  # no jobs can be waiting on a study created just now
        with db.reading() as session:
            prepared = session.get(Study, study.id)
            assert prepared is not None  # created just now; deleting it needs its name, which no one has had yet
            return prepared
    publish_prepare(db.settings, study_id=study.id)
    return study


def publish_prepare(settings: Settings, *, study_id: int) -> bool:
    """Send the study's prepare job; False (and a warning) when the broker cannot take it.

    The study stays ``preparing`` then; creating it again sends the job again.
    """
    configure(settings)
    try:
        with app.producer_or_acquire() as producer:
            app.send_task(PREPARE_TASK, args=[study_id], queue=settings.queue, producer=producer, retry=False)
    except Exception as exc:  # kombu raises the transport's own errors
        log.warning(
            "cannot publish the prepare job of study %s (%s); it stays preparing until it is created again",
            study_id, type(exc).__name__,
        )
        return False
    return True


def prepare_study(db: Database, *, study_id: int) -> list[int]:
    """Solve a ``preparing`` study's environment, store the solution and make the study ready.

    Returns the ids of its queued jobs, for the caller to publish (they were held back while it
    prepared). A solve that fails (a Q-learning π* too far from the optimum, ratio scoring with
    E[R(π*)] ≤ 0, memory) fails the study with the reason, and its waiting jobs with it.
    Running it twice is harmless: a study no longer ``preparing`` is left as it is.
    """
    from prefeval.evaluation import (  # torch: lazy, so that reading studies never loads it
        check_finite_solution,
        solve,
        thresholds,
    )

    with db.reading() as session:
        study = session.get(Study, study_id)
        if study is None or study.state != "preparing":
            return []
        spec, env_hash = study.environment.spec, study.environment.spec_hash
        config = config_of(study)
    solver = _solver_settings(config)
    solver_hash = canonical_hash(solver)
    try:
        mdp = build_mdp(spec)  # checked against the limits when the study was created
        with db.reading() as session:
            environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
            assert environment is not None  # the study's environment (a foreign key; nothing deletes them)
            stored = session.scalar(
                select(Solution).where(Solution.environment_id == environment.id, Solution.solver_hash == solver_hash)
            )
        solved = solution_of(stored) if stored is not None else solve(mdp=mdp, config=config)
        check_finite_solution(solution=solved, scored=thresholds(solution=solved, options=config.study), spec=spec)
    except Exception as exc:  # the science failed, not the store: the study cannot be used
        reason = str(exc) if isinstance(exc, PrefevalError) else f"{type(exc).__name__}: {exc}"
        fail_study(db, study_id=study_id, reason=f"preparing the study failed: {reason}")
        log.warning("study %s failed to prepare: %s", study_id, reason)
        return []
    try:
        with db.transaction() as session:
            environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
            assert environment is not None  # the study's environment (a foreign key; nothing deletes them)
            solution = _stored_solution(session, environment, mdp, solved, solver, solver_hash)
            study = session.get(Study, study_id)
            if study is None or study.state != "preparing":
                return []
            study.solution_id, study.state, study.state_reason = solution.id, "ready", None
    except IntegrityError:  # a rival prepare stored the same solution first: use it
        return prepare_study(db, study_id=study_id)
    with db.reading() as session:
        return list(
            session.scalars(select(Job.id).where(Job.study_id == study_id, Job.state == "queued").order_by(Job.id))
        )


def fail_study(db: Database, *, study_id: int, reason: str) -> list[int]:
    """Mark a study ``failed`` and fail its queued jobs with the reason; returns their ids."""
    with db.transaction() as session:
        study = session.get(Study, study_id)
        if study is None:
            return []
        study.state, study.state_reason = "failed", reason
        jobs = session.scalars(select(Job).where(Job.study_id == study_id, Job.state == "queued")).all()
        now = utcnow()
        for job in jobs:
            job.state, job.error, job.finished_at = "failed", reason, now
        return [job.id for job in jobs]


def study_state_of_jobs(db: Database, *, job_ids: list[int]) -> tuple[int, str, str | None] | None:
    """(study id, state, reason) of the study the jobs belong to; None when none exists."""
    with db.reading() as session:
        row = session.execute(
            select(Study.id, Study.state, Study.state_reason)
            .join(Job, Job.study_id == Study.id)
            .where(Job.id.in_(job_ids))
            .limit(1)
        ).first()
    return None if row is None else (row[0], row[1], row[2])


def _same_or_conflict(session: Session, study: Study, definition: StudyDefinition) -> Study:
    from prefeval.environments import spec_hash  # torch: lazy, so that reading studies never loads it

    environment = session.get(Environment, study.environment_id)
    assert environment is not None  # the study's environment (a foreign key; nothing deletes them)
    if (
        environment.spec_hash != spec_hash(definition.environment_spec) or study.config_hash != definition.config_hash
        or study.participation != definition.participation
    ):
        raise Conflict(
            f"a study named {definition.name!r} already exists with another environment or configuration; "
            "choose another name"
        )
    return study


def _solution_row(environment, mdp, solved: EnvironmentSolution, solver, solver_hash) -> Solution:
    from prefeval.solution import solution_arrays  # torch: lazy, so that reading studies never loads it

    buffer = io.BytesIO()
    arrays: dict[str, Any] = solution_arrays(solved)  # as Any: numpy's stub would match allow_pickle too
    np.savez_compressed(buffer, **arrays)
    ties = [
        {"step": int(t), "state": int(s), "actions": [mdp.action_names[a] for a in np.flatnonzero(acts)]}
        for t, s, acts in zip(solved.ties.steps, solved.ties.states, solved.ties.actions)
    ]
    return Solution(
        environment_id=environment.id, solver_hash=solver_hash, solver=solver,
        optimal_return=solved.optimal_return, least_ideal_return=solved.least_ideal_return,
        worst_return=solved.worst_return, completion_probability=solved.completion_probability,
        optimality_gap=solved.optimality_gap,
        has_ties=solved.has_ties, ties=ties,
        optimal_policy=solved.optimal.actions[..., 0].numpy(),
        least_ideal_policy=solved.least_ideal.actions[..., 0].numpy(),
        arrays=buffer.getvalue(),
    )


def get_study(session: Session, name: str) -> Study:
    study = session.scalar(select(Study).where(Study.name == name))
    if study is None:
        known = session.scalars(select(Study.name).order_by(Study.name).limit(10)).all()
        hint = f"; known studies: {', '.join(known)}" if known else "; create one with 'prefeval study create'"
        raise NotFound(f"no study named {name!r}{hint}")
    return study


# --- what a submit needs of its study ------------------------------------------------------------

CHECKER_CACHE_SIZE = 32
"""Studies whose environment a process keeps built for checking submitted sets (an MDP each)."""


@dataclass(frozen=True)
class SubmitContext:
    """A study as a submit needs it: its identity, read with one indexed query per submit, and
    what checking a set against its environment takes, built once per process."""

    id: int
    name: str
    config_hash: str
    environment_hash: str
    mdp: TabularMDP
    pad_with_stay: bool
    learner: str = "demonstrations"
    """What the study learns from: a set without it is refused at submit."""

    @property
    def resolution_key(self) -> str:
        """What the sets ``check`` resolves are resolved for (``demonstration_sets.resolved_for``)."""
        return resolution_key(environment_hash=self.environment_hash, pad_with_stay=self.pad_with_stay)

    def check(self, raw_sets: Sequence[RawDemonstrationSet]) -> list[DemonstrationSet]:
        """Every set resolved against the environment, each holding what the study's learner needs;
        raises DemonstrationError listing every problem."""
        problems = []
        try:
            check_learner_input(learner=self.learner, sets=raw_sets)
        except DemonstrationError as exc:
            problems.extend(exc.problems)
        try:
            resolved = resolve_batch(mdp=self.mdp, raw_sets=list(raw_sets), pad_with_stay=self.pad_with_stay)
        except DemonstrationError as exc:
            problems.extend(exc.problems)
        if problems:
            raise DemonstrationError(problems)
        return resolved


_studies, _environments = Study.__table__, Environment.__table__
_SUBMIT_STUDY = (  # built once: a submit runs it with its name
    select(_studies.c.id, _studies.c.name, _studies.c.config_hash, _studies.c.state, _environments.c.spec_hash)
    .join(_environments, _environments.c.id == _studies.c.environment_id)
    .where(_studies.c.name == bindparam("name"))
)


def submit_context(db: Database, session: Session, name: str) -> SubmitContext:
    """The study ``name`` for a submit (NotFound naming the known studies when there is none).

    The MDP and the padding rule are cached under the study's id, its environment's hash and
    its configuration's hash: content hashes, so a cached entry can never disagree with the row
    it was built from (another database, or a study made again under the same name, has other
    keys), and nothing needs invalidating. At most ``CHECKER_CACHE_SIZE`` studies are kept.
    """
    row = session.connection().execute(_SUBMIT_STUDY, {"name": name}).first()
    if row is None:
        get_study(session, name)  # raises NotFound with the hint
        raise AssertionError("unreachable")
    if row.state == "archived":
        raise Conflict(f"study {name!r} is archived: it takes no more submits")
    # The root database: one cache entry per engine, and a miss reads on a connection of its own.
    mdp, pad, learner = _checker(db.root, row.id, row.spec_hash, row.config_hash)
    return SubmitContext(
        id=row.id, name=row.name, config_hash=row.config_hash, environment_hash=row.spec_hash,
        mdp=mdp, pad_with_stay=pad, learner=learner,
    )


@lru_cache(maxsize=CHECKER_CACHE_SIZE)
def _checker(
    db: Database, study_id: int, environment_hash: str, config_hash: str
) -> tuple[TabularMDP, bool, str]:
    """(MDP, pad_with_stay, learner) of a study, from its rows; see ``submit_context``."""
    with db.reading() as session:
        spec, config = session.execute(
            select(Environment.spec, Study.config)
            .join(Study, Study.environment_id == Environment.id)
            .where(Study.id == study_id, Environment.spec_hash == environment_hash, Study.config_hash == config_hash)
        ).one()
    # EvaluationConfig.to_dict() writes the learner only when it is not demonstrations.
    return build_mdp(spec), study_options_of(config).pad_with_stay, config.get("learner", "demonstrations")


def study_beta(study: Study, solution: Any = None) -> float | None:
    """β as the study applies it: fixed, or eq. 3.1 (or its normalized form) from the solution's
    returns (``solution``: a row with them, by default the study's solution).

    None while a study has no solution (``preparing`` or ``failed``) and no fixed β.
    """
    if solution is None and study.solution_id is not None:
        solution = study.solution
    if solution is None:
        return study.beta
    return scoring(
        optimal_return=solution.optimal_return, least_ideal_return=solution.least_ideal_return,
        worst_return=solution.worst_return, options=study_options_of(study.config),
    ).beta


SOLUTION_FIGURES = (
    Solution.id, Solution.optimal_return, Solution.least_ideal_return, Solution.worst_return, Solution.has_ties,
    Solution.ties,
)
"""What describing a study reads of its solution: not the arrays (megabytes for a large world)."""


def _solution_figures(session: Session, solution_ids: Sequence[int | None]) -> dict[int | None, Any]:
    ids = [i for i in solution_ids if i is not None]
    if not ids:
        return {}
    return {row.id: row for row in session.execute(select(*SOLUTION_FIGURES).where(Solution.id.in_(ids)))}


def job_counts(session: Session, *conditions) -> dict[str, int]:
    """Jobs by state (every state, zeros included) among those matching ``conditions``."""
    found = dict(session.execute(select(Job.state, func.count()).where(*conditions).group_by(Job.state)).all())
    return {state: found.get(state, 0) for state in JOB_STATES}


def describe_study(db: Database, name: str) -> dict[str, Any]:
    """The study, its environment's solution and its job and verdict counts, as plain values."""
    with db.reading() as session:
        return _describe(session, get_study(session, name))


def included(study_id: int) -> ColumnElement[bool]:
    """Evaluations in the analysis: neither their participant nor their batch is excluded."""
    participants = select(Participant.id).where(
        Participant.study_id == study_id, Participant.excluded_reason.is_not(None)
    )
    batches = select(Batch.id).where(Batch.study_id == study_id, Batch.excluded_reason.is_not(None))
    return and_(EvaluationRow.participant_id.not_in(participants), EvaluationRow.batch_id.not_in(batches))


def excluded_reason() -> ColumnElement[Any]:
    """Why an evaluation is out of the analysis: its participant's reason, else its batch's; null
    when it is in it."""
    batch = select(Batch.excluded_reason).where(Batch.id == EvaluationRow.batch_id).scalar_subquery()
    return func.coalesce(Participant.excluded_reason, batch)


def _describe(session: Session, study: Study) -> dict[str, Any]:
    # Each participant once: the evaluation of its latest set (as the summary and the report),
    # the excluded left out.
    latest = (
        select(func.max(EvaluationRow.job_id))
        .where(EvaluationRow.study_id == study.id)
        .group_by(EvaluationRow.participant_id)
    )
    verdicts = dict(
        session.execute(
            select(EvaluationRow.verdict, func.count())
            .where(EvaluationRow.study_id == study.id, EvaluationRow.job_id.in_(latest), included(study.id))
            .group_by(EvaluationRow.verdict)
        ).all()
    )
    solution = _solution_figures(session, [study.solution_id]).get(study.solution_id)
    environment = study.environment
    return {
        "name": study.name,
        "description": study.description,
        "state": study.state,
        "state_reason": study.state_reason,
        "environment": {
            "name": environment.name, "kind": environment.kind, "spec_hash": environment.spec_hash,
            "n_states": environment.n_states, "horizon": environment.horizon,
        },
        "reward_observability": study.reward_observability,
        "score": study.score,
        "beta": study_beta(study, solution),
        "beta_fixed": study.beta is not None,
        # None until the study is ready: its solution is still being computed.
        "optimal_return": None if solution is None else solution.optimal_return,
        "least_ideal_return": None if solution is None else solution.least_ideal_return,
        "has_ties": None if solution is None else solution.has_ties,
        "ties": None if solution is None else solution.ties,
        "config": study.config,
        "mlflow_experiment_id": study.mlflow_experiment_id,
        "participation": study.participation,
        "jobs": job_counts(session, Job.study_id == study.id),
        "verdicts": verdicts,
        "created_at": study.created_at.isoformat(),
    }


def list_studies(session: Session) -> list[dict[str, Any]]:
    counts = dict(session.execute(select(Job.study_id, func.count()).group_by(Job.study_id)).all())
    done = dict(
        session.execute(select(Job.study_id, func.count()).where(Job.state == "succeeded").group_by(Job.study_id)).all()
    )
    studies = session.scalars(select(Study).order_by(Study.created_at)).all()
    solutions = _solution_figures(session, [study.solution_id for study in studies])
    environments = {
        environment_id: name for environment_id, name in session.execute(
            select(Environment.id, Environment.name).where(Environment.id.in_({s.environment_id for s in studies}))
        )
    }
    rows = []
    for study in studies:
        rows.append({
            "name": study.name,
            "environment": environments[study.environment_id],
            "state": study.state,
            "reward_observability": study.reward_observability,
            "beta": study_beta(study, solutions.get(study.solution_id)),
            "jobs": counts.get(study.id, 0),
            "succeeded": done.get(study.id, 0),
            "created_at": study.created_at.isoformat(timespec="seconds"),
        })
    return rows
