"""MLflow tracking: one experiment per study, one run per participant evaluation, directly in it.

Why flat: a study's participants arrive in one file or one HTTP request each, and the runs
table must read the same both ways. A parent run per batch made 400 collapsed rows for 400
participants posted one by one; a parent per condition needs one metadata key to be *the*
condition and re-parents nothing when a participant changes condition. So every evaluation is a
top-level run named after its participant, and what groups runs is a tag the UI can filter and
group by: ``prefeval.batch_id``, ``metadata.<key>`` (``metadata.condition``), and
``prefeval.current`` ("true" on each participant's latest evaluation, "false" on the ones it
replaced). A replaced run is also deleted in MLflow's own sense (lifecycle "deleted": the
runs table's State: Deleted lists it, Restore brings it back), so the table MLflow opens by
default holds one run per participant. The study's report is the one run, ``study report``,
of a second experiment, ``<study> · report``, so it is not a row among the participants.

MLflow 3.18's UI takes the runs table's columns and filter from the browser (its local
storage) or the address (``viewStateShareKey``, ``searchFilter``), never from the server, and
opens an experiment as GenAI or machine learning by a per-browser switch (``workflowType``),
not by ``mlflow.experimentKind``. So the experiment carries: the study's description with, under
it, the link to its saved view (``mlflow.note.content``, shown on whichever page the experiment
opens on); that saved view (``mlflow.sharedViewState.prefeval``, in MLflow's saved-view
envelope, so it is also in the runs page's Views menu: α, β, the verdict, the preference case,
EVD and the metadata keys as columns, the current evaluations, and a chart of α against β);
and the classic kind (``mlflow.experimentKind``, for MLflow versions that read it). Each run's
colour is its verdict's (``mlflow.runColor``), in the table and in every chart.

Artifacts: on a local SQLite store the experiment's artifact location is ``mlflow-artifacts:/…``
and the files are written under ``mlruns/`` beside the store's file, so a moved study folder
keeps its figures (``mlflow ui --artifacts-destination mlruns`` in that folder serves them); a
server stores them where its ``--artifacts-destination`` says.

The SQL database is the source of truth; MLflow is a copy for study-level analysis, written
after the SQL commit and retried later when the tracking server is down. So every call here
either succeeds or raises ``TrackingUnavailable``, fast, and a retry never duplicates data:

    experiment_id           get or create the study's experiment (name = the study)
    create_evaluation_runs  one run per evaluation, every tag set at creation; the caller stores
                            the run ids in SQL before logging, so a crash never makes two runs
                            for one evaluation (a retry finds them by their evaluation id)
    log_evaluation_runs     per run the artifacts (the files it is given included), the dataset
                            input, the status, then one ``log_batch`` (params and metrics); a run
                            already logged (it has ``alpha``) is left alone
    log_study_report        the study report's files on the report experiment's one run

Nothing here draws: the caller gives each run its figure as bytes (``RunInput.files``;
service.sync draws reward.png with service.render.figures). MLflow is imported on first use,
so ``import service.tracking`` stays cheap.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np
import requests
import sqlalchemy
import sqlalchemy.exc

from prefeval.record import field_types, figures
from service.errors import TrackingUnavailable
from service.settings import hide_passwords
from service.vocabulary import PARAM_KEY_LENGTH, flatten

if TYPE_CHECKING:
    from prefeval.evaluation import Evaluation

STUDY_TAG = "prefeval.study"
BATCH_TAG = "prefeval.batch_id"
EVALUATION_TAG = "prefeval.evaluation_id"
CURRENT_TAG = "prefeval.current"
KIND_TAG = "prefeval.kind"
FIGURE_ERROR_TAG = "prefeval.figure_error"
REPORT_KIND = "study-report"
REPORT_RUN_NAME = "study report"
REPORT_EXPERIMENT_SUFFIX = " · report"
"""The report experiment is named ``<study> · report``."""
DESCRIPTION_TAG = "mlflow.note.content"  # MLflow's own keys, read by its UI
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
CLASSIC_KIND = "custom_model_development"  # "genai_development" shows "Send your first trace"
VIEW_KEY = "prefeval"
VIEW_TAG = f"mlflow.sharedViewState.{VIEW_KEY}"
"""The runs table's saved view; the UI opens it with ``?viewStateShareKey=prefeval``."""
VIEW_NAME = "prefeval: α, β and the verdict"
"""The saved view's name in the runs page's Views menu."""
WORKFLOW_TYPE = "machine_learning"  # the UI's ?workflowType= for classic runs (its default is genai)
RUN_COLOUR_TAG = "mlflow.runColor"  # read by the UI: a run's colour in the table and the charts
VERDICT_COLOURS = {"adaptable": "#308613", "unadaptable": "#c83243", "depends": "#de7921", "undefined": "#5f7281"}
"""Each verdict's colour, from the UI's own palette."""
DISPLAY_DIGITS = 6
"""Significant digits of a run's one-value metrics: MLflow shows a metric as stored and has no
number format, so they are rounded when logged (as ``prefeval results`` prints them); the SQL
store, ``evaluation.json`` and the report's exports keep every digit."""



def figures_kind(name: str) -> str | None:
    """How a figure goes to MLflow (prefeval.record): metric, range, count or tag."""
    return {f.name: figure.mlflow for f, figure in figures()}[name]


