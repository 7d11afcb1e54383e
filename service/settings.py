"""One settings object, read from the environment, with defaults that work on a laptop.

With nothing set, prefeval keeps its results in ``prefeval.db`` and MLflow's in
``mlflow.db`` (MLflow 3's own default, artifacts in ``./mlruns``), both in the working
directory, and runs jobs in-process (the embedded mode). Production sets the database, the
broker and the tracking server (see ``docker-compose.yml``).

``Settings`` is a pydantic-settings model: each field is read from its environment variable
(``PREFEVAL_`` + the upper-case name; ``MLFLOW_TRACKING_URI`` for the tracking URI) and
validated, and a bad value is a ``ConfigError`` naming the variable. ``Settings.from_env``
is the constructor: it reads a given mapping (tests) or ``os.environ``.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping
from contextvars import ContextVar
from pathlib import Path
from typing import Any, ClassVar, Literal
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict
from pydantic_settings.sources.utils import parse_env_vars

from prefeval.configuration import MAX_SEED_ENSEMBLE
from prefeval.errors import ConfigError

# The mapping and working directory of the ``from_env`` call in progress: the environment
# source and the working-directory defaults read them (a context variable, so threads and
# tasks building settings at once do not see each other's).
_SOURCE: ContextVar[tuple[Mapping[str, str], Path] | None] = ContextVar("prefeval_settings_source", default=None)


def _cwd() -> Path:
    source = _SOURCE.get()
    return source[1] if source is not None else Path.cwd().resolve()


def _default_database() -> str:
    return f"sqlite:///{_cwd() / 'prefeval.db'}"


def _default_tracking() -> str:
    return f"sqlite:///{_cwd() / 'mlflow.db'}"


class AdminToken(SecretStr):
    """The administrator's bearer token: masked in ``str``, ``repr`` and dumps.

    ``get_secret_value()`` gives the token; ``encode()`` its bytes for ``hmac.compare_digest``.
    """

    def encode(self, encoding: str = "utf-8") -> bytes:
        return self.get_secret_value().encode(encoding)


def _env(variable: str, **kwargs: Any) -> Any:
    """A field read from ``variable`` (and settable by its name in ``replace``)."""
    return Field(validation_alias=variable, **kwargs)


class _EnvironSource(EnvSettingsSource):
    """The environment of ``from_env``: its mapping, else ``os.environ``; blank values are unset."""

    def _load_env_vars(self) -> Mapping[str, str | None]:
        source = _SOURCE.get()
        environ = os.environ if source is None else source[0]
        present = {k: v.strip() for k, v in environ.items() if isinstance(v, str) and v.strip()}
        return parse_env_vars(present, self.case_sensitive, self.env_ignore_empty, self.env_parse_none_str)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(
        frozen=True,  # hashable: engines and the Celery configuration are cached per settings
        case_sensitive=True,
        extra="ignore",
        validate_by_name=True,
        validate_by_alias=True,
        use_attribute_docstrings=True,
        hide_input_in_errors=True,  # ConfigError shows the (masked) input itself
    )

    database_url: str = _env("PREFEVAL_DATABASE_URL", default_factory=_default_database)
    """SQLAlchemy URL; a plain ``postgresql://user@host/db`` is given the psycopg 3 driver."""
    broker_url: str | None = _env("PREFEVAL_BROKER_URL", default=None)
    """Celery broker (``redis://host:6379/0``); unset means the embedded mode."""
    tracking_uri: str = _env("MLFLOW_TRACKING_URI", default_factory=_default_tracking)
    """MLflow tracking URI: a server (``http://host:5000``) or a local store."""
    mlflow_ui_url: str | None = _env("PREFEVAL_MLFLOW_UI_URL", default=None)
    """The MLflow UI's address as a reader's browser reaches it (``https://mlflow.lab.org``), for
    the links of a report; unset: the tracking URI when it is a server, else no links."""
    queue: str = _env("PREFEVAL_QUEUE", default="prefeval", min_length=1)
    """Celery queue the jobs go on."""
    chunk_size: int = _env("PREFEVAL_CHUNK_SIZE", default=16, ge=1)
    """Jobs of one study learned together by one task (batched IRL)."""
    max_attempts: int = _env("PREFEVAL_MAX_ATTEMPTS", default=3, ge=1)
    """Attempts a job gets (each claim by a worker counts) before it is ``failed``."""
    lease_seconds: float = _env("PREFEVAL_LEASE_SECONDS", default=300.0, gt=0, allow_inf_nan=False)
    """A running job's lease; its worker renews it every third of this while it works."""
    requeue_after_seconds: float = _env("PREFEVAL_REQUEUE_AFTER_SECONDS", default=600.0, gt=0, allow_inf_nan=False)
    """A queued job older than this, while the broker's queue is empty, is published again."""
    sweep_seconds: float = _env("PREFEVAL_SWEEP_SECONDS", default=60.0, ge=0, allow_inf_nan=False)
    """How often each worker looks for jobs whose lease ran out (0 turns the sweep off)."""
    worker_nice: int = _env("PREFEVAL_WORKER_NICE", default=10, ge=0, le=19)
    """The CPU niceness of ``prefeval worker`` and its pool processes (0: the API's priority, 19:
    the lowest). Learning is batch work and a submit is a person waiting: on a host the API
    shares, the scheduler gives a nice-0 process about nine times the CPU of a nice-10 one."""
    torch_threads: int = _env("PREFEVAL_TORCH_THREADS", default=1, ge=1)
    """Torch threads per worker process: one per process is fastest on shared cores."""
    device: Literal["auto", "cpu", "cuda"] = _env("PREFEVAL_DEVICE", default="auto")
    """What a study's ``irl.device: auto`` means in a worker: cpu, cuda, or auto (cuda when torch sees one)."""
    broker_timeout_seconds: float = _env("PREFEVAL_BROKER_TIMEOUT_SECONDS", default=5.0, gt=0, allow_inf_nan=False)
    """How long a publish keeps trying to reach the broker before the broker counts as down
    (a submit then stores its jobs and answers ``published: false``; the sweep publishes them)."""
    tracking_timeout_seconds: float = _env("PREFEVAL_TRACKING_TIMEOUT_SECONDS", default=10.0, gt=0, allow_inf_nan=False)
    """How long one MLflow request may take before the tracking server counts as down."""
    admin_token: AdminToken | None = _env("PREFEVAL_ADMIN_TOKEN", default=None)
    """Bearer token of the API's administrator (creates studies and tokens); unset: no admin."""
    max_body_bytes: int = _env("PREFEVAL_MAX_BODY_BYTES", default=10_000_000, ge=1)
    """Largest API request body."""
    max_import_bytes: int = _env("PREFEVAL_MAX_IMPORT_BYTES", default=100_000_000, ge=1)
    """Largest archive ``POST /studies/import`` takes (its files unpacked: at most 20 times this)."""
    max_request_seconds: float = _env("PREFEVAL_MAX_REQUEST_SECONDS", default=30.0, gt=0, allow_inf_nan=False)
    """CPU seconds the API may spend parsing and checking one request body (422 past it)."""
    max_sets_per_batch: int = _env("PREFEVAL_MAX_SETS_PER_BATCH", default=1000, ge=1)
    """Demonstration sets in one submitted batch."""
    max_trajectories_per_set: int = _env("PREFEVAL_MAX_TRAJECTORIES_PER_SET", default=100, ge=1)
    """Trajectories in one participant's set."""
    max_trajectory_length: int = _env("PREFEVAL_MAX_TRAJECTORY_LENGTH", default=10_000, ge=1)
    """Steps in one trajectory of an infinite-horizon world (a finite one allows its horizon)."""
    max_comparisons_per_set: int = _env("PREFEVAL_MAX_COMPARISONS_PER_SET", default=1000, ge=1)
    """Comparisons in one participant's set (each side's steps limited as a trajectory's)."""
    max_suggestions: int = _env("PREFEVAL_MAX_SUGGESTIONS", default=50, ge=1)
    """Pairs one suggestions request may ask for (``n``)."""
    max_metadata_keys: int = _env("PREFEVAL_MAX_METADATA_KEYS", default=50, ge=1)
    """Keys of one set's metadata, nested keys counted."""
    max_metadata_bytes: int = _env("PREFEVAL_MAX_METADATA_BYTES", default=8192, ge=1)
    """Size of one set's metadata as compact JSON."""
    max_states: int = _env("PREFEVAL_MAX_STATES", default=2_000_000, ge=1)
    """States of an environment (checked before anything that size is allocated)."""
    max_transitions: int = _env("PREFEVAL_MAX_TRANSITIONS", default=50_000_000, ge=1)
    """Stored (state, action, successor) entries of an environment: S · A · U."""
    max_horizon: int = _env("PREFEVAL_MAX_HORIZON", default=1000, ge=1)
    """Steps of a finite-horizon environment."""
    max_features: int = _env("PREFEVAL_MAX_FEATURES", default=1000, ge=1)
    """State features (the reward network's input)."""
    max_network_parameters: int = _env("PREFEVAL_MAX_NETWORK_PARAMETERS", default=1_000_000, ge=1)
    """Weights and biases of one participant's reward network."""
    max_irl_iterations: int = _env("PREFEVAL_MAX_IRL_ITERATIONS", default=5000, ge=1)
    """The largest ``irl.iterations`` a study may set."""
    max_q_learning_episodes: int = _env("PREFEVAL_MAX_Q_LEARNING_EPISODES", default=1_000_000, ge=1)
    """The largest ``q_learning.episodes`` a study may set."""
    max_q_learning_steps: int = _env("PREFEVAL_MAX_Q_LEARNING_STEPS", default=10_000, ge=1)
    """The largest ``q_learning.max_steps`` (steps of one episode) a study may set."""
    max_layers: int = _env("PREFEVAL_MAX_LAYERS", default=16, ge=1)
    """Hidden layers of the reward network (``irl.hidden_sizes``), checked before the list is walked."""
    max_layer_width: int = _env("PREFEVAL_MAX_LAYER_WIDTH", default=4096, ge=1)
    """Units of one hidden layer."""
    max_comparison_iterations: int = _env("PREFEVAL_MAX_COMPARISON_ITERATIONS", default=5000, ge=1)
    """The largest ``comparisons.iterations`` a study may set."""
    max_ensemble: int = _env("PREFEVAL_MAX_ENSEMBLE", default=32, ge=1)
    """The largest ``comparisons.ensemble`` (reward models per participant) a study may set."""
    max_seed_ensemble: int = _env("PREFEVAL_MAX_SEED_ENSEMBLE", default=MAX_SEED_ENSEMBLE, ge=1, le=MAX_SEED_ENSEMBLE)
    """The largest ``seed_ensemble`` a study may set (at most the science core's 32)."""
    max_steps_per_set: int = _env("PREFEVAL_MAX_STEPS_PER_SET", default=1_000_000, ge=1)
    """Steps of one participant's set: every trajectory's and both sides of every comparison."""
    app_session_calls: int = _env("PREFEVAL_APP_SESSION_CALLS", default=300, ge=1)
    """Calls one participant's session of the study app may make in 10 minutes (a page makes a
    few per episode); past it 429 with ``Retry-After``. Counted in each API process."""
    app_address_calls: int = _env("PREFEVAL_APP_ADDRESS_CALLS", default=3000, ge=1)
    """Study-app calls from one address in 10 minutes (a lab's participants may share one)."""
    app_new_sessions: int = _env("PREFEVAL_APP_NEW_SESSIONS", default=100, ge=1)
    """Study-app links opened from one address in an hour (each may open a session)."""
    job_time_limit_seconds: float = _env("PREFEVAL_JOB_TIME_LIMIT_SECONDS", default=3600.0, gt=0, allow_inf_nan=False)
    """Wall time one chunk of jobs may take; past it the job fails with that reason."""
    inline_solve_states: int = _env("PREFEVAL_INLINE_SOLVE_STATES", default=20_000, ge=1)
    """Environments up to this many states are solved inside ``POST /studies``; larger ones as a
    job of their own while the study is ``preparing``."""

    ENVIRONMENT: ClassVar[dict[str, str]]
    """The environment variable that sets each field (filled in below from the fields)."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Keyword arguments, then the environment; no .env file is read behind anyone's back.
        return init_settings, _EnvironSource(settings_cls)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, cwd: str | Path | None = None) -> Settings:
        """The settings of ``environ`` (default ``os.environ``); defaults under ``cwd`` (default: here)."""
        environ = os.environ if environ is None else environ
        folder = Path(cwd or os.getcwd()).resolve()
        token = _SOURCE.set((environ, folder))
        try:
            return cls()
        except ValidationError as exc:
            raise ConfigError(_explain(exc, environ)) from None
        finally:
            _SOURCE.reset(token)

    def replace(self, **changes: Any) -> Settings:
        """A copy with ``changes`` (field names), validated like the environment's values."""
        try:
            return type(self).model_validate({**dict(self), **changes})
        except ValidationError as exc:
            raise ConfigError(_explain(exc, {})) from None

    @field_validator("mlflow_ui_url")
    @classmethod
    def _a_web_address(cls, value: str | None) -> str | None:
        if value is not None and (not value.startswith(("http://", "https://")) or any(c.isspace() for c in value)):
            raise ValueError("must be the http:// or https:// address of the MLflow UI, such as https://mlflow.lab.org")
        return value

    @field_validator("database_url", "broker_url", "tracking_uri")
    @classmethod
    def _a_url(cls, value: str | None, info: Any) -> str | None:
        if value is None:
            return None
        example = {
            "database_url": "sqlite:///prefeval.db or postgresql://user@host/db",
            "broker_url": "redis://host:6379/0",
            "tracking_uri": "http://host:5000 or sqlite:///mlflow.db",
        }[info.field_name]
        if info.field_name != "tracking_uri" and "://" not in value:
            raise ValueError(f"must be a URL such as {example}")
        if any(c.isspace() for c in value):
            # A URL ends at whitespace wherever one is printed, so a raw space in a password
            # would escape the masking; URLs carry it percent-encoded (%20).
            raise ValueError("must not contain whitespace (percent-encode it, e.g. %20)")
        return value

    def __repr_args__(self) -> Any:
        # repr() and str() end up in logs and tracebacks: URLs there with their passwords hidden.
        for name, value in super().__repr_args__():
            yield name, hide_passwords(value) if isinstance(value, str) else value

    @property
    def mlflow_ui(self) -> str | None:
        """Where a browser opens the MLflow UI: ``mlflow_ui_url``, else the tracking URI when it is
        a server (a tracking server serves its UI at the same address), else None (a local store:
        ``prefeval ui`` serves one). Without a user and password: a report is shared."""
        address = self.mlflow_ui_url or self.tracking_uri
        if not address.startswith(("http://", "https://")):
            return None
        parts = urlsplit(address)
        return parts._replace(netloc=parts.netloc.rpartition("@")[2]).geturl().rstrip("/")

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

    def admin_token_value(self) -> str | None:
        """The administrator's token in clear (for comparing a request's token), or None."""
        return self.admin_token.get_secret_value() if self.admin_token is not None else None

    def describe_database(self) -> str:
        return hide_passwords(self.database_url)

    def describe(self, environ: Mapping[str, str] | None = None) -> list[tuple[str, str, str]]:
        """(environment variable, value in use, where it came from) with passwords and the token hidden."""
        environ = os.environ if environ is None else environ
        rows = []
        for name, variable in self.ENVIRONMENT.items():
            value = getattr(self, name)
            if name == "admin_token":
                shown = "(set, not shown)" if value is not None else "(unset: no administrator)"
            elif value is None and name == "mlflow_ui_url":
                shown = "(unset: the tracking URI where it is a server)"
            elif value is None:
                shown = "(unset: embedded mode, jobs run in-process)"
            else:
                shown = hide_passwords(str(value))
            source = "environment" if str(environ.get(variable, "")).strip() else "default"
            rows.append((variable, shown, source))
        return rows


