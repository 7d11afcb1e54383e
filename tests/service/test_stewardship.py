"""Withdrawal, exclusion, archiving and deletion (service.stewardship), on SQLite and PostgreSQL
with a local MLflow store: what goes, what stays (the audit row, without personal data), what the
analysis counts, and a withdrawal killed between its SQL commit and MLflow, finished on retry."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner
from sqlalchemy import func, select

from cli.main import cli
from service import running
from service.context import Context
from service.errors import Conflict, NotFound
from service.jobs import submit_batch
from service.read.queries import study_results
from service.read.reports import study_report, study_summary
from service.stewardship import (
    archive_study,
    delete_study,
    exclude,
    participant_hash,
    study_contents,
    withdraw_participant,
)
from service.store.db import Database, upgrade
from service.store.models import AuditEntry, Batch, DemonstrationSetRow, EvaluationRow, Job, Participant, Study
from service.studies import create_study, load_study_file
from service.sync import sync_evaluations
from service.tracking import Tracker
from tests.harness import command_environment
from tests.samples import ADMIN, THESIS, bearer, invoke, make_settings, row_counts, thesis_sets

WITHDRAWN = "P0-P01-adaptable"


def _evaluated(settings, db: Database, name: str = "thesis-sample") -> None:
    """The thesis participants, and a second set of WITHDRAWN (P02's trajectories under its id),
    each evaluated and logged to MLflow."""
    sets = thesis_sets()
    assert sets[0].participant == WITHDRAWN
    second = dataclasses.replace(sets[1], participant=WITHDRAWN)
    job_ids = submit_batch(db, study=name, raw_sets=sets).job_ids
    job_ids += submit_batch(db, study=name, raw_sets=[second]).job_ids
    assert running.evaluate_jobs(Context(settings=settings, database=db), job_ids)["succeeded"] == 4
    assert sync_evaluations(db, settings=settings).pending == 0


def _runs(settings, participant: str | None = None) -> list:
    """Every run MLflow holds of the participant (or of all), deleted ones included."""
    from mlflow.entities import ViewType

    client = Tracker(tracking_uri=settings.tracking_uri)._client
    experiments = [e.experiment_id for e in client.search_experiments(view_type=ViewType.ALL)]
    where = f"attributes.run_name = '{participant}'" if participant else ""
    return client.search_runs(experiments, filter_string=where, run_view_type=ViewType.ALL)


def _of_participant(db: Database, participant: str) -> dict[str, int]:
    with db.reading() as session:
        ids = list(session.scalars(select(Participant.id).where(Participant.external_id == participant)))
        return {
            model.__tablename__: session.scalar(
                select(func.count()).select_from(model).where(model.participant_id.in_(ids))
            ) for model in (DemonstrationSetRow, EvaluationRow)
        } | {"participants": len(ids)}


def test_a_withdrawn_participant_leaves_nothing_but_an_audit_row(study, tmp_path, monkeypatch):
    settings, db, name = study
    monkeypatch.chdir(tmp_path)
    _evaluated(settings, db)
    assert len(_runs(settings, WITHDRAWN)) == 2 and _of_participant(db, WITHDRAWN)["evaluations"] == 2
    before = study_summary(db, study=name)
    groups_before = {g["by"]: g for g in study_report(db, study=name)["groups"]}

    outcome = withdraw_participant(
        Context(settings=settings, database=db), study=name, participant=WITHDRAWN,
        reason="consent withdrawn", operator="ada (command line)",
    )
    assert outcome.warning is None and not outcome.again
    assert outcome.entry["removed"] == {"sets": 2, "jobs": 2, "evaluations": 2, "mlflow_runs": 2, "batches": 1}
    assert _of_participant(db, WITHDRAWN) == {"demonstration_sets": 0, "evaluations": 0, "participants": 0}
    with db.reading() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 2  # the others' jobs stay
        entry = session.scalars(select(AuditEntry)).one()
        columns = {c.key: getattr(entry, c.key) for c in AuditEntry.__mapper__.column_attrs}
    assert _runs(settings, WITHDRAWN) == []
    assert len(_runs(settings)) == 2  # the other participants' runs stay
    assert entry.action == "withdraw" and entry.operator == "ada (command line)" and entry.reason == "consent withdrawn"
    assert entry.participant_hash == participant_hash(name, WITHDRAWN) and entry.mlflow_state == "done"
    assert WITHDRAWN not in json.dumps(columns, default=str)  # no raw id, nor anything else of theirs

    after = study_summary(db, study=name)
    groups_after = {g["by"]: g for g in study_report(db, study=name)["groups"]}
    assert after["participants"] == before["participants"] - 1
    assert after["evaluations"] == before["evaluations"] - 2
    assert groups_after["study"]["participants"] == groups_before["study"]["participants"] - 1

    again = withdraw_participant(
        Context(settings=settings, database=db), study=name, participant=WITHDRAWN, reason="again", operator="x"
    )
    assert again.again and again.entry["id"] == entry.id
    with pytest.raises(NotFound, match="no participant 'P9'"):
        withdraw_participant(Context(settings=settings, database=db), study=name, participant="P9", reason="r",
                             operator="x")


@pytest.fixture
def evaluated(tmp_path, monkeypatch):
    """(settings, environ, db): the thesis study on SQLite, evaluated by ``_evaluated``, for a
    command line; the working directory is tmp_path."""
    monkeypatch.chdir(tmp_path)
    settings, environ = make_settings(tmp_path)
    upgrade(settings)
    db = Database(settings)
    create_study(db, load_study_file(THESIS / "study.yaml"))
    _evaluated(settings, db)
    yield settings, environ, db
    db.dispose()


KILLED_WITHDRAWAL = """
import os, signal, sys
import service.stewardship as stewardship

def killed(*args, **kwargs):  # after the SQL commit, before any MLflow deletion
    print("SQL committed; killed before MLflow", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)

stewardship.finish_pending = killed
from cli.main import cli
cli(sys.argv[1:])
"""


def test_a_withdrawal_killed_after_its_commit_is_finished_by_the_retry(evaluated, tmp_path):
    settings, environ, db = evaluated
    assert len(_runs(settings, WITHDRAWN)) == 2

    args = ["participant", "withdraw", "thesis-sample", WITHDRAWN, "--reason", "consent withdrawn"]
    done = subprocess.run(
        [sys.executable, "-c", KILLED_WITHDRAWAL, *args], env=command_environment(environ), cwd=tmp_path,
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == -signal.SIGKILL, done.stdout + done.stderr
    assert "killed before MLflow" in done.stdout
    # The SQL side is whole, the MLflow side is pending and named in the audit row.
    assert _of_participant(db, WITHDRAWN) == {"demonstration_sets": 0, "evaluations": 0, "participants": 0}
    with db.reading() as session:
        entry = session.scalars(select(AuditEntry)).one()
        assert entry.mlflow_state == "pending" and len(entry.mlflow_pending["run_ids"]) == 2
    assert len(_runs(settings, WITHDRAWN)) == 2

    result = invoke(environ, *args)
    assert result.exit_code == 0, result.output
    assert "already withdrawn" in result.output and "deleted in MLflow too" in result.output
    assert _runs(settings, WITHDRAWN) == []
    with db.reading() as session:
        entry = session.scalars(select(AuditEntry)).one()
        assert entry.mlflow_state == "done" and entry.mlflow_pending is None and entry.finished_at is not None


def test_sync_finishes_a_withdrawal_that_mlflow_refused(evaluated):
    settings, environ, db = evaluated
    down = settings.model_copy(update={"tracking_uri": "http://127.0.0.1:9", "tracking_timeout_seconds": 1.0})
    outcome = withdraw_participant(Context(settings=down, database=db), study="thesis-sample", participant=WITHDRAWN,
                                   reason="consent withdrawn", operator="x")
    assert outcome.entry["mlflow_state"] == "pending" and "prefeval sync" in outcome.warning
    assert len(_runs(settings, WITHDRAWN)) == 2
    result = invoke(environ, "sync")
    assert result.exit_code == 0, result.output
    assert "1 withdrawal(s) or deletion(s) finished in MLflow" in result.output
    assert _runs(settings, WITHDRAWN) == []


def test_excluded_participants_and_batches_leave_the_analysis_not_the_results(study, tmp_path, monkeypatch):
    settings, db, name = study
    monkeypatch.chdir(tmp_path)
    _evaluated(settings, db)
    assert study_summary(db, study=name)["participants"] == 3
    excluded = "P0-P03-optimal"

    exclude(db, study=name, participant=excluded, reason="did not follow the instructions", operator="x")
    summary, report = study_summary(db, study=name), study_report(db, study=name)
    assert summary["participants"] == 2 and summary["excluded"] == 1 and report["excluded"] == 1
    assert {g["by"]: g["participants"] for g in report["groups"]}["study"] == 2
    assert excluded not in [row["participant"] for row in report["participants"]]
    rows = {row["participant"]: row["excluded"] for row in study_results(db, study=name, current=True)}
    assert rows == {WITHDRAWN: None, "P0-P02-unadaptable": None, excluded: "did not follow the instructions"}

    assert exclude(db, study=name, participant=excluded, operator="x", excluded=False).entry["action"] == "include"
    assert study_summary(db, study=name)["participants"] == 3
    assert exclude(db, study=name, participant=excluded, operator="x", excluded=False).again

    with db.reading() as session:
        first = session.scalars(select(Batch.id).order_by(Batch.created_at)).first()
    exclude(db, study=name, batch=first[:8], reason="test submission", operator="x")
    summary = study_summary(db, study=name)
    assert summary["participants"] == 1 and summary["excluded"] == 2  # WITHDRAWN's latest set is in the other batch
    rows = {row["participant"]: row["excluded"] for row in study_results(db, study=name, current=True)}
    assert rows[excluded] == "test submission" and rows[WITHDRAWN] is None
    with pytest.raises(NotFound, match="no batch"):
        exclude(db, study=name, batch="zzz", reason="r", operator="x")


def test_an_archived_study_takes_no_submit_and_a_deleted_one_is_gone(study, tmp_path, monkeypatch):
    settings, db, name = study
    monkeypatch.chdir(tmp_path)
    _evaluated(settings, db)
    archive_study(db, study=name, operator="x")
    with pytest.raises(Conflict, match="is archived"):
        submit_batch(db, study=name, raw_sets=thesis_sets("Q"))
    assert study_summary(db, study=name)["participants"] == 3  # still readable
    archive_study(db, study=name, operator="x", archived=False)

    counts = study_contents(db, study=name)
    assert counts == {"participants": 3, "batches": 2, "sets": 4, "jobs": 4, "evaluations": 4, "mlflow_runs": 4,
                      "tokens": 0}
    outcome = delete_study(Context(settings=settings, database=db), study=name, operator="x")
    assert outcome.entry["removed"] == counts and outcome.entry["mlflow_state"] == "done"
    left = row_counts(db)
    assert left["studies"] == left["participants"] == left["evaluations"] == left["jobs"] == left["batches"] == 0
    assert left["audit_log"] == 3 and left["environments"] == 1  # the environment may serve another study
    assert _runs(settings) == []
    with db.reading() as session:
        assert session.scalar(select(Study).where(Study.name == name)) is None


def test_the_api_withdraws_excludes_archives_and_deletes_with_the_admin_token(api, tokens):
    sets = [s.to_json() for s in thesis_sets()]
    assert api.post("/studies/thesis-sample/batches", json=sets, headers=bearer(tokens["submit"])).status_code == 202
    body = {"participant": WITHDRAWN, "reason": "consent withdrawn"}
    refused = api.post("/studies/thesis-sample/withdrawals", json=body, headers=bearer(tokens["read"]))
    assert refused.status_code == 403
    assert api.post("/studies/thesis-sample/withdrawals", json={"participant": WITHDRAWN},
                    headers=bearer(ADMIN)).status_code == 422
    answer = api.post("/studies/thesis-sample/withdrawals", json=body, headers=bearer(ADMIN))
    assert answer.status_code == 200, answer.text
    assert answer.json()["operator"] == "admin token" and answer.json()["removed"]["evaluations"] == 1
    excluded = api.post("/studies/thesis-sample/exclusions", json={"participant": "P0-P03-optimal", "reason": "r"},
                        headers=bearer(ADMIN))
    assert excluded.status_code == 200 and excluded.json()["action"] == "exclude"
    summary = api.get("/studies/thesis-sample/summary", headers=bearer(tokens["read"])).json()
    assert summary["participants"] == 1 and summary["excluded"] == 1
    results = api.get("/studies/thesis-sample/results", headers=bearer(tokens["read"])).json()
    assert {r["participant"]: r["excluded"] for r in results["results"]}["P0-P03-optimal"] == "r"

    assert api.post("/studies/thesis-sample/archive", headers=bearer(ADMIN)).status_code == 200
    late = api.post("/studies/thesis-sample/batches", json=sets, headers=bearer(tokens["submit"]))
    assert late.status_code == 409 and "archived" in late.text
    gone = api.delete("/studies/thesis-sample", headers=bearer(ADMIN))
    assert gone.status_code == 200 and gone.json()["removed"]["participants"] == 2
    assert api.get("/studies/thesis-sample", headers=bearer(ADMIN)).status_code == 404


def test_the_command_line_asks_before_deleting_a_study(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    settings, environ = make_settings(tmp_path)
    upgrade(settings)
    db = Database(settings)
    create_study(db, load_study_file(THESIS / "study.yaml"))
    refused = CliRunner().invoke(cli, ["study", "delete", "thesis-sample"], env=environ, input="thesis\n")
    assert refused.exit_code == 1 and "nothing deleted" in str(refused.exception)  # main() prints it
    assert "0 participant(s), 0 set(s), 0 evaluation(s)" in refused.output
    typed = CliRunner().invoke(cli, ["study", "delete", "thesis-sample"], env=environ, input="thesis-sample\n")
    assert typed.exit_code == 0 and "study thesis-sample deleted" in typed.output
    db.dispose()
