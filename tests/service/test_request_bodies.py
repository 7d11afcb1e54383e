"""Request bodies cost time linear in their size, off the event loop, within a CPU budget.

The attack of issue 19: an 80 KB body of ``\\"`` pairs froze every route for 35-40 s, because
the nesting check's regular expression backtracked quadratically on the event loop.
"""

from __future__ import annotations

import time

import httpx
import pytest
import yaml

from prefeval.configuration import json_depth
from service.api import create_app
from service.errors import LimitExceeded
from service.inputs import Budget, parse_json
from service.store.db import upgrade
from tests.harness import ApiServer, command_environment, latencies_while, quantile
from tests.samples import (
    ADMIN,
    THESIS,
    bearer,
    holds_in_a_round,
    make_settings,
    thesis_batch,
    unterminated_escapes,
)

ENVIRONMENT = yaml.safe_load((THESIS / "environment.yaml").read_text())


def fastest(work, body: bytes, repeats: int = 9) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        work(body)
        times.append(time.perf_counter() - started)
    return min(times)


@pytest.mark.parametrize(
    ("make", "size"),
    # The old regex: 0.1 s, then 1.3 s.
    [(unterminated_escapes, 2000), (lambda n: b"[" + b'"\\\\", ' * n + b"1]", 100_000)],
    ids=["unterminated", "strings"],
)
def test_the_depth_check_takes_time_linear_in_the_body(make, size):
    small, large = make(size), make(4 * size)
    holds_in_a_round(  # the old regex took ~11-16x every time
        lambda: fastest(json_depth, large) / fastest(json_depth, small), lambda ratio: ratio < 8,
        what="a body 4x larger took this many times as long, not linear",
    )


def test_the_depth_check_still_counts_only_outside_strings():
    assert json_depth(unterminated_escapes(1000)) == 1  # everything after the open quote is the string
    assert json_depth(b'[["\\\\"], ["\\"]]"]]') == 2
    assert json_depth(b'["\\\\\\"[[[", [[]]]') == 3


def test_a_spent_budget_refuses_naming_its_setting():
    budget = Budget(1e-9)
    with pytest.raises(LimitExceeded, match="PREFEVAL_MAX_REQUEST_SECONDS"), budget.running():
        parse_json(thesis_batch(20))
    assert budget.spent > 0
    with Budget(60).running():
        assert len(parse_json(thesis_batch(20))) == 20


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
    """``prefeval serve`` in a process of its own, /health polled from another while the issue's
    bodies are posted. Before: 80 KB froze every route 35-40 s, 9.8 MB for hours; the legal
    bodies gave p99 320-600 ms (single parser calls, full collections, /health's own probes)."""
    settings, environ = make_settings(tmp_path, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_BROKER_URL=redis_url)
    upgrade(settings)
    server = ApiServer(env=command_environment(environ), cwd=tmp_path, log=tmp_path / "api.log").start()
    try:
        base = server.url
        study = {"name": "a", "environment": ENVIRONMENT, "reward_observability": "full"}
        assert httpx.post(f"{base}/studies", json=study, headers=bearer(ADMIN), timeout=60).status_code == 201
        token = httpx.post(f"{base}/studies/a/tokens", json={"scope": "submit"}, headers=bearer(ADMIN)).json()["token"]
        headers = {**bearer(token), "Content-Type": "application/json"}
        cases = (
            ("80 KB of \\\"", unterminated_escapes(40_000), 422),
            ("2 MB of \\\"", unterminated_escapes(1_000_000), 422),
            ("2 MB list of integers", b"[" + b"1," * 1_000_000 + b"1]", 422),
            ("300 sets x 100 trajectories", thesis_batch(300), 202),
        )

        def measure() -> dict[str, float]:
            p99s = {}
            for name, body, status in cases:
                def post(body=body):
                    return httpx.post(f"{base}/studies/a/batches", content=body, headers=headers, timeout=120)

                answer, latencies = latencies_while(f"{base}/health", post)
                assert answer.status_code == status, (name, answer.text[:300])
                p99s[name] = quantile(latencies, 0.99)
            print({name: f"p99 {p99 * 1000:.0f} ms" for name, p99 in p99s.items()})
            return p99s

        # The target is p99 < 100 ms, met on a quiet machine (bench/health_under_load.py);
        # this suite shares two cores among three processes, hence the margin.
        holds_in_a_round(measure, lambda p99s: max(p99s.values()) < 0.25, what="/health's p99 was over 250 ms")
    finally:
        server.stop()
