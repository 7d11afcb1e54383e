"""MLflow tracking: one experiment per study, a parent run per batch, one nested run per
participant evaluation (docs/design.md, Runtime).

The SQL database is the source of truth; MLflow is a copy for study-level analysis, written
after the SQL commit and retried later when the tracking server is down. So every call here
either succeeds or raises ``TrackingUnavailable``, fast, and a retry never duplicates data:

    experiment_id           get or create the study's experiment (name = the study)
    batch_run               the batch's parent run, created once
    create_evaluation_runs  one nested run per evaluation; the caller stores the run ids in SQL
                            before logging, so a crash never makes two runs for one evaluation
    log_evaluation_runs     params, metrics, tags and artifacts (figure included) of each run,
                            in a few ``log_batch`` calls; a run already logged is left alone

The figure itself is service/figures.py. MLflow and matplotlib are imported on first use, so
``import service.tracking`` stays cheap.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.errors import TrackingUnavailable
from service.figures import RewardFigure, write_figure
from service.settings import hide_passwords

if TYPE_CHECKING:
    from prefeval.evaluation import Evaluation
    from prefeval.mdp import TabularMDP

STUDY_TAG = "prefeval.study"
BATCH_TAG = "prefeval.batch_id"
EVALUATION_TAG = "prefeval.evaluation_id"
N_SETS_TAG = "prefeval.n_sets"
FIGURE_ERROR_TAG = "prefeval.figure_error"
PARENT_TAG = "mlflow.parentRunId"  # MLflow's own key: the UI nests the run under its parent

SCALAR_METRICS = (
    "beta", "optimal_return", "least_ideal_return", "learned_return", "evd", "iterations", "optimality_gap", "alpha",
)
"""Logged after the training curve, ``alpha`` last: a run that has ``alpha`` has every metric."""
CURVE_METRICS = ("loss", "visitation_gap")
"""Step metrics, one value per IRL iteration (step = iteration, from 1)."""
DONE_METRIC = "alpha"

MAX_PARAM_LENGTH = 6000  # MLflow's limit on a param value; longer metadata is cut, not refused
PARAM_KEY = re.compile(r"[/\w.\- :]*")
"""The characters MLflow accepts in a param name (the API refuses metadata keys outside it)."""
PARAM_KEY_LENGTH = 250
_BAD_KEY_CHARACTERS = re.compile(r"[^/\w.\- :]")
_SEARCH_PAGE = 1000

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunInput:
    """What one participant's run is made of."""

    evaluation: Evaluation
    """The participant's evaluation."""
    evaluation_id: int
    """prefeval's SQL id, tagged on the run as ``prefeval.evaluation_id``."""
    environment_hash: str
    config: dict
    """``EvaluationConfig.to_dict()``; logged flattened as params (``irl.learning_rate``, ``solver``, ...)."""
    batch_id: str


