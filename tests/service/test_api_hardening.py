"""The API against hostile input: each test replays an attack and asserts the refusal.

The app here has an unreachable broker: a submit is stored and answered without running IRL,
which is also the broker-down outcome that ``prefeval submit`` must share.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import httpx
import pytest
import yaml

from prefeval.configuration import json_depth
from service.api import create_app
from service.inputs import MAX_JSON_DEPTH, parse_json
from service.store.db import upgrade
from tests.samples import ADMIN, ROOT, THESIS, bearer, make_settings, row_counts, serving

SET = json.loads((THESIS / "participants.jsonl").read_text().splitlines()[0])
ENVIRONMENT = yaml.safe_load((THESIS / "environment.yaml").read_text())
NO_BROKER = "redis://:broker-pw@127.0.0.1:1/0"
API_SETTINGS = {
    "PREFEVAL_BROKER_URL": NO_BROKER, "PREFEVAL_BROKER_TIMEOUT_SECONDS": 0.2,  # refused at once: no more tries
    "PREFEVAL_MAX_BODY_BYTES": 1_000_000, "PREFEVAL_MAX_METADATA_KEYS": 5,
    "PREFEVAL_MAX_METADATA_BYTES": 400,
}


@pytest.fixture
def api(api):
    """The service tests' app with two studies, ``a`` and ``b``; ``api.tokens`` their tokens."""
    tokens = {}
    for name in ("a", "b"):
        made = api.post(
            "/studies",
            json={"name": name, "environment": ENVIRONMENT, "reward_observability": "full"},
            headers=bearer(ADMIN),
        )
        assert made.status_code == 201, made.text
        for scope in ("submit", "read"):
            tokens[f"{name}-{scope}"] = api.post(
                f"/studies/{name}/tokens", json={"scope": scope}, headers=bearer(ADMIN)
            ).json()["token"]
    api.tokens = tokens
    return api


def post_raw(api, body: bytes | str, study: str = "a"):
    content = body.encode("utf-8", "surrogatepass") if isinstance(body, str) else body
    return api.post(
        f"/studies/{study}/batches",
        content=content,
        headers={**bearer(api.tokens[f"{study}-submit"]), "Content-Type": "application/json"},
    )


def refused(response, status: int, *words: str) -> None:
    assert response.status_code == status, response.text
    text = response.text
    for word in words:
        assert word in text, f"{word!r} not in {text[:400]}"


# -- numbers -----------------------------------------------------------------------------------


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_anywhere_are_422_naming_the_field(api, literal):
    before = row_counts(api.db)
    body = json.dumps(dict(SET, metadata={"condition": "A", "score": "X"})).replace('"X"', literal)
    refused(post_raw(api, body), 422, "metadata.score", "finite")
    study = json.dumps({"name": "c", "environment": ENVIRONMENT, "reward_observability": "full", "beta": 0.5})
    refused(api.post("/studies", content=study.replace("0.5", literal), headers=bearer(ADMIN)), 422, "beta", "finite")
    assert row_counts(api.db) == before


def test_a_5000_digit_integer_is_422_not_500(api):
    body = json.dumps(dict(SET, metadata={"n": 1})).replace('"n": 1', '"n": ' + "9" * 5000)
    refused(post_raw(api, body), 422, "metadata.n", "64-bit")
    over = json.dumps({"participant": "P", "trajectories": [{"states": [2**63]}]})
    refused(post_raw(api, over), 422, "64-bit")


def test_a_body_that_is_not_utf8_json_is_422_naming_the_byte(api):
    before = row_counts(api.db)
    refused(post_raw(api, json.dumps(SET).encode("utf-16")), 422, "not UTF-8 JSON text", "NUL byte at byte")
    refused(post_raw(api, json.dumps(SET).encode()[:20] + b"\x00" + json.dumps(SET).encode()[20:]), 422, "byte 20")
    assert row_counts(api.db) == before


def test_nesting_100000_deep_is_refused_before_the_decoder_recurses(api):
    deep = "[" * 100_000 + "]" * 100_000
    refused(post_raw(api, deep), 422, f"the limit is {MAX_JSON_DEPTH}")
    nested_metadata = (
        '{"participant": "P", "trajectories": [{"actions": ["Up"]}], "metadata": '
        + '{"k":' * 50_000
        + "1"
        + "}" * 50_000
        + "}"
    )
    refused(post_raw(api, nested_metadata), 422, "nested")
    study = '{"name": "d", "reward_observability": "full", "environment": ' + "[" * 100_000 + "]" * 100_000 + "}"
    refused(api.post("/studies", content=study, headers=bearer(ADMIN)), 422, "nested")


