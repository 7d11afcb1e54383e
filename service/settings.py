"""One settings object, read from the environment, with defaults that work on a laptop.

With nothing set, prefeval keeps its results in ``prefeval.db`` and MLflow's in
``mlflow.db`` (MLflow 3's own default, artifacts in ``./mlruns``), both in the working
directory, and runs jobs in-process (the embedded mode). Production sets the database, the
broker and the tracking server (see ``docker-compose.yml``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Mapping

from prefeval.errors import ConfigError


@dataclass(frozen=True)
class Settings:
    database_url: str
    """SQLAlchemy URL; a plain ``postgresql://user@host/db`` is given the psycopg 3 driver."""
    broker_url: str | None
    """Celery broker (``redis://host:6379/0``); unset means the embedded mode."""
    tracking_uri: str
    """MLflow tracking URI: a server (``http://host:5000``) or a local store."""
    queue: str = "prefeval"
    """Celery queue the jobs go on."""
    chunk_size: int = 16
    """Jobs of one study learned together by one task (batched IRL)."""
    max_attempts: int = 3
    """Attempts a job gets (each claim by a worker counts) before it is ``failed``."""
    lease_seconds: float = 300.0
    """A running job's lease; its worker renews it every third of this while it works."""
    requeue_after_seconds: float = 600.0
    """A queued job older than this, while the broker's queue is empty, is published again."""
    sweep_seconds: float = 60.0
    """How often each worker looks for jobs whose lease ran out (0 turns the sweep off)."""
    torch_threads: int = 1
    """Torch threads per worker process: one per process is fastest on shared cores."""
    tracking_timeout_seconds: float = 10.0
    """How long one MLflow request may take before the tracking server counts as down."""
    admin_token: str | None = field(default=None, repr=False)
    """Bearer token of the API's administrator (creates studies and tokens); unset: no admin."""
    max_body_bytes: int = 10_000_000
    """Largest API request body."""
    max_sets_per_batch: int = 1000
    """Demonstration sets in one submitted batch."""
    max_trajectories_per_set: int = 100
    """Trajectories in one participant's set."""
    max_trajectory_length: int = 10_000
    """Steps in one trajectory of an infinite-horizon world (a finite one allows its horizon)."""
    max_metadata_keys: int = 50
    """Keys of one set's metadata, nested keys counted."""
    max_metadata_bytes: int = 8192
    """Size of one set's metadata as compact JSON."""
    max_states: int = 2_000_000
    """States of an environment (checked before anything that size is allocated)."""
    max_transitions: int = 50_000_000
    """Stored (state, action, successor) entries of an environment: S · A · U."""
    max_horizon: int = 1000
    """Steps of a finite-horizon environment."""
    max_features: int = 1000
    """State features (the reward network's input)."""
    max_network_parameters: int = 1_000_000
    """Weights and biases of one participant's reward network."""
    max_irl_iterations: int = 5000
    """The largest ``irl.iterations`` a study may set."""
    max_q_learning_episodes: int = 1_000_000
    """The largest ``q_learning.episodes`` a study may set."""
    job_time_limit_seconds: float = 3600.0
    """Wall time one chunk of jobs may take; past it the job fails with that reason."""
    inline_solve_states: int = 20_000
    """Environments up to this many states are solved inside ``POST /studies``; larger ones as a
    job of their own while the study is ``preparing``."""

    ENVIRONMENT = {
        "database_url": "PREFEVAL_DATABASE_URL",
        "broker_url": "PREFEVAL_BROKER_URL",
        "tracking_uri": "MLFLOW_TRACKING_URI",
        "queue": "PREFEVAL_QUEUE",
        "chunk_size": "PREFEVAL_CHUNK_SIZE",
        "max_attempts": "PREFEVAL_MAX_ATTEMPTS",
        "lease_seconds": "PREFEVAL_LEASE_SECONDS",
        "requeue_after_seconds": "PREFEVAL_REQUEUE_AFTER_SECONDS",
        "sweep_seconds": "PREFEVAL_SWEEP_SECONDS",
        "torch_threads": "PREFEVAL_TORCH_THREADS",
        "tracking_timeout_seconds": "PREFEVAL_TRACKING_TIMEOUT_SECONDS",
        "admin_token": "PREFEVAL_ADMIN_TOKEN",
        "max_body_bytes": "PREFEVAL_MAX_BODY_BYTES",
        "max_sets_per_batch": "PREFEVAL_MAX_SETS_PER_BATCH",
        "max_trajectories_per_set": "PREFEVAL_MAX_TRAJECTORIES_PER_SET",
        "max_trajectory_length": "PREFEVAL_MAX_TRAJECTORY_LENGTH",
        "max_metadata_keys": "PREFEVAL_MAX_METADATA_KEYS",
        "max_metadata_bytes": "PREFEVAL_MAX_METADATA_BYTES",
        "max_states": "PREFEVAL_MAX_STATES",
        "max_transitions": "PREFEVAL_MAX_TRANSITIONS",
        "max_horizon": "PREFEVAL_MAX_HORIZON",
        "max_features": "PREFEVAL_MAX_FEATURES",
        "max_network_parameters": "PREFEVAL_MAX_NETWORK_PARAMETERS",
        "max_irl_iterations": "PREFEVAL_MAX_IRL_ITERATIONS",
        "max_q_learning_episodes": "PREFEVAL_MAX_Q_LEARNING_EPISODES",
        "job_time_limit_seconds": "PREFEVAL_JOB_TIME_LIMIT_SECONDS",
        "inline_solve_states": "PREFEVAL_INLINE_SOLVE_STATES",
    }
    """The environment variable that sets each field."""

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, cwd: str | Path | None = None) -> "Settings":
        environ = os.environ if environ is None else environ
        cwd = Path(cwd or os.getcwd()).resolve()
        values: dict[str, object] = {
            "database_url": f"sqlite:///{cwd / 'prefeval.db'}",
            "broker_url": None,
            "tracking_uri": f"sqlite:///{cwd / 'mlflow.db'}",
        }
        types = {f.name: f.type for f in fields(cls)}
        for name, variable in cls.ENVIRONMENT.items():
            raw = environ.get(variable)
            if raw is None or raw.strip() == "":
                continue
            raw = raw.strip()
            kind = types[name]
            try:
                values[name] = int(raw) if kind == "int" else float(raw) if kind == "float" else raw
            except ValueError:
                raise ConfigError(f"{variable} must be a number, got {raw!r}") from None
        settings = cls(**values)
        settings.check()
        return settings

    def check(self) -> None:
        for name in (
            "chunk_size", "max_attempts", "torch_threads", "max_body_bytes", "max_sets_per_batch",
            "max_trajectories_per_set", "max_trajectory_length", "max_metadata_keys", "max_metadata_bytes",
            "max_states", "max_transitions", "max_horizon", "max_features", "max_network_parameters",
            "max_irl_iterations", "max_q_learning_episodes", "inline_solve_states",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{self.ENVIRONMENT[name]} must be at least 1, got {getattr(self, name)}")
        for name in ("lease_seconds", "requeue_after_seconds", "tracking_timeout_seconds", "job_time_limit_seconds"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{self.ENVIRONMENT[name]} must be positive, got {getattr(self, name)}")
        if self.sweep_seconds < 0:
            raise ConfigError(f"{self.ENVIRONMENT['sweep_seconds']} must be >= 0, got {self.sweep_seconds}")
        if "://" not in self.database_url:
            raise ConfigError(
                f"{self.ENVIRONMENT['database_url']} must be a URL such as sqlite:///prefeval.db or "
                f"postgresql://user@host/db, got {self.database_url!r}"
            )

    @property
    def embedded(self) -> bool:
        """No broker: ``submit`` runs the jobs in-process through the same task code."""
        return self.broker_url is None

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL with a driver SQLAlchemy has here (psycopg 3 for PostgreSQL)."""
        url = self.database_url
        for prefix in ("postgres://", "postgresql://"):
            if url.startswith(prefix):
                return "postgresql+psycopg://" + url[len(prefix):]
        return url

    def describe_database(self) -> str:
        return hide_passwords(self.database_url)

    def describe(self, environ: Mapping[str, str] | None = None) -> list[tuple[str, str, str]]:
        """(environment variable, value in use, where it came from) with passwords hidden."""
        environ = os.environ if environ is None else environ
        rows = []
        for name, variable in self.ENVIRONMENT.items():
            value = getattr(self, name)
            if name == "admin_token":
                shown = "(set, not shown)" if value else "(unset: no administrator)"
            elif value is None:
                shown = "(unset: embedded mode, jobs run in-process)"
            else:
                shown = hide_passwords(str(value))
            source = "environment" if environ.get(variable, "").strip() else "default"
            rows.append((variable, shown, source))
        return rows


_CREDENTIALS = re.compile(r"(://[^/\s:@]*):[^/\s@]*@")


def hide_passwords(text: str) -> str:
    """``scheme://user:secret@host`` becomes ``scheme://user:***@host``, wherever a URL is in the text."""
    return _CREDENTIALS.sub(r"\1:***@", text)
