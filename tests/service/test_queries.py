"""Reads: results paged and filtered in SQL, LIKE wildcards literal, connection loss by type."""

from __future__ import annotations

import dataclasses
import json
import socket
from collections import Counter

import pytest
from sqlalchemy import event, text
from sqlalchemy.exc import OperationalError, ProgrammingError

from service.errors import StoreUnavailable
from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.read.analysis import label
from service.read.queries import results_page, study_results
from service.read.reports import study_report
from service.store.db import Database, connection_lost
from service.studies import create_study, load_study_file
from tests.samples import STUDY_FILE, evaluations_for, make_settings, thesis_sets

METADATA = [
    {"condition": "A", "age": 31, "pilot": True},
    {"condition": "B", "age": 40, "pilot": False},
    {"condition": "A", "age": 40, "pilot": False, "note": "50%_off"},
]


@pytest.fixture
def evaluated(store):
    """A study with three evaluated participants, each with the metadata above."""
    settings, db = store
    study, _ = create_study(db, load_study_file(STUDY_FILE))
    sets = [dataclasses.replace(s, metadata=m) for s, m in zip(thesis_sets(), METADATA)]
    submitted = submit_batch(db, study=study.name, raw_sets=sets)
    claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
    finish_jobs(db, claim=claim, evaluations=evaluations_for(db, study.name, claim))
    return db, study.name, submitted


def statements(db: Database) -> list[str]:
    """The SQL the engine runs from now on."""
    seen: list[str] = []
    event.listen(db.engine, "before_cursor_execute", lambda _c, _cur, statement, *_: seen.append(statement))
    return seen


def test_a_page_is_counted_and_cut_in_sql(evaluated):
    db, name, submitted = evaluated
    everything = study_results(db, study=name)
    assert [r["job"] for r in everything] == submitted.job_ids
    seen = statements(db)
    total, page = results_page(db, study=name, limit=1, offset=1)
    assert total == 3 and [r["job"] for r in page] == submitted.job_ids[1:2]
    selects = [s for s in seen if "evaluations" in s.lower()]
    assert any("count(" in s.lower() for s in selects), selects
    assert any("limit" in s.lower() and "offset" in s.lower() for s in selects), selects
    total, page = results_page(db, study=name, limit=10, offset=5)
    assert (total, page) == (3, [])


@pytest.mark.parametrize(
    ("filters", "participants"),
    [
        ({"condition": "A"}, [0, 2]),
        ({"condition": "B"}, [1]),
        ({"age": "40"}, [1, 2]),  # a number matches its JSON text
        ({"age": "40", "condition": "A"}, [2]),
        ({"pilot": "true"}, [0]),
        ({"pilot": "false"}, [1, 2]),
        ({"note": "50%_off"}, [2]),
        ({"note": "50%"}, []),  # equality, not a pattern
        ({"condition": "C"}, []),
    ],
)
def test_metadata_is_filtered_in_sql_alike_on_both_databases(evaluated, filters, participants):
    db, name, _ = evaluated
    ids = [r["participant"] for r in study_results(db, study=name)]
    total, rows = results_page(db, study=name, metadata=filters)
    assert [r["participant"] for r in rows] == [ids[i] for i in participants]
    assert total == len(participants)


def test_batch_filter_takes_like_wildcards_literally(evaluated):
    db, name, submitted = evaluated
    assert results_page(db, study=name, batch="%")[0] == 0  # once matched every batch
    assert results_page(db, study=name, batch="_")[0] == 0
    assert results_page(db, study=name, batch=submitted.batch_id[:8])[0] == 3  # a prefix still works


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens once the socket is closed


def test_a_refused_connection_is_store_unavailable(tmp_path):
    url = f"postgresql://lab:pa/ss@127.0.0.1:{closed_port()}/prefeval"
    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url)
    db = Database(settings)
    with pytest.raises(StoreUnavailable) as error, db.reading() as session:
        session.execute(text("SELECT 1"))
    assert str(error.value) == "the database is unavailable"
    assert "cannot reach the database" in error.value.detail and "pa/ss" not in error.value.detail
    db.dispose()


def test_an_unopenable_sqlite_file_is_store_unavailable(tmp_path):
    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=f"sqlite:///{tmp_path}/no/such/folder/x.db")
    with pytest.raises(StoreUnavailable) as error, Database(settings).reading() as session:
        session.execute(text("SELECT 1"))
    assert "cannot reach the database" in error.value.detail


def test_an_sql_error_is_not_connection_loss(store):
    """Even one whose text says "connect": the driver's exception type decides, not the words."""
    _settings, db = store
    with pytest.raises((OperationalError, ProgrammingError)) as error, db.reading() as session:
        session.execute(text('SELECT * FROM "no_connect_table"'))
    assert not isinstance(error.value, StoreUnavailable)
    assert not connection_lost(error.value)


# Keys a JSON path of SQLite named wrongly or not at all (non-ASCII is stored escaped, a quote
# ends a path's key), and the values a filter and a group name are made of.
AWKWARD = [
    {"条件": "甲", "two words": 1, 'quo"te': True, "back\\slash": 0.30000000000000004},
    {"条件": "乙", "two words": "1", 'quo"te': False, "back\\slash": 2.5},
    {"条件": "甲", "two words": 2, "back\\slash": "x\\y"},
]


@pytest.fixture
def awkward(study):
    """The ``study`` fixture's thesis study with three participants of the metadata above,
    stored through the job store (the API would refuse the quote and the backslash as MLflow
    names, but the read model takes any key)."""
    settings, db, name = study
    sets = [dataclasses.replace(s, metadata=m) for s, m in zip(thesis_sets(), AWKWARD)]
    submitted = submit_batch(db, study=name, raw_sets=sets)
    claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
    finish_jobs(db, claim=claim, evaluations=evaluations_for(db, name, claim))
    return db, name


def as_text(value) -> str:
    """A metadata value as the query string writes it (PostgreSQL's ->>)."""
    return value if isinstance(value, str) else json.dumps(value)


@pytest.mark.parametrize("key", ["条件", "two words", 'quo"te', "back\\slash"])
def test_any_metadata_key_filters_and_groups_alike_on_both_databases(awkward, key):
    db, name = awkward
    ids = [r["participant"] for r in study_results(db, study=name)]
    for value in {as_text(m[key]) for m in AWKWARD if key in m}:
        expected = [ids[i] for i, m in enumerate(AWKWARD) if key in m and as_text(m[key]) == value]
        total, rows = results_page(db, study=name, metadata={key: value})
        assert (total, [r["participant"] for r in rows]) == (len(expected), expected), value
    groups = {g["value"]: g["participants"] for g in study_report(db, study=name, by=[key])["groups"] if g["by"] == key}
    expected_groups = Counter(label(m.get(key)) for m in AWKWARD)
    assert groups == dict(expected_groups) and len(groups) > 1  # not everyone in "(none)"
