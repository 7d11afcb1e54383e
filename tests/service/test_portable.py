"""A study exported as files and imported elsewhere (service.portable, ``prefeval export`` and
``import``): the same results, history, exclusions and audit log on SQLite and PostgreSQL; a
tampered or hostile folder refused with nothing written; a taken name refused, ``--as`` works."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import pytest
from sqlalchemy import select

from service import running
from service.context import Context
from service.errors import Conflict, ExportError
from service.jobs import submit_batch
from service.portable import FILES, MANIFEST, export_study, import_study
from service.read.queries import study_results
from service.read.reports import study_report, study_summary
from service.stewardship import archive_study, exclude, withdraw_participant
from service.store.db import Database
from service.store.models import AuditEntry, DemonstrationSetRow, EvaluationRow, Study
from tests.samples import invoke, make_settings, row_counts, thesis_sets

NAME = "thesis-sample"
RESUBMITTED, EXCLUDED, WITHDRAWN = "P0-P01-adaptable", "P0-P03-optimal", "Q0-P02-unadaptable"
MACHINE = ("job", "mlflow_run_id", "in_mlflow")
"""What a result row holds of its database and MLflow, not of the study."""


@pytest.fixture(scope="module")
def source(tmp_path_factory, templates):
    """(db, export folder): the thesis study on SQLite with a participant who sent a second set,
    one excluded, one withdrawn and a batch excluded, archived, and exported once."""
    folder = tmp_path_factory.mktemp("source")
    settings, _ = make_settings(folder, PREFEVAL_DATABASE_URL=templates.sqlite(folder / "p.db", with_study=True))
    db = Database(settings)
    sets = thesis_sets()
    again = dataclasses.replace(sets[1], participant=RESUBMITTED)
    job_ids = submit_batch(db, study=NAME, raw_sets=sets).job_ids
    job_ids += submit_batch(db, study=NAME, raw_sets=[again, thesis_sets("Q")[1]]).job_ids
    job_ids += submit_batch(db, study=NAME, raw_sets=[thesis_sets("R")[0]]).job_ids
    assert running.evaluate_jobs(Context(settings=settings, database=db), job_ids)["succeeded"] == 6
    exclude(db, study=NAME, participant=EXCLUDED, reason="did not follow the instructions", operator="ada")
    with db.reading() as session:
        last = session.scalars(select(EvaluationRow.batch_id).order_by(EvaluationRow.job_id.desc())).first()
    exclude(db, study=NAME, batch=last, reason="test submission", operator="ada")
    withdraw_participant(Context(settings=settings, database=db), study=NAME, participant=WITHDRAWN,
                         reason="consent withdrawn", operator="ada")
    archive_study(db, study=NAME, operator="ada")
    out = folder / "export"
    export_study(db, study=NAME, out=out)
    yield db, out
    db.dispose()


def _results(db: Database, name: str) -> dict[str, list[dict]]:
    return {
        which: [{k: v for k, v in row.items() if k not in MACHINE} for row in study_results(db, study=name, current=c)]
        for which, c in (("all", False), ("current", True))
    }


def _audit(db: Database, name: str) -> list[dict]:
    with db.reading() as session:
        entries = session.scalars(select(AuditEntry).where(AuditEntry.study == name).order_by(AuditEntry.id))
        return [{"action": e.action, "hash": e.participant_hash, "reason": e.reason, "removed": e.removed,
                 "at": e.created_at} for e in entries]


def _counts(report: dict) -> dict:
    return {"excluded": report["excluded"], "groups": [(g["by"], g["participants"]) for g in report["groups"]]}


def test_an_imported_study_has_the_same_results_history_and_audit_log(source, store, tmp_path):
    origin, folder = source
    _, db = store
    imported = import_study(db, folder=folder)
    assert imported["counts"] == {"participants": 4, "batches": 3, "sets": 5, "jobs": 5, "evaluations": 5, "audit": 4}
    before, after = _results(origin, NAME), _results(db, NAME)
    assert after == before
    assert [r["participant"] for r in after["all"]].count(RESUBMITTED) == 2
    assert {r["participant"]: r["excluded"] for r in after["current"]}[EXCLUDED] == "did not follow the instructions"
    assert WITHDRAWN not in {r["participant"] for r in after["all"]}
    assert study_summary(db, study=NAME) == study_summary(origin, study=NAME)
    assert _counts(study_report(db, study=NAME)) == _counts(study_report(origin, study=NAME))
    assert _audit(db, NAME) == _audit(origin, NAME)
    with db.reading() as session:
        assert session.scalar(select(Study.state).where(Study.name == NAME)) == "archived"
        assert all(s.resolved is not None for s in session.scalars(select(DemonstrationSetRow)))
        evaluations = session.scalars(select(EvaluationRow)).all()
        assert evaluations and not any(e.in_mlflow or e.mlflow_run_id for e in evaluations)  # sync logs them

    # Exported again from the imported study (on PostgreSQL too), the files say the same.
    again = tmp_path / "again"
    export_study(db, study=NAME, out=again)
    for file in FILES:
        assert _without_ids(again / file) == _without_ids(folder / file), file


def _without_ids(path: Path) -> list[dict]:
    """A file's records less their database ids, which an import gives anew."""
    ids = {"id", "job_id", "participant_id", "demonstration_set_id"}
    return [{k: v for k, v in json.loads(line).items() if k not in ids} for line in path.read_text().splitlines()]


