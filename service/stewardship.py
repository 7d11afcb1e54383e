"""Removing and setting aside a study's data: withdrawal, exclusion, archiving, deletion.

- ``withdraw_participant``: a participant who withdraws consent. Their sets, jobs,
  evaluations and study-app session (with its episodes) are deleted from SQL, their MLflow
  runs (and the study's report run, which lists every participant) from MLflow, and an audit
  row keeps who, when, why, the study and an opaque hash of the participant id: no id, no
  metadata.
- ``exclude`` / ``include``: a participant or a batch left out of the analysis (the report's
  groups and statistics, the summary) without deleting anything; ``results`` shows the reason.
- ``archive_study``: read-only, no more submits (409 naming the state).
- ``delete_study``: the study, everything in it, and its MLflow experiment.

Exactly once, as a submit: the SQL side is one transaction, which also writes the audit row
with the MLflow runs still to delete (``mlflow_state`` pending). MLflow is deleted after the
commit and the row marked done; a process killed in between leaves the row pending, and the
same command again, or ``prefeval sync``, finishes it (``finish_pending``). Deleting a run
already gone is not an error, so finishing twice is harmless.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.context import Context
from service.errors import Conflict, NotFound, StudyFileError, TrackingUnavailable
from service.store.db import Database
from service.store.models import (
    AuditEntry,
    Batch,
    DemonstrationSetRow,
    EvaluationRow,
    Job,
    Participant,
    ParticipationSession,
    Study,
    Token,
    utcnow,
)
from service.studies import get_study

log = logging.getLogger("prefeval.stewardship")

ADMIN_OPERATOR = "admin token"
"""The operator an API request is recorded as."""
MAX_REASON = 2000


def participant_hash(study: str, participant: str) -> str:
    """The audit log's name for a participant: SHA-256 of the study and the id. It tells two
    entries of one participant apart from others and lets whoever holds the id check it was
    withdrawn; it cannot be read back into the id (a short, guessable id can be guessed)."""
    return hashlib.sha256(f"prefeval-participant\0{study}\0{participant}".encode()).hexdigest()


def checked_reason(reason: str | None, *, required: bool = True) -> str | None:
    """The reason as stored: stripped, non-empty when required, at most MAX_REASON characters."""
    text = (reason or "").strip()
    if required and not text:
        raise StudyFileError("a reason is required (--reason TEXT, or 'reason' in the body)")
    if len(text) > MAX_REASON:
        raise StudyFileError(f"the reason has {len(text)} characters; at most {MAX_REASON}")
    return text or None


def audit_document(entry: AuditEntry) -> dict[str, Any]:
    return {
        "id": entry.id, "action": entry.action, "study": entry.study, "participant_hash": entry.participant_hash,
        "batch": entry.batch_id, "operator": entry.operator, "reason": entry.reason, "removed": dict(entry.removed),
        "mlflow_state": entry.mlflow_state, "created_at": entry.created_at.isoformat(),
        "finished_at": entry.finished_at.isoformat() if entry.finished_at else None,
    }


@dataclass(frozen=True)
class Outcome:
    entry: dict[str, Any]
    """The audit row (``audit_document``)."""
    warning: str | None = None
    """Why MLflow still holds runs to delete (the tracking server is down): the row stays pending."""
    again: bool = False
    """The same action was already done (or its MLflow side finished now)."""


# --- withdrawal ------------------------------------------------------------------------------


def withdraw_participant(context: Context, *, study: str, participant: str, reason: str, operator: str) -> Outcome:
    """Delete everything of the participant in SQL (one transaction, with the audit row), then in
    MLflow. A participant already withdrawn is not an error: the pending MLflow side is finished."""
    db = context.database
    reason = checked_reason(reason) or ""
    hashed = participant_hash(study, participant)
    with db.transaction() as session:
        row = get_study(session, study)
        found = session.scalar(
            select(Participant).where(Participant.study_id == row.id, Participant.external_id == participant)
        )
        in_app = _app_session_ids(session, row.id, participant)
        if found is None and not in_app:
            entry_id = _last_withdrawal(session, study, hashed)
            if entry_id is None:
                raise NotFound(f"study {study!r} has no participant {participant!r}")
        else:
            entry_id = _withdraw_rows(
                db, session, row, found, in_app, reason=reason, operator=operator, hashed=hashed
            ).id
    return _finished(context, entry_id, again=found is None and not in_app)


def _app_session_ids(session: Session, study_id: int, participant: str) -> list[int]:
    """The participant's study-app session (service.participation), by the external id: one at most."""
    return list(session.scalars(
        select(ParticipationSession.id).where(
            ParticipationSession.study_id == study_id, ParticipationSession.external_id == participant
        )
    ))


