"""Celery tasks: thin. Claim the jobs, call the science core, store through the service.

One task learns a chunk of jobs of one study together (batched Deep MaxEnt IRL). A heartbeat
thread renews the chunk's lease while it works, so a worker that dies is noticed one lease
later, and writes the progress. The evaluations are committed first and logged to MLflow
after; when the tracking server is down they wait in SQL for ``prefeval sync``.
"""

from __future__ import annotations

import logging
import threading

from prefeval.demonstrations import DemonstrationError, resolve_batch
from prefeval.evaluation import evaluate
from service.db import Database, database
from service.errors import StoreUnavailable
from service.jobs import Claim, claim_jobs, finish_jobs, release_jobs, renew_lease
from service.models import Study
from service.queue import EVALUATE_TASK, app, current_settings, publish
from service.settings import Settings
from service.studies import config_of, mdp_of, solution_of
from service.sync import sync_evaluations

log = logging.getLogger("prefeval.worker")


class Heartbeat:
    """Renews a claim's lease every third of it and records the IRL progress, from a thread."""

    def __init__(self, db: Database, claim: Claim, settings: Settings, iterations: int):
        self.db, self.claim, self.settings, self.iterations = db, claim, settings, iterations
        self.progress = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefeval-heartbeat", daemon=True)

    def update(self, iteration: int, _active: int) -> None:
        self.progress = min(1.0, iteration / self.iterations)

    def _run(self) -> None:
        interval = max(0.2, min(self.settings.lease_seconds / 3.0, 2.0))
        while not self._stop.wait(interval):
            try:
                renew_lease(self.db, claim=self.claim, settings=self.settings, progress=self.progress)
            except Exception as exc:  # a missed beat is retried; the lease has slack for two
                log.warning("could not renew the lease of jobs %s: %s", [j.job_id for j in self.claim.jobs], exc)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def evaluate_jobs(job_ids: list[int], fill: bool = True) -> dict:
    """Claim, learn, store and log a chunk of jobs; what it did, for the log."""
    settings = current_settings()
    db = database(settings)
    claim = claim_jobs(db, job_ids=job_ids, settings=settings, fill=fill)
    if not claim.jobs:
        return {"claimed": 0, "failed_over_cap": claim.failed}
    held = [j.job_id for j in claim.jobs]
    with db.reading() as session:
        study = session.get(Study, claim.study_id)
        mdp, solution, config = mdp_of(study.environment), solution_of(study.solution), config_of(study)
        spec = study.environment.spec
    try:
        sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs], pad_with_stay=config.study.pad_with_stay)
        with Heartbeat(db, claim, settings, config.irl.iterations) as heartbeat:
            evaluations = evaluate(
                mdp=mdp, demonstrations=sets, config=config, solution=solution, progress=heartbeat.update, spec=spec
            )
    except Exception as exc:
        reason = str(exc) if isinstance(exc, DemonstrationError) else f"{type(exc).__name__}: {exc}"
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
    sync = sync_evaluations(db, settings=settings, evaluation_ids=evaluation_ids)
    return {"claimed": len(held), "succeeded": len(evaluation_ids), "in_mlflow": sync.logged, "mlflow_error": sync.error}


RETRY_BACKOFF_MAX_SECONDS = 60


@app.task(bind=True, name=EVALUATE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True, max_retries=None)
def evaluate_jobs_task(self, job_ids: list[int], fill: bool = True) -> dict:
    try:
        return evaluate_jobs([int(i) for i in job_ids], fill=bool(fill))
    except StoreUnavailable as exc:
        if self.request.is_eager:  # the embedded mode: the caller sees the error
            raise
        # Acked as failed, the message would be gone with its jobs still queued: send it
        # again later instead, backing off while the database is away.
        delay = min(RETRY_BACKOFF_MAX_SECONDS, 2 ** min(self.request.retries, 6))
        log.warning("database unavailable (%s); jobs %s again in %d s", exc, job_ids, delay)
        raise self.retry(countdown=delay)
