"""Reading studies' jobs, batches and results: queries only, nothing here writes.

The writes (submit, claim, leases, release, the sweep) are in ``service.jobs``. Results are
filtered and paged in SQL: a page of a large study reads that page, not the study.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import Select, false, func, or_, select
from sqlalchemy.orm import Session, load_only

from service.db import Database
from service.errors import NotFound
from service.models import (
    JOB_STATES,
    Batch,
    DemonstrationSetRow,
    EvaluationRow,
    Job,
    Participant,
    Study,
)
from service.schema import EvaluationFigures, JobEvaluation
from service.studies import get_study, job_counts


def study_status(db: Database, *, study: str) -> dict[str, Any]:
    with db.reading() as session:
        row = get_study(session, study)
        counts = job_counts(session, Job.study_id == row.id)
        running = _jobs_of(session, row.id, "running", Job.progress, Job.attempts, Job.worker, Job.lease_expires_at)
        failed = _jobs_of(session, row.id, "failed", Job.attempts, Job.error)
        pending_mlflow = session.scalar(
            select(func.count()).select_from(EvaluationRow)
            .where(EvaluationRow.study_id == row.id, EvaluationRow.in_mlflow.is_(False))
        )
    return {
        "study": row.name,
        "jobs": counts,
        "running": [
            {"job": j, "participant": p, "progress": progress, "attempts": a, "worker": w,
             "lease_expires_at": lease.isoformat() if lease else None}
            for j, p, progress, a, w, lease in running
        ],
        "failed": [{"job": j, "participant": p, "attempts": a, "error": e} for j, p, a, e in failed],
        "not_in_mlflow": pending_mlflow,
    }


def _jobs_of(session: Session, study_id: int, state: str, *columns: Any) -> Sequence[Any]:
    """(job id, participant id, *columns) of a study's jobs in ``state``."""
    return session.execute(
        select(Job.id, Participant.external_id, *columns)
        .join(DemonstrationSetRow, DemonstrationSetRow.id == Job.demonstration_set_id)
        .join(Participant, Participant.id == DemonstrationSetRow.participant_id)
        .where(Job.study_id == study_id, Job.state == state)
        .order_by(Job.id)
    ).all()


def batch_progress(db: Database, *, job_ids: Sequence[int]) -> dict[str, Any]:
    """States and mean progress of a set of jobs (``submit --wait``)."""
    with db.reading() as session:
        rows = session.execute(select(Job.state, Job.progress).where(Job.id.in_(list(job_ids)))).all()
    counts = dict.fromkeys(JOB_STATES, 0)
    done = 0.0
    for state, progress in rows:
        counts[state] += 1
        done += 1.0 if state in ("succeeded", "failed") else float(progress or 0.0)
    finished = counts["succeeded"] + counts["failed"] == len(rows)
    return {"jobs": counts, "done": done, "total": len(rows), "finished": finished}


# --- results ------------------------------------------------------------------------------


def _results_query(
    db: Database,
    study_id: int,
    *,
    verdict: str | None,
    batch: str | None,
    metadata: dict[str, str] | None,
    job_ids: Sequence[int] | None,
    current: bool = False,
) -> Select[EvaluationRow, Participant]:
    query = (
        select(EvaluationRow, Participant)
        .join(Participant, Participant.id == EvaluationRow.participant_id)
        .where(EvaluationRow.study_id == study_id)
    )
    if verdict:
        query = query.where(EvaluationRow.verdict == verdict)
    if batch:
        # A batch id prefix; % and _ in it are literal characters, not LIKE wildcards.
        query = query.where(EvaluationRow.batch_id.startswith(batch, autoescape=True))
    if job_ids is not None:
        query = query.where(EvaluationRow.job_id.in_(list(job_ids)))
    if current:  # each participant's latest set: the evaluation of its last job
        latest = (
            select(func.max(EvaluationRow.job_id))
            .where(EvaluationRow.study_id == study_id)
            .group_by(EvaluationRow.participant_id)
        )
        query = query.where(EvaluationRow.job_id.in_(latest))
    for key, value in (metadata or {}).items():
        query = query.where(_metadata_matches(db, key, value))
    return query


def _metadata_matches(db: Database, key: str, value: str) -> Any:
    """The participant's metadata ``key``, as text, equals ``value``.

    A string value compares as itself; a number, boolean or null as its JSON text (``3``,
    ``2.5``, ``true``), as the query string writes it. PostgreSQL's ``->>`` gives that text
    for every scalar; SQLite's ``json_extract`` gives the SQL value, so there the element's
    JSON text (``->``) is compared for non-string filters.
    """
    if '"' in key or "\\" in key:
        return false()  # a JSON path cannot name such a key on SQLite; metadata keys never hold them
    element = Participant.metadata_[key]
    condition = element.as_string() == value
    try:
        parsed = json.loads(value)
    except ValueError:
        parsed = value
    if db.dialect == "sqlite" and not isinstance(parsed, str | dict | list):
        condition = or_(condition, Participant.metadata_.op("->")(f'$."{key}"') == value)
    return condition