def _always_a_number(name: str) -> bool:
    """A metric figure whose type has no None: every run logs it."""
    return field_types()[name] in (int, float)


DONE_METRIC = "alpha"
FIRST_METRICS = ("alpha", "beta")
"""Logged first, so the run page lists them first (it lists metrics in the order logged)."""
METRIC_FIGURES = (
    *FIRST_METRICS,
    *(f.name for f, figure in figures()
      if figure.mlflow in ("metric", "range", "count") and f.name not in FIRST_METRICS),
)
"""The figures a run logs as metrics (prefeval.record): α and β, then the fields' order."""
SCALAR_METRICS = tuple(name for name in METRIC_FIGURES if figures_kind(name) == "metric" and _always_a_number(name))
"""The one-value metrics every run has, in the order logged; the run is FINISHED after them."""
TAG_FIGURES = tuple(f.name for f, figure in figures() if figure.mlflow == "tag" and f.name != "participant")
"""The figures a run has as tags; the participant is the run's name."""
CURVE_METRICS = ("loss", "visitation_gap", "comparison_loss")
"""Step metrics, one value per IRL iteration (step = iteration, from 1): TrainingCurve's fields."""
VIEW_COLUMNS = ("metrics.`alpha`", "metrics.`beta`", "tags.`verdict`", "tags.`preference_case`", "metrics.`evd`")
"""The runs table's columns in the saved view (the UI's keys), then ``tags.`metadata.<key>```."""
MAX_VIEW_METADATA_COLUMNS = 8

MAX_PARAM_LENGTH = 6000  # MLflow's limit on a param value; longer text is cut, not refused
MAX_TAG_LENGTH = 8000
_BAD_KEY_CHARACTERS = re.compile(r"[^/\w.\- :]")
_SEARCH_PAGE = 1000
_PROXIED = "mlflow-artifacts:"
LOCAL_ARTIFACTS = "mlruns"
"""Where a local store's artifacts go, beside its database file."""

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
    """``EvaluationConfig.to_dict()``; the settings that apply are logged as params (``irl.learning_rate``, ...)."""
    batch_id: str
    set_hash: str
    """The demonstration set's content hash: the dataset input's digest."""
    demonstrations: dict
    """The set as submitted (participant, metadata, trajectories): ``demonstrations.json``."""
    environment: dict
    """The environment specification: ``environment.json``."""
    current: bool = True
    """The participant's latest evaluation (``prefeval.current``)."""
    superseded: tuple[str, ...] = field(default=())
    """Run ids of the participant's earlier evaluations, whose ``prefeval.current`` turns false."""
    files: dict[str, bytes] = field(default_factory=dict)
    """More artifacts, file name → content, made by the caller: ``reward.png`` on grid worlds."""
    figure_error: str | None = None
    """Why the caller could not draw a figure: the run is tagged ``prefeval.figure_error``."""