class Tracker:
    """The MLflow side of prefeval, on one tracking URI (a server or a local store)."""

    def __init__(self, *, tracking_uri: str, timeout_seconds: float = 10.0) -> None:
        if not timeout_seconds > 0:
            raise ValueError(f"timeout_seconds must be positive, got {timeout_seconds!r}")
        self.tracking_uri = tracking_uri
        self.timeout_seconds = float(timeout_seconds)
        _configure_http(self.timeout_seconds)
        mlflow = _import_mlflow()
        self._errors = _tracking_errors()
        with self._guard("open the tracking store"):
            self._client = mlflow.MlflowClient(tracking_uri=tracking_uri)

    # -- public calls ---------------------------------------------------------------------------
    def check(self) -> None:
        """A cheap reachability probe (one request); raises TrackingUnavailable."""
        with self._guard("be reached"):
            self._client.search_experiments(max_results=1)

    def experiment_id(self, *, study: str) -> str:
        """The study's experiment (named after the study, tagged ``prefeval.study``), made if new."""
        from mlflow.exceptions import MlflowException

        with self._guard(f"get or create the experiment of study {study!r}"):
            experiment = self._client.get_experiment_by_name(study)
            if experiment is None:
                try:
                    return self._client.create_experiment(study, tags={STUDY_TAG: study})
                except MlflowException as exc:
                    if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                        raise
                    experiment = self._client.get_experiment_by_name(study)  # another worker won the race
                    if experiment is None:
                        raise
            if experiment.lifecycle_stage == "deleted":
                # Runs cannot be created in a deleted experiment, and the study still has results.
                self._client.restore_experiment(experiment.experiment_id)
            if experiment.tags.get(STUDY_TAG) != study:
                self._client.set_experiment_tag(experiment.experiment_id, STUDY_TAG, study)
            return experiment.experiment_id

    def batch_run(
        self, *, experiment_id: str, batch_id: str, study: str, n_sets: int, run_id: str | None = None
    ) -> str:
        """The parent run of a batch: created when ``run_id`` is None, else ``run_id`` as is."""
        if run_id is not None:
            return run_id
        with self._guard(f"create the run of batch {batch_id}"):
            tags = {BATCH_TAG: batch_id, STUDY_TAG: study, N_SETS_TAG: str(n_sets)}
            run = self._client.create_run(experiment_id, run_name=f"batch {batch_id[:8]}", tags=tags)
            # The parent only groups its children, and a batch is logged chunk by chunk with no
            # call at its end; closed now, it never shows as running forever in the UI.
            self._client.set_terminated(run.info.run_id, status="FINISHED")
            return run.info.run_id

    def create_evaluation_runs(self, *, experiment_id: str, parent_run_id: str, items: list[RunInput]) -> list[str]:
        """One nested run per item, in order. A child of the parent that already carries an
        item's ``prefeval.evaluation_id`` (made by an attempt that crashed before the caller
        stored its id) is reused instead of made twice."""
        if not items:
            return []
        with self._guard(f"create the runs of batch run {parent_run_id}"):
            existing = self._children(experiment_id=experiment_id, parent_run_id=parent_run_id)
            run_ids = []
            for item in items:
                run_id = existing.get(str(item.evaluation_id))
                if run_id is None:
                    participant = item.evaluation.participant
                    tags = {
                        PARENT_TAG: parent_run_id,
                        "participant": participant,
                        EVALUATION_TAG: str(item.evaluation_id),
                        BATCH_TAG: item.batch_id,
                    }
                    run_id = self._client.create_run(experiment_id, run_name=participant, tags=tags).info.run_id
                run_ids.append(run_id)
            return run_ids

    def log_evaluation_runs(self, *, runs: list[tuple[str, RunInput]], mdp: TabularMDP) -> None:
        """Log each run's params, metrics, tags and artifacts, then mark it FINISHED.

        Per run: one ``get_run`` (what a previous attempt already logged), one ``log_batch``
        (params, tags and every metric; MLflow splits it past 1000 values), one
        ``log_artifacts`` and one ``set_terminated``. A retry re-sends params, tags and
        artifacts (the same values, harmless) but never a metric value already there.
        """
        if not runs:
            return
        figure = RewardFigure(mdp) if RewardFigure.applies_to(mdp) else None
        for run_id, item in runs:
            with self._guard(f"log run {run_id} of participant {item.evaluation.participant!r}"):
                self._log_run(run_id, item, figure)

    # -- internals ------------------------------------------------------------------------------
    def _log_run(self, run_id: str, item: RunInput, figure: RewardFigure | None) -> None:
        from mlflow.entities import Metric, Param, RunTag

        run = self._client.get_run(run_id)
        logged = run.data.metrics
        if run.info.status == "FINISHED" and DONE_METRIC in logged:
            return  # a previous attempt finished this run
        evaluation = item.evaluation
        params = [Param(k, v) for k, v in run_params(item).items()]
        tags = [RunTag(k, v) for k, v in run_tags(evaluation).items()]
        metrics = []
        if DONE_METRIC not in logged:
            now = int(time.time() * 1000)
            done_steps = {key: self._logged_steps(run_id, key) if key in logged else set() for key in CURVE_METRICS}
            curve = evaluation.training_curve
            for key, values in (("loss", curve.loss), ("visitation_gap", curve.visitation_gap)):
                metrics += [
                    Metric(key, float(v), now, step)
                    for step, v in enumerate(values, start=1)
                    if step not in done_steps[key]
                ]
            # One value each: one already there came from the same evaluation (MLflow may have
            # split the batch between them).
            metrics += [Metric(k, v, now, 0) for k, v in run_metrics(evaluation).items() if k not in logged]
        with tempfile.TemporaryDirectory(prefix="prefeval-run-") as folder:
            problem = write_artifacts(Path(folder), evaluation=evaluation, figure=figure)
            if problem:
                tags.append(RunTag(FIGURE_ERROR_TAG, problem))
            self._client.log_batch(run_id, metrics=metrics, params=params, tags=tags)
            self._client.log_artifacts(run_id, folder)
        self._client.set_terminated(run_id, status="FINISHED")

    def _logged_steps(self, run_id: str, key: str) -> set[int]:
        return {m.step for m in self._client.get_metric_history(run_id, key)}

    def _children(self, *, experiment_id: str, parent_run_id: str) -> dict[str, str]:
        """{prefeval.evaluation_id: run id} of the parent's live child runs."""
        children: dict[str, str] = {}
        token = None
        while True:
            page = self._client.search_runs(
                [experiment_id],
                filter_string=f"tags.`{PARENT_TAG}` = '{parent_run_id}'",
                max_results=_SEARCH_PAGE,
                page_token=token,
            )
            for run in page:
                evaluation_id = run.data.tags.get(EVALUATION_TAG)
                if evaluation_id is not None:
                    children.setdefault(evaluation_id, run.info.run_id)
            token = page.token
            if not token:
                return children

    @contextmanager
    def _guard(self, what: str) -> Iterator[None]:
        """MLflow, HTTP, database and file errors become one-line TrackingUnavailable."""
        try:
            yield
        except TrackingUnavailable:
            raise
        except self._errors as exc:
            raise TrackingUnavailable(
                _one_line(f"MLflow tracking at {self.tracking_uri} could not {what}: {str(exc) or type(exc).__name__}")
            ) from exc