def _last_withdrawal(session: Session, study: str, hashed: str) -> int | None:
    return session.scalar(
        select(AuditEntry.id)
        .where(AuditEntry.study == study, AuditEntry.action == "withdraw", AuditEntry.participant_hash == hashed)
        .order_by(AuditEntry.id.desc()).limit(1)
    )


def _withdraw_rows(
    db: Database, session: Session, study: Study, participant: Participant | None, app_sessions: list[int], *,
    reason: str, operator: str, hashed: str,
) -> AuditEntry:
    """Delete the participant's sets, jobs, evaluations and study-app session (its episodes: a
    session abandoned before its set went in has only those); ``participant`` None: no set."""
    participant_id = participant.id if participant is not None else -1  # -1: no row matches
    evaluations = select(EvaluationRow.id, EvaluationRow.mlflow_run_id).where(
        EvaluationRow.participant_id == participant_id
    )
    if db.dialect == "postgresql":  # wait for a sync logging them: its run ids are committed before we read
        evaluations = evaluations.with_for_update()
    found = session.execute(evaluations).all()
    set_ids = list(session.scalars(
        select(DemonstrationSetRow.id).where(DemonstrationSetRow.participant_id == participant_id)
    ))
    jobs = session.execute(select(Job.id, Job.batch_id).where(Job.demonstration_set_id.in_(set_ids))).all()
    batches = {batch_id for _, batch_id in jobs}
    episodes = sum(len(e) for e in session.scalars(
        select(ParticipationSession.episodes).where(ParticipationSession.id.in_(app_sessions))
    ))
    session.execute(delete(EvaluationRow).where(EvaluationRow.participant_id == participant_id))
    session.execute(delete(Job).where(Job.demonstration_set_id.in_(set_ids)))
    session.execute(delete(DemonstrationSetRow).where(DemonstrationSetRow.participant_id == participant_id))
    session.execute(delete(Participant).where(Participant.id == participant_id))
    session.execute(delete(ParticipationSession).where(ParticipationSession.id.in_(app_sessions)))
    emptied = _drop_empty_batches(session, batches)
    run_ids = [run_id for _, run_id in found if run_id]
    removed = {"sets": len(set_ids), "jobs": len(jobs), "evaluations": len(found), "mlflow_runs": len(run_ids),
               "batches": emptied}
    if study.participation is not None:  # a study with an app: what of it went too
        removed |= {"app_sessions": len(app_sessions), "app_episodes": episodes}
    pending = None
    if study.mlflow_experiment_id is not None:
        pending = {"experiment_id": study.mlflow_experiment_id, "run_ids": run_ids,
                   "evaluation_ids": [evaluation_id for evaluation_id, _ in found], "report": True}
    entry = _audit(session, "withdraw", study.name, operator=operator, reason=reason, removed=removed,
                   participant_hash=hashed, pending=pending)
    log.info("withdrawal %s committed in SQL: %s", entry.id, removed)
    return entry


def _drop_empty_batches(session: Session, batch_ids: set[str]) -> int:
    """Delete the batches of ``batch_ids`` left without a job; returns how many."""
    if not batch_ids:
        return 0
    still = set(session.scalars(select(Job.batch_id).where(Job.batch_id.in_(batch_ids)).distinct()))
    empty = batch_ids - still
    if empty:
        session.execute(delete(Batch).where(Batch.id.in_(empty)))
    return len(empty)


def _audit(
    session: Session, action: str, study: str, *, operator: str, reason: str | None = None,
    removed: dict[str, Any] | None = None, participant_hash: str | None = None, batch_id: str | None = None,
    pending: dict[str, Any] | None = None,
) -> AuditEntry:
    entry = AuditEntry(
        action=action, study=study, participant_hash=participant_hash, batch_id=batch_id, operator=operator[:200],
        reason=reason, removed=removed or {}, mlflow_state="none" if pending is None else "pending",
        mlflow_pending=pending,
    )
    session.add(entry)
    session.flush()
    return entry


