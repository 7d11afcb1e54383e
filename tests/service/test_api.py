"""The HTTP API: access control, limits, validation and the documents it returns."""

from __future__ import annotations

import json
import logging

import mlflow
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from tests.samples import ADMIN, ROOT, THESIS_SETS, bearer, make_settings, row_counts, study_document

API_SETTINGS = {
    "PREFEVAL_MAX_BODY_BYTES": 20_000, "PREFEVAL_MAX_SETS_PER_BATCH": 5, "PREFEVAL_MAX_TRAJECTORIES_PER_SET": 3,
    "PREFEVAL_MAX_TRAJECTORY_LENGTH": 50,
}
"""Small limits, so that a test reaches each with a small body (the ``api`` fixture reads them)."""


def test_health_says_only_ok_without_the_admin_token_and_details_with_it(api):
    response = api.get("/health")
    assert response.status_code == 200 and response.json() == {"status": "ok"}
    assert api.get("/health", headers=bearer("pfv_wrong")).json() == {"status": "ok"}
    detailed = api.get("/health", headers=bearer(ADMIN))
    assert detailed.json() == {"status": "ok", "database": "ok", "broker": "embedded", "tracking": "ok"}


def test_health_is_503_degraded_and_masks_the_password(tmp_path):
    url = "postgresql://prefeval:s3cret-pw@127.0.0.1:1/none"
    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url, PREFEVAL_ADMIN_TOKEN=ADMIN)
    with TestClient(create_app(settings)) as client:
        anyone = client.get("/health")
        admin = client.get("/health", headers=bearer(ADMIN))
    assert anyone.status_code == 503 and anyone.json() == {"status": "degraded"}
    assert admin.status_code == 503 and admin.json()["status"] == "degraded"
    assert admin.json()["database"] == "error: the database is unavailable"
    assert "127.0.0.1" not in admin.text and "none" not in admin.text
    assert "s3cret-pw" not in admin.text and "s3cret-pw" not in anyone.text


def test_tokens_let_in_only_who_belongs(api, tokens):
    assert api.get("/studies").status_code == 401
    assert api.get("/studies", headers=bearer("pfv_not-a-token")).status_code == 401
    assert api.get("/studies", headers={"Authorization": "Basic abc"}).status_code == 401
    assert api.post("/studies", json=study_document("x"), headers=bearer(tokens["submit"])).status_code == 403
    assert (
        api.post("/studies/thesis-sample/tokens", json={"scope": "read"}, headers=bearer(tokens["read"])).status_code
        == 403
    )
    # A read token cannot submit; a submit token cannot read results.
    assert (
        api.post("/studies/thesis-sample/batches", json=THESIS_SETS, headers=bearer(tokens["read"])).status_code == 403
    )
    assert api.get("/studies/thesis-sample/results", headers=bearer(tokens["submit"])).status_code == 403
    # A token of another study.
    api.post("/studies", json=study_document("other"), headers=bearer(ADMIN))
    other = api.post("/studies/other/tokens", json={"scope": "submit"}, headers=bearer(ADMIN)).json()
    refused = api.post("/studies/thesis-sample/batches", json=THESIS_SETS, headers=bearer(other["token"]))
    assert refused.status_code == 403 and "another study" in refused.json()["detail"]
    assert [s["name"] for s in api.get("/studies", headers=bearer(other["token"])).json()] == ["other"]
    assert {s["name"] for s in api.get("/studies", headers=bearer(ADMIN)).json()} == {"thesis-sample", "other"}
    # Revoked: refused from then on.
    assert api.delete(f"/tokens/{other['id']}", headers=bearer(ADMIN)).status_code == 200
    assert api.get("/studies", headers=bearer(other["token"])).status_code == 401


