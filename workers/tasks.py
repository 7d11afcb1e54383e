"""Celery tasks: thin wrappers of the job code (service.running), with Celery's own parts:
the time limits, the retries while the database is away, and draining the background sync
when a pool process stops.

A task runs on a context (service.context): in a worker, the worker process's own, built from
the environment it started with (``worker_context``); in the embedded mode, the one its caller
passes in-process (``context``, never in a message).
"""

from __future__ import annotations

import logging

from celery import signals
from celery.exceptions import SoftTimeLimitExceeded

from service.context import Context
from service.errors import StoreUnavailable
from service.queue import EVALUATE_TASK, app
from service.running import evaluate_jobs, prepare_study_job
from service.settings import Settings, install_log_masking
from service.studies import PREPARE_TASK
from service.sync import RETRY_BACKOFF_MAX_SECONDS, drain_background_sync

log = logging.getLogger("prefeval.worker")

DRAIN_SECONDS = 60.0

_worker_context: Context | None = None
"""This worker process's context (``worker_context``); a pool process forked from the worker inherits it."""


def worker_context() -> Context:
    """The context of this worker process: built from the environment it started with, once
    (``run_worker`` builds it before the pool starts)."""
    global _worker_context
    if _worker_context is None:
        install_log_masking()  # before Celery's first record of the worker or a task
        _worker_context = Context.from_env()
    return _worker_context


def _context_of(task, given: Context | None) -> Context:
    """The caller's context when the task runs in-process (``Task.apply``), else this worker's."""
    if not task.request.is_eager:
        return worker_context()
    if given is None:  # in a caller's process the environment is not the worker's to read
        raise RuntimeError(f"{task.name} run in-process needs its caller's context (service.dispatch passes it)")
    return given


@signals.worker_process_shutdown.connect
def _drain_background_sync(**_kwargs) -> None:
    """A pool process that stops gives its background sync a minute to finish; what is left
    waits in SQL for the next worker or ``prefeval sync``."""
    if not drain_background_sync(DRAIN_SECONDS):
        log.warning("stopped with evaluations not yet in MLflow; the next worker or 'prefeval sync' logs them")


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
    evaluate_jobs_task.soft_time_limit, evaluate_jobs_task.time_limit = celery_time_limits(worker_context().settings)


@app.task(
    bind=True, name=PREPARE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True, max_retries=None
)
def prepare_study_task(self, study_id: int, context: Context | None = None) -> dict:
    try:
        return prepare_study_job(_context_of(self, context), int(study_id))
    except StoreUnavailable as exc:
        if self.request.is_eager:
            raise
        delay = min(RETRY_BACKOFF_MAX_SECONDS, 2 ** min(self.request.retries, 6))
        log.warning("database unavailable (%s); preparing study %s again in %d s", exc.detail, study_id, delay)
        raise self.retry(countdown=delay) from exc


@app.task(
    bind=True, name=EVALUATE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True, max_retries=None
)
def evaluate_jobs_task(self, job_ids: list[int], fill: bool = True, context: Context | None = None) -> dict:
    try:
        # A worker logs to MLflow beside learning; the embedded mode (eager) before it returns.
        return evaluate_jobs(
            _context_of(self, context), [int(i) for i in job_ids], fill=bool(fill),
            background=not self.request.is_eager,
            time_limit_errors=(SoftTimeLimitExceeded,),
        )
    except StoreUnavailable as exc:
        if self.request.is_eager:  # the embedded mode: the caller sees the error
            raise
        # Acked as failed, the message would be gone with its jobs still queued: send it
        # again later instead, backing off while the database is away.
        delay = min(RETRY_BACKOFF_MAX_SECONDS, 2 ** min(self.request.retries, 6))
        log.warning("database unavailable (%s); jobs %s again in %d s", exc.detail, job_ids, delay)
        raise self.retry(countdown=delay) from exc