def test_depth_is_counted_outside_strings():
    assert json_depth(b'{"a": "[[[[[[[[", "b": [[1]]}') == 3
    assert json_depth(b'["\\"[[[[", {"x": []}]') == 3
    assert parse_json(b'{"a": [1, 2.5, "x"]}') == {"a": [1, 2.5, "x"]}


# -- strings ------------------------------------------------------------------------------------


def test_participant_length_nul_controls_and_lone_surrogates_are_422_naming_the_field(api):
    before = row_counts(api.db)
    refused(post_raw(api, json.dumps(dict(SET, participant="x" * 201))), 422, "participant", "200 characters")
    refused(post_raw(api, json.dumps(dict(SET, participant="P\u0000one"))), 422, "participant", "control character")
    refused(post_raw(api, json.dumps(dict(SET, participant="P\x1b]8;;http://evil\x07"))), 422, "participant")
    refused(post_raw(api, json.dumps(dict(SET, participant="two\nlines"))), 422, "participant")
    lone = json.dumps(dict(SET, participant="SURROGATE")).replace("SURROGATE", "\\ud800")
    refused(post_raw(api, lone), 422, "participant", "lone surrogate")
    in_metadata = json.dumps(dict(SET, metadata={"note": "NUL"})).replace("NUL", "\\u0000")
    refused(post_raw(api, in_metadata), 422, "metadata.note", "control character")
    study = {"name": "bad\u0000name", "environment": ENVIRONMENT, "reward_observability": "full"}
    refused(api.post("/studies", json=study, headers=bearer(ADMIN)), 422, "name")
    assert row_counts(api.db) == before


def test_a_200_character_participant_is_accepted(api):
    response = post_raw(api, json.dumps(dict(SET, participant="p" * 200)))
    assert response.status_code == 202, response.text


# -- metadata ------------------------------------------------------------------------------------


def test_metadata_limits_name_their_setting(api):
    nested = {"a": {"b": {"c": 1, "d": 2}}, "e": 1, "f": 2}  # 6 keys counted at every level
    refused(post_raw(api, json.dumps(dict(SET, metadata=nested))), 422, "6 keys", "PREFEVAL_MAX_METADATA_KEYS")
    refused(post_raw(api, json.dumps(dict(SET, metadata={"note": "x" * 500}))), 422, "PREFEVAL_MAX_METADATA_BYTES")


def test_metadata_keys_mlflow_cannot_take_are_refused_naming_the_key(api):
    for metadata, key in (
        ({"cond$ition": "A"}, "cond$ition"),
        ({"a/../b": 1}, "a/../b"),
        ({"path/": 1}, "path/"),
        ({"x" * 245: 1}, "x" * 245),
        ({"a": {"b": 1}, "a.b": 2}, "a.b"),  # two keys that would silently become one param
    ):
        refused(post_raw(api, json.dumps(dict(SET, metadata=metadata))), 422, key)


# -- shapes ---------------------------------------------------------------------------------------


def test_actions_that_are_not_a_list_are_422(api):
    body = json.dumps({"participant": "P", "trajectories": [{"states": [0, 1], "actions": 5}]})
    refused(post_raw(api, body), 422, "trajectories[0].actions")


def test_the_study_route_uses_the_schema(api):
    base = {"name": "e", "environment": ENVIRONMENT, "reward_observability": "full"}
    refused(api.post("/studies", json={**base, "colour": "red"}, headers=bearer(ADMIN)), 422, "unknown key 'colour'")
    refused(
        api.post("/studies", json={**base, "reward_observability": "some"}, headers=bearer(ADMIN)),
        422,
        "reward_observability",
    )
    refused(
        api.post("/studies", json={**base, "verdict_tolerance": -1}, headers=bearer(ADMIN)), 422, "verdict_tolerance"
    )
    refused(
        api.post("/studies", json={**base, "environment": {"size": 3}}, headers=bearer(ADMIN)), 422, "environment.kind"
    )


# -- access: no oracle -------------------------------------------------------------------------