RESULT_COLUMNS = tuple(
    getattr(EvaluationRow, name) for name in (*EvaluationFigures.model_fields, "batch_id", "job_id")
)


def _result_row(e: EvaluationRow, p: Participant) -> dict[str, Any]:
    return {
        "participant": p.external_id,
        "metadata": p.metadata_,
        **evaluation_figures(e),
        "batch": e.batch_id,
        "job": e.job_id,
    }


def study_results(
    db: Database, *, study: str, verdict: str | None = None, batch: str | None = None,
    job_ids: Sequence[int] | None = None, metadata: dict[str, str] | None = None, current: bool = False,
) -> list[dict[str, Any]]:
    """One row per evaluation of the study, in the order the jobs were submitted; ``current``:
    one per participant, the evaluation of its latest set."""
    return results_page(
        db, study=study, verdict=verdict, batch=batch, job_ids=job_ids, metadata=metadata, current=current
    )[1]


def results_page(
    db: Database,
    *,
    study: str,
    verdict: str | None = None,
    batch: str | None = None,
    metadata: dict[str, str] | None = None,
    job_ids: Sequence[int] | None = None,
    limit: int | None = None,
    offset: int = 0,
    current: bool = False,
) -> tuple[int, list[dict[str, Any]]]:
    """(matching rows in all, the page of them), counted and paged in SQL, in submission order.

    ``metadata`` matches participant metadata as text (see ``_metadata_matches``).
    """
    if offset < 0 or (limit is not None and limit < 0):
        raise ValueError(f"limit and offset must be >= 0, got limit={limit}, offset={offset}")
    with db.reading() as session:
        row = get_study(session, study)
        query = _results_query(
            db, row.id, verdict=verdict, batch=batch, metadata=metadata, job_ids=job_ids, current=current
        )
        total = session.scalar(select(func.count()).select_from(query.order_by(None).subquery())) or 0
        # Only the columns a row shows: not the learned reward, policy and curve (kilobytes each).
        page = query.options(load_only(*RESULT_COLUMNS)).order_by(EvaluationRow.job_id).offset(offset)
        if limit is not None:
            page = page.limit(limit)
        rows = session.execute(page).all()
        return total, [_result_row(e, p) for e, p in rows]


def evaluation_figures(e: EvaluationRow, *, analysis: bool = False) -> dict[str, Any]:
    """An evaluation's figures as a study reads them, the fields of the schema's
    EvaluationFigures (JobEvaluation with ``analysis``: the tie analysis too), in its order."""
    model = JobEvaluation if analysis else EvaluationFigures
    out = {name: getattr(e, name) for name in model.model_fields}
    if analysis:  # rows from before migration 0003 have none
        out["tie_preferences"] = out["tie_preferences"] or []
        out["new_ties"] = out["new_ties"] or []
    return out


# --- jobs and batches ---------------------------------------------------------------------


def job_detail(db: Database, *, job_id: int) -> dict[str, Any]:
    """A job's state, progress and error, with its evaluation's figures once it succeeded."""
    with db.reading() as session:
        job = session.get(Job, job_id)
        if job is None:
            raise NotFound(f"no job with id {job_id}")
        participant = session.get(Participant, job.demonstration_set.participant_id)
        evaluation = session.scalar(select(EvaluationRow).where(EvaluationRow.job_id == job.id))
        study = session.get(Study, job.study_id)
        out: dict[str, Any] = {
            "job": job.id, "study": study.name if study else None, "study_id": job.study_id, "batch": job.batch_id,
            "participant": participant.external_id if participant else None, "state": job.state,
            "progress": job.progress, "attempts": job.attempts, "error": job.error,
            "created_at": job.created_at.isoformat(), "started_at": _iso(job.started_at),
            "finished_at": _iso(job.finished_at), "evaluation": None,
        }
        if evaluation is not None:
            out["evaluation"] = evaluation_figures(evaluation, analysis=True)
    return out


def batch_detail(db: Database, *, batch_id: str) -> dict[str, Any]:
    with db.reading() as session:
        batch = session.get(Batch, batch_id)
        if batch is None:
            raise NotFound(f"no batch with id {batch_id!r}")
        study = session.get(Study, batch.study_id)
        job_ids = session.scalars(select(Job.id).where(Job.batch_id == batch.id).order_by(Job.id)).all()
        counts = job_counts(session, Job.batch_id == batch.id)
    return {
        "batch": batch.id, "study": study.name if study else None, "study_id": batch.study_id,
        "n_sets": batch.n_sets, "created_at": batch.created_at.isoformat(), "job_ids": list(job_ids),
        "jobs": counts, "done": counts["succeeded"] + counts["failed"] == len(job_ids),
    }


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value else None
