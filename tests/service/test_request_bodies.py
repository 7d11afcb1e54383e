"""Request bodies cost time linear in their size, off the event loop, within a CPU budget.

The attack of issue 19: an 80 KB body of ``\\"`` pairs froze every route for 35-40 s, because
the nesting check's regular expression backtracked quadratically on the event loop.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest
import yaml

from service.api import create_app
from service.errors import LimitExceeded
from service.inputs import Budget, json_depth, parse_json
from service.store.db import upgrade
from tests.samples import ADMIN, THESIS, bearer, holds_in_a_round, make_settings, serving

ENVIRONMENT = yaml.safe_load((THESIS / "environment.yaml").read_text())
ACTIONS = ["Down", "Up", "Right", "Left"]


def escapes(pairs: int) -> bytes:
    """An unterminated string of escaped quotes: each ``"`` was a new start for the old regex."""
    return b'{"participant": "' + b'\\"' * pairs


def sets(count: int) -> bytes:
    """A legal batch: ``count`` participants of 100 trajectories each."""
    one = [{"actions": ACTIONS}] * 100
    return json.dumps([{"participant": f"p{i}", "trajectories": one} for i in range(count)]).encode()


def fastest(work, body: bytes, repeats: int = 9) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        work(body)
        times.append(time.perf_counter() - started)
    return min(times)


@pytest.mark.parametrize(
    ("make", "size"),
    [(escapes, 2000), (lambda n: b"[" + b'"\\\\", ' * n + b"1]", 100_000)],  # the old regex: 0.1 s, then 1.3 s
    ids=["unterminated", "strings"],
)
def test_the_depth_check_takes_time_linear_in_the_body(make, size):
    small, large = make(size), make(4 * size)
    holds_in_a_round(  # the old regex took ~11-16x every time
        lambda: fastest(json_depth, large) / fastest(json_depth, small), lambda ratio: ratio < 8,
        what="a body 4x larger took this many times as long, not linear",
    )


def test_the_depth_check_still_counts_only_outside_strings():
    assert json_depth(escapes(1000)) == 1  # everything after the open quote is the string
    assert json_depth(b'[["\\\\"], ["\\"]]"]]') == 2
    assert json_depth(b'["\\\\\\"[[[", [[]]]') == 3


def test_a_spent_budget_refuses_naming_its_setting():
    budget = Budget(1e-9)
    with pytest.raises(LimitExceeded, match="PREFEVAL_MAX_REQUEST_SECONDS"), budget.running():
        parse_json(sets(20))
    assert budget.spent > 0
    with Budget(60).running():
        assert len(parse_json(sets(20))) == 20


def test_the_api_refuses_a_body_over_its_cpu_budget_and_writes_nothing(tmp_path):
    from fastapi.testclient import TestClient

    settings, _ = make_settings(tmp_path, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_MAX_REQUEST_SECONDS=0.001)
    upgrade(settings)
    study = {"name": "big", "environment": ENVIRONMENT, "reward_observability": "full",
             "known": {f"k{i}": list(range(1000)) for i in range(200)}}
    with TestClient(create_app(settings)) as client:
        response = client.post("/studies", json=study, headers=bearer(ADMIN))
        assert response.status_code == 422, response.text
        assert "PREFEVAL_MAX_REQUEST_SECONDS" in response.json()["detail"]
        assert client.get("/studies", headers=bearer(ADMIN)).json() == []


def test_the_token_route_answers_body_errors_like_every_other_route(tmp_path):
    from fastapi.testclient import TestClient

    settings, _ = make_settings(tmp_path, PREFEVAL_ADMIN_TOKEN=ADMIN)
    upgrade(settings)
    deep = b"[" * 5000 + b"]" * 5000
    headers = {**bearer(ADMIN), "Content-Type": "application/json"}
    with TestClient(create_app(settings)) as client:
        made = client.post("/studies", json={"name": "a", "environment": ENVIRONMENT, "reward_observability": "full"},
                           headers=bearer(ADMIN))
        assert made.status_code == 201, made.text
        routes = ("/studies", "/studies/a/tokens")
        answers = {route: client.post(route, content=deep, headers=headers) for route in routes}
        for route, answer in answers.items():
            assert answer.status_code == 422, (route, answer.text)
            assert "nested 5000 levels deep; the limit is 32" in answer.json()["detail"], route
        assert answers["/studies"].json() == answers["/studies/a/tokens"].json()
        wrong = client.post("/studies/a/tokens", json={"scope": "owner", "extra": 1}, headers=bearer(ADMIN))
        assert wrong.status_code == 422
        reasons = [p["reason"] for p in wrong.json()["problems"]]
        assert any(r.startswith("scope:") for r in reasons) and any(r.startswith("extra:") for r in reasons), reasons
        assert client.post("/studies/a/tokens", json={"scope": "read"}, headers=bearer(ADMIN)).status_code == 201


def test_health_answers_while_hostile_and_large_bodies_are_checked(tmp_path, redis_url):
    """/health polled while the issue's bodies are posted: its p99 stays far under the seconds
    each one held the loop (80 KB: 35-40 s; 2 MB would have been hours; 1000 sets: 5-7 s)."""
    settings, _ = make_settings(tmp_path, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_BROKER_URL=redis_url)
    upgrade(settings)
    with serving(create_app(settings)) as base:
        study = {"name": "a", "environment": ENVIRONMENT, "reward_observability": "full"}
        assert httpx.post(f"{base}/studies", json=study, headers=bearer(ADMIN), timeout=60).status_code == 201
        token = httpx.post(f"{base}/studies/a/tokens", json={"scope": "submit"}, headers=bearer(ADMIN)).json()["token"]
        headers = {**bearer(token), "Content-Type": "application/json"}
        report = {}
        for name, body, status in (
            ("80 KB of \\\"", escapes(40_000), 422),
            ("2 MB of \\\"", escapes(1_000_000), 422),
            ("300 sets x 100 trajectories", sets(300), 202),
        ):
            latencies, stop = [], threading.Event()

            def poll(latencies=latencies, stop=stop):
                with httpx.Client(timeout=60) as client:
                    while not stop.is_set():
                        started = time.perf_counter()
                        assert client.get(f"{base}/health").status_code == 200
                        latencies.append(time.perf_counter() - started)
                        time.sleep(0.01)

            poller = threading.Thread(target=poll)
            poller.start()
            time.sleep(0.2)
            answer = httpx.post(f"{base}/studies/a/batches", content=body, headers=headers, timeout=120)
            time.sleep(0.2)
            stop.set()
            poller.join(60)
            assert answer.status_code == status, (name, answer.text[:300])
            latencies.sort()
            report[name] = (latencies[len(latencies) // 2], latencies[int(0.99 * (len(latencies) - 1))])
        print({name: f"p50 {p50 * 1000:.0f} ms, p99 {p99 * 1000:.0f} ms" for name, (p50, p99) in report.items()})
        # The target is p99 < 100 ms; this 2-core machine is shared, hence the margin.
        assert all(p99 < 1.5 for _, p99 in report.values()), report
