"""Logging stored evaluations to MLflow, after their SQL commit, and again later when it failed.

Each evaluation gets exactly one run (directly in the study's experiment, see service.tracking):
run ids are created and committed first, then the runs are filled (with the reward figure,
drawn here: the MLflow client only uploads what it is given) and the evaluation is marked
``in_mlflow``. A crash between the two reuses the run;
a tracking server that cannot be reached leaves the evaluations for ``prefeval sync``. On
PostgreSQL the rows are locked with SKIP LOCKED, so two syncs never log the same one.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import func, select

from prefeval.demonstrations import DemonstrationError
from service.errors import TrackingUnavailable, reason
from service.render.figures import FIGURE_NAME, RewardFigure, draw_figure
from service.settings import Settings
from service.store.db import Database, database
from service.store.models import DemonstrationSetRow, EvaluationRow, Participant, Study, utcnow
from service.store.records import evaluation_from_row
from service.store.resolved import StoredSet, sets_of
from service.studies import mdp_of, set_key_of, study_options_of
from service.tracking import RunInput, Tracker

if TYPE_CHECKING:
    from prefeval.demonstrations import Trajectory
    from prefeval.mdp import TabularMDP

log = logging.getLogger("prefeval.worker")


@dataclass(frozen=True)
class SyncReport:
    logged: int
    """Evaluations that reached MLflow in this call."""
    pending: int
    """Evaluations still not in MLflow afterwards (of those asked for)."""
    error: str | None = None
    """Why the rest could not be logged (the tracking server is down, say)."""


def _pending(session, db: Database, ids: Sequence[int] | None, *, locked: bool):
    query = (
        select(EvaluationRow, Participant)
        .join(Participant, Participant.id == EvaluationRow.participant_id)
        .where(EvaluationRow.in_mlflow.is_(False))
        .order_by(EvaluationRow.study_id, EvaluationRow.batch_id, EvaluationRow.id)
    )
    if ids is not None:
        query = query.where(EvaluationRow.id.in_(list(ids)))
    if locked and db.dialect == "postgresql":
        query = query.with_for_update(skip_locked=True, of=EvaluationRow)
    return session.execute(query).all()


def _groups(rows):
    groups: dict[tuple[int, str], list] = {}
    for row, participant in rows:
        groups.setdefault((row.study_id, row.batch_id), []).append((row, participant))
    return groups


def _set_rows(session, group) -> dict[int, DemonstrationSetRow]:
    """The set rows of a group of (row, participant), by id."""
    set_ids = [row.demonstration_set_id for row, _ in group]
    return {s.id: s for s in session.scalars(select(DemonstrationSetRow).where(DemonstrationSetRow.id.in_(set_ids)))}


def _inputs(session, study: Study, group, sets: dict[int, DemonstrationSetRow]) -> list[RunInput]:
    """The runs of a group of (row, participant), with their sets (``sets``: ``_set_rows``), the
    environment, and which evaluation is each participant's current one (its latest job's, as
    ``results`` reads it)."""
    siblings: dict[int, list[tuple[int, str | None]]] = {}
    query = select(EvaluationRow.participant_id, EvaluationRow.job_id, EvaluationRow.mlflow_run_id).where(
        EvaluationRow.study_id == study.id, EvaluationRow.participant_id.in_({p.id for _, p in group})
    )
    for participant_id, job_id, run_id in session.execute(query):
        siblings.setdefault(participant_id, []).append((job_id, run_id))
    inputs = []
    for row, participant in group:
        others = siblings.get(participant.id, [])
        current = row.job_id >= max(job_id for job_id, _ in others)
        superseded = tuple(run for job_id, run in others if current and run and job_id < row.job_id)
        content = sets[row.demonstration_set_id]
        inputs.append(RunInput(
            evaluation=evaluation_from_row(row, participant), evaluation_id=row.id,
            environment_hash=study.environment.spec_hash, config=study.config, batch_id=row.batch_id,
            set_hash=content.content_hash, demonstrations=content.content, environment=study.environment.spec,
            current=current, superseded=superseded,
        ))
    return inputs


def with_figures(
    items: list[RunInput], mdp: TabularMDP, demonstrations: Sequence[Sequence[Trajectory]] | None = None
) -> list[RunInput]:
    """The items with their ``reward.png`` on grid worlds (the figure built once per MDP), or
    with the reason it could not be drawn; unchanged elsewhere. ``demonstrations``: each item's
    trajectories, resolved (``_drawn``), drawn as its paths; None draws none."""
    if not RewardFigure.applies_to(mdp):
        return items
    figure = RewardFigure.for_mdp(mdp)
    drawn = []
    for i, item in enumerate(items):
        paths = None if demonstrations is None else demonstrations[i]
        png, problem = draw_figure(figure, evaluation=item.evaluation, demonstrations=paths)
        files = {**item.files, FIGURE_NAME: png} if png is not None else item.files
        drawn.append(dataclasses.replace(item, files=files, figure_error=problem))
    return drawn


def _drawn(study: Study, group, sets: dict[int, DemonstrationSetRow], mdp: TabularMDP) -> list[tuple[Trajectory, ...]]:
    """Each evaluation's trajectories for its figure: the indices stored on its set's row (a set
    stored before 0007 and not run since: resolved here; one that does not resolve: none)."""
    key, pad = set_key_of(study), study_options_of(study.config).pad_with_stay
    out: list[tuple[Trajectory, ...]] = []
    for row, participant in group:
        try:
            stored = [StoredSet.of_row(sets[row.demonstration_set_id])]
            (resolved,), _ = sets_of(stored, mdp=mdp, key=key, pad_with_stay=pad)
        except DemonstrationError:  # checked when submitted: only a changed world gets here
            log.warning("the demonstrations of %r are not drawn: they do not resolve", participant.external_id)
            out.append(())
            continue
        out.append(resolved.trajectories)
    return out


def sync_evaluations(db: Database, *, settings: Settings, evaluation_ids: Sequence[int] | None = None) -> SyncReport:
    """Log the evaluations not yet in MLflow (all of them, or those of ``evaluation_ids``)."""
    if evaluation_ids is not None and not evaluation_ids:
        return SyncReport(logged=0, pending=0)
    logged = 0
    try:
        tracker = Tracker(tracking_uri=settings.tracking_uri, timeout_seconds=settings.tracking_timeout_seconds)
        # Phase 1: one run id per evaluation, each committed as soon as MLflow has made it:
        # the experiment, then the group's runs (a retry finds any made before a failure in the
        # experiment, by their batch and evaluation id tags).
        with db.reading() as session:
            groups = {
                key: [row.id for row, _ in group]
                for key, group in _groups(_pending(session, db, evaluation_ids, locked=False)).items()
            }
        for (study_id, _), ids in groups.items():
            lock = db.dialect == "postgresql"
            with db.transaction() as session:
                study = session.get(Study, study_id, with_for_update=lock)
                if study is None:  # deleted since it was read (prefeval study delete): its rows went with it
                    continue
                if study.mlflow_experiment_id is None:
                    study.mlflow_experiment_id = tracker.experiment_id(study=study.name, description=study.description)
                experiment_id = study.mlflow_experiment_id
            with db.transaction() as session:
                new = [(row, p) for row, p in _pending(session, db, ids, locked=True) if row.mlflow_run_id is None]
                if new:
                    study = session.get(Study, study_id)
                    assert study is not None  # its rows were found just now, in this transaction
                    items = _inputs(session, study, new, _set_rows(session, new))
                    run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, items=items)
                    for (row, _), run_id in zip(new, run_ids):
                        row.mlflow_run_id = run_id
        # Phase 2: fill the runs, group by group, each committed as it reaches MLflow.
        while True:
            with db.transaction() as session:
                groups = _groups(_pending(session, db, evaluation_ids, locked=True))
                if not groups:
                    break
                (study_id, _), group = next(iter(groups.items()))
                group = [(row, p) for row, p in group if row.mlflow_run_id is not None]
                if not group:
                    break
                study = session.get(Study, study_id)
                assert study is not None  # its rows were found just now, in this transaction
                sets, mdp = _set_rows(session, group), mdp_of(study.environment)
                inputs = with_figures(_inputs(session, study, group, sets), mdp, _drawn(study, group, sets, mdp))
                runs = [(row.mlflow_run_id, item) for (row, _), item in zip(group, inputs, strict=True)]
                tracker.log_evaluation_runs(runs=runs)
                now = utcnow()
                for row, _ in group:
                    row.in_mlflow, row.logged_at = True, now
                logged += len(group)
    except TrackingUnavailable as exc:
        # INFO: a worker logs it; a command line keeps its one-line error (which names no host).
        log.info("MLflow: %s", exc.detail)
        return SyncReport(logged=logged, pending=_count_pending(db, evaluation_ids), error=str(exc))
    return SyncReport(logged=logged, pending=_count_pending(db, evaluation_ids))


def _count_pending(db: Database, ids: Sequence[int] | None) -> int:
    query = select(func.count()).select_from(EvaluationRow).where(EvaluationRow.in_mlflow.is_(False))
    if ids is not None:
        query = query.where(EvaluationRow.id.in_(list(ids)))
    with db.reading() as session:
        return session.scalar(query) or 0  # COUNT(*) always gives one row: never None


# -- the background mode: a worker's thread ----------------------------------------------------

MLFLOW_RETRY_FIRST_SECONDS = 2.0
"""The first wait before evaluations MLflow refused are tried again (doubling to RETRY_BACKOFF_MAX_SECONDS)."""
RETRY_BACKOFF_MAX_SECONDS = 60
STORE_RETRIES = 8
"""Tries of a pass while the database is away (backing off to RETRY_BACKOFF_MAX_SECONDS)."""


class BackgroundSync:
    """``sync_evaluations`` in the background: logs committed evaluations to MLflow from a thread
    of the worker process, one chunk at a time in the order they were committed, while the
    process learns the next chunk.

    Nothing is lost with the process: an evaluation is in SQL before it is handed over, and one
    the thread did not log stays ``in_mlflow`` false. The thread's first pass logs those
    committed before it started (a previous process's leftovers); ``prefeval sync`` logs them
    all by hand.
    Each pass writes its outcome to the worker's log (``in_mlflow``, ``mlflow_error``).
    What a pass could not log (the tracking server away or dropping a connection) is tried
    again with the next pass, or after a back-off when no pass comes.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.started = utcnow()
        self._unlogged: list[int] = []
        self._retry_seconds = MLFLOW_RETRY_FIRST_SECONDS
        self._queue: queue.Queue[list[int] | None] = queue.Queue()
        self._queue.put(None)  # first: what was left pending before this process started
        self._thread = threading.Thread(target=self._run, name="prefeval-mlflow", daemon=True)
        self._thread.start()

    def submit(self, evaluation_ids: list[int]) -> None:
        if evaluation_ids:
            self._queue.put(list(evaluation_ids))

    def drain(self, timeout: float) -> bool:
        """Wait until what was handed over is logged (or given up on); False on timeout."""
        deadline = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self._queue.unfinished_tasks

    def _run(self) -> None:
        db = database(self.settings)
        while True:
            try:
                ids = self._queue.get(timeout=self._retry_seconds if self._unlogged else None)
            except queue.Empty:  # nothing new: try again what MLflow refused before
                self._log(db, [])
                self._retry_seconds = min(RETRY_BACKOFF_MAX_SECONDS, 2 * self._retry_seconds)
                continue
            try:
                self._log(db, ids)
            finally:
                self._queue.task_done()

    def _log(self, db: Database, ids: list[int] | None) -> None:
        for attempt in range(STORE_RETRIES + 1):
            try:
                if ids is None:
                    ids = left_pending(db, before=self.started)
                ids = sorted(set(self._unlogged) | set(ids))
                sync = sync_evaluations(db, settings=self.settings, evaluation_ids=ids)
                if ids:
                    log.info("MLflow %s", {"evaluations": ids, "in_mlflow": sync.logged, "mlflow_error": sync.error})
                self._unlogged = not_in_mlflow(db, ids) if sync.pending else []
                if not self._unlogged:
                    self._retry_seconds = MLFLOW_RETRY_FIRST_SECONDS
                return
            except Exception as exc:  # the database away: try again, backing off, as a task would
                delay = min(RETRY_BACKOFF_MAX_SECONDS, 2**attempt)
                log.warning("could not log evaluations %s to MLflow (%s); again in %d s", ids, reason(exc), delay)
                time.sleep(delay)
        log.warning("gave up logging evaluations %s to MLflow; 'prefeval sync' logs them", ids)


def left_pending(db: Database, *, before) -> list[int]:
    """Evaluations committed before ``before`` and not yet in MLflow."""
    with db.reading() as session:
        query = select(EvaluationRow.id).where(EvaluationRow.in_mlflow.is_(False), EvaluationRow.created_at < before)
        return list(session.scalars(query.order_by(EvaluationRow.id)))


def not_in_mlflow(db: Database, ids: list[int]) -> list[int]:
    """Those of ``ids`` not yet in MLflow."""
    with db.reading() as session:
        query = select(EvaluationRow.id).where(EvaluationRow.in_mlflow.is_(False), EvaluationRow.id.in_(ids))
        return list(session.scalars(query.order_by(EvaluationRow.id)))


_BACKGROUND: dict[int, BackgroundSync] = {}
_BACKGROUND_LOCK = threading.Lock()


def background_sync(settings: Settings) -> BackgroundSync:
    """This process's background sync (one per process: a forked pool child starts its own)."""
    with _BACKGROUND_LOCK:
        running = _BACKGROUND.get(os.getpid())
        if running is None:
            running = _BACKGROUND[os.getpid()] = BackgroundSync(settings)
        return running


def drain_background_sync(timeout: float) -> bool:
    """Wait until this process's background sync logged what it was handed; True without one."""
    running = _BACKGROUND.get(os.getpid())
    return running is None or running.drain(timeout)