Settings.ENVIRONMENT = {name: str(field.validation_alias) for name, field in Settings.model_fields.items()}

_VARIABLE = {**{v: v for v in Settings.ENVIRONMENT.values()}, **Settings.ENVIRONMENT}
_SECRET_FIELDS = {"PREFEVAL_ADMIN_TOKEN"}


def _explain(exc: ValidationError, environ: Mapping[str, str]) -> str:
    """One line per bad value, naming its environment variable; never the token itself."""
    lines = []
    for error in exc.errors(include_input=False):
        variable = _VARIABLE.get(str(error["loc"][0]), str(error["loc"][0])) if error["loc"] else "settings"
        kind, ctx = error["type"], error.get("ctx") or {}
        if kind in ("int_parsing", "int_from_float", "float_parsing", "int_type", "float_type"):
            text = "must be a number" + (" (a whole one)" if kind.startswith("int") else "")
        elif kind == "finite_number":
            text = "must be a finite number"
        elif kind == "greater_than_equal":
            text = f"must be at least {ctx['ge']}" if ctx["ge"] else "must be >= 0"
        elif kind == "greater_than":
            text = "must be positive" if ctx["gt"] == 0 else f"must be more than {ctx['gt']}"
        elif kind == "value_error":
            text = str(ctx.get("error", error["msg"]))
        else:
            text = error["msg"].lower()
        raw = environ.get(variable)
        # A URL with whitespace in it could not be masked reliably: it is not echoed.
        if raw is not None and variable not in _SECRET_FIELDS and not any(c.isspace() for c in raw.strip()):
            text += f", got {hide_passwords(raw.strip())!r}"
        lines.append(f"{variable} {text}")
    return "; ".join(lines)


