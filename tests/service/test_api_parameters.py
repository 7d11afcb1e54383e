"""Path and query parameters: every route refuses unfit ones naming them, on SQLite and
PostgreSQL, and an id of another study answers like a missing one, in what and in how long."""

from __future__ import annotations

import re
import statistics
import time
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.common import MAX_ID
from service.jobs import submit_batch
from service.studies import create_study, parse_study
from service.tokens import create_token
from tests.samples import ADMIN, bearer, holds_in_a_round, make_settings, study_document, thesis_sets

SAMPLES = 48
"""Interleaved requests of each kind in the timing test (the issue's probe used 20)."""


@pytest.fixture
def served(study, tmp_path):
    """A TestClient on the ``study`` database (SQLite, PostgreSQL) with a second study,
    ``other``, a batch of the thesis study's sets (stored, not run) and tokens of both."""
    settings, db, name = study
    create_study(db, parse_study(study_document("other")))
    submitted = submit_batch(db, study=name, raw_sets=thesis_sets())
    app_settings, _ = make_settings(
        tmp_path, PREFEVAL_DATABASE_URL=settings.database_url, PREFEVAL_ADMIN_TOKEN=ADMIN,
        PREFEVAL_BROKER_URL="redis://127.0.0.1:1/0", PREFEVAL_BROKER_TIMEOUT_SECONDS=0.2,
    )
    with TestClient(create_app(app_settings)) as client:
        client.study, client.submitted, client.settings = name, submitted, app_settings
        client.tokens = {
            f"{study}-{scope}": create_token(db, study=study, scope=scope)[0]
            for study in (name, "other") for scope in ("submit", "read")
        }
        yield client


def hostile(limit: int) -> list[str]:
    """NUL, a control character, DEL, a C1 control, and one character over the limit."""
    return ["a\x00b", "a\x1bb", "\x7f", "a\x85", "x" * (limit + 1)]


def operations(client) -> list[tuple[str, str, list[dict]]]:
    """(method, path template, parameters) of every operation of the OpenAPI document."""
    return [
        (method.upper(), path, operation.get("parameters", []))
        for path, item in client.app.openapi()["paths"].items()
        for method, operation in item.items()
    ]


def fill(client, template: str, **values: str) -> str:
    ordinary = {"name": client.study, "participant": "P01", "batch_id": client.submitted.batch_id, "job_id": "1",
                "token_id": "1"}
    return re.sub(r"\{(\w+)\}", lambda m: values.get(m.group(1), ordinary.get(m.group(1), "1")), template)


def refused_naming(response, where: str) -> None:
    assert response.status_code == 422, f"{where}: {response.status_code} {response.text[:300]}"
    document = response.json()
    assert where in document["detail"], document
    assert any(where in p["reason"] for p in document["problems"]), document


def test_every_path_and_query_parameter_of_every_route_is_checked(served):
    from service.vocabulary import NAME_LENGTH

    checked = 0
    for method, template, parameters in operations(served):
        for parameter in parameters:
            place, name = parameter["in"], parameter["name"]
            if place not in ("path", "query"):
                continue
            limit = NAME_LENGTH if place == "path" else served.settings.max_metadata_bytes
            for value in hostile(limit):
                if place == "path":
                    url, params = fill(served, template, **{name: quote(value, safe="")}), {}
                else:
                    url, params = fill(served, template), {name: value}
                response = served.request(method, url, params=params, headers=bearer(ADMIN))
                refused_naming(response, f"{place}.{name}")
                checked += 1
            if parameter["schema"].get("type") == "integer":  # ids are 32-bit on PostgreSQL
                for number in (2**31, 2**63):
                    values = {name: str(number)}
                    url = fill(served, template, **values) if place == "path" else fill(served, template)
                    response = served.request(
                        method, url, params={} if place == "path" else values, headers=bearer(ADMIN)
                    )
                    if number > parameter["schema"].get("maximum", number):
                        refused_naming(response, f"{place}.{name}")
                    assert response.status_code < 500, (method, url, name, response.text[:300])
    assert checked >= 5 * 10, checked  # every route's parameters, not a few