def test_tokens_are_stored_only_as_hashes_and_never_logged(api, tokens, caplog):
    caplog.set_level(logging.DEBUG)
    api.post("/studies/thesis-sample/batches", json=THESIS_SETS, headers=bearer(tokens["submit"]))
    dump = "\n".join(
        "\n".join(str(v) for v in row) for row in api.db.engine.connect().exec_driver_sql("SELECT * FROM tokens")
    )
    for token in tokens.values():
        assert token not in dump and token not in caplog.text
    client = mlflow.MlflowClient(tracking_uri=api.settings.tracking_uri)
    runs = client.search_runs([client.get_experiment_by_name("thesis-sample").experiment_id])
    logged = json.dumps([(r.data.params, r.data.tags) for r in runs])
    assert len(runs) == 3 and all(token not in logged for token in tokens.values())  # one run per participant


def test_submit_gives_202_and_the_same_set_twice_is_the_same_job(api, tokens):
    first = api.post("/studies/thesis-sample/batches", json=THESIS_SETS, headers=bearer(tokens["submit"]))
    assert first.status_code == 202, first.text
    body = first.json()
    assert len(body["job_ids"]) == 3 and body["new_job_ids"] == body["job_ids"] and body["published"]
    again = api.post("/studies/thesis-sample/batches", json=THESIS_SETS[1], headers=bearer(tokens["submit"])).json()
    assert again["job_ids"] == [body["job_ids"][1]] and again["new_job_ids"] == []
    batch = api.get(f"/batches/{body['batch_id']}", headers=bearer(tokens["submit"])).json()
    assert batch["jobs"]["succeeded"] == 3 and batch["done"]
    job = api.get(f"/jobs/{body['job_ids'][0]}", headers=bearer(tokens["submit"])).json()
    assert job["state"] == "succeeded" and job["participant"] == "P01-adaptable"
    assert job["evaluation"]["alpha"] == pytest.approx(0.9) and job["evaluation"]["verdict"] == "adaptable"


def test_bad_input_is_422_naming_where_and_writes_nothing(api, tokens):
    before = row_counts(api.db)
    bad = [*THESIS_SETS[:2], {"participant": "P9", "trajectories": [{"actions": ["Down", "Up", "Hop", "Left"]}]}]
    response = api.post("/studies/thesis-sample/batches", json=bad, headers=bearer(tokens["submit"]))
    assert response.status_code == 422
    problems = response.json()["problems"]
    assert problems == [
        {
            "reason": "unknown action 'Hop' (actions are Up, Down, Left, Right, Stay)",
            "participant": "P9",
            "trajectory": 1,
            "step": 3,
            "source": "request item 3",
            "comparison": None,
            "side": None,
        }
    ]
    for body, reason in (
        (b"{not json", "not valid JSON"),
        (b"", "needs a JSON body"),
        (b'{"participant": "P1"}', "'trajectories' or 'comparisons' must be a non-empty list"),
        (b"[1, 2]", "a demonstration set must be an object"),
    ):
        refused = api.post("/studies/thesis-sample/batches", content=body, headers=bearer(tokens["submit"]))
        assert refused.status_code == 422 and reason in refused.text
    assert row_counts(api.db) == before


def test_limits_name_the_limit(api, tokens):
    headers = bearer(tokens["submit"])
    huge = api.post("/studies/thesis-sample/batches", content=b"[" + b" " * 30_000 + b"]", headers=headers)
    assert huge.status_code == 413 and "PREFEVAL_MAX_BODY_BYTES" in huge.json()["detail"]
    many = [dict(THESIS_SETS[0], participant=f"M{i}") for i in range(6)]
    assert (
        "PREFEVAL_MAX_SETS_PER_BATCH"
        in api.post("/studies/thesis-sample/batches", json=many, headers=headers).json()["detail"]
    )
    long_set = dict(THESIS_SETS[0], trajectories=THESIS_SETS[0]["trajectories"] * 4)
    refused = api.post("/studies/thesis-sample/batches", json=long_set, headers=headers)
    assert refused.status_code == 422 and "PREFEVAL_MAX_TRAJECTORIES_PER_SET" in refused.text
    steps = dict(THESIS_SETS[0], trajectories=[{"actions": ["Stay"] * 51}])
    refused = api.post("/studies/thesis-sample/batches", json=steps, headers=headers)
    assert refused.status_code == 422 and "PREFEVAL_MAX_TRAJECTORY_LENGTH" in refused.text
    at_horizon = dict(THESIS_SETS[0], trajectories=[{"actions": ["Stay"] * 5}])  # within the limit, past the horizon
    refused = api.post("/studies/thesis-sample/batches", json=at_horizon, headers=headers)
    assert (
        refused.status_code == 422
        and refused.json()["problems"][0]["reason"] == "5 steps is longer than the horizon (4)"
    )


