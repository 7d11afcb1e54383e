"""Running a claimed chunk of jobs: claim, learn, store, log; the lease's heartbeat and the
failure policy. The Celery tasks (workers/tasks.py) and the embedded mode call this.

One call learns a chunk of jobs of one study together (batched Deep MaxEnt IRL). A heartbeat
thread renews the chunk's lease while it works, so a worker that dies is noticed one lease
later, and writes the progress. The evaluations are committed first and logged to MLflow
after, by the process's background sync while it learns the next chunk (service.sync); when
the tracking server is down they wait in SQL for ``prefeval sync``.

Each chunk gets ``job_time_limit_seconds``: the heartbeat checks the deadline at every IRL
iteration (in a worker and in the embedded mode alike) and Celery's soft and hard time limits
back it up. A chunk over it is split like any failed chunk, each job alone gets the limit
again, and the one still over it fails with the reason. Jobs of a study still ``preparing``
wait: they are published again by ``prepare_study_job`` once its solution is stored.
"""

from __future__ import annotations

import logging
import threading
import time

from prefeval.demonstrations import DemonstrationError
from prefeval.errors import NonFiniteError, PrefevalError
from prefeval.evaluation import evaluate
from prefeval.record import Evaluation, non_finite_figures
from service.context import Context
from service.dispatch import publish
from service.errors import reason
from service.jobs import Claim, claim_jobs, finish_jobs, keep_resolved, mark_published, release_jobs, renew_lease
from service.settings import Settings
from service.store.db import Database
from service.store.models import Study
from service.store.resolved import encode_resolved, sets_of
from service.studies import (
    config_of,
    fail_study,
    mdp_of,
    prepare_study,
    set_key_of,
    solution_of,
    study_state_of_jobs,
)
from service.sync import background_sync, sync_evaluations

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
                jobs = [j.job_id for j in self.claim.jobs]
                log.warning("could not renew the lease of jobs %s: %s", jobs, reason(exc))

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def evaluate_jobs(
    context: Context,
    job_ids: list[int],
    fill: bool = True,
    background: bool = False,
    time_limit_errors: tuple[type[BaseException], ...] = (),
) -> dict:
    """Claim, learn, store and log a chunk of jobs; what it did, for the log.

    ``background``: hand the committed evaluations to this process's background sync thread
    (service.sync) instead of logging them before returning (what a worker does; the
    embedded mode logs them before the command ends). ``time_limit_errors``: what the caller's
    own time limit raises inside the work (Celery's soft limit), read as ``JobTimeLimit``.
    """
    settings, db = context.settings, context.database
    started = time.monotonic()
    logger = background_sync(settings) if background else None  # before the commit: its leftovers pass skips ours
    held_back = _held_back(db, job_ids)
    if held_back is not None:
        return held_back
    claim = claim_jobs(db, job_ids=job_ids, settings=settings, fill=fill)
    if not claim.jobs:
        return {"claimed": 0, "failed_over_cap": claim.failed}
    held = [j.job_id for j in claim.jobs]
    with db.reading() as session:
        study = session.get(Study, claim.study_id)
        if study is None:  # deleted since the claim (prefeval study delete): its jobs went with it
            return {"claimed": 0, "deleted": held}
        # _held_back let only a ready study's jobs through, and a ready study has its solution.
        assert study.solution is not None
        mdp, solution, config = mdp_of(study.environment), solution_of(study.solution), config_of(study)
        spec, key = study.environment.spec, set_key_of(study)
    try:
        # The indices the submit's check stored; a set stored before 0007 is resolved here, once.
        stored = [j.stored for j in claim.jobs]
        sets, fresh = sets_of(stored, mdp=mdp, key=key, pad_with_stay=config.study.pad_with_stay)
        forms = {claim.jobs[i].demonstration_set_id: encode_resolved(sets[i]) for i in fresh}
        keep_resolved(db, forms=forms, key=key)
        with Heartbeat(db, claim, settings, config.irl.iterations, started=started) as heartbeat:
            evaluations = evaluate(
                mdp=mdp, demonstrations=sets, config=config, solution=solution, progress=heartbeat.update, spec=spec,
                auto_device=settings.device,
            )
        check_finite(evaluations)
    except Exception as exc:
        if isinstance(exc, time_limit_errors):  # the caller's backstop: past the deadline outside the IRL
            exc = JobTimeLimit(time_limit_reason(settings))
        return after_failure(context, claim, exc)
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