# --- MLflow: the pending deletions -------------------------------------------------------------


def _finished(context: Context, entry_id: int, *, again: bool = False) -> Outcome:
    """Finish the entry's MLflow side where it is pending; the entry as it then stands."""
    warning = None
    try:
        finish_pending(context, entry_ids=[entry_id])
    except TrackingUnavailable as exc:
        log.info("MLflow: %s", exc.detail)
        warning = f"{exc}; the SQL side is done: 'prefeval sync' (or the same command again) deletes the MLflow runs"
    with context.database.reading() as session:
        entry = session.get(AuditEntry, entry_id)
        assert entry is not None  # written by this action: audit rows are never deleted
        return Outcome(entry=audit_document(entry), warning=warning, again=again)


def pending_entries(db: Database, entry_ids: Sequence[int] | None = None) -> list[int]:
    query = select(AuditEntry.id).where(AuditEntry.mlflow_state == "pending").order_by(AuditEntry.id)
    if entry_ids is not None:
        query = query.where(AuditEntry.id.in_(list(entry_ids)))
    with db.reading() as session:
        return list(session.scalars(query))


def finish_pending(context: Context, *, entry_ids: Sequence[int] | None = None) -> int:
    """Delete in MLflow what pending audit rows (all, or ``entry_ids``) name, each marked done
    once MLflow has deleted it; returns how many were finished. Raises TrackingUnavailable."""
    db = context.database
    done = 0
    for entry_id in pending_entries(db, entry_ids):
        with db.reading() as session:
            entry = session.get(AuditEntry, entry_id)
            assert entry is not None  # listed just now: audit rows are never deleted
            pending = dict(entry.mlflow_pending or {})
        experiment_id = pending.get("experiment_id")
        if experiment_id:
            tracker = context.tracker
            run_ids = list(pending.get("run_ids") or [])
            if pending.get("experiment"):
                run_ids += tracker.experiment_runs(experiment_id)
            tracker.delete_runs(
                experiment_id=experiment_id, run_ids=run_ids, evaluation_ids=pending.get("evaluation_ids") or [],
                report=bool(pending.get("report")),
            )
            if pending.get("experiment"):
                tracker.delete_experiment(experiment_id)
        with db.transaction() as session:
            entry = session.get(AuditEntry, entry_id)
            assert entry is not None  # as above
            if entry.mlflow_state == "pending":
                entry.mlflow_state, entry.mlflow_pending, entry.finished_at = "done", None, utcnow()
                done += 1
    return done


# --- exclusion ---------------------------------------------------------------------------------


def exclude(
    db: Database, *, study: str, participant: str | None = None, batch: str | None = None,
    reason: str | None = None, operator: str, excluded: bool = True,
) -> Outcome:
    """Leave a participant or a batch out of the analysis (``excluded`` False: back in it).

    Nothing is deleted; the reason is stored on the row and shown by ``results``. Excluding again
    replaces the reason; including what is not excluded changes nothing (``again``).
    """
    if (participant is None) == (batch is None):
        raise StudyFileError("name one participant or one batch (--batch BATCH_ID)")
    text = checked_reason(reason, required=excluded)
    with db.transaction() as session:
        row = get_study(session, study)
        target: Participant | Batch
        if participant is not None:
            found = session.scalar(
                select(Participant).where(Participant.study_id == row.id, Participant.external_id == participant)
            )
            if found is None:
                raise NotFound(f"study {study!r} has no participant {participant!r}")
            target, hashed, batch_id = found, participant_hash(study, participant), None
        else:
            target = _batch(session, row, str(batch))
            hashed, batch_id = None, target.id
        new = text if excluded else None
        if target.excluded_reason == new:  # already so: nothing to change, nothing to record
            entry = session.scalar(
                select(AuditEntry).where(
                    AuditEntry.study == study, AuditEntry.participant_hash == hashed, AuditEntry.batch_id == batch_id,
                    AuditEntry.action.in_(("exclude", "include")),
                ).order_by(AuditEntry.id.desc()).limit(1)
            )
            document = audit_document(entry) if entry is not None else _unrecorded(study, hashed, batch_id)
            return Outcome(entry=document, again=True)
        target.excluded_reason, target.excluded_at = new, utcnow() if excluded else None
        entry = _audit(session, "exclude" if excluded else "include", study, operator=operator, reason=text,
                       participant_hash=hashed, batch_id=batch_id)
        return Outcome(entry=audit_document(entry))


