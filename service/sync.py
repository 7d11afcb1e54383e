"""Logging stored evaluations to MLflow, after their SQL commit, and again later when it failed.

Each evaluation gets exactly one run: run ids are created and committed first, then the runs
are filled and the evaluation is marked ``in_mlflow``. A crash between the two reuses the run;
a tracking server that cannot be reached leaves the evaluations for ``prefeval sync``. On
PostgreSQL the rows are locked with SKIP LOCKED, so two syncs never log the same one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import MISSING, dataclass, fields

from sqlalchemy import func, select

from prefeval.evaluation import Evaluation
from prefeval.irl import TrainingCurve
from service.db import Database
from service.errors import TrackingUnavailable
from service.models import Batch, EvaluationRow, Participant, Study, evaluation_columns, utcnow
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


def stored_evaluation(row: EvaluationRow, participant: Participant) -> Evaluation:
    """The science core's Evaluation, read back from its row (rows from before a column was
    added read as that field's default)."""
    defaults = {
        f.name: f.default_factory() if f.default_factory is not MISSING else f.default for f in fields(Evaluation)
    }
    values = {name: getattr(row, name) for name in evaluation_columns()}
    values = {
        name: defaults[name] if value is None and defaults[name] is not MISSING else value
        for name, value in values.items()
    }
    return Evaluation(
        participant=participant.external_id, metadata=dict(participant.metadata_),
        training_curve=TrainingCurve(**row.training_curve), **values,
    )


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


def _inputs(study: Study, group) -> list[RunInput]:
    return [
        RunInput(
            evaluation=stored_evaluation(row, participant), evaluation_id=row.id,
            environment_hash=study.environment.spec_hash, config=study.config, batch_id=row.batch_id,
        )
        for row, participant in group
    ]


def sync_evaluations(db: Database, *, settings: Settings, evaluation_ids: Sequence[int] | None = None) -> SyncReport:
    """Log the evaluations not yet in MLflow (all of them, or those of ``evaluation_ids``)."""
    if evaluation_ids is not None and not evaluation_ids:
        return SyncReport(logged=0, pending=0)
    logged = 0
    try:
        tracker = Tracker(tracking_uri=settings.tracking_uri, timeout_seconds=settings.tracking_timeout_seconds)
        # Phase 1: one run id per evaluation, each committed as soon as MLflow has made it:
        # the experiment, the batch's run, then the batch's evaluation runs (a retry finds any
        # made before a failure under the committed batch run, by their evaluation id tag).
        with db.reading() as session:
            groups = {
                key: [row.id for row, _ in group]
                for key, group in _groups(_pending(session, db, evaluation_ids, locked=False)).items()
            }
        for (study_id, batch_id), ids in groups.items():
            lock = db.dialect == "postgresql"
            with db.transaction() as session:
                study = session.get(Study, study_id, with_for_update=lock)
                assert study is not None  # an evaluation row's study (a foreign key; nothing deletes studies)
                if study.mlflow_experiment_id is None:
                    study.mlflow_experiment_id = tracker.experiment_id(study=study.name)
                experiment_id = study.mlflow_experiment_id
            with db.transaction() as session:
                # Locked, so that two workers finishing chunks of one batch make one batch run.
                batch = session.get(Batch, batch_id, with_for_update=lock)
                assert batch is not None  # an evaluation row's batch (a foreign key; nothing deletes batches)
                if batch.mlflow_run_id is None:
                    batch.mlflow_run_id = tracker.batch_run(
                        experiment_id=experiment_id, batch_id=batch.id, study=study.name, n_sets=batch.n_sets
                    )
                parent_run_id = batch.mlflow_run_id
            with db.transaction() as session:
                new = [(row, p) for row, p in _pending(session, db, ids, locked=True) if row.mlflow_run_id is None]
                if new:
                    study = session.get(Study, study_id)
                    assert study is not None  # an evaluation row's study (a foreign key; nothing deletes studies)
                    run_ids = tracker.create_evaluation_runs(
                        experiment_id=experiment_id, parent_run_id=parent_run_id, items=_inputs(study, new)
                    )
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
                inputs = _inputs(study, group)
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
