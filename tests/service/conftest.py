"""The service tests' fixtures: the one ``api``, the thesis study's tokens on it, a clock."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from tests.samples import ADMIN, bearer, make_settings, study_document

API_DEFAULTS = {"PREFEVAL_ADMIN_TOKEN": ADMIN}


@pytest.fixture
def api(request, tmp_path, templates):
    """An embedded API on a SQLite database at head: a submit runs its jobs after the response
    (TestClient waits for them). A test module's ``API_SETTINGS`` (environment variable names)
    go on top of ``API_DEFAULTS``. ``api.settings``, ``api.environ`` and ``api.db`` are the
    app's own."""
    from service.api import create_app
    from service.store.db import Database

    overrides = {**API_DEFAULTS, **getattr(request.module, "API_SETTINGS", {})}
    url = templates.sqlite(tmp_path / "prefeval.db")
    settings, environ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url, **overrides)
    with TestClient(create_app(settings)) as client:
        client.settings, client.environ, client.db = settings, environ, Database(settings)
        yield client
        client.db.dispose()


@pytest.fixture
def tokens(api) -> dict[str, str]:
    """The thesis study created through the API, and a submit and a read token for it."""
    response = api.post("/studies", json=study_document(), headers=bearer(ADMIN))
    assert response.status_code == 201, response.text
    made = {}
    for scope in ("submit", "read"):
        answer = api.post("/studies/thesis-sample/tokens", json={"scope": scope}, headers=bearer(ADMIN))
        assert answer.status_code == 201
        made[scope] = answer.json()["token"]
    return made


class Clock:
    """The time the job code reads (``service.jobs.utcnow``), moved by the test: a lease runs
    out when the test says so, not after a sleep."""

    def __init__(self, now: datetime):
        self.now = now

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def clock(monkeypatch) -> Clock:
    from service import jobs
    from service.store.models import utcnow

    made = Clock(utcnow())
    monkeypatch.setattr(jobs, "utcnow", made)
    return made
