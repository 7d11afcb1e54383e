"""A study exported and imported through the API as one zip archive (service.api.portable,
service.portable_zip): the same results on SQLite and PostgreSQL, under another name with
``?as=``; a hostile archive (a zip bomb, a path, a link, a twice-given member, a forged
directory) refused before anything is unpacked, nothing stored; admin only."""

from __future__ import annotations

import io
import re
import stat
import struct
import warnings
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service import running
from service.api import create_app
from service.context import Context
from service.jobs import submit_batch
from service.portable_zip import MEMBERS
from service.read.reports import study_summary
from service.stewardship import exclude
from service.store.db import Database
from tests.samples import ADMIN, bearer, make_settings, row_counts, thesis_sets
from tests.service.test_portable import _field, _results, _rewrite

NAME = "thesis-sample"
EXCLUDED = "P0-P02-unadaptable"
API_SETTINGS = {"PREFEVAL_MAX_IMPORT_BYTES": 1_000_000}
"""The ``api`` fixture's: archives over 1 MB are 413, files unpacking past 20 MB refused."""


@pytest.fixture(scope="module")
def source(tmp_path_factory, templates):
    """(client, db, archive): the thesis study on SQLite, two participants evaluated, one of them
    excluded, behind an API; ``archive`` is its export, fetched once."""
    folder = tmp_path_factory.mktemp("source")
    settings, _ = make_settings(folder, PREFEVAL_DATABASE_URL=templates.sqlite(folder / "p.db", with_study=True),
                                PREFEVAL_ADMIN_TOKEN=ADMIN)
    db = Database(settings)
    sets = thesis_sets()[:2]
    assert sets[1].participant == EXCLUDED
    job_ids = submit_batch(db, study=NAME, raw_sets=sets).job_ids
    assert running.evaluate_jobs(Context(settings=settings, database=db), job_ids)["succeeded"] == 2
    exclude(db, study=NAME, participant=EXCLUDED, reason="did not follow the instructions", operator="ada")
    with TestClient(create_app(settings)) as client:
        answer = client.get(f"/studies/{NAME}/export", headers=bearer(ADMIN))
        assert answer.status_code == 200, answer.text
        assert answer.headers["content-type"] == "application/zip"
        assert f'filename="{NAME}-export.zip"' in answer.headers["content-disposition"]
        yield client, db, answer.content
    db.dispose()


def _import(client, archive: bytes, query: str = "", token: str = ADMIN):
    return client.post(f"/studies/import{query}", content=archive, headers={
        **bearer(token), "Content-Type": "application/zip"})