class Tracker:
    """The MLflow side of prefeval, on one tracking URI (a server or a local store)."""

    def __init__(self, *, tracking_uri: str, timeout_seconds: float = 10.0) -> None:
        if not timeout_seconds > 0:
            raise ValueError(f"timeout_seconds must be positive, got {timeout_seconds!r}")
        self.tracking_uri = tracking_uri
        self.timeout_seconds = float(timeout_seconds)
        self.artifact_root = local_artifact_root(tracking_uri)
        """Where proxied artifacts of a local store are written (None for a server)."""
        _configure_http(self.timeout_seconds)
        mlflow = _import_mlflow()
        self._errors = _tracking_errors()
        self._fresh: dict[str, tuple[str, str]] = {}  # runs made here, not logged: id -> (artifact URI, experiment)
        self._views: dict[str, str] = {}  # experiment id -> its saved view's tag, as last set
        self._retired: set[str] = set()  # runs this Tracker deleted (``retire``)
        with self._guard("open the tracking store"):
            self._client = mlflow.MlflowClient(tracking_uri=tracking_uri)
            if self.artifact_root is not None:
                _write_ahead_log(self._client)

    # -- public calls ---------------------------------------------------------------------------
    def check(self) -> None:
        """A cheap reachability probe (one request); raises TrackingUnavailable."""
        with self._guard("be reached"):
            self._client.search_experiments(max_results=1)

    def experiment_id(self, *, study: str, description: str | None = None) -> str:
        """The study's experiment (named after the study, tagged ``prefeval.study``), made if new,
        with the description and the link to its saved view, the classic kind and the view."""
        with self._guard(f"get or create the experiment of study {study!r}"):
            experiment = self._experiment(study, study=study, kind=None)
            wanted = {STUDY_TAG: study, EXPERIMENT_KIND_TAG: CLASSIC_KIND}
            if description or DESCRIPTION_TAG not in experiment.tags:  # no description given: the one there stays
                wanted[DESCRIPTION_TAG] = experiment_note(description, experiment.experiment_id)
            # A new view, or this prefeval's form of an older one (its columns kept).
            wanted[VIEW_TAG] = saved_view(experiment.tags.get(VIEW_TAG), made=experiment.creation_time or 0)
            self._set_tags(experiment, wanted)
            return experiment.experiment_id

    def _experiment(self, name: str, *, study: str, kind: str | None):
        """The live experiment ``name`` (made if new, restored if deleted), refused when it is
        not the study's experiment of this ``kind`` (a study named like another's report)."""
        from mlflow.exceptions import MlflowException  # mlflow: seconds to import, loaded on first use

        experiment = self._client.get_experiment_by_name(name)
        if experiment is None:
            location = f"{_PROXIED}/{_slug(name)}" if self.artifact_root is not None else None
            tags = {STUDY_TAG: study, **({KIND_TAG: kind} if kind else {})}
            try:
                self._client.create_experiment(name, artifact_location=location, tags=tags)
            except MlflowException as exc:
                if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                    raise
            experiment = self._client.get_experiment_by_name(name)  # made here, or by a worker that won the race
            if experiment is None:
                raise TrackingUnavailable(f"MLflow made no experiment {name!r}")
        tags = experiment.tags
        if tags.get(KIND_TAG) != kind or tags.get(STUDY_TAG, study) != study:
            owner = f"study {tags.get(STUDY_TAG)!r}" + ("'s report" if tags.get(KIND_TAG) == REPORT_KIND else "")
            clash = f"MLflow experiment {name!r} is {owner}, not study {study!r}'s; rename the study or that experiment"
            raise TrackingUnavailable(clash, hint=clash)
        if experiment.lifecycle_stage == "deleted":
            # Runs cannot be created in a deleted experiment, and the study still has results.
            self._client.restore_experiment(experiment.experiment_id)
        return experiment

    def _set_tags(self, experiment, wanted: dict[str, str]) -> None:
        for key, value in wanted.items():
            if experiment.tags.get(key) != value:
                self._client.set_experiment_tag(experiment.experiment_id, key, value)

    def create_evaluation_runs(self, *, experiment_id: str, items: list[RunInput]) -> list[str]:
        """One run per item, in order, directly in the experiment, with every tag. A run of the
        experiment that already carries an item's ``prefeval.evaluation_id`` (made by an attempt
        that crashed before the caller stored its id) is reused instead of made twice."""
        if not items:
            return []
        with self._guard(f"create the runs of experiment {experiment_id}"):
            existing: dict[str, str] = {}
            for batch_id in dict.fromkeys(item.batch_id for item in items):
                existing.update(self._evaluation_runs(experiment_id=experiment_id, batch_id=batch_id))
            run_ids = []
            for item in items:
                run_id = existing.get(str(item.evaluation_id))
                if run_id is None:
                    run = self._client.create_run(
                        experiment_id, run_name=item.evaluation.participant, tags=run_tags(item)
                    )
                    run_id = run.info.run_id
                    self._fresh[run_id] = (run.info.artifact_uri, experiment_id)
                run_ids.append(run_id)
            return run_ids

    def log_evaluation_runs(self, *, runs: list[tuple[str, RunInput]]) -> None:
        """Log each run's artifacts, dataset input, status (FINISHED), params and metrics.

        Per run: the artifacts, one ``log_inputs``, one ``log_batch`` (params and every
        metric, ``alpha`` last; MLflow splits it past 1000 values) and last ``set_terminated``,
        so that a FINISHED run with ``alpha`` is complete; a run not made by this Tracker is
        read first (``get_run``) and gets ``prefeval.current`` again, and a retry never sends
        a metric value already there. The saved view gains a column per new
        metadata key. Last, a participant's earlier runs, and a run that is not its
        participant's current one, are tagged ``prefeval.current`` false and deleted (``retire``).
        """
        if not runs:
            return
        experiment_ids: dict[str, list[str]] = {}
        for run_id, item in runs:
            with self._guard(f"log run {run_id} of participant {item.evaluation.participant!r}"):
                experiment_id = self._log_run(run_id, item)
                if experiment_id is not None:
                    experiment_ids.setdefault(experiment_id, []).extend(metadata_tags(item.evaluation.metadata))
        # After every run is logged: MLflow logs nothing to a deleted run.
        for run_id, item in runs:
            for old in (*item.superseded, *(() if item.current else (run_id,))):
                with self._guard(f"retire run {old}, no longer the current evaluation"):
                    self.retire(old)
        for experiment_id, keys in experiment_ids.items():
            with self._guard(f"update the runs table's view of experiment {experiment_id}"):
                self._extend_view(experiment_id, keys)

    def retire(self, run_id: str) -> None:
        """A run that is no longer its participant's current evaluation: tagged
        ``prefeval.current`` false, then deleted (restorable: MLflow's State: Deleted lists it).
        One already deleted, or gone, is left as it is."""
        from mlflow.exceptions import MlflowException  # mlflow: seconds to import, loaded on first use

        try:
            if self._client.get_run(run_id).info.lifecycle_stage == "deleted":
                return
        except MlflowException as exc:
            if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
                return
            raise
        self._client.set_tag(run_id, CURRENT_TAG, "false")
        self._client.delete_run(run_id)
        self._retired.add(run_id)

    def log_study_report(self, *, study: str, folder: Path, description: str | None = None) -> str:
        """Log every file under ``folder`` (report.html, figures, CSV, Parquet), at its relative
        path, on the one run of the study's report experiment (``<study> · report``, made once,
        its run found again by its tag); returns the run's id. A report run an older prefeval
        kept among the participants' runs is deleted once this one is logged.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"the study report folder {folder} does not exist")
        study_experiment = self.experiment_id(study=study, description=description)
        with self._guard(f"log the report of study {study!r}"):
            experiment = self._experiment(report_experiment_name(study), study=study, kind=REPORT_KIND)
            self._set_tags(experiment, {
                EXPERIMENT_KIND_TAG: CLASSIC_KIND, DESCRIPTION_TAG: report_note(study, study_experiment),
            })
            found = self._report_runs(experiment.experiment_id)
            if found:
                run_id, artifact_uri = found[0].info.run_id, found[0].info.artifact_uri
            else:
                tags = {KIND_TAG: REPORT_KIND, STUDY_TAG: study, **software_tags()}
                run = self._client.create_run(experiment.experiment_id, run_name=REPORT_RUN_NAME, tags=tags)
                run_id, artifact_uri = run.info.run_id, run.info.artifact_uri
            self._store_artifacts(run_id, artifact_uri, folder)
            self._client.set_terminated(run_id, status="FINISHED")
            for old in self._report_runs(study_experiment):
                self._delete_run(old.info.run_id)
            return run_id

    def _report_runs(self, experiment_id: str) -> list:
        return list(self._client.search_runs(
            [experiment_id], filter_string=f"tags.`{KIND_TAG}` = '{REPORT_KIND}'", max_results=100
        ))

    def report_experiment(self, experiment_id: str) -> str | None:
        """The id of the report experiment of the study whose experiment is ``experiment_id``,
        if it has one."""
        from mlflow.exceptions import MlflowException  # mlflow: seconds to import, loaded on first use

        try:
            study = self._client.get_experiment(experiment_id)
        except MlflowException as exc:
            if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
                return None
            raise
        if study.tags.get(KIND_TAG) == REPORT_KIND:  # a report experiment has none of its own
            return None
        name = study.tags.get(STUDY_TAG, study.name)
        report = self._client.get_experiment_by_name(report_experiment_name(name))
        if report is None or report.tags.get(KIND_TAG) != REPORT_KIND or report.tags.get(STUDY_TAG) != name:
            return None
        return report.experiment_id

    def delete_runs(
        self, *, experiment_id: str, run_ids: Sequence[str], evaluation_ids: Sequence[int] = (), report: bool = False
    ) -> int:
        """Delete the runs (a run already gone counts as deleted), the live runs of the experiment
        tagged with one of ``evaluation_ids`` (made by a sync that crashed before SQL kept their
        ids), and with ``report`` the study's report run (it lists every participant), in the
        report experiment or, logged by an older prefeval, in this one. Returns how many were
        deleted. Repeating it deletes nothing twice.

        On a local store the runs are purged at once, with their artifacts (what ``mlflow gc``
        does); a server marks them deleted, and its ``mlflow gc`` purges them.
        """
        wanted = list(dict.fromkeys(run_ids))
        with self._guard(f"find the runs to delete in experiment {experiment_id}"):
            for i in evaluation_ids:
                filter_string = f"tags.`{EVALUATION_TAG}` = '{int(i)}'"
                for run in self._client.search_runs([experiment_id], filter_string=filter_string, max_results=100):
                    wanted.append(run.info.run_id)
            if report:
                report_experiment = self.report_experiment(experiment_id)
                for where in (experiment_id, *([report_experiment] if report_experiment else [])):
                    wanted += [run.info.run_id for run in self._report_runs(where)]
        deleted = 0
        for run_id in dict.fromkeys(wanted):
            with self._guard(f"delete run {run_id}"):
                deleted += self._delete_run(run_id)
        return deleted

    def delete_experiment(self, experiment_id: str) -> None:
        """Mark the experiment deleted (purged on a local store, as ``mlflow gc`` would), and its
        study's report experiment with its run; the study's runs go first (``delete_runs``). One
        already gone is left as it is."""
        from mlflow.exceptions import MlflowException  # mlflow: seconds to import, loaded on first use

        with self._guard(f"delete the report experiment of experiment {experiment_id}"):
            report = self.report_experiment(experiment_id)
            if report is not None:
                for run in self._report_runs(report):
                    self._delete_run(run.info.run_id)
                self.delete_experiment(report)
        with self._guard(f"delete experiment {experiment_id}"):
            try:
                experiment = self._client.get_experiment(experiment_id)
            except MlflowException as exc:
                if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
                    return
                raise
            if experiment.lifecycle_stage != "deleted":
                self._client.delete_experiment(experiment_id)
            store = self._local_store()
            if store is not None:
                store._hard_delete_experiment(experiment_id)

    def experiment_runs(self, experiment_id: str) -> list[str]:
        """Every live run of the experiment (for deleting a study)."""
        runs: list[str] = []
        token = None
        with self._guard(f"list the runs of experiment {experiment_id}"):
            while True:
                page = self._client.search_runs([experiment_id], max_results=_SEARCH_PAGE, page_token=token)
                runs += [run.info.run_id for run in page]
                token = page.token
                if not token:
                    return runs

    def _delete_run(self, run_id: str) -> int:
        """1 when the run was there to delete, 0 when it was gone already."""
        from mlflow.exceptions import MlflowException  # mlflow: seconds to import, loaded on first use

        try:
            run = self._client.get_run(run_id)
        except MlflowException as exc:
            if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
                return 0
            raise
        if run.info.lifecycle_stage != "deleted":
            self._client.delete_run(run_id)
        store = self._local_store()
        if store is not None:
            local = self._local_path(run.info.artifact_uri)
            if local is not None:
                shutil.rmtree(local.parent if local.name == "artifacts" else local, ignore_errors=True)
            store._hard_delete_run(run_id)
        return 1

    def _local_store(self):
        """MLflow's own store object on a local SQLite store (where runs can be purged), else None."""
        if self.artifact_root is None:
            return None
        store = getattr(getattr(self._client, "_tracking_client", None), "store", None)
        return store if hasattr(store, "_hard_delete_run") else None

    # -- internals ------------------------------------------------------------------------------
    def _log_run(self, run_id: str, item: RunInput) -> str | None:
        """Log one run; its experiment id, or None when a previous attempt had finished it."""
        from mlflow.entities import Metric, Param, RunTag  # mlflow: loaded on first use

        logged: dict[str, float] = {}
        tags = []
        deleted = run_id in self._retired
        if run_id in self._fresh:  # made just now with every tag
            artifact_uri, experiment_id = self._fresh.pop(run_id)
        else:  # made by an earlier attempt: see what it logged; a newer set may have come since
            run = self._client.get_run(run_id)
            logged = run.data.metrics
            if run.info.status == "FINISHED" and DONE_METRIC in logged:
                return None
            artifact_uri, experiment_id = run.info.artifact_uri, run.info.experiment_id
            deleted = run.info.lifecycle_stage == "deleted"
            tags.append(RunTag(CURRENT_TAG, str(item.current).lower()))
        if deleted:  # retired by a newer evaluation logged first: back to log it (retired again after)
            self._client.restore_run(run_id)
            self._retired.discard(run_id)
        evaluation = item.evaluation
        params = [Param(k, v) for k, v in run_params(item).items()]
        now = int(time.time() * 1000)
        # The one-value metrics first (the run page lists metrics in the order logged), one value
        # each: one already there came from the same evaluation.
        metrics = [Metric(k, v, now, 0) for k, v in run_metrics(evaluation).items() if k not in logged]
        done_steps = {key: self._logged_steps(run_id, key) if key in logged else set() for key in CURVE_METRICS}
        curve = evaluation.training_curve
        for key, values in ((key, getattr(curve, key)) for key in CURVE_METRICS):
            metrics += [
                Metric(key, float(v), now, step)
                for step, v in enumerate(values, start=1)
                if step not in done_steps[key]
            ]
        if item.figure_error:
            tags.append(RunTag(FIGURE_ERROR_TAG, item.figure_error[:MAX_TAG_LENGTH]))
        with self._artifact_folder(artifact_uri) as (folder, upload):
            write_artifacts(folder, item=item)
            if upload:
                self._client.log_artifacts(run_id, str(folder))
        self._client.log_inputs(run_id, datasets=[dataset_input(item)])
        # MLflow splits a batch past 1000 values into several calls, so the status comes last:
        # a FINISHED run with ``alpha`` is complete, and one that is not is logged again.
        self._client.log_batch(run_id, metrics=metrics, params=params, tags=tags)
        self._client.set_terminated(run_id, status="FINISHED")
        return experiment_id

    @contextmanager
    def _artifact_folder(self, artifact_uri: str) -> Iterator[tuple[Path, bool]]:
        """(folder, upload): the run's own artifact folder on a local store (nothing to copy),
        else a temporary folder that ``log_artifacts`` uploads."""
        local = self._local_path(artifact_uri)
        if local is not None:
            local.mkdir(parents=True, exist_ok=True)
            yield local, False
            return
        with tempfile.TemporaryDirectory(prefix="prefeval-run-") as folder:
            yield Path(folder), True

    def _local_path(self, artifact_uri: str) -> Path | None:
        if self.artifact_root is None or not artifact_uri.startswith(_PROXIED):
            return None
        relative = artifact_uri[len(_PROXIED):].lstrip("/")
        path = (self.artifact_root / relative).resolve()
        if self.artifact_root.resolve() not in path.parents:
            raise TrackingUnavailable(f"artifact location {artifact_uri} is outside {self.artifact_root}")
        return path

    def _store_artifacts(self, run_id: str, artifact_uri: str, folder: Path) -> None:
        local = self._local_path(artifact_uri)
        if local is None:
            self._client.log_artifacts(run_id, str(folder))
        else:
            shutil.copytree(folder, local, dirs_exist_ok=True)

    def _extend_view(self, experiment_id: str, metadata_keys: list[str]) -> None:
        """Add the metadata keys' columns to the saved view, once each (one request per new key set)."""
        text = self._views.get(experiment_id)
        if text is None:
            experiment = self._client.get_experiment(experiment_id)
            text = saved_view(experiment.tags.get(VIEW_TAG), made=experiment.creation_time or 0)
        state = view_state(text)
        known = set(state.get("selectedColumns", []))
        new = [key for key in dict.fromkeys(metadata_keys) if f"tags.`{key}`" not in known]
        shown = view_metadata_keys(state)
        new = new[: max(0, MAX_VIEW_METADATA_COLUMNS - len(shown))]
        if new:
            text = runs_view(shown + new, made=json.loads(text).get("createdAt", 0))
            self._client.set_experiment_tag(experiment_id, VIEW_TAG, text)
        self._views[experiment_id] = text

    def _logged_steps(self, run_id: str, key: str) -> set[int]:
        return {m.step for m in self._client.get_metric_history(run_id, key)}

    def _evaluation_runs(self, *, experiment_id: str, batch_id: str) -> dict[str, str]:
        """{prefeval.evaluation_id: run id} of the batch's runs, retired ones included."""
        from mlflow.entities import ViewType  # mlflow: loaded on first use

        runs: dict[str, str] = {}
        token = None
        while True:
            page = self._client.search_runs(
                [experiment_id],
                filter_string=f"tags.`{BATCH_TAG}` = '{_quoted(batch_id)}'",
                run_view_type=ViewType.ALL,  # a retired run is still the evaluation's
                max_results=_SEARCH_PAGE,
                page_token=token,
            )
            for run in page:
                evaluation_id = run.data.tags.get(EVALUATION_TAG)
                if evaluation_id is not None:
                    runs.setdefault(evaluation_id, run.info.run_id)
            token = page.token
            if not token:
                return runs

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
    """The settings that applied to this evaluation, flattened, and the environment's hash.

    Left out: what the run did not use (``q_learning.*`` and ``max_optimality_gap`` unless the
    solver is Q-learning, ``comparisons.*`` unless comparisons were learned from, ``known``
    under full observability), what is unset (null: β comes from eq. 3.1 and is a metric), and
    what is not a setting (the participant and its metadata are tags).
    """
    config = dict(item.config)
    solver = config.get("solver")
    if solver != "q_learning":
        config.pop("q_learning", None)
        config.pop("max_optimality_gap", None)
    if config.get("learner", "demonstrations") == "demonstrations":
        config.pop("comparisons", None)
    if config.get("reward_observability", "full") == "full":
        config.pop("known", None)
    if config.get("beta") is not None:
        config["fixed_beta"] = config["beta"]  # a study's fixed β (thesis 6.3); the metric is `beta`
    config.pop("beta", None)
    params: dict[str, str] = {}
    for key, value in flatten(config).items():
        if value is None:
            continue
        params.setdefault(_clean_key(key), _param_value(value))  # a key made equal by the clean-up keeps the first
    params["environment_hash"] = item.environment_hash
    return params


