"""The SQL schema (SQLAlchemy 2 typed ORM); SQLite and PostgreSQL are both first-class.

The database is the source of truth for a study: the broker only carries job ids, and
MLflow is a view of what is here. Arrays (learned rewards and policies, the environment's
policies) are stored as ``.npy`` bytes; a set's resolved indices in service.store.resolved's form.
"""

from __future__ import annotations

import io
from datetime import UTC, datetime
from typing import Any, ClassVar

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from service.vocabulary import HASH_LENGTH


def utcnow() -> datetime:
    return datetime.now(UTC)


class NumpyArray(TypeDecorator):
    """A numpy array kept as ``.npy`` bytes (dtype and shape included)."""

    impl = LargeBinary
    cache_ok = True

    def process_bind_param(self, value: np.ndarray | None, dialect) -> bytes | None:
        if value is None:
            return None
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(value), allow_pickle=False)
        return buffer.getvalue()

    def process_result_value(self, value: bytes | None, dialect) -> np.ndarray | None:
        if value is None:
            return None
        return np.load(io.BytesIO(value), allow_pickle=False)


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC timestamps on both databases (SQLite drops the zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is not None and value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value


class Base(DeclarativeBase):
    # Named constraints, so that Alembic migrations can refer to them on both databases.
    metadata = MetaData(
        naming_convention={
            "ix": "ix_%(table_name)s_%(column_0_N_name)s",
            "uq": "uq_%(table_name)s_%(column_0_N_name)s",
            "ck": "ck_%(table_name)s_%(constraint_name)s",
            "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
            "pk": "pk_%(table_name)s",
        }
    )
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, list[Any]: JSON, datetime: UTCDateTime}


