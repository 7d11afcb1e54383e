"""Batches and jobs in SQL: submit, claim with a lease, renew, finish once, fail, sweep.

Only writes live here; the read queries (status, results, job and batch details) are in
``service.read.queries``.

The job row is the truth. A worker may only work on a job it has claimed: the claim counts an
attempt, sets a fresh lease token and an expiry, and only the holder of the current token can
finish the job. A message delivered twice, or a worker that comes back after its lease was
taken over, therefore finds nothing to do, and a set gets exactly one evaluation.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import (
    CursorResult,
    Integer,
    Table,
    Text,
    and_,
    bindparam,
    insert,
    literal,
    null,
    or_,
    select,
    union_all,
    update,
)
from sqlalchemy import cast as sql_cast
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from prefeval.demonstrations import DemonstrationError, DemonstrationProblem, RawDemonstrationSet
from service.settings import Settings
from service.store.db import Database
from service.store.models import (
    Batch,
    DemonstrationSetRow,
    EvaluationRow,
    Job,
    Participant,
    Study,
    utcnow,
)
from service.store.records import row_from_evaluation
from service.store.resolved import StoredSet, encode_resolved
from service.studies import SubmitContext, submit_context

if TYPE_CHECKING:
    from prefeval.evaluation import Evaluation

WORKER_LOST = "the worker was lost while it held the job (its lease ran out)"


@dataclass(frozen=True)
class SubmittedBatch:
    batch_id: str
    study: str
    job_ids: list[int]
    """Every job of the submitted sets, in the order of the sets."""
    new_job_ids: list[int]
    """Jobs this submit created; the others were already there."""
    to_publish: list[int]
    """The new jobs, and stored ones never published (an earlier submit died after its commit)."""
    resubmitted: tuple[dict[str, Any], ...] = ()
    """The sets the study had before, with whose evaluation is current (service.submission fills it
    in from the read model's ``resubmitted_sets``)."""


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def submit_batch(
    db: Database, *, study: str, raw_sets: Sequence[RawDemonstrationSet], source: str | None = None
) -> SubmittedBatch:
    """Validate the whole batch, then write its jobs in one transaction.

    A set already in the study (same content) keeps its job; the same batch sent again is
    the same batch. Nothing is published here: the caller publishes ``new_job_ids`` after
    this returns, that is after the commit.
    """
    if not raw_sets:
        raise DemonstrationError([DemonstrationProblem("the batch has no demonstration sets")])
    hashes = [s.content_hash() for s in raw_sets]
    batch_hash = hashlib.sha256("".join(sorted(hashes)).encode()).hexdigest()
    resolved: list[bytes] = []
    for attempt in range(3):  # a concurrent submit of the same sets wins a unique key: read its rows
        try:
            with db.transaction() as session:
                context = submit_context(db, session, study)  # the environment built once per process
                if attempt == 0:
                    # Every set against the environment, duplicates within the batch included;
                    # kept as indices on the set's row, so that nothing after resolves it again.
                    resolved = [encode_resolved(s) for s in context.check(raw_sets)]
                return _write_batch(session, context, raw_sets, hashes, batch_hash, source, resolved)
        except IntegrityError:
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


# The submit path in SQL Core, its statements built once: a submit is one participant at a time
# from many study apps, and building statements and ORM objects was most of its time.
_batches, _sets, _participants, _jobs = (
    cast(Table, model.__table__) for model in (Batch, DemonstrationSetRow, Participant, Job)
)
# What the batch finds stored, in one round trip: the batch ("b", its id), its sets ("s", content
# hash, id, resolved_for) and its participants ("p", external id, id, metadata as JSON text).
_FIND_STORED = union_all(
    select(literal("b").label("kind"), _batches.c.id.label("key"), sql_cast(null(), Integer).label("id"),
           sql_cast(null(), Text).label("extra")).where(
        _batches.c.study_id == bindparam("study"), _batches.c.content_hash == bindparam("hash")
    ),
    select(literal("s"), _sets.c.content_hash, _sets.c.id, _sets.c.resolved_for).where(
        _sets.c.study_id == bindparam("study"), _sets.c.content_hash.in_(bindparam("hashes", expanding=True))
    ),
    select(
        literal("p"), _participants.c.external_id, _participants.c.id, sql_cast(_participants.c["metadata"], Text)
    ).where(
        _participants.c.study_id == bindparam("study"),
        _participants.c.external_id.in_(bindparam("ids", expanding=True)),
    ),
)
_FIND_JOBS = select(_jobs.c.demonstration_set_id, _jobs.c.id, _jobs.c.state, _jobs.c.published_at).where(
    _jobs.c.demonstration_set_id.in_(bindparam("sets", expanding=True)), _jobs.c.config_hash == bindparam("config")
)
_ADD_BATCH = insert(_batches)
_ADD_PARTICIPANTS = insert(_participants).returning(_participants.c.id, sort_by_parameter_order=True)
_ADD_SETS = insert(_sets).returning(_sets.c.id, sort_by_parameter_order=True)
_ADD_JOBS = insert(_jobs).returning(_jobs.c.id, sort_by_parameter_order=True)
_SET_METADATA = update(_participants).where(_participants.c.id == bindparam("participant")).values(
    metadata=bindparam("merged")
)
_KEEP_RESOLVED = update(_sets).where(_sets.c.id == bindparam("set")).values(
    resolved=bindparam("form"), resolved_for=bindparam("key")
)
_MARK_PUBLISHED = update(_jobs).where(_jobs.c.id.in_(bindparam("ids", expanding=True))).values(
    published_at=bindparam("published")
)


def _write_batch(
    session: Session, study: SubmitContext, raw_sets, hashes, batch_hash, source, resolved: list[bytes]
) -> SubmittedBatch:
    """The batch's rows: new participants, sets and jobs, one statement each kind for the whole
    batch. ``resolved``: each set's resolved form (encode_resolved), in the order of the sets."""
    sql = session.connection()
    key = study.resolution_key
    found_stored = sql.execute(_FIND_STORED, {
        "study": study.id, "hash": batch_hash, "hashes": hashes, "ids": list({raw.participant for raw in raw_sets}),
    }).all()
    batch_id = next((key for kind, key, _, _ in found_stored if kind == "b"), None)
    stored_sets = [(key, row_id, extra) for kind, key, row_id, extra in found_stored if kind == "s"]
    existing_sets = {content_hash: set_id for content_hash, set_id, _ in stored_sets}
    # A set stored before 0007 (or for another key) gets the form this check made.
    stale = {content_hash for content_hash, _, resolved_for in stored_sets if resolved_for != key}
    if stale:
        forms = dict(zip(hashes, resolved))
        sql.execute(_KEEP_RESOLVED, [{"set": existing_sets[h], "form": forms[h], "key": key} for h in stale])
    if batch_id is None:
        batch_id = str(uuid.uuid4())
        sql.execute(_ADD_BATCH, {
            "id": batch_id, "study_id": study.id, "content_hash": batch_hash, "n_sets": len(raw_sets), "source": source,
        })
    stored = {key: (row_id, json.loads(extra)) for kind, key, row_id, extra in found_stored if kind == "p"}
    # A participant's metadata: what is stored (a new one: its first set's), updated by each set with other values.
    metadata: dict[str, dict[str, Any]] = {}
    for raw in raw_sets:
        current = metadata.get(raw.participant)
        if current is None and raw.participant not in stored:
            metadata[raw.participant] = dict(raw.metadata)
            continue
        if current is None:
            current = stored[raw.participant][1]
        if raw.metadata and current != raw.metadata:
            current = {**current, **raw.metadata}
        metadata[raw.participant] = current
    participant_ids = {external_id: participant_id for external_id, (participant_id, _) in stored.items()}
    new_participants = [external_id for external_id in metadata if external_id not in stored]
    if new_participants:
        rows = [{"study_id": study.id, "external_id": p, "metadata": metadata[p]} for p in new_participants]
        participant_ids.update(zip(new_participants, sql.execute(_ADD_PARTICIPANTS, rows).scalars()))
    changed = [
        {"participant": participant_ids[p], "merged": m}
        for p, m in metadata.items() if p in stored and m != stored[p][1]
    ]
    if changed:
        sql.execute(_SET_METADATA, changed)

    new_sets = [(raw, h, form) for raw, h, form in zip(raw_sets, hashes, resolved) if h not in existing_sets]
    set_ids = dict(existing_sets)
    if new_sets:
        rows = [
            {
                "study_id": study.id, "participant_id": participant_ids[raw.participant], "content_hash": h,
                "content": raw.to_json(), "n_trajectories": len(raw.trajectories),
                "n_comparisons": len(raw.comparisons), "resolved": form, "resolved_for": key,
            }
            for raw, h, form in new_sets
        ]
        set_ids.update(zip([h for _, h, _ in new_sets], sql.execute(_ADD_SETS, rows).scalars()))
    # Only a set stored before can have a job already.
    jobs = {}
    if existing_sets:
        found = sql.execute(_FIND_JOBS, {"sets": list(existing_sets.values()), "config": study.config_hash})
        jobs = {set_id: (job_id, state, published_at) for set_id, job_id, state, published_at in found}
    to_add = [h for h in hashes if set_ids[h] not in jobs]
    if to_add:
        rows = [
            {
                "study_id": study.id, "batch_id": batch_id, "demonstration_set_id": set_ids[h],
                "config_hash": study.config_hash,
            }
            for h in to_add
        ]
        added = dict(zip(to_add, sql.execute(_ADD_JOBS, rows).scalars()))
    else:
        added = {}
    job_ids = [added[h] if h in added else jobs[set_ids[h]][0] for h in hashes]
    unpublished = [
        jobs[set_ids[h]][0] for h in hashes
        if h not in added and jobs[set_ids[h]][1] == "queued" and jobs[set_ids[h]][2] is None
    ]
    return SubmittedBatch(
        batch_id=batch_id, study=study.name, job_ids=job_ids, new_job_ids=list(added.values()),
        to_publish=list(added.values()) + unpublished,
    )


def mark_published(db: Database, job_ids: Sequence[int], *, published: bool = True) -> None:
    with db.connection() as sql:
        sql.execute(_MARK_PUBLISHED, {"ids": list(job_ids), "published": utcnow() if published else None})


# --- claiming and finishing -------------------------------------------------------------


@dataclass(frozen=True)
class ClaimedJob:
    job_id: int
    demonstration_set_id: int
    participant_id: int
    batch_id: str
    raw: RawDemonstrationSet
    stored: StoredSet
    """The set's row: its JSON and the resolved form the submit kept (service.store.resolved)."""


@dataclass(frozen=True)
class Claim:
    """Jobs of one study held by one worker under one lease token."""

    token: str
    study_id: int
    jobs: list[ClaimedJob]
    failed: list[int]
    """Jobs found past their attempt cap, failed by this claim."""


def _holder_is_dead(worker: str | None) -> bool:
    """A holder on this host whose process is gone (a pool child killed with SIGKILL)."""
    if not worker or ":" not in worker:
        return False
    host, _, pid = worker.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def claim_jobs(
    db: Database, *, job_ids: Sequence[int], settings: Settings, worker: str | None = None, fill: bool = False
) -> Claim:
    """Take the jobs that are free: queued, or running under a lease that ran out or whose holder died.

    With ``fill``, other queued jobs of the same study are taken too, up to ``chunk_size``:
    participants posted one at a time are then still learned together. Their own messages
    find them taken and do nothing.
    """
    worker = worker or worker_name()
    token = str(uuid.uuid4())
    now = utcnow()
    with db.transaction() as session:
        query = select(Job).where(Job.id.in_(list(job_ids)), Job.state.in_(("queued", "running"))).order_by(Job.id)
        if db.dialect == "postgresql":
            # Wait for a row another transaction holds (a publisher marking it, a rival claim):
            # skipping it would consume this message with the job still queued.
            query = query.with_for_update()
        claimed: list[Job] = []
        failed: list[int] = []
        study_id = _take(session.scalars(query).all(), claimed, failed, None, token, worker, now, settings)
        if fill and claimed and len(claimed) < settings.chunk_size:
            extra = (
                select(Job)
                # Never tried yet: a job given back after its chunk failed waits to run alone.
                .where(Job.study_id == study_id, Job.state == "queued", Job.attempts == 0, Job.id.not_in(list(job_ids)))
                .order_by(Job.id)
                .limit(settings.chunk_size - len(claimed))
            )
            if db.dialect == "postgresql":
                extra = extra.with_for_update(skip_locked=True)  # extras only: others may take them
            _take(session.scalars(extra).all(), claimed, failed, study_id, token, worker, now, settings)
        jobs = []
        for job in claimed:
            row = job.demonstration_set
            jobs.append(
                ClaimedJob(
                    job_id=job.id, demonstration_set_id=row.id, participant_id=row.participant_id,
                    batch_id=job.batch_id, raw=RawDemonstrationSet.from_json(row.content),
                    stored=StoredSet.of_row(row),
                )
            )
    return Claim(token=token, study_id=study_id or 0, jobs=jobs, failed=failed)


def _take(candidates, claimed: list, failed: list, study_id, token: str, worker: str, now, settings: Settings):
    """Claim the free jobs among ``candidates`` (one study); fail those past the attempt cap."""
    for job in candidates:
        if (
            job.state == "running"
            and job.lease_expires_at
            and job.lease_expires_at > now
            and not _holder_is_dead(job.worker)
        ):
            continue  # another worker is on it
        if study_id is not None and job.study_id != study_id:
            continue  # a chunk is one study; the publisher never mixes them
        if job.attempts >= settings.max_attempts:
            job.state = "failed"
            job.error = f"gave up after {job.attempts} attempt(s); last: {job.error or WORKER_LOST}"
            job.finished_at, job.lease_token, job.lease_expires_at = now, None, None
            failed.append(job.id)
            continue
        if job.state == "running":
            job.error = WORKER_LOST
        study_id = job.study_id
        job.state, job.attempts, job.worker = "running", job.attempts + 1, worker
        job.lease_token, job.lease_expires_at = token, now + timedelta(seconds=settings.lease_seconds)
        job.progress, job.started_at = 0.0, now
        claimed.append(job)
    return study_id


def keep_resolved(db: Database, *, forms: dict[int, bytes], key: str) -> None:
    """Store resolved forms on their sets' rows (set id → encode_resolved bytes, made for ``key``):
    what a worker resolved of a set stored before migration 0007, so that it is resolved once."""
    if forms:
        with db.connection() as sql:
            sql.execute(_KEEP_RESOLVED, [{"set": set_id, "form": form, "key": key} for set_id, form in forms.items()])


def renew_lease(db: Database, *, claim: Claim, settings: Settings, progress: float) -> int:
    """Extend the lease of the jobs still held under the claim's token; returns how many."""
    with db.transaction() as session:
        # An UPDATE's result is a CursorResult, which carries the row count.
        result = cast(CursorResult[Any], session.execute(
            update(Job)
            .where(Job.id.in_([j.job_id for j in claim.jobs]), Job.lease_token == claim.token, Job.state == "running")
            .values(lease_expires_at=utcnow() + timedelta(seconds=settings.lease_seconds), progress=progress)
        ))
        return result.rowcount


def finish_jobs(db: Database, *, claim: Claim, evaluations: Sequence[Evaluation]) -> list[int]:
    """Store each evaluation and mark its job succeeded, in one transaction; returns the evaluation ids.

    A job no longer held under this claim's token (its lease ran out and another worker took
    it) is skipped: that worker stores the evaluation.
    """
    study_id = claim.study_id
    ids = []
    with db.transaction() as session:
        study = session.get(Study, study_id)
        if study is None:  # deleted while the jobs ran (prefeval study delete)
            return []
        for job_ref, evaluation in zip(claim.jobs, evaluations):
            query = select(Job).where(Job.id == job_ref.job_id)
            if db.dialect == "postgresql":
                query = query.with_for_update()
            job = session.scalar(query)
            if job is None:  # its participant withdrew while it ran: nothing to store
                continue
            if job.state != "running" or job.lease_token != claim.token:
                continue
            row = evaluation_row(evaluation, job=job, job_ref=job_ref, study=study)
            session.add(row)
            job.state, job.progress, job.error = "succeeded", 1.0, None
            job.finished_at, job.lease_token, job.lease_expires_at = utcnow(), None, None
            session.flush()
            ids.append(row.id)
    return ids


def evaluation_row(evaluation: Evaluation, *, job: Job, job_ref: ClaimedJob, study: Study) -> EvaluationRow:
    return row_from_evaluation(
        evaluation, job_id=job.id, study_id=study.id, batch_id=job.batch_id, participant_id=job_ref.participant_id,
        demonstration_set_id=job.demonstration_set_id, config_hash=job.config_hash,
    )


def release_jobs(
    db: Database, *, claim: Claim, job_ids: Sequence[int], error: str, settings: Settings, refund: bool = False
) -> tuple[list[int], list[int]]:
    """Give held jobs back after an error: queued again under the cap, else failed.

    ``refund`` gives the attempt back: a chunk that failed as a whole is split and each job
    tried alone, and the split is not the job's fault. Returns (requeued, failed).
    """
    requeued, failed = [], []
    now = utcnow()
    with db.transaction() as session:
        for job in session.scalars(select(Job).where(Job.id.in_(list(job_ids)), Job.lease_token == claim.token)):
            if refund:
                job.attempts -= 1
            job.error = error
            job.lease_token, job.lease_expires_at, job.progress = None, None, 0.0
            if job.attempts >= settings.max_attempts:
                job.state, job.finished_at = "failed", now
                job.error = f"failed after {job.attempts} attempt(s): {error}"
                failed.append(job.id)
            else:
                job.state = "queued"
                requeued.append(job.id)
    return requeued, failed


# --- the sweep ----------------------------------------------------------------------------


def jobs_to_republish(db: Database, *, settings: Settings, queued: str) -> list[tuple[int, list[int]]]:
    """Jobs whose message may be lost, grouped by study, marked as published now.

    A running job whose lease ran out is published again once per expiry. Queued jobs, by
    ``queued``: ``stale`` (the broker's queue is empty, so a job waiting past
    ``requeue_after_seconds`` lost its message to a broker restart), ``unpublished`` (only jobs
    never published: the submitter died between commit and publish) or ``all`` (the embedded
    mode, where nothing else will run them).
    """
    now = utcnow()
    stale = now - timedelta(seconds=settings.requeue_after_seconds)
    running_lost = and_(
        Job.state == "running",
        Job.lease_expires_at < now,
        or_(Job.published_at.is_(None), Job.published_at < Job.lease_expires_at),
    )
    queued_lost = {
        "all": Job.state == "queued",
        "stale": and_(
            Job.state == "queued",
            or_(Job.published_at < stale, and_(Job.published_at.is_(None), Job.created_at < stale)),
        ),
        "unpublished": and_(Job.state == "queued", Job.published_at.is_(None), Job.created_at < stale),
    }[queued]
    with db.transaction() as session:
        query = select(Job).where(or_(running_lost, queued_lost)).order_by(Job.study_id, Job.id)
        if db.dialect == "postgresql":
            query = query.with_for_update(skip_locked=True)
        jobs = session.scalars(query).all()
        by_study: dict[int, list[int]] = {}
        for job in jobs:
            job.published_at = now
            by_study.setdefault(job.study_id, []).append(job.id)
    return list(by_study.items())