def run_metrics(evaluation: Evaluation) -> dict[str, float]:
    """The metric figures (those None here left out), the tie analysis as counts (all of it is in
    evaluation.json) and a range as its two ends; α and β first, each to ``DISPLAY_DIGITS``."""
    out: dict[str, float] = {}
    for key in METRIC_FIGURES:
        value = getattr(evaluation, key)
        kind = figures_kind(key)
        if kind == "count":
            out[f"{key}_count"] = float(len(value))
        elif value is None:
            continue
        elif kind == "range":
            out[f"{key}_min"], out[f"{key}_max"] = shown(value[0]), shown(value[1])
        else:
            out[key] = shown(value)
    return out


def shown(value: float) -> float:
    """``value`` to ``DISPLAY_DIGITS`` significant digits (0.7666666666666667 → 0.766667)."""
    return float(f"{float(value):.{DISPLAY_DIGITS}g}")


def run_tags(item: RunInput) -> dict[str, str]:
    """Every tag of an evaluation's run, set when it is made: its verdict and the other figures,
    the participant's metadata as ``metadata.<key>``, then where it came from; its colour is
    its verdict's. The participant is the run's name, the software MLflow's own source tags."""
    evaluation = item.evaluation
    tags: dict[str, str] = {}  # in the order the run page lists them: the verdict first
    for key in TAG_FIGURES:  # a None or empty figure (no reason, no robust verdict) is no tag
        value = getattr(evaluation, key)
        if value is not None and value != "":
            tags[key] = str(value).lower() if isinstance(value, bool) else str(value)[:MAX_TAG_LENGTH]
    for key, value in metadata_tags(evaluation.metadata).items():
        tags.setdefault(key, value)
    tags.update({
        CURRENT_TAG: str(item.current).lower(),
        BATCH_TAG: item.batch_id,
        EVALUATION_TAG: str(item.evaluation_id),
        DESCRIPTION_TAG: run_description(evaluation),
        RUN_COLOUR_TAG: VERDICT_COLOURS.get(evaluation.verdict, VERDICT_COLOURS["undefined"]),
        **software_tags(),
    })
    return tags


