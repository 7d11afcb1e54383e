"""Studies: reading a study file, creating the study with its environment's solution, listing.

A study file needs no more than a name, an environment (a path relative to the file, or the
spec inline) and what participants knew of the reward:

    name: pilot
    environment: environment.yaml
    reward_observability: full

and may add ``description``, a fixed ``beta``, ``score``, ``pad_with_stay``, ``solver``,
``q_learning`` and ``irl`` settings (the keys of ``prefeval evaluate --config``).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from prefeval.configuration import read_yaml
from prefeval.environments import build_environment, load_spec, spec_hash
from prefeval.errors import ConfigError, SpecError
from prefeval.evaluation import EvaluationConfig, solve, thresholds
from prefeval.mdp import TabularMDP
from prefeval.planning import EnvironmentSolution, solution_arrays, solution_from_arrays
from service.db import Database
from service.errors import Conflict, NotFound, StudyFileError
from service.models import JOB_STATES, Environment, EvaluationRow, Job, Solution, Study

STUDY_KEYS = {"name", "description", "environment"}
NAME_LENGTH = 200


@dataclass(frozen=True)
class StudyDefinition:
    """A study as its file defines it, checked."""

    name: str
    environment_spec: dict[str, Any]
    config: EvaluationConfig
    description: str | None = None

    @property
    def config_hash(self) -> str:
        return _hash(self.config.to_dict())


def _hash(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def parse_study(data: Any, *, base_dir: Path | None = None, source: str = "study") -> StudyDefinition:
    """Check a study mapping; ``environment`` may be a path relative to ``base_dir``."""
    if not isinstance(data, dict):
        raise StudyFileError(f"{source}: a study must be a mapping with 'name', 'environment' and 'reward_observability'")
    missing = [k for k in ("name", "environment", "reward_observability") if k not in data]
    if missing:
        raise StudyFileError(f"{source}: missing {', '.join(repr(k) for k in missing)}")
    name = data["name"]
    if not isinstance(name, str) or not name.strip() or len(name) > NAME_LENGTH or name != name.strip():
        raise StudyFileError(f"{source}: 'name' must be a non-empty string of at most {NAME_LENGTH} characters, got {name!r}")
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
        build_environment(spec)  # refuse a bad environment before anything is stored
        config = EvaluationConfig.from_dict({k: v for k, v in data.items() if k not in STUDY_KEYS})
        config.check_environment(spec)
    except (SpecError, ConfigError) as exc:
        raise StudyFileError(f"{source}: {exc}") from None
    return StudyDefinition(name=name, environment_spec=spec, config=config, description=description)


def load_study_file(path: str | Path) -> StudyDefinition:
    path = Path(path)
    data = read_yaml(path, what="study file", error=StudyFileError)
    return parse_study(data, base_dir=path.parent, source=str(path))


@lru_cache(maxsize=16)
def _mdp(spec_json: str) -> TabularMDP:
    return build_environment(json.loads(spec_json))


def mdp_of(environment: Environment) -> TabularMDP:
    """The environment's MDP, built once per process."""
    return _mdp(json.dumps(environment.spec, sort_keys=True))


@lru_cache(maxsize=16)
def _solution(solution_id: int, arrays: bytes) -> EnvironmentSolution:
    with np.load(io.BytesIO(arrays), allow_pickle=False) as stored:
        return solution_from_arrays(dict(stored))


def solution_of(solution: Solution) -> EnvironmentSolution:
    """The stored solution as the science core's object, read once per process."""
    return _solution(solution.id, solution.arrays)


def config_of(study: Study) -> EvaluationConfig:
    return EvaluationConfig.from_dict(study.config)


SOLUTION_RULES = 2
"""Raised when the rules of a solution change (2: stationary π̃ completes the task; time-indexed
Q-learning), so a stored solution of older rules is never reused."""


def _solver_settings(config: EvaluationConfig) -> dict[str, Any]:
    settings: dict[str, Any] = {"solver": config.solver, "rules": SOLUTION_RULES}
    if config.solver == "q_learning":
        settings["q_learning"] = config.to_dict()["q_learning"]
    return settings


