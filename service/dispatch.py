"""Jobs onto the queue: publishing in chunks, and publishing again what may be lost.

The marks in SQL (``published_at``) and the messages go together here, so that the sweep can
tell a job whose message was never sent from one a worker holds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from service.errors import BrokerUnavailable
from service.jobs import jobs_to_republish, mark_published
from service.queue import EVALUATE_TASK, broker_queue_length, embedded_task
from service.settings import hide_passwords
from service.store.db import Database

if TYPE_CHECKING:
    from service.context import Context


def chunks(job_ids: Sequence[int], size: int) -> list[list[int]]:
    ids = list(job_ids)
    return [ids[i:i + size] for i in range(0, len(ids), size)]


def publish(
    context: Context,
    *,
    job_ids: Sequence[int],
    fill: bool = True,
    on_chunk_done: Callable[[list[int]], None] | None = None,
    db: Database | None = None,
) -> int:
    """Send the jobs of one study in chunks of ``chunk_size``; returns the number of messages.

    Call it after the jobs' transaction committed, so a worker never gets an id it cannot read.
    ``fill=False`` keeps a job alone (a retry after its chunk failed). ``db``: where to mark
    them (a ``one_connection`` block's database); by default the context's.
    """
    if not job_ids:
        return 0
    settings = context.settings
    db = context.database if db is None else db
    app = context.queue
    parts = chunks(job_ids, settings.chunk_size)
    # Marked before sending: a worker must never find the rows locked by this update.
    mark_published(db, job_ids)
    if settings.embedded:
        task = embedded_task()
        for part in parts:
            # In-process, never serialised: the task runs on the caller's context, not a worker's.
            task.apply(args=[part, fill], kwargs={"context": context}, throw=True)
            if on_chunk_done:
                on_chunk_done(part)
        return len(parts)
    try:
        with app.producer_or_acquire() as producer:  # a pooled connection, not a new one per publish
            for part in parts:
                app.send_task(EVALUATE_TASK, args=[part, fill], queue=settings.queue, producer=producer, retry=False)
    except Exception as exc:  # kombu raises the transport's own errors
        mark_published(db, job_ids, published=False)  # the sweep publishes never-published jobs
        raise BrokerUnavailable(hide_passwords(f"cannot publish to the broker {settings.broker_url}: {exc}")) from None
    return len(parts)



def requeue_lost(context: Context) -> int:
    """Publish again the jobs whose message may be lost (see ``jobs_to_republish``); returns how many."""
    settings, db = context.settings, context.database
    if settings.embedded:
        queued = "all"
    else:
        waiting = broker_queue_length(settings)
        queued = "stale" if waiting == 0 else "unpublished"
    groups = jobs_to_republish(db, settings=settings, queued=queued)
    published, failure = 0, None
    for _study, job_ids in groups:
        try:  # every group gets its try: publish marks a failed one unpublished for the next sweep
            publish(context, job_ids=job_ids)
            published += len(job_ids)
        except BrokerUnavailable as exc:
            failure = exc
    if failure is not None:
        raise failure
    return published