def test_studies_are_created_once_and_a_taken_name_conflicts(api):
    assert api.post("/studies", json=study_document(), headers=bearer(ADMIN)).status_code == 201
    again = api.post("/studies", json=study_document(), headers=bearer(ADMIN))
    assert again.status_code == 200 and again.json()["beta"] == pytest.approx(115 / 150)
    conflict = api.post("/studies", json=study_document(reward_observability="unknown"), headers=bearer(ADMIN))
    assert conflict.status_code == 409
    by_path = api.post(
        "/studies", json={**study_document("p"), "environment": "environment.yaml"}, headers=bearer(ADMIN)
    )
    assert by_path.status_code == 422 and "inline" in by_path.json()["detail"]
    bad = api.post("/studies", json=study_document("q", irl={"loss": "hinge"}), headers=bearer(ADMIN))
    assert bad.status_code == 422 and "'loss' must be one of" in bad.json()["detail"]


def test_results_filter_paginate_and_summarise(api, tokens):
    sets = [
        dict(s, participant=f"{c}-{s['participant']}", metadata={"condition": c})
        for c in ("A", "B")
        for s in THESIS_SETS
    ]
    submit = bearer(tokens["submit"])
    assert api.post("/studies/thesis-sample/batches", json=sets[:5], headers=submit).status_code == 202
    assert api.post("/studies/thesis-sample/batches", json=sets[5:], headers=submit).status_code == 202
    read = bearer(tokens["read"])
    page = api.get("/studies/thesis-sample/results", params={"limit": 4, "offset": 0}, headers=read).json()
    rest = api.get("/studies/thesis-sample/results", params={"limit": 4, "offset": 4}, headers=read).json()
    assert page["total"] == 6 and len(page["results"]) == 4 and len(rest["results"]) == 2
    names = [r["participant"] for r in page["results"] + rest["results"]]
    assert sorted(names) == sorted(s["participant"] for s in sets)
    b = api.get(
        "/studies/thesis-sample/results", params={"metadata.condition": "B", "verdict": "adaptable"}, headers=read
    ).json()
    assert sorted(r["participant"] for r in b["results"]) == ["B-P01-adaptable", "B-P03-optimal"]
    for route, params in (("results", {"metadata.conditon": "B"}), ("report", {"by": ["condition", "conditon"]})):
        typo = api.get(f"/studies/thesis-sample/{route}", params=params, headers=read)
        assert typo.status_code == 422, typo.text
        assert typo.json()["detail"].endswith(
            "no participant of study 'thesis-sample' has the metadata key 'conditon' (did you mean 'condition'?); "
            "the keys there are: condition"
        )
    csv_text = api.get("/studies/thesis-sample/results", params={"format": "csv"}, headers=read)
    assert csv_text.headers["content-type"].startswith("text/csv") and len(csv_text.text.splitlines()) == 7
    summary = api.get("/studies/thesis-sample/summary", headers=read).json()
    assert summary["verdicts"] == {"adaptable": 4, "unadaptable": 2} and summary["evaluations"] == 6
    assert summary["alpha"]["max"] == pytest.approx(1.0) and summary["alpha"]["min"] == pytest.approx(8 / 150)
    assert summary["beta"] == pytest.approx(115 / 150)
    assert api.get("/studies/nope/summary", headers=bearer(ADMIN)).status_code == 404
    report = api.get("/studies/thesis-sample/report", params={"by": "condition"}, headers=read).json()
    groups = {(g["by"], g["value"]): g for g in report["groups"]}
    assert groups[("study", "all")]["participants"] == 6
    assert (groups[("condition", "A")]["adaptable"], groups[("condition", "B")]["adaptable"]) == (2, 2)
    (comparison,) = report["comparisons"]
    assert (comparison["a"], comparison["b"], comparison["share_difference"]) == ("A", "B", 0.0)
    assert comparison["fisher_p"] == pytest.approx(1.0)
    assert api.get("/studies/thesis-sample/report", headers=bearer(tokens["submit"])).status_code == 403
    status = api.get("/studies/thesis-sample/status", headers=bearer(tokens["submit"])).json()
    assert {k: status[k] for k in ("done", "failed", "running", "queued", "total", "eta_seconds")} == {
        "done": 6, "failed": 0, "running": 0, "queued": 0, "total": 6, "eta_seconds": 0
    }
    assert status["jobs"]["succeeded"] == 6 and status["running_jobs"] == status["failed_jobs"] == []
    assert api.get("/studies/nope/status", headers=bearer(ADMIN)).status_code == 404