def create_study(db: Database, definition: StudyDefinition) -> tuple[Study, bool]:
    """Store a study (and its environment and solution, once); returns (study, created).

    Creating the same definition again returns the stored study; a different definition
    under a taken name is a conflict.
    """
    with db.reading() as session:
        existing = session.scalar(select(Study).where(Study.name == definition.name))
        if existing is not None:
            return _same_or_conflict(session, existing, definition), False

    mdp = build_environment(definition.environment_spec)
    env_hash = spec_hash(definition.environment_spec)
    solver = _solver_settings(definition.config)
    solver_hash = _hash(solver)
    solution = None
    with db.reading() as session:
        environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
        if environment is not None:
            solution = session.scalar(
                select(Solution).where(Solution.environment_id == environment.id, Solution.solver_hash == solver_hash)
            )
    if solution is None:
        solved = solve(mdp=mdp, config=definition.config)  # outside any transaction: it can take a while
    else:
        solved = solution_of(solution)
    thresholds(solution=solved, options=definition.config.study)  # refuse ratio scoring when E[R(π*)] ≤ 0

    try:
        with db.transaction() as session:
            environment = session.scalar(select(Environment).where(Environment.spec_hash == env_hash))
            if environment is None:
                environment = Environment(
                    spec_hash=env_hash, name=mdp.name, kind=definition.environment_spec["kind"],
                    spec=definition.environment_spec, n_states=mdp.n_states, n_actions=mdp.n_actions,
                    horizon=mdp.horizon,
                )
                session.add(environment)
                session.flush()
            solution = session.scalar(
                select(Solution).where(Solution.environment_id == environment.id, Solution.solver_hash == solver_hash)
            )
            if solution is None:
                solution = _solution_row(environment, mdp, solved, solver, solver_hash)
                session.add(solution)
                session.flush()
            config = definition.config
            study = Study(
                name=definition.name, description=definition.description, environment_id=environment.id,
                solution_id=solution.id, reward_observability=config.study.reward_observability,
                beta=config.study.beta, score=config.study.score, config=config.to_dict(),
                config_hash=definition.config_hash,
            )
            session.add(study)
    except IntegrityError:  # created at the same moment by someone else
        with db.reading() as session:
            existing = session.scalar(select(Study).where(Study.name == definition.name))
            if existing is None:
                raise
            return _same_or_conflict(session, existing, definition), False
    return study, True


def _same_or_conflict(session: Session, study: Study, definition: StudyDefinition) -> Study:
    environment = session.get(Environment, study.environment_id)
    if environment.spec_hash != spec_hash(definition.environment_spec) or study.config_hash != definition.config_hash:
        raise Conflict(
            f"a study named {definition.name!r} already exists with another environment or configuration; "
            "choose another name"
        )
    return study


def _solution_row(environment, mdp, solved: EnvironmentSolution, solver, solver_hash) -> Solution:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **solution_arrays(solved))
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


def study_beta(study: Study) -> float:
    """β as the study applies it: fixed, or eq. 3.1 (or its normalized form) from the solution."""
    return thresholds(solution=solution_of(study.solution), options=config_of(study).study).beta


def job_counts(session: Session, *conditions) -> dict[str, int]:
    """Jobs by state (every state, zeros included) among those matching ``conditions``."""
    found = dict(session.execute(select(Job.state, func.count()).where(*conditions).group_by(Job.state)).all())
    return {state: found.get(state, 0) for state in JOB_STATES}


def describe_study(db: Database, name: str) -> dict[str, Any]:
    """The study, its environment's solution and its job and verdict counts, as plain values."""
    with db.reading() as session:
        return _describe(session, get_study(session, name))


def _describe(session: Session, study: Study) -> dict[str, Any]:
    verdicts = dict(
        session.execute(
            select(EvaluationRow.verdict, func.count()).where(EvaluationRow.study_id == study.id).group_by(EvaluationRow.verdict)
        ).all()
    )
    solution = study.solution
    environment = study.environment
    return {
        "name": study.name,
        "description": study.description,
        "environment": {
            "name": environment.name, "kind": environment.kind, "spec_hash": environment.spec_hash,
            "n_states": environment.n_states, "horizon": environment.horizon,
        },
        "reward_observability": study.reward_observability,
        "score": study.score,
        "beta": study_beta(study),
        "beta_fixed": study.beta is not None,
        "optimal_return": solution.optimal_return,
        "least_ideal_return": solution.least_ideal_return,
        "has_ties": solution.has_ties,
        "ties": solution.ties,
        "config": study.config,
        "mlflow_experiment_id": study.mlflow_experiment_id,
        "jobs": job_counts(session, Job.study_id == study.id),
        "verdicts": verdicts,
        "created_at": study.created_at.isoformat(),
    }


def list_studies(session: Session) -> list[dict[str, Any]]:
    counts = dict(session.execute(select(Job.study_id, func.count()).group_by(Job.study_id)).all())
    done = dict(
        session.execute(select(Job.study_id, func.count()).where(Job.state == "succeeded").group_by(Job.study_id)).all()
    )
    rows = []
    for study in session.scalars(select(Study).order_by(Study.created_at)):
        rows.append({
            "name": study.name,
            "environment": study.environment.name,
            "reward_observability": study.reward_observability,
            "beta": study_beta(study),
            "jobs": counts.get(study.id, 0),
            "succeeded": done.get(study.id, 0),
            "created_at": study.created_at.isoformat(timespec="seconds"),
        })
    return rows