def run_description(evaluation) -> str:
    """The run page's description, one line: who, the verdict, α, β and the learner."""
    return (
        f"{evaluation.participant}: {evaluation.verdict}, α {evaluation.alpha:.4g}, β {evaluation.beta:.4g}, "
        f"learner {evaluation.learner}"
    )[:MAX_TAG_LENGTH]


def metadata_tags(metadata: dict[str, Any]) -> dict[str, str]:
    """``{"condition": "A"}`` → ``{"metadata.condition": "A"}``; nested keys are dotted, other
    values JSON (``3``, ``true``)."""
    out: dict[str, str] = {}
    for key, value in flatten(metadata, prefix="metadata.").items():
        out.setdefault(_clean_key(key), (value if isinstance(value, str) else json.dumps(value))[:MAX_TAG_LENGTH])
    return out


def dataset_input(item: RunInput):
    """The demonstrations as the run's dataset input: digest the set's hash, source the
    environment it was recorded in (its hash), profile its size."""
    from mlflow.entities import Dataset, DatasetInput, InputTag  # mlflow: loaded on first use

    trajectories = item.demonstrations.get("trajectories") or []
    comparisons = item.demonstrations.get("comparisons") or []
    dataset = Dataset(
        name="demonstrations",
        digest=item.set_hash[:36],
        source_type="prefeval",
        source=json.dumps({"environment_hash": item.environment_hash, "set_hash": item.set_hash}),
        profile=json.dumps({"trajectories": len(trajectories), "comparisons": len(comparisons)}),
    )
    return DatasetInput(dataset, tags=[InputTag("mlflow.data.context", "training")])