def after_failure(context: Context, claim: Claim, exc: Exception) -> dict:
    """The failure policy of a claimed chunk; what was done, for the log.

    A chunk of several jobs is split, each job published alone (one participant's failure must
    not fail the others); a job alone is released to be retried under the attempt cap, except
    one alone over the time limit or with a figure that is not finite, which fails at once
    (another attempt would only take as long again, or overflow again). Bad input, the time
    limit and a figure not finite are reported as they are; anything else with its type,
    since it is a bug.
    """
    settings, db = context.settings, context.database
    held = [j.job_id for j in claim.jobs]
    told = (DemonstrationError, JobTimeLimit, NonFiniteError)
    reason = str(exc) if isinstance(exc, told) else f"{type(exc).__name__}: {exc}"
    if isinstance(exc, (JobTimeLimit, NonFiniteError)) and len(held) == 1:
        requeued, failed = release_jobs(db, claim=claim, job_ids=held, error=reason, settings=_last_attempt(settings))
        log.warning("job %s failed: %s", held, reason)
        return {"claimed": 1, "requeued": requeued, "failed": failed}
    if len(held) > 1:
        requeued, failed = release_jobs(db, claim=claim, job_ids=held, error=reason, settings=settings, refund=True)
        for job_id in requeued:
            publish(context, job_ids=[job_id], fill=False)
        return {"claimed": len(held), "split": requeued, "failed": failed}
    requeued, failed = release_jobs(db, claim=claim, job_ids=held, error=reason, settings=settings)
    log.warning("job %s failed (%s); %s", held, reason, "will be retried" if requeued else "giving up")
    if requeued:
        publish(context, job_ids=requeued, fill=False)
    return {"claimed": len(held), "requeued": requeued, "failed": failed}


def check_finite(evaluations: list[Evaluation]) -> None:
    """Refuse to store an infinity or NaN: SQLite would refuse the row (NULL in a NOT NULL
    column) after the claim, and PostgreSQL would keep a figure nothing can average."""
    for evaluation in evaluations:
        bad = non_finite_figures(evaluation)
        if bad:
            figures = ", ".join(f"{name} is {value}" for name, value in bad)
            raise NonFiniteError(f"participant {evaluation.participant}: {figures}: not stored, as it is not finite")


def _last_attempt(settings: Settings) -> Settings:
    """Settings under which ``release_jobs`` fails a job instead of queueing it again."""
    return settings.replace(max_attempts=1)


def _held_back(db: Database, job_ids: list[int]) -> dict | None:
    """Leave jobs of a study that is not ready: what was done, or None to go on.

    Jobs of a ``preparing`` study are marked unpublished (its prepare job publishes them once
    the solution is stored); jobs of a study that ``failed`` to prepare fail with its reason.
    """
    found = study_state_of_jobs(db, job_ids=job_ids)
    if found is None or found[1] in ("ready", "archived"):  # an archived study was ready: its stored jobs run
        return None
    study_id, state, reason = found
    if state == "preparing":
        mark_published(db, job_ids, published=False)
        return {"claimed": 0, "waiting": list(job_ids)}
    return {"claimed": 0, "failed": fail_study(db, study_id=study_id, reason=reason or "the study failed to prepare")}


def prepare_study_job(context: Context, study_id: int) -> dict:
    """Solve a preparing study, then publish the jobs that waited for it."""
    waiting = prepare_study(context.database, study_id=study_id)
    if waiting:
        publish(context, job_ids=waiting)
    return {"study": study_id, "published": len(waiting)}
