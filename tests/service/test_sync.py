"""service.sync on SQLite and a local MLflow store in tmp_path: evaluations read back from
their rows, which ones are pending, one run per evaluation, and a tracking server that is down."""

from __future__ import annotations

import dataclasses
import logging
import os

import numpy as np
import pytest
from sqlalchemy import select, update

from prefeval.demonstrations import resolve_batch
from prefeval.evaluation import Evaluation, evaluate
from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.store.db import Database, upgrade
from service.store.models import EvaluationRow, Participant, Study
from service.store.records import evaluation_from_row
from service.studies import create_study, load_study_file, mdp_of, solution_of
from service.sync import SyncReport, sync_evaluations
from service.tracking import CURRENT_TAG, EVALUATION_TAG, RunInput, Tracker
from tests.samples import THESIS, make_settings, thesis_sets

PARENT_TAG = "mlflow.parentRunId"  # MLflow's nesting tag: prefeval's runs have none
HTTP_VARIABLES = (
    "MLFLOW_HTTP_REQUEST_TIMEOUT",
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES",
    "MLFLOW_DISABLE_TELEMETRY",
    "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT",
)


@pytest.fixture
def stored(tmp_path, monkeypatch):
    """(settings, db, evaluations): the thesis sample learned and committed, not yet in MLflow.

    The working directory is tmp_path, where MLflow's local store puts its artifacts
    (./mlruns); the variables a Tracker sets are put back afterwards.
    """
    for name in HTTP_VARIABLES:
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)
    monkeypatch.chdir(tmp_path)
    settings, _ = make_settings(tmp_path)
    upgrade(settings)
    db = Database(settings)
    study, _ = create_study(db, load_study_file(THESIS / "study.yaml"))
    job_ids = submit_batch(db, study=study.name, raw_sets=thesis_sets()).job_ids
    claim = claim_jobs(db, job_ids=job_ids, settings=settings)
    with db.reading() as session:
        row = session.get(Study, study.id)
        mdp, solution = mdp_of(row.environment), solution_of(row.solution)
    sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs], pad_with_stay=False)
    evaluations = evaluate(mdp=mdp, demonstrations=sets, solution=solution)
    assert len(finish_jobs(db, claim=claim, evaluations=evaluations)) == len(evaluations) == 3
    yield settings, db, evaluations
    db.dispose()


def rows(db) -> list[tuple[EvaluationRow, Participant]]:
    with db.reading() as session:
        query = select(EvaluationRow, Participant).join(Participant, Participant.id == EvaluationRow.participant_id)
        return session.execute(query.order_by(EvaluationRow.id)).all()


def assert_same_evaluation(read: Evaluation, original: Evaluation) -> None:
    for field in dataclasses.fields(Evaluation):
        got, want = getattr(read, field.name), getattr(original, field.name)
        if isinstance(want, np.ndarray):
            np.testing.assert_array_equal(np.asarray(got), want, err_msg=field.name)
        elif field.name == "training_curve":
            assert list(got.loss) == pytest.approx(list(want.loss)), field.name
        elif isinstance(want, float):
            assert got == pytest.approx(want, rel=1e-12), field.name
        else:
            assert got == want, field.name


def mlflow_children(settings) -> list:
    """The per-evaluation runs of the local store, read with MLflow's own client."""
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    client = MlflowClient(tracking_uri=settings.tracking_uri)
    experiment = client.get_experiment_by_name("thesis-sample")
    runs = client.search_runs([experiment.experiment_id], max_results=1000, run_view_type=ViewType.ALL)
    assert not any(PARENT_TAG in r.data.tags for r in runs)  # every run is in the experiment itself
    return [r for r in runs if EVALUATION_TAG in r.data.tags]


# -- evaluation_from_row -------------------------------------------------------------------------
def test_a_row_reads_back_as_the_evaluation_that_was_stored(stored):
    _, db, evaluations = stored
    by_participant = {e.participant: e for e in evaluations}
    read = [evaluation_from_row(row, participant) for row, participant in rows(db)]
    assert sorted(e.participant for e in read) == sorted(by_participant)
    for e in read:
        assert_same_evaluation(e, by_participant[e.participant])


def test_an_old_row_without_the_new_columns_reads_as_their_defaults(stored):
    """Rows written before migration 0003 hold NULL in the columns it added."""
    _, db, evaluations = stored
    with db.transaction() as session:
        old = {"verdict_reason": None, "optimality_gap": None, "tie_preferences": None, "new_ties": None}
        session.execute(update(EvaluationRow).values(**old))
    defaults = {f.name: f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
                for f in dataclasses.fields(Evaluation)}
    assert any(e.optimality_gap or e.tie_preferences or e.new_ties for e in evaluations)  # the NULLs change something
    for row, participant in rows(db):
        e = evaluation_from_row(row, participant)
        assert (e.verdict_reason, e.optimality_gap, e.tie_preferences, e.new_ties) == (
            defaults["verdict_reason"], 0.0, [], []
        )
        original = next(o for o in evaluations if o.participant == e.participant)
        assert e.alpha == pytest.approx(original.alpha) and e.verdict == original.verdict