class Environment(Base):
    """An environment specification, stored once by the hash of its content."""

    __tablename__ = "environments"

    id: Mapped[int] = mapped_column(primary_key=True)
    spec_hash: Mapped[str] = mapped_column(String(HASH_LENGTH), unique=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(40))
    spec: Mapped[dict[str, Any]]
    n_states: Mapped[int]
    n_actions: Mapped[int]
    horizon: Mapped[int | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    solutions: Mapped[list[Solution]] = relationship(back_populates="environment")


class Solution(Base):
    """The environment's own side of the pipeline (π*, π̃, their returns, ties), per solver.

    Computed once, when the first study on the environment is created; workers load it
    instead of planning again. ``arrays`` holds every array of the solution (npz bytes).
    """

    __tablename__ = "solutions"
    __table_args__ = (UniqueConstraint("environment_id", "solver_hash"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environments.id", ondelete="CASCADE"))
    solver_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    """Hash of the solver settings (value iteration, or Q-learning and its configuration)."""
    solver: Mapped[dict[str, Any]]
    optimal_return: Mapped[float] = mapped_column(Float)
    least_ideal_return: Mapped[float] = mapped_column(Float)
    worst_return: Mapped[float] = mapped_column(Float)
    completion_probability: Mapped[float] = mapped_column(Float)
    optimality_gap: Mapped[float | None] = mapped_column(Float)
    """Exact E[R(π*)] minus the solver's: non-zero only for Q-learning."""
    has_ties: Mapped[bool] = mapped_column(Boolean)
    ties: Mapped[list[Any]]
    optimal_policy: Mapped[np.ndarray] = mapped_column(NumpyArray)
    """[T, S] int8 π*."""
    least_ideal_policy: Mapped[np.ndarray] = mapped_column(NumpyArray)
    """[T, S] int8 π̃."""
    arrays: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    environment: Mapped[Environment] = relationship(back_populates="solutions")


class Study(Base):
    """A user study: one environment, what participants knew of R, and the configuration."""

    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environments.id"))
    solution_id: Mapped[int | None] = mapped_column(ForeignKey("solutions.id"))
    """None while the study is ``preparing`` (or ``failed`` to prepare)."""
    state: Mapped[str] = mapped_column(String(20), default="ready", server_default="ready")
    """preparing | ready | failed | archived (STUDY_STATES)."""
    state_reason: Mapped[str | None] = mapped_column(Text)
    """Why preparing failed; None otherwise."""
    reward_observability: Mapped[str] = mapped_column(String(20))
    beta: Mapped[float | None] = mapped_column(Float)
    """A fixed β (thesis 6.3), or None for eq. 3.1."""
    score: Mapped[str] = mapped_column(String(20))
    config: Mapped[dict[str, Any]]
    """EvaluationConfig.to_dict(): IRL settings, solver and the study options."""
    config_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    mlflow_experiment_id: Mapped[str | None] = mapped_column(String(64))
    participation: Mapped[dict[str, Any] | None]
    """The study file's ``participation:`` section, checked (service.participation); None: no app."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    environment: Mapped[Environment] = relationship()
    solution: Mapped[Solution | None] = relationship()


class Participant(Base):
    """A participant, by the study's own pseudonymous id."""

    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("study_id", "external_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    external_id: Mapped[str] = mapped_column(String(200))
    metadata_: Mapped[dict[str, Any]] = mapped_column("metadata", default=dict)
    """What the study records about the participant, such as the condition."""
    excluded_reason: Mapped[str | None] = mapped_column(Text)
    """Why the participant is left out of the analysis (``prefeval participant exclude``); None: in it."""
    excluded_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Batch(Base):
    """Demonstration sets submitted together; the same content sent again is the same batch."""

    __tablename__ = "batches"
    __table_args__ = (UniqueConstraint("study_id", "content_hash"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    content_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    """Hash of the sorted set hashes."""
    n_sets: Mapped[int]
    source: Mapped[str | None] = mapped_column(String(500))
    mlflow_run_id: Mapped[str | None] = mapped_column(String(64))
    excluded_reason: Mapped[str | None] = mapped_column(Text)
    """Why the batch's evaluations are left out of the analysis (a test submission, say); None: in it."""
    excluded_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class DemonstrationSetRow(Base):
    """One participant's demonstrations as submitted; unique by content within a study."""

    __tablename__ = "demonstration_sets"
    __table_args__ = (UniqueConstraint("study_id", "content_hash"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    content_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    content: Mapped[dict[str, Any]]
    """The set as submitted: participant, metadata, trajectories, and comparisons when it has any."""
    n_trajectories: Mapped[int]
    n_comparisons: Mapped[int] = mapped_column(default=0, server_default="0")
    resolved: Mapped[bytes | None] = mapped_column(LargeBinary)
    """The set as state and action indices, as the submit's check resolved it (zlib-compressed int64,
    service.store.resolved); null on a row stored before migration 0007."""
    resolved_for: Mapped[str | None] = mapped_column(String(HASH_LENGTH))
    """What ``resolved`` was resolved for: its format, the environment's spec hash and the padding."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    participant: Mapped[Participant] = relationship()


class Job(Base):
    """Learning and scoring one demonstration set under the study's configuration."""

    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("demonstration_set_id", "config_hash"),
        Index("ix_jobs_study_state", "study_id", "state"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    batch_id: Mapped[str] = mapped_column(ForeignKey("batches.id", ondelete="CASCADE"), index=True)
    demonstration_set_id: Mapped[int] = mapped_column(ForeignKey("demonstration_sets.id", ondelete="CASCADE"))
    config_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    state: Mapped[str] = mapped_column(String(20), default="queued")
    """queued | running | succeeded | failed."""
    attempts: Mapped[int] = mapped_column(default=0)
    """Claims by a worker so far; a claim past Settings.max_attempts fails the job."""
    lease_token: Mapped[str | None] = mapped_column(String(36))
    """Set at each claim: only the holder of the current token may finish the job."""
    lease_expires_at: Mapped[datetime | None]
    worker: Mapped[str | None] = mapped_column(String(200))
    """host:pid of the worker holding the lease."""
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    """0..1: IRL iterations done over the cap."""
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    published_at: Mapped[datetime | None]
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    demonstration_set: Mapped[DemonstrationSetRow] = relationship()


class EvaluationRow(Base):
    """Every figure of one participant's evaluation, with R̂ and π̂; one per set and configuration."""

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("demonstration_set_id", "config_hash"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), unique=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    batch_id: Mapped[str] = mapped_column(ForeignKey("batches.id", ondelete="CASCADE"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    demonstration_set_id: Mapped[int] = mapped_column(ForeignKey("demonstration_sets.id", ondelete="CASCADE"))
    config_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    optimal_return: Mapped[float] = mapped_column(Float)
    least_ideal_return: Mapped[float] = mapped_column(Float)
    beta: Mapped[float] = mapped_column(Float)
    learned_return: Mapped[float] = mapped_column(Float)
    alpha: Mapped[float] = mapped_column(Float)
    verdict: Mapped[str] = mapped_column(String(20))
    preference_case: Mapped[str] = mapped_column(String(20))
    score: Mapped[str] = mapped_column(String(20))
    has_ties: Mapped[bool] = mapped_column(Boolean)
    ties: Mapped[list[Any]]
    demonstrations_optimal: Mapped[bool] = mapped_column(Boolean)
    demonstration_returns: Mapped[list[Any]]
    evd: Mapped[float] = mapped_column(Float)
    learned_reward: Mapped[np.ndarray] = mapped_column(NumpyArray)
    """[S] R̂ per state."""
    learned_policy: Mapped[np.ndarray] = mapped_column(NumpyArray)
    """[T, S] int8 π̂."""
    training_curve: Mapped[dict[str, Any]]
    """The TrainingCurve's fields ({"loss": [...], "visitation_gap": [...], ...}) per iteration."""
    iterations: Mapped[int]
    converged: Mapped[bool] = mapped_column(Boolean)
    optimal_actions: Mapped[list[Any] | None]
    learned_actions: Mapped[list[Any] | None]
    verdict_reason: Mapped[str | None] = mapped_column(Text)
    """Why the verdict is undefined; null when there is one."""
    horizon: Mapped[int | None]
    optimality_gap: Mapped[float | None] = mapped_column(Float)
    """Exact E[R(π*)] minus the solver's (0 for value iteration)."""
    tie_preferences: Mapped[list[Any] | None]
    """The ties of R the participant reached, with R̂'s ranking of the tied actions."""
    new_ties: Mapped[list[Any] | None]
    """Where the participant's action is not optimal under R, with the return lost."""
    alpha_range: Mapped[list[Any] | None]
    beta_range: Mapped[list[Any] | None]
    robust_verdict: Mapped[str | None] = mapped_column(String(20))
    """Partial observability: adaptable | unadaptable for every reward participants could believe, or depends."""
    learner: Mapped[str] = mapped_column(String(20), default="demonstrations", server_default="demonstrations")
    """demonstrations | comparisons | both: what R̂ was learned from."""
    comparison_accuracy: Mapped[float | None] = mapped_column(Float)
    """Share of the participant's strict answers that R̂ orders the same way; null without comparisons."""
    ensemble_disagreement: Mapped[float | None] = mapped_column(Float)
    """Mean variance across the ensemble of P̂[a ≻ b] on the participant's pairs."""
    member_rewards: Mapped[np.ndarray | None] = mapped_column(NumpyArray)
    """[K, S] each ensemble member's normalised R̂: what suggestions rank the next pairs with."""
    alpha_min: Mapped[float | None] = mapped_column(Float)
    """The lowest α over every policy optimal under R̂, for every seed; null before migration 0006."""
    alpha_max: Mapped[float | None] = mapped_column(Float)
    seed_alphas: Mapped[list[Any] | None]
    """α of π̂ for each seed of the ensemble, the learner's seed first."""
    relative_alpha: Mapped[float | None] = mapped_column(Float)
    """(E[R(π̂)] − E[R(π̃)]) / (E[R(π*)] − E[R(π̃)]): α in units that shifting R does not move."""
    learned_completion: Mapped[float | None] = mapped_column(Float)
    """The probability that π̂ completes the task."""
    required_completion: Mapped[float | None] = mapped_column(Float)
    """The probability of completing the study requires (by default π*'s own)."""
    reward_inputs: Mapped[str] = mapped_column(String(20), default="state", server_default="state")
    """state | state_action | transition: what the learned reward reads, r(s), r(s, a) or r(s, a, s′)."""
    mlflow_run_id: Mapped[str | None] = mapped_column(String(64))
    in_mlflow: Mapped[bool] = mapped_column(Boolean, default=False, index=True)
    """The run is fully logged; False means ``prefeval sync`` still has it to do."""
    logged_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    participant: Mapped[Participant] = relationship()


class Token(Base):
    """A study's API token: only its SHA-256 is kept; the token itself is shown once."""

    __tablename__ = "tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    scope: Mapped[str] = mapped_column(String(10))
    """submit (the study's app: submit, read its own jobs) | read (analysis)."""
    token_hash: Mapped[str] = mapped_column(String(HASH_LENGTH), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))
    """The token's first characters, to tell tokens apart in listings."""
    label: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]


class AuditEntry(Base):
    """One withdrawal, exclusion, inclusion, archiving or deletion: who, when, why, and what went.

    No personal data: the participant is an opaque hash (``service.stewardship.participant_hash``),
    never its id or metadata; the study is its name, which outlives a deleted study. Where MLflow
    runs go with it, their ids are written here in the same transaction as the SQL deletion
    (``mlflow_state`` pending), and the entry is marked done once MLflow has deleted them.
    """

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    action: Mapped[str] = mapped_column(String(20))
    """withdraw | exclude | include | archive | delete (AUDIT_ACTIONS)."""
    study: Mapped[str] = mapped_column(String(200), index=True)
    participant_hash: Mapped[str | None] = mapped_column(String(HASH_LENGTH))
    batch_id: Mapped[str | None] = mapped_column(String(36))
    operator: Mapped[str] = mapped_column(String(200))
    """The command line's user, or "admin token" for the API."""
    reason: Mapped[str | None] = mapped_column(Text)
    removed: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """What went: counts of sets, evaluations, jobs and MLflow runs (and participants for a study)."""
    mlflow_state: Mapped[str] = mapped_column(String(10), default="none", index=True)
    """none (nothing in MLflow) | pending (runs to delete) | done."""
    mlflow_pending: Mapped[dict[str, Any] | None]
    """What MLflow still has to delete: experiment id, run ids, evaluation ids, the experiment itself."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]


class Invite(Base):
    """One invited-mode link (``prefeval invite``): only the SHA-256 of its secret is kept."""

    __tablename__ = "invites"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    secret_hash: Mapped[str] = mapped_column(String(HASH_LENGTH), unique=True)
    label: Mapped[str] = mapped_column(String(200))
    """What the participant is called in the study's results (``invite-0001``)."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    used_at: Mapped[datetime | None]
    """When the link opened its session: each link opens one."""


class ParticipationSession(Base):
    """One participant's visit to a study's app (service.participation), from the link to the code.

    The browser holds the session's secret in a cookie; only its SHA-256 is kept. ``episodes``
    are the demonstration episodes as they were posted (actions and step times), kept when the
    session is abandoned; the set is submitted (``batch_id``) once the last one has come.
    """

    __tablename__ = "participation_sessions"
    __table_args__ = (UniqueConstraint("study_id", "external_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    secret_hash: Mapped[str] = mapped_column(String(HASH_LENGTH), unique=True)
    external_id: Mapped[str] = mapped_column(String(200))
    """The recruitment platform's id (open mode) or the invite's label (invited mode)."""
    invite_id: Mapped[int | None] = mapped_column(ForeignKey("invites.id", ondelete="CASCADE"), unique=True)
    condition: Mapped[str | None] = mapped_column(String(200))
    stage: Mapped[str] = mapped_column(String(20))
    """consent | instructions | practice | demonstrations | comparisons | completion (participation.STAGES)."""
    episodes: Mapped[list[Any]] = mapped_column(default=list)
    comparisons: Mapped[list[Any]] = mapped_column(default=list, server_default="[]")
    """The comparison questions, chosen when the stage begins (``left``, ``right``: trajectories,
    ``states``: each one's states for the page), each with its ``choice`` and ``time_ms`` once answered."""
    playing: Mapped[dict[str, Any] | None]
    """In a world the server steps (slip, several start states): the episode in progress, its
    ``episode`` number (0: the practice), ``states`` drawn so far, ``actions``, ``step_times_ms``
    and the session's ``seed``; None where the page moves the participant itself."""
    batch_id: Mapped[str | None] = mapped_column(String(36))
    """The batch the participant's set went in with, once every demonstration and answer came."""
    completion_code: Mapped[str] = mapped_column(String(32))
    abandoned: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    """Expired before it finished; its episodes are kept."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    expires_at: Mapped[datetime]
    finished_at: Mapped[datetime | None]
