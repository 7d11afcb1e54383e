"""Celery tasks: thin. Claim the jobs, call the science core, store through the service.

One task learns a chunk of jobs of one study together (batched Deep MaxEnt IRL). A heartbeat
thread renews the chunk's lease while it works, so a worker that dies is noticed one lease
later, and writes the progress. The evaluations are committed first and logged to MLflow
after, by a thread of the worker process while it learns the next chunk (``MlflowLogger``);
when the tracking server is down they wait in SQL for ``prefeval sync``.

Each chunk gets ``job_time_limit_seconds``: the heartbeat checks the deadline at every IRL
iteration (in a worker and in the embedded mode alike) and Celery's soft and hard time limits
back it up. A chunk over it is split like any failed chunk, each job alone gets the limit
again, and the one still over it fails with the reason. Jobs of a study still ``preparing``
wait: they are published again by ``prepare_study_task`` once its solution is stored.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time

from celery import signals
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy import select

from prefeval.demonstrations import DemonstrationError, resolve_batch
from prefeval.errors import PrefevalError
from prefeval.evaluation import evaluate
from service.db import Database, database
from service.dispatch import publish
from service.errors import StoreUnavailable
from service.jobs import Claim, claim_jobs, finish_jobs, mark_published, release_jobs, renew_lease
from service.models import EvaluationRow, Study, utcnow
from service.queue import EVALUATE_TASK, app, current_settings
from service.settings import Settings
from service.studies import PREPARE_TASK, config_of, fail_study, mdp_of, prepare_study, solution_of, study_state_of_jobs
from service.sync import sync_evaluations

log = logging.getLogger("prefeval.worker")


class JobTimeLimit(PrefevalError):
    """A chunk of jobs ran past ``job_time_limit_seconds``."""


def time_limit_reason(settings: Settings) -> str:
    return f"over the time limit of {settings.job_time_limit_seconds:g} s (PREFEVAL_JOB_TIME_LIMIT_SECONDS)"


class Heartbeat:
    """Renews a claim's lease every third of it and records the IRL progress, from a thread.

    ``update`` (the IRL's progress callback, once per iteration) raises ``JobTimeLimit`` once
    the chunk's deadline has passed: the lease would otherwise be renewed for ever.
    """

    def __init__(self, db: Database, claim: Claim, settings: Settings, iterations: int, started: float | None = None):
        self.db, self.claim, self.settings, self.iterations = db, claim, settings, iterations
        self.progress = 0.0
        self.deadline = (time.monotonic() if started is None else started) + settings.job_time_limit_seconds
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefeval-heartbeat", daemon=True)

    def update(self, iteration: int, _active: int) -> None:
        self.progress = min(1.0, iteration / self.iterations)
        if time.monotonic() > self.deadline:
            raise JobTimeLimit(time_limit_reason(self.settings))

    def _run(self) -> None:
        interval = max(0.2, min(self.settings.lease_seconds / 3.0, 2.0))
        while not self._stop.wait(interval):
            try:
                renew_lease(self.db, claim=self.claim, settings=self.settings, progress=self.progress)
            except Exception as exc:  # a missed beat is retried; the lease has slack for two
                log.warning("could not renew the lease of jobs %s: %s", [j.job_id for j in self.claim.jobs], exc)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def evaluate_jobs(job_ids: list[int], fill: bool = True, background: bool = False) -> dict:
    """Claim, learn, store and log a chunk of jobs; what it did, for the log.

    ``background``: hand the committed evaluations to this process's MLflow logger thread
    instead of logging them before returning (what a worker does; the embedded mode logs
    them before the command ends).
    """
    settings = current_settings()
    db = database(settings)
    started = time.monotonic()
    logger = mlflow_logger(settings) if background else None  # before the commit: its leftovers pass skips ours
    held_back = _held_back(db, job_ids)
    if held_back is not None:
        return held_back
    claim = claim_jobs(db, job_ids=job_ids, settings=settings, fill=fill)
    if not claim.jobs:
        return {"claimed": 0, "failed_over_cap": claim.failed}
    held = [j.job_id for j in claim.jobs]
    with db.reading() as session:
        study = session.get(Study, claim.study_id)
        assert study is not None  # the claimed jobs' study (a foreign key; nothing deletes studies)
        # _held_back let only a ready study's jobs through, and a ready study has its solution.
        assert study.solution is not None
        mdp, solution, config = mdp_of(study.environment), solution_of(study.solution), config_of(study)
        spec = study.environment.spec
    try:
        sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs], pad_with_stay=config.study.pad_with_stay)
        with Heartbeat(db, claim, settings, config.irl.iterations, started=started) as heartbeat:
            evaluations = evaluate(
                mdp=mdp, demonstrations=sets, config=config, solution=solution, progress=heartbeat.update, spec=spec
            )
    except Exception as exc:
        if isinstance(exc, SoftTimeLimitExceeded):  # Celery's backstop: past the deadline outside the IRL
            exc = JobTimeLimit(time_limit_reason(settings))
        reason = str(exc) if isinstance(exc, (DemonstrationError, JobTimeLimit)) else f"{type(exc).__name__}: {exc}"
        if isinstance(exc, JobTimeLimit) and len(held) == 1:
            # Alone and still over the limit: another attempt would only take as long again.
            requeued, failed = release_jobs(
                db, claim=claim, job_ids=held, error=reason, settings=_last_attempt(settings)
            )
            log.warning("job %s failed: %s", held, reason)
            return {"claimed": 1, "requeued": requeued, "failed": failed}
        if len(held) > 1:
            # One participant's failure must not fail the others: try each job alone.
            requeued, failed = release_jobs(db, claim=claim, job_ids=held, error=reason, settings=settings, refund=True)
            for job_id in requeued:
                publish(db, settings=settings, job_ids=[job_id], fill=False)
            return {"claimed": len(held), "split": requeued, "failed": failed}
        requeued, failed = release_jobs(db, claim=claim, job_ids=held, error=reason, settings=settings)
        log.warning("job %s failed (%s); %s", held, reason, "will be retried" if requeued else "giving up")
        if requeued:
            publish(db, settings=settings, job_ids=requeued, fill=False)
        return {"claimed": len(held), "requeued": requeued, "failed": failed}
    evaluation_ids = finish_jobs(db, claim=claim, evaluations=evaluations)
    if logger is not None:
        logger.submit(evaluation_ids)
        return {"claimed": len(held), "succeeded": len(evaluation_ids), "to_mlflow": len(evaluation_ids)}
    sync = sync_evaluations(db, settings=settings, evaluation_ids=evaluation_ids)
    return {
        "claimed": len(held),
        "succeeded": len(evaluation_ids),
        "in_mlflow": sync.logged,
        "mlflow_error": sync.error,
    }


class MlflowLogger:
    """Logs committed evaluations to MLflow from a thread of the worker process, one chunk at a
    time in the order they were committed, while the process learns the next chunk.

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
                log.warning("could not log evaluations %s to MLflow (%s); again in %d s", ids, exc, delay)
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


_LOGGERS: dict[int, MlflowLogger] = {}
_LOGGERS_LOCK = threading.Lock()


def mlflow_logger(settings: Settings) -> MlflowLogger:
    """This process's logger (one per process: a forked pool child starts its own)."""
    with _LOGGERS_LOCK:
        logger = _LOGGERS.get(os.getpid())
        if logger is None:
            logger = _LOGGERS[os.getpid()] = MlflowLogger(settings)
        return logger


DRAIN_SECONDS = 60.0
MLFLOW_RETRY_FIRST_SECONDS = 2.0
"""The first wait before evaluations MLflow refused are tried again (doubling to RETRY_BACKOFF_MAX_SECONDS)."""
STORE_RETRIES = 8
"""Tries of a pass while the database is away (backing off to RETRY_BACKOFF_MAX_SECONDS)."""


@signals.worker_process_shutdown.connect
def _drain_mlflow_logger(**_kwargs) -> None:
    """A pool process that stops gives its logger a minute to finish; what is left waits in
    SQL for the next worker or ``prefeval sync``."""
    logger = _LOGGERS.get(os.getpid())
    if logger is not None and not logger.drain(DRAIN_SECONDS):
        log.warning("stopped with evaluations not yet in MLflow; the next worker or 'prefeval sync' logs them")


def _last_attempt(settings: Settings) -> Settings:
    """Settings under which ``release_jobs`` fails a job instead of queueing it again."""
    return settings.replace(max_attempts=1)


def _held_back(db: Database, job_ids: list[int]) -> dict | None:
    """Leave jobs of a study that is not ready: what was done, or None to go on.

    Jobs of a ``preparing`` study are marked unpublished (its prepare job publishes them once
    the solution is stored); jobs of a study that ``failed`` to prepare fail with its reason.
    """
    found = study_state_of_jobs(db, job_ids=job_ids)
    if found is None or found[1] == "ready":
        return None
    study_id, state, reason = found
    if state == "preparing":
        mark_published(db, job_ids, published=False)
        return {"claimed": 0, "waiting": list(job_ids)}
    return {"claimed": 0, "failed": fail_study(db, study_id=study_id, reason=reason or "the study failed to prepare")}


def prepare_study_job(study_id: int) -> dict:
    """Solve a preparing study, then publish the jobs that waited for it."""
    settings = current_settings()
    db = database(settings)
    waiting = prepare_study(db, study_id=study_id)
    if waiting:
        publish(db, settings=settings, job_ids=waiting)
    return {"study": study_id, "published": len(waiting)}


RETRY_BACKOFF_MAX_SECONDS = 60
HARD_LIMIT_MARGIN_SECONDS = 30
"""Celery's hard time limit is this far above the soft one: room to store the failure."""
SOFT_LIMIT_MARGIN_SECONDS = 60
"""Celery's soft limit is this far above the job time limit, which the heartbeat enforces
itself: room for claiming, storing and logging to MLflow around the evaluation."""


def celery_time_limits(settings: Settings) -> tuple[float, float]:
    """(soft, hard) Celery time limits of the evaluation task."""
    soft = settings.job_time_limit_seconds + SOFT_LIMIT_MARGIN_SECONDS
    return soft, soft + HARD_LIMIT_MARGIN_SECONDS


@signals.worker_init.connect
def _set_time_limits(**_kwargs) -> None:
    """Task time limits from the settings, before the worker takes a message (they are read per
    request from the task, and the settings are only known at run time)."""
    evaluate_jobs_task.soft_time_limit, evaluate_jobs_task.time_limit = celery_time_limits(current_settings())


@app.task(
    bind=True, name=PREPARE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True, max_retries=None
)
def prepare_study_task(self, study_id: int) -> dict:
    try:
        return prepare_study_job(int(study_id))
    except StoreUnavailable as exc:
        if self.request.is_eager:
            raise
        delay = min(RETRY_BACKOFF_MAX_SECONDS, 2 ** min(self.request.retries, 6))
        log.warning("database unavailable (%s); preparing study %s again in %d s", exc, study_id, delay)
        raise self.retry(countdown=delay) from exc


@app.task(
    bind=True, name=EVALUATE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True, max_retries=None
)
def evaluate_jobs_task(self, job_ids: list[int], fill: bool = True) -> dict:
    try:
        # A worker logs to MLflow beside learning; the embedded mode (eager) before it returns.
        return evaluate_jobs([int(i) for i in job_ids], fill=bool(fill), background=not self.request.is_eager)
    except StoreUnavailable as exc:
        if self.request.is_eager:  # the embedded mode: the caller sees the error
            raise
        # Acked as failed, the message would be gone with its jobs still queued: send it
        # again later instead, backing off while the database is away.
        delay = min(RETRY_BACKOFF_MAX_SECONDS, 2 ** min(self.request.retries, 6))
        log.warning("database unavailable (%s); jobs %s again in %d s", exc, job_ids, delay)
        raise self.retry(countdown=delay) from exc