_WHITESPACE = re.compile(r"\s")
_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.\-]*://")
# ?password=…, &auth_token=…, libpq's password='…': the value, quoted or to the next '&' or space.
_NAMED_SECRET = re.compile(
    r"(?i)(?<![A-Za-z0-9])((?:[A-Za-z0-9]+[_.-])*(?:password|passwd|pwd|secret|token|api_?key)=)"
    r"('(?:[^'\\]|\\.)*'?|[^&\s]*)"
)
MASK = "***"


def hide_passwords(text: str) -> str:
    """Every URL in ``text`` with its password, and any ``password=`` value, shown as ``***``.

    ``scheme://user:secret@host`` becomes ``scheme://user:***@host`` wherever a URL is in free
    text (driver and broker errors quote them). Parsers disagree on a raw password: SQLAlchemy
    reads ``postgresql://u:2024/x@h`` as the password ``2024/x``, urllib as the port 2024; so
    the userinfo is taken to run to the last '@' before whitespace, the most any parser could
    read as a password, and urllib decides only where there is no '@' (``host:port``).
    """
    out, done = [], 0
    for found in _SCHEME.finditer(text):
        start = found.end()
        if start <= done:
            continue  # inside a URL already masked (a password holding '://')
        end = _token_end(text, start)
        at = text.rfind("@", start, end)
        if at >= 0:
            colon = text.find(":", start, at)
            if colon >= 0:
                out.append(text[done:colon + 1] + MASK)
                done = at
            continue
        cut = _bad_port(text[start:end])
        if cut is not None:  # user:pass without its '@' here: a cut or whitespace-split URL
            line_end = text.find("\n", end)
            at = text.find("@", end, len(text) if line_end < 0 else line_end)
            out.append(text[done:start + cut + 1] + MASK)
            done = at if at >= 0 else end
    out.append(text[done:])
    return _NAMED_SECRET.sub(lambda m: m.group(1) + MASK, "".join(out))