SCATTER_CHART = {
    "uuid": "prefeval-alpha-beta", "type": "SCATTER", "displayName": "α against β (colour: verdict)",
    "xaxis": {"key": "beta", "type": "METRIC"}, "yaxis": {"key": "alpha", "type": "METRIC"},
    "runsCountToCompare": 1000, "metricSectionId": "prefeval-section", "deleted": False, "isGenerated": False,
}
"""The saved view's chart, in the UI's own chart configuration: α (y) against β (x) of each
run, coloured by its verdict (``mlflow.runColor``); adaptable where β ≤ α ≤ 1."""
CHART_SECTION = {
    "uuid": "prefeval-section", "name": "α against β, coloured by verdict", "display": True, "isReordered": False,
    "deleted": False, "isGenerated": False,
}


def runs_view(metadata_keys: list[str], *, made: int = 0) -> str:
    """The runs table's saved view, as the experiment tag's value: MLflow's envelope (a name, so
    the Views menu lists it) around the UI's own state: α, β, the verdict, the preference case,
    EVD and the metadata keys as columns, only each participant's current evaluation, and the
    chart of α against β. ``made``: when the view was made (ms), for the Views menu."""
    state = {
        "searchFilter": f"tags.`{CURRENT_TAG}` = 'true'",
        "orderByKey": "attributes.start_time",
        "orderByAsc": False,
        "selectedColumns": [*VIEW_COLUMNS, *(f"tags.`{key}`" for key in metadata_keys)],
        "compareRunCharts": [SCATTER_CHART],
        "compareRunSections": [CHART_SECTION],
        "useGroupedValuesInCharts": False,
        "hideEmptyCharts": True,
    }
    return json.dumps({"name": VIEW_NAME, "createdAt": made, "updatedAt": made, "state": json.dumps(state)})


