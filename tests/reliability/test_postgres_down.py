"""Fault 4: PostgreSQL refusing connections, or dropping them, during a submit.

Everything, workers included, reaches PostgreSQL through a TCP proxy in the test; the test
reads the database directly. A submit that cannot reach the database, or whose connection
drops in the middle of its transaction, fails with one line naming the database and writes
nothing; one whose COMMIT went through but whose answer was lost has written the whole batch,
and sending it again finds it (the sweep publishes its jobs). The HTTP API answers 503.
"""

from __future__ import annotations

import json
import os
import signal

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.store.models import Job
from tests.pipeline import write_sets
from tests.reliability.helpers import assert_once_each, assert_one_run_each, study_file, through
from tests.samples import row_counts, thesis_sets

pytestmark = pytest.mark.slow

ADMIN = "admin-token-of-the-fault-test"


def test_a_submit_while_postgres_refuses_fails_cleanly_and_writes_nothing(
    postgres_proxy, pipeline, migrated_postgres_url, mlflow_server, tmp_path
):
    # The pipeline's own database (at head), reached through the proxy.
    proxied = through(postgres_proxy, migrated_postgres_url)
    p = pipeline(PREFEVAL_DATABASE_URL=proxied, PREFEVAL_ADMIN_TOKEN=ADMIN)
    study = "postgres-down"
    worker = p.start_worker()  # its database connections go through the proxy too; it starts meanwhile
    p.invoke("study", "create", str(study_file(tmp_path, study)))
    submit_token = p.invoke("token", "create", study, "--scope", "submit").stdout.strip()
    p.wait_ready()
    first, second = thesis_sets("first"), thesis_sets("second")
    first_file = write_sets(tmp_path / "first.jsonl", first)
    second_file = write_sets(tmp_path / "second.jsonl", second)
    before = row_counts(p.db)

    from cli.main import EXIT_CODES
    from service.api import create_app
    from service.errors import StoreUnavailable

    api = TestClient(create_app(p.settings), raise_server_exceptions=False)

    def post(sets, token: str):
        return api.post(
            f"/studies/{study}/batches", content=json.dumps([s.to_json() for s in sets]),
            headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        )

    def assert_refused(result, *, reason: str) -> None:
        """A ``--debug`` run: the traceback names no server; its last line, the reason, does."""
        assert result.returncode == EXIT_CODES[StoreUnavailable.code] == 3, result.stdout + result.stderr
        *_, error = result.stderr.strip().splitlines()
        assert "Traceback" in result.stderr and "StoreUnavailable: the database is unavailable" in result.stderr
        assert error.startswith(f"reason: cannot reach the database {proxied}: "), error
        assert reason in error, error

    # 1. Refused: nothing listens.
    postgres_proxy.stop()
    plain = p.cli("submit", study, str(first_file), check=False).stderr.strip()
    assert plain == "error: the database is unavailable (run with --debug for the reason)", plain
    assert_refused(p.cli("--debug", "submit", study, str(first_file), check=False), reason="Connection refused")
    for token in (ADMIN, submit_token):  # the admin token reaches the submit; a study token its check
        response = post(first, token)
        assert response.status_code == 503, response.text
        assert response.json()["detail"] == "the database is unavailable"  # not where: that is in the log
    assert row_counts(p.db) == before

    # 2. Dropped in the middle of the submit's transaction (batch, participant and set inserted).
    postgres_proxy.start(cut_before=b"INSERT INTO jobs")
    closed = "server closed the connection"
    assert_refused(p.cli("--debug", "submit", study, str(first_file), check=False), reason=closed)
    assert postgres_proxy.tripped.is_set()
    assert row_counts(p.db) == before
    postgres_proxy.start(cut_before=b"INSERT INTO jobs")
    response = post(first, ADMIN)
    assert response.status_code == 503, response.text
    assert postgres_proxy.tripped.is_set()
    assert row_counts(p.db) == before

    # 3. The COMMIT reached PostgreSQL, its answer never came back: the batch is stored whole.
    # (The worker is paused meanwhile, so that its sweep cannot publish the stored jobs in the
    # moment before the connections are cut, and so this shows what the submit itself did.)
    os.killpg(worker.pid, signal.SIGSTOP)
    postgres_proxy.start(lose_reply=(b"INSERT INTO jobs", b"COMMIT"))
    closed = "server closed the connection"
    assert_refused(p.cli("--debug", "submit", study, str(second_file), check=False), reason=closed)
    assert postgres_proxy.tripped.is_set()
    after = row_counts(p.db)
    grown = {table: after[table] - before[table] for table in after if after[table] != before[table]}
    assert grown == {"batches": 1, "participants": 3, "demonstration_sets": 3, "jobs": 3}, grown
    with p.db.reading() as session:
        stored = session.scalars(select(Job)).all()
    assert [(j.state, j.published_at) for j in stored] == [("queued", None)] * 3  # never published

    # Back: the same submits succeed; the worker, cut off meanwhile, finishes everything once.
    postgres_proxy.start()
    os.killpg(worker.pid, signal.SIGCONT)
    out = p.invoke("submit", study, str(first_file), "--wait").stdout
    assert "3 job(s), 3 new" in out
    out = p.invoke("submit", study, str(second_file), "--wait").stdout
    assert "3 job(s), 0 new, 3 already submitted" in out
    again = post(first, submit_token)
    assert again.status_code == 202 and again.json()["new_job_ids"] == [], again.text
    jobs = p.wait_all_finished(6, timeout=60)
    assert_once_each(p, jobs, 6)
    assert [j.attempts for j in jobs] == [1] * 6
    assert worker.poll() is None
    p.wait_in_mlflow(6)
    assert_one_run_each(mlflow_server, study, p.stored_results(study))


def test_a_message_delivered_while_postgres_is_down_is_not_dropped(
    postgres_proxy, pipeline, migrated_postgres_url, tmp_path
):
    proxied = through(postgres_proxy, migrated_postgres_url)
    p = pipeline(PREFEVAL_DATABASE_URL=proxied, PREFEVAL_REQUEUE_AFTER_SECONDS=600)
    study = "postgres-down-at-delivery"
    worker = p.start_worker()  # it starts up while the study is made
    p.invoke("study", "create", str(study_file(tmp_path, study)))
    p.wait_ready()
    os.killpg(worker.pid, signal.SIGSTOP)  # the message waits in Redis
    p.invoke("submit", study, str(write_sets(tmp_path / "batch.jsonl", thesis_sets())))
    postgres_proxy.stop()
    os.killpg(worker.pid, signal.SIGCONT)  # the worker takes the message while PostgreSQL is down
    # The task cannot claim: it sends its message again with a back-off instead of dropping it.
    p.wait_for(lambda: "database unavailable" in p.log_of(worker), 30, "the delivery to fail")
    postgres_proxy.start()
    jobs = p.wait_all_finished(3, timeout=30)
    assert_once_each(p, jobs, 3)
    assert [j.attempts for j in jobs] == [1] * 3  # the failed delivery claimed nothing