# -- which evaluations, and once -----------------------------------------------------------------
def test_only_the_pending_evaluations_asked_for_are_logged(stored):
    settings, db, _ = stored
    first, *rest = [row.id for row, _ in rows(db)]
    assert sync_evaluations(db, settings=settings, evaluation_ids=[]) == SyncReport(logged=0, pending=0)

    report = sync_evaluations(db, settings=settings, evaluation_ids=[first])
    assert (report.logged, report.pending, report.error) == (1, 0, None)
    assert [(row.id, row.in_mlflow) for row, _ in rows(db)] == [(first, True)] + [(i, False) for i in rest]
    assert rows(db)[0][0].logged_at is not None

    # Everything pending now: the one already in MLflow is not logged again.
    report = sync_evaluations(db, settings=settings)
    assert (report.logged, report.pending, report.error) == (len(rest), 0, None)
    assert all(row.in_mlflow for row, _ in rows(db))
    assert sync_evaluations(db, settings=settings).logged == 0
    children = mlflow_children(settings)
    assert sorted(int(r.data.tags[EVALUATION_TAG]) for r in children) == [first, *rest]


def test_a_run_made_before_a_crash_is_filled_not_made_again(stored):
    """A worker made the run of an evaluation and stored its id, then died before logging it:
    the sync fills that run, and MLflow ends with one run per evaluation."""
    settings, db, _ = stored
    (row, participant), *_ = rows(db)
    tracker = Tracker(tracking_uri=settings.tracking_uri)
    experiment_id = tracker.experiment_id(study="thesis-sample")
    item = RunInput(
        evaluation=evaluation_from_row(row, participant), evaluation_id=row.id, environment_hash="h", config={},
        batch_id=row.batch_id, set_hash="s", demonstrations={}, environment={},
    )
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[item])
    with db.transaction() as session:
        session.get(Study, row.study_id).mlflow_experiment_id = experiment_id
        session.get(type(row), row.id).mlflow_run_id = run_id

    report = sync_evaluations(db, settings=settings)
    assert (report.logged, report.pending, report.error) == (3, 0, None)
    assert rows(db)[0][0].mlflow_run_id == run_id
    children = mlflow_children(settings)
    assert len(children) == 3 and len({r.data.tags[EVALUATION_TAG] for r in children}) == 3
    assert {r.data.tags["prefeval.batch_id"] for r in children} == {row.batch_id}
    filled = next(r for r in children if r.info.run_id == run_id)
    assert filled.info.status == "FINISHED" and "alpha" in filled.data.metrics


def test_tracking_down_leaves_every_evaluation_pending_and_says_why(stored, caplog):
    settings, db, _ = stored
    caplog.set_level(logging.INFO, logger="prefeval.worker")  # where the detail goes
    down = settings.replace(tracking_uri="http://lab:hunter2@127.0.0.1:9", tracking_timeout_seconds=1.0)
    assert "hunter2" in down.tracking_uri
    report = sync_evaluations(db, settings=down)
    assert (report.logged, report.pending) == (0, 3)
    assert report.error == "the tracking server is unavailable"  # which; where is in the log
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("MLflow: ")]  # at INFO
    assert logged and "127.0.0.1:9" in logged[0] and "hunter2" not in logged[0] and "\n" not in logged[0]
    assert not any(row.in_mlflow or row.mlflow_run_id for row, _ in rows(db))
    # Back up: the same evaluations go in, once.
    report = sync_evaluations(db, settings=settings)
    assert (report.logged, report.pending, report.error) == (3, 0, None)
    assert len(mlflow_children(settings)) == 3


def test_a_resubmitted_participant_turns_its_earlier_run_not_current(stored):
    """The study's description is the experiment's; a participant's new set makes its run the
    current one and its earlier run no longer current, as ``results`` reads it."""
    settings, db, _ = stored
    assert sync_evaluations(db, settings=settings).logged == 3
    first = {r.info.run_name: r for r in mlflow_children(settings)}
    raw = thesis_sets()[0]
    again = dataclasses.replace(raw, trajectories=raw.trajectories[:1] * 2)  # new content: a new set
    job_ids = submit_batch(db, study="thesis-sample", raw_sets=[again]).job_ids
    claim = claim_jobs(db, job_ids=job_ids, settings=settings)
    with db.reading() as session:
        study = session.scalar(select(Study).where(Study.name == "thesis-sample"))
        mdp, solution, description = mdp_of(study.environment), solution_of(study.solution), study.description
    sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs], pad_with_stay=False)
    finish_jobs(db, claim=claim, evaluations=evaluate(mdp=mdp, demonstrations=sets, solution=solution))
    assert sync_evaluations(db, settings=settings).logged == 1
    runs = mlflow_children(settings)
    current = {r.info.run_id for r in runs if r.data.tags[CURRENT_TAG] == "true"}
    assert len(runs) == 4 and len(current) == 3
    assert first[raw.participant].info.run_id not in current
    assert {r.info.run_name for r in runs if r.info.run_id in current} == set(first)
    # The replaced run is deleted in MLflow's sense: the table MLflow opens lists the current ones.
    assert {r.info.run_id for r in runs if r.info.lifecycle_stage == "active"} == current
    from mlflow import MlflowClient

    experiment = MlflowClient(tracking_uri=settings.tracking_uri).get_experiment_by_name("thesis-sample")
    assert description and experiment.tags["mlflow.note.content"].startswith(description + "\n\n")


def test_the_worker_logger_logs_what_was_left_pending_then_what_it_is_handed(stored):
    """A worker's MLflow thread: its first pass logs the evaluations committed before it
    started (an earlier process's leftovers), then each chunk handed over, once."""
    from service.sync import BackgroundSync, left_pending

    settings, db, _ = stored
    ids = [row.id for row, _ in rows(db)]
    logger = BackgroundSync(settings)
    assert logger.drain(120)
    assert all(row.in_mlflow for row, _ in rows(db))
    assert left_pending(db, before=logger.started) == []
    logger.submit(ids)  # handed again (a message delivered twice): nothing new
    assert logger.drain(120)
    runs = mlflow_children(settings)
    assert sorted(int(r.data.tags[EVALUATION_TAG]) for r in runs) == ids