def test_a_resubmitted_participant_counts_once_with_its_latest_set(api, tokens):
    first = dict(THESIS_SETS[1], participant="again")  # Down, Up, Stay, Stay: unadaptable
    latest = dict(THESIS_SETS[2], participant="again")  # then an optimal set: adaptable
    for demonstration_set in (first, latest):
        posted = api.post("/studies/thesis-sample/batches", json=demonstration_set, headers=bearer(tokens["submit"]))
        assert posted.status_code == 202
    read = bearer(tokens["read"])
    assert api.get("/studies/thesis-sample/results", headers=read).json()["total"] == 2  # every set
    summary = api.get("/studies/thesis-sample/summary", headers=read).json()
    assert summary["participants"] == 1 and summary["evaluations"] == 2
    assert summary["verdicts"] == {"adaptable": 1}
    (row,) = api.get("/studies/thesis-sample/report", headers=read).json()["participants"]
    assert row["participant"] == "again" and row["verdict"] == "adaptable"
    assert api.get("/studies/thesis-sample", headers=bearer(ADMIN)).json()["verdicts"] == {"adaptable": 1}


def test_the_openapi_document_in_the_repository_is_current(api):
    kept = json.loads((ROOT / "docs" / "openapi.json").read_text())
    assert kept == json.loads(json.dumps(api.app.openapi())), "run: prefeval openapi > docs/openapi.json"
    assert {"/studies", "/studies/{name}/batches", "/jobs/{job_id}", "/health"} <= set(kept["paths"])


def test_the_served_app_runs_embedded_jobs(tmp_path):
    """`prefeval serve`'s app registers the task, so an embedded submit over HTTP really runs."""
    import subprocess
    import sys

    script = (
        "from cli.pipeline import api_app\n"
        "from service.queue import EVALUATE_TASK, embedded_task\n"
        "print(type(api_app()).__name__, embedded_task().name == EVALUATE_TASK)\n"
    )
    environ = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=environ, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["FastAPI", "True"]


def test_every_success_response_has_a_schema(api):
    document = api.app.openapi()
    missing = [
        f"{method.upper()} {path} {status}"
        for path, operations in document["paths"].items()
        for method, operation in operations.items()
        for status, response in operation["responses"].items()
        if status.startswith("2") and not any(c.get("schema") for c in response.get("content", {}).values())
    ]
    assert missing == []
    for path, method in (("/studies", "post"), ("/studies/{name}/batches", "post")):
        body = document["paths"][path][method]["requestBody"]["content"]["application/json"]["schema"]
        assert body["$ref"].rsplit("/", 1)[1] in document["components"]["schemas"]