# -- what a run holds ----------------------------------------------------------------------------
def run_params(item: RunInput) -> dict[str, str]:
    """The flattened config, the environment hash, the participant and ``metadata.<key>``."""
    params: dict[str, str] = {}

    def put(key: str, value: Any) -> None:
        key = _BAD_KEY_CHARACTERS.sub("_", key)[:PARAM_KEY_LENGTH]
        params.setdefault(key, _param_value(value))  # a key made equal by the clean-up keeps the first

    for key, value in flatten(item.config).items():
        put(key, value)
    put("environment_hash", item.environment_hash)
    put("participant", item.evaluation.participant)
    for key, value in flatten(item.evaluation.metadata, prefix="metadata.").items():
        put(key, value)
    return params


def run_metrics(evaluation: Evaluation) -> dict[str, float]:
    """The scalar figures, the tie analysis as counts (all of it is in evaluation.json) and a
    range as its two ends; ``alpha`` last."""
    out = {key: float(getattr(evaluation, key)) for key in SCALAR_METRICS if key != DONE_METRIC}
    out["tie_preferences_count"] = float(len(evaluation.tie_preferences))
    out["new_ties_count"] = float(len(evaluation.new_ties))
    for key in ("alpha_range", "beta_range"):
        value = getattr(evaluation, key)
        if value is not None:
            out[f"{key}_min"], out[f"{key}_max"] = float(value[0]), float(value[1])
    out[DONE_METRIC] = float(getattr(evaluation, DONE_METRIC))
    return out


def run_tags(evaluation: Evaluation) -> dict[str, str]:
    tags = {
        "participant": evaluation.participant,
        "verdict": evaluation.verdict,
        "preference_case": evaluation.preference_case,
        "converged": str(evaluation.converged).lower(),
    }
    if evaluation.verdict_reason:
        tags["verdict_reason"] = evaluation.verdict_reason
    if evaluation.robust_verdict:
        tags["robust_verdict"] = evaluation.robust_verdict
    return tags


def flatten(data: dict[str, Any], *, prefix: str = "") -> dict[str, Any]:
    """``{"irl": {"learning_rate": 0.01}}`` → ``{"irl.learning_rate": 0.01}``; lists stay values."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, prefix=f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _param_value(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)  # None → null, [32, 32]
    return text[:MAX_PARAM_LENGTH]


def write_artifacts(folder: Path, *, evaluation: Evaluation, figure: RewardFigure | None) -> str | None:
    """learned_reward.npy [S], learned_policy.npy [T, S], evaluation.json, and reward.png on
    grids. A figure that fails is left out, so that the run still gets its figures and
    arrays, and the reason is returned (the run is tagged with it)."""
    np.save(folder / "learned_reward.npy", np.asarray(evaluation.learned_reward))
    np.save(folder / "learned_policy.npy", np.asarray(evaluation.learned_policy))
    (folder / "evaluation.json").write_text(json.dumps(evaluation.summary(), indent=1, default=str))
    return None if figure is None else write_figure(folder, figure=figure, evaluation=evaluation)


# -- MLflow set-up -------------------------------------------------------------------------------
def _configure_http(timeout_seconds: float) -> None:
    """MLflow's HTTP client reads these on every request, process-wide. Its defaults (120 s a
    request, 7 retries with backoff) take minutes to notice a server that is down; prefeval
    retries tracking later on its own, so one attempt within the timeout is enough."""
    os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] = str(max(1, math.ceil(timeout_seconds)))  # an int variable
    os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] = "0"
    # Else set_terminated on a server fetches the run once more to print two "View run" lines
    # to stdout: a request per run and noise in a worker's log.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")


def _import_mlflow():
    # MLflow 3 starts a usage-telemetry client when imported, which calls out to the network;
    # off unless the deployment asks for it.
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import mlflow

    return mlflow


def _tracking_errors() -> tuple[type[BaseException], ...]:
    from mlflow.exceptions import MlflowException

    errors: list[type[BaseException]] = [MlflowException, OSError]  # OSError: local artifact copies
    try:
        import requests

        errors.append(requests.RequestException)
    except ImportError:  # pragma: no cover - MLflow depends on requests
        pass
    try:
        import sqlalchemy.exc

        errors.append(sqlalchemy.exc.SQLAlchemyError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


def _one_line(text: str, limit: int = 400) -> str:
    """A message on one line, passwords hidden; a long one keeps its head and its tail (where
    MLflow puts the cause)."""
    text = hide_passwords(" ".join(text.split()))
    if len(text) > limit:
        text = text[: limit - 100] + " … " + text[-97:]
    return text