@pytest.fixture
def target(templates, tmp_path):
    """(settings, environ, db): an empty SQLite database at head, for a command line."""
    settings, environ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=templates.sqlite(tmp_path / "t.db"))
    db = Database(settings)
    yield settings, environ, db
    db.dispose()


def _copy(folder: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    return copy


def _rewrite(folder: Path, file: str, line: int, change, *, rehash: bool = True) -> None:
    """Change record ``line`` (from 1) of ``file``; ``rehash``: and the manifest to match, as a
    forger would."""
    path = folder / file
    lines = path.read_text().splitlines()
    lines[line - 1] = change(lines[line - 1])
    path.write_text("".join(item + "\n" for item in lines))
    if rehash:
        manifest = json.loads((folder / MANIFEST).read_text())
        data = path.read_bytes()
        manifest["files"][file].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
        (folder / MANIFEST).write_text(json.dumps(manifest))


def _field(name: str, value):
    def change(line: str) -> str:
        record = json.loads(line)
        record[name] = value
        return json.dumps(record, separators=(",", ":"), ensure_ascii=False)
    return change


@pytest.mark.parametrize(("file", "line", "change", "message"), [
    ("evaluations.jsonl", 2, lambda line: line.replace('"alpha":', '"alphA":'),
     "evaluations.jsonl: its SHA-256 is not the manifest's"),
    ("evaluations.jsonl", 3, _field("alpha", "high"), "evaluations.jsonl line 3: alpha: Input should be a valid"),
    ("evaluations.jsonl", 1, _field("job_id", 10**6), "evaluations.jsonl line 1: job_id 1000000 is not in jobs.jsonl"),
    ("evaluations.jsonl", 1, _field("surprise", 1), "evaluations.jsonl line 1: surprise: Extra inputs are not"),
    ("sets.jsonl", 2, lambda line: line.replace('"Up"', '"Sideways"', 1), "sets.jsonl line 2: content_hash"),
    ("participants.jsonl", 1, _field("external_id", "a\u0007b"), "participants.jsonl line 1: external_id"),
    ("jobs.jsonl", 1, _field("state", "queued"), "jobs.jsonl line 1: a job must be succeeded or failed"),
    ("audit.jsonl", 1, _field("action", "delete"), "audit.jsonl line 1: action"),
    ("evaluations.jsonl", 2, lambda line: line[:-5], "evaluations.jsonl line 2: Invalid JSON"),
])
def test_a_tampered_export_is_refused_and_nothing_is_written(source, target, tmp_path, file, line, change, message):
    _, folder = source
    _, _, db = target
    copy = _copy(folder, tmp_path)
    _rewrite(copy, file, line, change, rehash="SHA-256" not in message)
    before = row_counts(db)
    with pytest.raises(ExportError, match=message.replace("(", r"\(")):
        import_study(db, folder=copy)
    assert row_counts(db) == before


def test_a_hostile_folder_is_refused(source, target, tmp_path):
    _, folder = source
    _, _, db = target
    copy = _copy(folder, tmp_path)
    manifest = json.loads((copy / MANIFEST).read_text())
    manifest["files"]["../../etc/passwd"] = manifest["files"].pop("audit.jsonl")
    (copy / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match="'files' must name"):
        import_study(db, folder=copy)
    shutil.rmtree(copy)
    copy = _copy(folder, tmp_path)
    (copy / "audit.jsonl").unlink()
    (copy / "audit.jsonl").symlink_to(folder / "audit.jsonl")
    with pytest.raises(ExportError, match=r"audit\.jsonl is not a regular file"):
        import_study(db, folder=copy)
    (copy / "audit.jsonl").unlink()
    shutil.copy(folder / "audit.jsonl", copy / "audit.jsonl")
    manifest = (copy / MANIFEST).read_text()
    (copy / MANIFEST).write_text(manifest.replace('"schema_revision": "', '"schema_revision": "9'))
    with pytest.raises(ExportError, match=r"schema revision '9\d+' is not one this prefeval"):
        import_study(db, folder=copy)
    assert row_counts(db)["studies"] == 0


def test_a_taken_name_is_refused_and_as_imports_under_another(source, target):
    _, folder = source
    _, environ, db = target
    first = invoke(environ, "import", str(folder))
    assert first.exit_code == 0, first.output
    assert f"study {NAME} imported" in first.output and "'prefeval sync' logs them" in first.output
    before = row_counts(db)
    with pytest.raises(Conflict, match=f"a study named '{NAME}' already exists in this database.*--as NEW_NAME"):
        import_study(db, folder=folder)
    assert row_counts(db) == before
    copy = invoke(environ, "import", str(folder), "--as", "thesis-copy")
    assert copy.exit_code == 0, copy.output
    assert "its batches have new ids" in copy.output  # the same batches are in this database already
    original, copied = _results(db, NAME), _results(db, "thesis-copy")
    batches = {r["batch"] for r in original["all"]}
    assert not batches & {r["batch"] for r in copied["all"]}
    strip = [{k: v for k, v in r.items() if k != "batch"} for r in original["all"]]
    assert [{k: v for k, v in r.items() if k != "batch"} for r in copied["all"]] == strip


def test_export_refuses_a_folder_that_holds_files(source, tmp_path):
    db, folder = source
    with pytest.raises(ExportError, match="is not an empty folder"):
        export_study(db, study=NAME, out=folder)
    assert sorted(p.name for p in folder.iterdir()) == sorted((*FILES, MANIFEST))