def view_state(text: str | None) -> dict[str, Any]:
    """The UI state of a saved view's tag: MLflow's envelope, or the bare state an older
    prefeval wrote; an empty view without one."""
    if not text:
        return json.loads(json.loads(runs_view([]))["state"])
    value = json.loads(text)
    return json.loads(value["state"]) if isinstance(value, dict) and "state" in value else value


def view_metadata_keys(state: dict[str, Any]) -> list[str]:
    """The metadata keys a saved view's state shows as columns."""
    return [c[len("tags.`"):-1] for c in state.get("selectedColumns", []) if c.startswith("tags.`metadata.")]


def saved_view(text: str | None, *, made: int) -> str:
    """The saved view's tag as this prefeval writes it, keeping the metadata columns of ``text``
    (the tag as it is, if any) and when it was made."""
    if text:
        value = json.loads(text)
        made = value.get("createdAt", made) if isinstance(value, dict) and "state" in value else made
    return runs_view(view_metadata_keys(view_state(text)), made=made)


def runs_table_path(experiment_id: str) -> str:
    """The saved view of the experiment's runs table, relative to the UI's address: the classic
    view, opened on α, β and the verdict."""
    return f"#/experiments/{quote(experiment_id)}/runs?workflowType={WORKFLOW_TYPE}&viewStateShareKey={VIEW_KEY}"


def runs_table_url(*, experiment_id: str, base: str) -> str:
    """The experiment's runs table in the MLflow UI at ``base``, on the saved view."""
    return f"{base.rstrip('/')}/{runs_table_path(experiment_id)}"


VIEW_LINK_TEXT = "α, β and the verdict of each participant"


def experiment_note(description: str | None, experiment_id: str) -> str:
    """The experiment's description (markdown, shown on its page in either of the UI's modes):
    the study's, then the link to the saved view, which MLflow opens on no page by itself."""
    link = f"[{VIEW_LINK_TEXT}]({runs_table_path(experiment_id)}) (prefeval's saved view)"
    if not description:
        return link
    return f"{description[: MAX_TAG_LENGTH - len(link) - 2]}\n\n{link}"


def report_experiment_name(study: str) -> str:
    return f"{study}{REPORT_EXPERIMENT_SUFFIX}"