def test_another_studys_job_and_batch_answer_as_if_missing(api):
    submitted = api.post("/studies/b/batches", json=SET, headers=bearer(ADMIN))
    assert submitted.status_code == 202, submitted.text
    batch, job = submitted.json()["batch_id"], submitted.json()["job_ids"][0]
    for scope in ("submit", "read"):
        headers = bearer(api.tokens[f"a-{scope}"])
        for theirs, missing in (
            (f"/jobs/{job}", f"/jobs/{job + 1000}"),
            (f"/batches/{batch}", "/batches/no-such-batch"),
        ):
            other, absent = api.get(theirs, headers=headers), api.get(missing, headers=headers)
            assert other.status_code == absent.status_code == 404
            assert other.json()["problems"] == absent.json()["problems"] == []
            # Same wording: only the id the caller sent differs.
            assert other.json()["detail"].replace(theirs.rsplit("/", 1)[1], "ID") == absent.json()["detail"].replace(
                missing.rsplit("/", 1)[1], "ID"
            )
            assert "'b'" not in other.text and '"b"' not in other.text
        assert api.get(f"/jobs/{job}", headers=bearer(api.tokens["b-read"])).status_code == 200


def test_refusals_never_name_another_study(api):
    for path in ("/studies/b", "/studies/b/results", "/studies/b/summary", "/studies/missing/summary"):
        response = api.get(path, headers=bearer(api.tokens["a-read"]))
        assert response.status_code == 403 and "b" not in response.json()["detail"].replace("belongs", "")
        assert "missing" not in response.text


# -- broker down: one outcome for the API and the CLI ---------------------------------------------


def test_broker_down_the_api_stores_and_answers_published_false(api):
    response = api.post("/studies/a/batches", json=SET, headers=bearer(api.tokens["a-submit"]))
    assert response.status_code == 202 and response.json()["published"] is False
    assert row_counts(api.db)["jobs"] == 1
    assert "broker-pw" not in response.text


def test_broker_down_the_cli_stores_warns_and_exits_0(api, tmp_path):
    sets = tmp_path / "sets.json"
    sets.write_text(json.dumps(SET))
    environ = {**api.environ, "PATH": os.environ["PATH"], "HOME": str(tmp_path), "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", "from cli.main import main; main()", "submit", "a", str(sets)],
        cwd=tmp_path,
        env=environ,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "warning:" in out.stderr and "sweep publishes" in out.stderr and "broker-pw" not in out.stderr
    assert "1 job(s), 1 new" in out.stdout
    assert row_counts(api.db)["jobs"] == 1


# -- POST /studies off the event loop -------------------------------------------------------------


def test_a_slow_study_creation_leaves_every_other_route_answering(tmp_path, monkeypatch):
    import service.studies

    settings, _ = make_settings(tmp_path, PREFEVAL_ADMIN_TOKEN=ADMIN)
    upgrade(settings)
    started, release, real = threading.Event(), threading.Event(), service.studies.build_mdp

    def slow_build(spec, **options):  # what an objectworld of size 2000 did: seconds of work in the request
        started.set()
        release.wait(30)  # busy until the test has had its answer from another route
        return real(spec, **options)

    monkeypatch.setattr(service.studies, "build_mdp", slow_build)
    with serving(create_app(settings)) as base:
        outcome = {}

        def create():
            study = {"name": "slow", "environment": ENVIRONMENT, "reward_observability": "full"}
            outcome["response"] = httpx.post(f"{base}/studies", json=study, headers=bearer(ADMIN), timeout=60)

        creator = threading.Thread(target=create)
        creator.start()
        assert started.wait(10), "the study creation never began"
        answer = httpx.get(f"{base}/openapi.json", timeout=10)
        assert answer.status_code == 200
        assert creator.is_alive(), "another route answered only after the slow creation ended"
        release.set()
        creator.join(60)
        assert outcome["response"].status_code == 201, outcome["response"].text


def test_an_objectworld_of_size_2000_is_refused_at_once_naming_the_limit(api):
    """The attack of the issue: 4·10⁶ states froze every route while they were built."""
    import time

    study = {"name": "huge", "reward_observability": "full", "environment": {"kind": "objectworld", "size": 2000}}
    started = time.monotonic()
    response = api.post("/studies", json=study, headers=bearer(ADMIN))
    assert time.monotonic() - started < 5
    assert response.status_code in (413, 422), response.text
    assert "PREFEVAL_MAX_STATES" in response.json()["detail"]
    assert api.get("/openapi.json").status_code == 200


def test_every_kind_of_user_error_has_a_status_and_an_exit_code():
    from cli.main import EXIT_CODES
    from prefeval.errors import ERROR_CODES, PrefevalError
    from service.api.common import HTTP_STATUS

    assert set(HTTP_STATUS) == set(EXIT_CODES) == set(ERROR_CODES)
    kinds = [PrefevalError]
    while kinds:  # every subclass, loaded or not yet named here, declares a known code
        kind = kinds.pop()
        assert kind.code in ERROR_CODES, kind
        kinds.extend(kind.__subclasses__())
    assert HTTP_STATUS["unavailable"] == 503 and EXIT_CODES["unavailable"] == 3
