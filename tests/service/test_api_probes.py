"""Probes of the first hardening round that held, kept as tests (docs/reliability.md, "Hostile
probes"): identical submits at once, and clients that send their request a byte at a time."""

from __future__ import annotations

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx

from service.api import create_app
from service.tokens import create_token
from tests.samples import ADMIN, THESIS_SETS, bearer, make_settings, row_counts, serving

CLIENTS = 50


def app_on(study, tmp_path, broker: str):
    settings, db, name = study
    app_settings, _ = make_settings(
        tmp_path, PREFEVAL_DATABASE_URL=settings.database_url, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_BROKER_URL=broker,
    )
    return create_app(app_settings), create_token(db, study=name, scope="submit")[0]


def test_fifty_identical_submits_at_once_make_one_job(study, tmp_path, redis_url):
    """The same set from 50 clients at the same moment: every answer 202 with the same job,
    and one set and one job stored."""
    _, db, name = study
    app, token = app_on(study, tmp_path, redis_url)
    start = threading.Barrier(CLIENTS)
    with serving(app) as base:

        def post(_):
            with httpx.Client(timeout=120) as client:
                start.wait()
                return client.post(f"{base}/studies/{name}/batches", json=THESIS_SETS[0], headers=bearer(token))

        with ThreadPoolExecutor(CLIENTS) as pool:
            answers = list(pool.map(post, range(CLIENTS)))
    assert [a.status_code for a in answers] == [202] * CLIENTS, [a.text for a in answers if a.status_code != 202][:3]
    assert len({tuple(a.json()["job_ids"]) for a in answers}) == 1
    assert sum(len(a.json()["new_job_ids"]) for a in answers) == 1
    counts = row_counts(db)
    assert (counts["demonstration_sets"], counts["jobs"]) == (1, 1), counts


def test_clients_sending_a_byte_at_a_time_hold_no_route(study, tmp_path, redis_url):
    """40 connections trickling their request line and 10 trickling a declared 1 MB body
    (slowloris): meanwhile every route answers, the thread-pool ones too (a slow body waits
    on the event loop, never in a thread)."""
    _, _, name = study
    app, token = app_on(study, tmp_path, redis_url)
    with serving(app) as base:
        host, port = base.removeprefix("http://").split(":")
        slow = []
        for i in range(CLIENTS):
            connection = socket.create_connection((host, int(port)))
            if i < 40:
                connection.sendall(b"GET /health HTTP/1.1\r\nHost: x")
            else:
                connection.sendall(
                    f"POST /studies/{name}/batches HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
                    "Content-Type: application/json\r\nContent-Length: 1000000\r\n\r\n[".encode()
                )
            slow.append(connection)
        try:
            latencies = []
            with httpx.Client(timeout=30) as client:
                for _ in range(5):
                    for connection in slow:
                        connection.sendall(b" ")  # one more byte of each, as a slow client does
                    for path in ("/health", f"/studies/{name}"):
                        started = time.perf_counter()
                        answer = client.get(f"{base}{path}", headers=bearer(ADMIN))
                        latencies.append(time.perf_counter() - started)
                        assert answer.status_code == 200, (path, answer.text)
            assert max(latencies) < 2, latencies  # a held thread pool or loop would be the 30 s timeout
        finally:
            for connection in slow:
                connection.close()