def test_an_archive_lists_the_export_in_order_and_says_nothing_of_when(source):
    _, _, archive = source
    with zipfile.ZipFile(io.BytesIO(archive)) as opened:
        assert opened.namelist() == list(MEMBERS)
        assert {info.date_time for info in opened.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        assert opened.testzip() is None


def test_an_archive_imported_elsewhere_has_the_same_results(source, store, tmp_path):
    _, origin, archive = source
    settings, db = store
    with TestClient(create_app(settings.replace(admin_token=ADMIN))) as client:
        answer = _import(client, archive)
        assert answer.status_code == 201, answer.text
        body = answer.json()
        assert (body["study"], body["from"], body["state"], body["in_mlflow"]) == (NAME, NAME, "ready", False)
        assert body["counts"] == {"participants": 2, "batches": 1, "sets": 2, "jobs": 2, "evaluations": 2, "audit": 1}
        assert _results(db, NAME) == _results(origin, NAME)
        assert study_summary(db, study=NAME) == study_summary(origin, study=NAME)

        taken = _import(client, archive)
        assert taken.status_code == 409 and "?as=NEW_NAME" in taken.json()["detail"], taken.text
        copy = _import(client, archive, "?as=thesis-copy")
        assert copy.status_code == 201 and copy.json()["new_batch_ids"], copy.text
        strip = [{k: v for k, v in r.items() if k != "batch"} for r in _results(origin, NAME)["all"]]
        assert [{k: v for k, v in r.items() if k != "batch"} for r in _results(db, "thesis-copy")["all"]] == strip
        bad_name = _import(client, archive, "?as=a%0Ab")
        assert bad_name.status_code == 422 and "query.as" in bad_name.text, bad_name.text


def _entries(archive: bytes) -> list[tuple[zipfile.ZipInfo, bytes]]:
    with zipfile.ZipFile(io.BytesIO(archive)) as opened:
        return [(info, opened.read(info)) for info in opened.infolist()]


def _zip(entries: list[tuple[zipfile.ZipInfo | str, bytes]]) -> bytes:
    out = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        warnings.simplefilter("ignore")  # "Duplicate name": meant, below
        for info, data in entries:
            archive.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    return out.getvalue()


def _renamed(archive: bytes, old: str, new: str) -> bytes:
    return _zip([(new if info.filename == old else info, data) for info, data in _entries(archive)])


def _bomb(archive: bytes) -> bytes:
    """evaluations.jsonl as 30 MB of blanks: about 30 KB deflated, and declared as 30 MB."""
    return _zip([(info, b" " * 30_000_000 if info.filename == "evaluations.jsonl" else data)
                 for info, data in _entries(archive)])


def _link(archive: bytes) -> bytes:
    entries = _entries(archive)
    for info, _ in entries:
        if info.filename == "audit.jsonl":
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return _zip(entries)


def _crowded_directory(archive: bytes) -> bytes:
    """The end record declaring 60,000 members (a directory zipfile would parse whole)."""
    at = archive.rindex(b"PK\x05\x06")
    return archive[:at + 8] + struct.pack("<2H", 60_000, 60_000) + archive[at + 12:]


def _tampered(archive: bytes, tmp_path: Path) -> bytes:
    """evaluations.jsonl line 1's alpha a string, the manifest's hash made to match, as a forger would."""
    folder = tmp_path / "unpacked"
    folder.mkdir()
    for info, data in _entries(archive):
        (folder / info.filename).write_bytes(data)
    _rewrite(folder, "evaluations.jsonl", 1, _field("alpha", "high"))
    return _zip([(name, (folder / name).read_bytes()) for name in MEMBERS])


@pytest.mark.parametrize(("make", "message"), [
    (_bomb, r"would unpack to 30,0\d\d,\d{3} bytes; at most 20,000,000 are taken \(20 times PREFEVAL_MAX_IMPORT_BYTES"),
    (lambda a: _renamed(a, "audit.jsonl", "../audit.jsonl"), r"member '\.\./audit\.jsonl': a path"),
    (lambda a: _renamed(a, "audit.jsonl", "/etc/audit.jsonl"), r"member '/etc/audit\.jsonl': a path"),
    (lambda a: _renamed(a, "audit.jsonl", "manifest.json"), r"member 'manifest\.json' is given twice"),
    (lambda a: _renamed(a, "audit.jsonl", "notes.txt"), r"member 'notes\.txt' is not a file of an export"),
    (_link, r"member 'audit\.jsonl' is not a regular file"),
    (_crowded_directory, r"declares 60,000 members"),
    (lambda a: b"PK\x03\x04 not really", r"not a zip archive"),
    (lambda a: a[: len(a) // 2] + a[-22:], r"damaged|not a zip"),
])
def test_a_hostile_archive_is_refused_before_it_is_unpacked(source, api, monkeypatch, make, message):
    from service import portable_zip

    def unpack(*_args):
        raise AssertionError("unpacked a refused archive")

    monkeypatch.setattr(portable_zip, "_unpack", unpack)
    before = row_counts(api.db)
    answer = _import(api, make(source[2]))
    assert answer.status_code == 422, answer.text
    assert re.search(message, answer.json()["detail"]), answer.json()["detail"]
    assert row_counts(api.db) == before


def test_a_forged_record_is_named_by_file_and_line_and_nothing_is_stored(source, api, tmp_path):
    before = row_counts(api.db)
    answer = _import(api, _tampered(source[2], tmp_path))
    assert answer.status_code == 422, answer.text
    assert answer.json()["detail"].startswith("evaluations.jsonl line 1: alpha: Input should be a valid number")
    assert answer.json()["problems"][0]["source"] == "evaluations.jsonl line 1"
    assert row_counts(api.db) == before


def test_an_archive_over_its_own_limit_is_413_while_other_bodies_keep_theirs(source, api):
    answer = _import(api, b"\0" * 1_000_001)
    assert answer.status_code == 413 and "PREFEVAL_MAX_IMPORT_BYTES" in answer.json()["detail"], answer.text
    under = _import(api, source[2])
    assert under.status_code == 201, under.text


def test_only_the_admin_exports_and_imports(source):
    client, _, archive = source
    made = client.post(f"/studies/{NAME}/tokens", json={"scope": "read"}, headers=bearer(ADMIN))
    assert made.status_code == 201, made.text
    read = made.json()["token"]
    assert client.get(f"/studies/{NAME}/export", headers=bearer(read)).status_code == 403
    refused = _import(client, archive, token=read)
    assert refused.status_code == 403 and refused.json()["detail"] == "this needs the admin token"
    assert client.get(f"/studies/{NAME}/export").status_code == 401
    assert client.get("/studies/no-such/export", headers=bearer(ADMIN)).status_code == 404
