"""Logging stored evaluations to MLflow, after their SQL commit, and again later when it failed.

Each evaluation gets exactly one run (directly in the study's experiment, see service.tracking):
run ids are created and committed first, then the runs are filled and the evaluation is marked
``in_mlflow``. A crash between the two reuses the run;
a tracking server that cannot be reached leaves the evaluations for ``prefeval sync``. On
PostgreSQL the rows are locked with SKIP LOCKED, so two syncs never log the same one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import func, select

from service.db import Database
from service.errors import TrackingUnavailable
from service.models import DemonstrationSetRow, EvaluationRow, Participant, Study, utcnow
from service.records import evaluation_from_row
from service.settings import Settings
from service.studies import mdp_of
from service.tracking import RunInput, Tracker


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


def _inputs(session, study: Study, group) -> list[RunInput]:
    """The runs of a group of (row, participant), with their sets, the environment, and which
    evaluation is each participant's current one (its latest job's, as ``results`` reads it)."""
    set_ids = [row.demonstration_set_id for row, _ in group]
    sets = {s.id: s for s in session.scalars(select(DemonstrationSetRow).where(DemonstrationSetRow.id.in_(set_ids)))}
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
                assert study is not None  # an evaluation row's study (a foreign key; nothing deletes studies)
                if study.mlflow_experiment_id is None:
                    study.mlflow_experiment_id = tracker.experiment_id(study=study.name, description=study.description)
                experiment_id = study.mlflow_experiment_id
            with db.transaction() as session:
                new = [(row, p) for row, p in _pending(session, db, ids, locked=True) if row.mlflow_run_id is None]
                if new:
                    study = session.get(Study, study_id)
                    assert study is not None  # an evaluation row's study (a foreign key; nothing deletes studies)
                    items = _inputs(session, study, new)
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
                assert study is not None  # an evaluation row's study (a foreign key; nothing deletes studies)
                inputs = _inputs(session, study, group)
                runs = [(row.mlflow_run_id, item) for (row, _), item in zip(group, inputs, strict=True)]
                tracker.log_evaluation_runs(runs=runs, mdp=mdp_of(study.environment))
                now = utcnow()
                for row, _ in group:
                    row.in_mlflow, row.logged_at = True, now
                logged += len(group)
    except TrackingUnavailable as exc:
        return SyncReport(logged=logged, pending=_count_pending(db, evaluation_ids), error=str(exc))
    return SyncReport(logged=logged, pending=_count_pending(db, evaluation_ids))


def _count_pending(db: Database, ids: Sequence[int] | None) -> int:
    query = select(func.count()).select_from(EvaluationRow).where(EvaluationRow.in_mlflow.is_(False))
    if ids is not None:
        query = query.where(EvaluationRow.id.in_(list(ids)))
    with db.reading() as session:
        return session.scalar(query) or 0  # COUNT(*) always gives one row: never None