def _unrecorded(study: str, hashed: str | None, batch_id: str | None) -> dict[str, Any]:
    """What ``include`` answers for something never excluded: no audit row, nothing changed."""
    return {"id": None, "action": "include", "study": study, "participant_hash": hashed, "batch": batch_id,
            "operator": None, "reason": None, "removed": {}, "mlflow_state": "none", "created_at": None,
            "finished_at": None}


def _batch(session: Session, study: Study, batch: str) -> Batch:
    """The study's batch of this id, or of the only id it begins."""
    text = batch.strip()
    found = session.scalars(
        select(Batch).where(Batch.study_id == study.id, Batch.id.startswith(text, autoescape=True)).limit(2)
    ).all() if text else []
    if len(found) != 1:
        what = "no batch" if not found else "more than one batch"
        raise NotFound(f"study {study.name!r} has {what} whose id begins {batch!r}")
    return found[0]


# --- archiving and deleting a study -----------------------------------------------------------


def archive_study(db: Database, *, study: str, operator: str, archived: bool = True) -> Outcome:
    """Make a ready study read-only (``archived`` False: ready again). Its stored jobs still run."""
    with db.transaction() as session:
        row = get_study(session, study)
        wanted, source = ("archived", "ready") if archived else ("ready", "archived")
        if row.state == wanted:
            entry = session.scalar(
                select(AuditEntry).where(AuditEntry.study == study, AuditEntry.action == "archive")
                .order_by(AuditEntry.id.desc()).limit(1)
            )
            if entry is not None and archived:
                return Outcome(entry=audit_document(entry), again=True)
        elif row.state != source:
            raise Conflict(f"study {study!r} is {row.state}: only a {source} study can be "
                           f"{'archived' if archived else 'taken out of the archive'}")
        row.state = wanted
        entry = _audit(session, "archive", study, operator=operator,
                       reason=None if archived else "taken out of the archive", removed={"state": wanted})
        return Outcome(entry=audit_document(entry))


def study_contents(db: Database, *, study: str) -> dict[str, int]:
    """What deleting the study deletes: counts of its participants, batches, sets, jobs,
    evaluations, MLflow runs and tokens."""
    with db.reading() as session:
        return _contents(session, get_study(session, study))


def _contents(session: Session, study: Study) -> dict[str, int]:
    def count(model: Any, *where: Any) -> int:
        return session.scalar(select(func.count()).select_from(model).where(model.study_id == study.id, *where)) or 0

    return {
        "participants": count(Participant), "batches": count(Batch), "sets": count(DemonstrationSetRow),
        "jobs": count(Job), "evaluations": count(EvaluationRow),
        "mlflow_runs": count(EvaluationRow, EvaluationRow.mlflow_run_id.is_not(None)), "tokens": count(Token),
    }


def delete_study(context: Context, *, study: str, operator: str, reason: str | None = None) -> Outcome:
    """Delete the study and everything in it (one transaction, the database's cascades), then its
    MLflow experiment's runs and the experiment. The study's environment and solution stay:
    other studies may share them."""
    db = context.database
    text = checked_reason(reason, required=False)
    with db.transaction() as session:
        row = session.scalar(select(Study).where(Study.name == study))
        if row is None:
            entry_id = session.scalar(
                select(AuditEntry.id).where(AuditEntry.study == study, AuditEntry.action == "delete")
                .order_by(AuditEntry.id.desc()).limit(1)
            )
            if entry_id is None:
                get_study(session, study)  # raises NotFound naming the known studies
                raise AssertionError("unreachable")
            gone = True
        else:
            removed = _contents(session, row)
            run_ids = list(session.scalars(
                select(EvaluationRow.mlflow_run_id)
                .where(EvaluationRow.study_id == row.id, EvaluationRow.mlflow_run_id.is_not(None))
            ))
            pending = None
            if row.mlflow_experiment_id is not None:
                pending = {"experiment_id": row.mlflow_experiment_id, "run_ids": run_ids, "experiment": True}
            session.execute(delete(Study).where(Study.id == row.id))  # the rest goes by ON DELETE CASCADE
            entry_id = _audit(session, "delete", study, operator=operator, reason=text, removed=removed,
                              pending=pending).id
            gone = False
    return _finished(context, entry_id, again=gone)