def _token_end(text: str, start: int) -> int:
    match = _WHITESPACE.search(text, start)
    return match.start() if match else len(text)


def _bad_port(token: str) -> int | None:
    """Where the ':' of ``user:secret`` is in a URL's authority that urllib cannot read as
    ``host:port``, or None for one it can (or one without a ':')."""
    authority = re.split(r"[/?#]", token, maxsplit=1)[0]
    try:
        _ = urlsplit(f"//{authority}").port  # ValueError for a port that is not a number
    except ValueError:
        return authority.find(":") if ":" in authority else None
    return None


class MaskSecrets(logging.Filter):
    """Masks URL passwords (``hide_passwords``) in a record's message, arguments and traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # a malformed record is logging's to report, unmasked parts left out
            message = str(record.msg)
        masked = hide_passwords(message)
        if masked != message:
            # Keep the arguments where masking them one by one is enough: some formatters read
            # them (uvicorn's access log unpacks five); else the masked message alone.
            record.msg, record.args = _masked_arguments(record.msg), _masked_arguments(record.args)
            try:
                rest = record.getMessage() != masked
            except Exception:
                rest = True
            if rest:
                record.msg, record.args = masked, ()
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = hide_passwords(record.exc_text)
        if record.stack_info:
            record.stack_info = hide_passwords(record.stack_info)
        return True


def _masked_arguments(value: Any) -> Any:
    """A record's message or arguments with each string that holds a password masked; other
    values kept as they are (a ``%d`` still gets its number)."""
    if isinstance(value, tuple):
        return tuple(_masked_arguments(item) for item in value)
    if isinstance(value, dict):
        return {key: _masked_arguments(item) for key, item in value.items()}
    text = value if isinstance(value, str) else str(value)
    masked = hide_passwords(text)
    return value if masked == text else masked


_MASKING = MaskSecrets()


def install_log_masking() -> None:
    """Mask every log record of this process, whichever logger and handler it goes through.

    Through the record factory: a handler's filter misses the handlers uvicorn and Celery add
    later, a logger's filter the records its children propagate. Idempotent.
    """
    previous = logging.getLogRecordFactory()
    if getattr(previous, "masks_secrets", False):
        return

    def masked(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        _MASKING.filter(record)
        return record

    masked.masks_secrets = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(masked)
