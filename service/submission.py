"""Submit a batch and publish its jobs: the one path ``prefeval submit`` and the API share.

Validate (the limits, the schema, the study's environment), store the batch in one
transaction, then publish. The database is the truth: when the broker cannot be reached the
batch stays stored, the answer says ``published: false`` with a warning, and the workers'
sweep publishes the jobs later. Both callers therefore give the same outcome.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from prefeval.demonstrations import RawDemonstrationSet
from service.context import Context
from service.dispatch import publish
from service.errors import BrokerUnavailable
from service.inputs import check_demonstration_sets, check_limits
from service.jobs import SubmittedBatch, submit_batch
from service.read.queries import resubmitted_sets
from service.store.db import Database

log = logging.getLogger("prefeval.submission")


@dataclass(frozen=True)
class Submission:
    batch_id: str
    study: str
    job_ids: list[int]
    new_job_ids: list[int]
    to_publish: list[int]
    published: bool
    """False when the broker could not be reached; the jobs are stored all the same."""
    warning: str | None = None
    """Why ``published`` is False, for the caller to show."""
    resubmitted: tuple[dict[str, Any], ...] = ()
    """Each set the study had before: its participant, when it came and whose evaluation is
    current (``resubmitted_sets``), with a ``note`` saying so."""


def submit_and_publish(
    context: Context,
    *,
    study: str,
    raw_sets: Sequence[RawDemonstrationSet],
    source: str | None = None,
    on_stored: Callable[[SubmittedBatch], Callable[[list[int]], None] | None] | None = None,
    run_later: Callable[..., Any] | None = None,
    db: Database | None = None,
) -> Submission:
    """Check, store and publish a batch; see the module's docstring.

    ``on_stored`` is called once the batch is committed (the CLI prints it there) and may
    return a callback for each finished chunk of the embedded mode. ``run_later(fn, *args,
    **kwargs)`` defers the embedded mode's in-process run (the API's background task). ``db``:
    where to store and mark the batch (a ``one_connection`` block's database); by default the
    context's.
    """
    settings = context.settings
    db = context.database if db is None else db
    check_limits(raw_sets, settings=settings)
    check_demonstration_sets(raw_sets, settings=settings)
    submitted = submit_batch(db, study=study, raw_sets=raw_sets, source=source)
    new = set(submitted.new_job_ids)
    known = [job for job in submitted.job_ids if job not in new]
    if known:  # said before any job runs: which evaluation is current when the batch came
        submitted = dataclasses.replace(
            submitted, resubmitted=tuple(resubmitted_sets(db, study=study, job_ids=known))
        )
    on_chunk_done = on_stored(submitted) if on_stored else None
    published, warning = True, None
    todo = submitted.to_publish
    if todo:
        if settings.embedded and run_later is not None:
            run_later(publish, context, job_ids=todo)  # on the context's database: ``db``'s block may have ended
        else:
            try:
                publish(context, job_ids=todo, on_chunk_done=on_chunk_done, db=db)
            except BrokerUnavailable as exc:
                published = False
                log.warning("batch %s stored, not published: %s", submitted.batch_id, exc.detail)
                warning = (  # to the caller: which server, not where
                    f"{exc}; the batch is stored and its {len(todo)} job(s) wait: "
                    "the workers' sweep publishes them once the broker is back"
                )
    return Submission(
        batch_id=submitted.batch_id,
        study=submitted.study,
        job_ids=submitted.job_ids,
        new_job_ids=submitted.new_job_ids,
        to_publish=todo,
        published=published,
        warning=warning,
        resubmitted=submitted.resubmitted,
    )