def report_note(study: str, study_experiment_id: str) -> str:
    """The report experiment's description: what its run holds, and the way to the participants."""
    return (
        f"The report of study {study}: report.html, its figures, participants.csv and .parquet (the run's "
        f"artifacts), made by `prefeval report {study} --out DIR`.\n\n"
        f"[{VIEW_LINK_TEXT}]({runs_table_path(study_experiment_id)}) (the study's experiment)"
    )[:MAX_TAG_LENGTH]


@functools.cache
def software_tags() -> dict[str, str]:
    """prefeval's version and commit as MLflow's own source tags, found once per process: the
    commit is ``git rev-parse`` where prefeval runs from a checkout, else ``PREFEVAL_COMMIT``
    (an image built from one), else none."""
    try:
        prefeval_version = version("prefeval")
    except PackageNotFoundError:
        prefeval_version = "unknown"
    commit = _git_commit() or os.environ.get("PREFEVAL_COMMIT", "").strip()
    tags = {"mlflow.source.name": f"prefeval {prefeval_version}"}  # the run page's Source
    if commit:
        tags["mlflow.source.git.commit"] = commit  # shown beside it
    return tags


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip()
    return commit if re.fullmatch(r"[0-9a-f]{40}", commit) else None


def _clean_key(key: str) -> str:
    return _BAD_KEY_CHARACTERS.sub("_", key)[:PARAM_KEY_LENGTH]


def _param_value(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)  # [32, 32], true
    return text[:MAX_PARAM_LENGTH]


def _quoted(value: str) -> str:
    """A value inside '...' of an MLflow filter string."""
    return value.replace("\\", "\\\\").replace("'", "\\'")


def _slug(study: str) -> str:
    """A study's artifact folder name: readable, and unique by a hash of the name."""
    readable = re.sub(r"[^A-Za-z0-9_.-]+", "-", study).strip("-.")[:60] or "study"
    return f"{readable}-{hashlib.sha256(study.encode()).hexdigest()[:8]}"


def local_artifact_root(tracking_uri: str) -> Path | None:
    """``mlruns/`` beside a local SQLite store's file (``sqlite:///path/mlflow.db``), else None."""
    if not tracking_uri.startswith("sqlite:///"):
        return None
    path = Path(tracking_uri[len("sqlite:///"):].split("?", 1)[0])
    if not path.is_absolute():
        path = Path.cwd() / path
    return path.parent / LOCAL_ARTIFACTS


def write_artifacts(folder: Path, *, item: RunInput) -> None:
    """learned_reward.npy ([S], [S, A] or [S, A, U] by the reward inputs), learned_policy.npy [T, S],
    evaluation.json, environment.json, demonstrations.json, and the item's ``files`` (reward.png
    on grids, drawn by the caller)."""
    evaluation = item.evaluation
    np.save(folder / "learned_reward.npy", np.asarray(evaluation.learned_reward))
    np.save(folder / "learned_policy.npy", np.asarray(evaluation.learned_policy))
    (folder / "evaluation.json").write_text(json.dumps(evaluation.summary(), indent=1, default=str))
    (folder / "environment.json").write_text(json.dumps(item.environment, indent=1, default=str))
    (folder / "demonstrations.json").write_text(json.dumps(item.demonstrations, default=str))
    for name, content in item.files.items():
        (folder / name).write_bytes(content)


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


def _write_ahead_log(client) -> None:
    """A local SQLite store in WAL mode, synced at checkpoints rather than at each commit.

    MLflow commits several times per call (a ``log_batch`` is four transactions), and each
    commit of SQLite's default journal waits for the disk twice: most of what logging a run
    cost. WAL also lets ``mlflow ui`` read while workers write. A process that crashes loses
    nothing committed; only a power cut can drop the last commits of this copy (the SQL
    database keeps the evaluations). Reached through MLflow's store object; a store without
    one keeps SQLite's defaults.
    """
    engine = getattr(getattr(getattr(client, "_tracking_client", None), "store", None), "engine", None)
    if not isinstance(engine, sqlalchemy.engine.Engine) or engine.dialect.name != "sqlite":
        return

    if not sqlalchemy.event.contains(engine, "connect", _sqlite_pragmas):  # MLflow shares one engine per URI
        sqlalchemy.event.listen(engine, "connect", _sqlite_pragmas)
        engine.dispose()  # connections opened before the listener get the pragmas on reopening


def _sqlite_pragmas(connection, _record) -> None:
    cursor = connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def _import_mlflow():
    # MLflow 3 starts a usage-telemetry client when imported, which calls out to the network;
    # off unless the deployment asks for it.
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import mlflow  # mlflow: seconds to import, loaded on first use (and after the line above)

    return mlflow


def _tracking_errors() -> tuple[type[BaseException], ...]:
    from mlflow.exceptions import MlflowException  # mlflow: loaded on first use

    # OSError: local artifact copies; requests: a server's HTTP; SQLAlchemy: a local store.
    return (MlflowException, OSError, requests.RequestException, sqlalchemy.exc.SQLAlchemyError)


def _one_line(text: str, limit: int = 400) -> str:
    """A message on one line, passwords hidden; a long one keeps its head and its tail (where
    MLflow puts the cause)."""
    text = hide_passwords(" ".join(text.split()))
    if len(text) > limit:
        text = text[: limit - 100] + " … " + text[-97:]
    return text