@pytest.mark.parametrize(
    ("query", "where"),
    [
        ("metadata.%00=1", "query.'metadata.\\x00'"),
        ("metadata.k=%00", "query.metadata.k"),
        ("metadata.k%01=1", "query.'metadata.k\\x01'"),
        ("by=%00", "query.by"),
        ("batch=%00", "query.batch"),
        ("metadata." + "k" * 300 + "=1", "query.'metadata.kkkk"),
    ],
)
@pytest.mark.parametrize("route", ["results", "report", "summary"])
def test_the_reported_requests_are_refused_naming_the_parameter(served, query, where, route):
    reader = bearer(served.tokens[f"{served.study}-read"])
    response = served.get(f"/studies/{served.study}/{route}?{query}", headers=reader)
    refused_naming(response, where)


@pytest.mark.parametrize("path", ["/batches/%00", "/studies/%00", "/studies/a%00b/summary", "/jobs/%00"])
def test_a_nul_in_a_path_is_refused_before_any_lookup(served, path):
    refused_naming(served.get(path, headers=bearer(ADMIN)), "path.")


def test_what_a_metadata_value_may_hold_is_still_a_filter(served):
    # Tabs, line breaks and non-ASCII text are metadata text; a filter on them is an answer (on
    # a study without participants yet, which has no keys to refuse one by).
    response = served.get(
        "/studies/other/results", params={"metadata.条件 x": "a\tb\nc"}, headers=bearer(served.tokens["other-read"]),
    )
    assert response.status_code == 200, response.text
    assert response.json()["total"] == 0


def test_another_studys_ids_answer_as_missing_ones(served):
    """The same 404 body, and the admin and the study's own tokens still see them."""
    mine, theirs = served.tokens[f"{served.study}-read"], served.tokens["other-read"]
    job, batch = served.submitted.job_ids[0], served.submitted.batch_id
    missing_job, missing_batch = MAX_ID, "00000000-0000-0000-0000-000000000000"
    for route, found, missing in (("jobs", job, missing_job), ("batches", batch, missing_batch)):
        for token in (ADMIN, mine):
            assert served.get(f"/{route}/{found}", headers=bearer(token)).status_code == 200
        foreign = served.get(f"/{route}/{found}", headers=bearer(theirs))
        absent = served.get(f"/{route}/{missing}", headers=bearer(theirs))
        assert foreign.status_code == absent.status_code == 404
        assert foreign.json()["detail"].replace(str(found), "ID") == absent.json()["detail"].replace(str(missing), "ID")


@pytest.mark.parametrize("route", ["jobs", "batches"])
def test_another_studys_ids_take_as_long_as_missing_ones(served, route):
    """The issue's probe, interleaved: another study's ids and unused ones, lower quartiles compared.
    Before the lookup was scoped, another study's job took 1.7-2x as long (PostgreSQL 11.9-12.5
    ms against 6.2-7.1 ms; SQLite 6.9-9.1 against 4.2-5.6)."""
    theirs = bearer(served.tokens["other-read"])
    if route == "jobs":
        foreign, missing = served.submitted.job_ids, [MAX_ID - k for k in range(len(served.submitted.job_ids))]
    else:
        foreign, missing = [served.submitted.batch_id], [f"{k:08d}-0000-0000-0000-000000000000" for k in range(3)]
    for _ in range(3):  # warm: the first requests open connections and fill caches
        served.get(f"/{route}/{foreign[0]}", headers=theirs)
        served.get(f"/{route}/{missing[0]}", headers=theirs)

    def lower_quartiles() -> tuple[float, float]:
        timings: dict[str, list[float]] = {"foreign": [], "missing": []}
        for k in range(SAMPLES):
            pair = [("foreign", foreign[k % len(foreign)]), ("missing", missing[k % len(missing)])]
            for kind, ident in pair if k % 2 else pair[::-1]:  # alternate which goes first
                start = time.perf_counter()
                response = served.get(f"/{route}/{ident}", headers=theirs)
                timings[kind].append(time.perf_counter() - start)
                assert response.status_code == 404
        # The lower quartile: the load of a busy machine (the suite runs three processes) only
        # adds time, so it moves the medians more than the faster requests.
        foreign_ms, missing_ms = (statistics.quantiles(timings[k], n=4)[0] * 1000 for k in timings)
        print(f"{route}: another study's {foreign_ms:.2f} ms, missing {missing_ms:.2f} ms (lower quartiles)")
        return foreign_ms, missing_ms

    holds_in_a_round(
        lower_quartiles, lambda ms: abs(ms[0] - ms[1]) <= max(0.25 * ms[1], 1.0),
        what="another study's ids and missing ones differ (ms)",
    )
