"""Property-based fuzzing of the API against its own OpenAPI document (schemathesis).

Every operation gets generated requests, valid and invalid, with the admin token, with a
study's tokens and with none: no response may be a 500, and every refusal says why.
"""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
import yaml
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.api import create_app
from service.store.db import Database, upgrade
from service.studies import create_study, parse_study
from service.tokens import create_token
from tests.samples import THESIS, make_settings

ADMIN = "fuzz-admin-token"
_workdir = Path(tempfile.mkdtemp(prefix="prefeval-fuzz-"))
atexit.register(shutil.rmtree, _workdir, ignore_errors=True)
# A broker that refuses connections: submits are stored and answered 202 without running IRL.
_settings, _ = make_settings(
    _workdir,
    PREFEVAL_ADMIN_TOKEN=ADMIN,
    PREFEVAL_BROKER_URL="redis://127.0.0.1:1/0",
    PREFEVAL_BROKER_TIMEOUT_SECONDS=0.2,  # refused at once: no need to keep trying
    MLFLOW_TRACKING_URI="http://127.0.0.1:1",
    PREFEVAL_TRACKING_TIMEOUT_SECONDS=1,
    PREFEVAL_MAX_BODY_BYTES=100_000,
)
upgrade(_settings)
_db = Database(_settings)
create_study(
    _db,
    parse_study(
        {
            "name": "fuzz",
            "environment": yaml.safe_load((THESIS / "environment.yaml").read_text()),
            "reward_observability": "full",
        }
    ),
)
TOKENS = {"admin": ADMIN, **{scope: create_token(_db, study="fuzz", scope=scope)[0] for scope in ("submit", "read")}}
_db.dispose()

_app = create_app(_settings)
# POST /studies/import takes a zip archive: random bytes, and random bytes after a zip's signature.
schemathesis.openapi.media_type(
    "application/zip", st.binary(max_size=4096) | st.binary(max_size=4096).map(lambda data: b"PK\x03\x04" + data)
)
schema = schemathesis.openapi.from_asgi("/openapi.json", _app)


@pytest.fixture(autouse=True, scope="module")
def broker_refuses_at_once():
    """The broker is down here; kombu takes about 6 s to give up on a refused connection, so the
    refusal is made instant (the submit path still takes its broker-down branch: 202, published false)."""
    import service.submission
    from service.errors import BrokerUnavailable

    def refuse(*_args, **_kwargs):
        raise BrokerUnavailable("cannot publish to the broker (down for the fuzz run)")

    import service.api.health

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(service.submission, "publish", refuse)
        patch.setattr(service.api.health, "check_broker", refuse)  # /health: the same 6 s per request
        yield


def refusal_says_why(response) -> None:
    # 503 is a real answer here: this app's broker and tracking server are unreachable on purpose.
    assert response.status_code < 500 or response.status_code == 503, f"{response.status_code}: {response.text[:500]}"
    if response.status_code >= 400:
        body = response.json()
        # /health says only "degraded" to anyone, and what is down to the admin.
        reason = body.get("detail") or body.get("broker") or body.get("status")
        assert isinstance(reason, str) and reason.strip(), f"a {response.status_code} without a reason"


@pytest.mark.slow
@pytest.mark.parametrize("who", ["admin", "submit", "read", "nobody"])
@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_error_and_every_refusal_says_why(case, who):
    headers = {} if who == "nobody" else {"Authorization": f"Bearer {TOKENS[who]}"}
    if (
        case.path_parameters
        and "name" in case.path_parameters
        and who != "nobody"
        and case.path_parameters["name"] == ""
    ):
        case.path_parameters["name"] = "fuzz"
    response = case.call(headers=headers)
    refusal_says_why(response)


# -- hostile bodies the document's schemas do not generate -------------------------------------------

HOSTILE_NUMBERS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "9" * 5000, str(2**64)]
CONTROL = st.text(
    alphabet=st.characters(min_codepoint=0, max_codepoint=0x9F) | st.sampled_from(["\ud800", "\udfff"]),
    min_size=1,
    max_size=8,
)
BATCH = json.dumps(
    {"participant": "P", "metadata": {"m": "SLOT"}, "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]}
)
STUDY = json.dumps(
    {
        "name": "SLOTNAME",
        "environment": yaml.safe_load((THESIS / "environment.yaml").read_text()),
        "reward_observability": "full",
        "beta": "SLOT",
    }
)
# The admin token: the schemathesis run above may revoke the study tokens.
ROUTES = [("/studies/fuzz/batches", "admin", BATCH), ("/studies", "admin", STUDY)]


def _post(client, path, who, body: str):
    headers = {"Authorization": f"Bearer {TOKENS[who]}", "Content-Type": "application/json"}
    return client.post(path, content=body.encode("utf-8", "surrogatepass"), headers=headers)


@pytest.fixture(scope="module")
def client():
    with TestClient(_app, raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize("number", HOSTILE_NUMBERS)
@pytest.mark.parametrize("path,who,template", ROUTES)
def test_hostile_numbers_are_refused_without_a_server_error(client, path, who, template, number):
    body = template.replace('"SLOT"', number).replace("SLOTNAME", "n")
    response = _post(client, path, who, body)
    assert response.status_code == 422, response.text
    refusal_says_why(response)


@pytest.mark.parametrize("depth", [33, 1000, 100_000])
@pytest.mark.parametrize("path,who,template", ROUTES)
def test_deep_nesting_is_refused_without_a_server_error(client, path, who, template, depth):
    body = template.replace('"SLOT"', "[" * depth + "]" * depth).replace("SLOTNAME", "n")
    response = _post(client, path, who, body)
    assert response.status_code in (413, 422), response.text
    refusal_says_why(response)


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(text=CONTROL, where=st.sampled_from(["participant", "metadata value", "metadata key", "study name"]))
def test_control_characters_and_surrogates_in_strings_never_500(client, text, where):
    escaped = json.dumps(text)[1:-1]  # JSON escapes: \u0000, lone \ud800 and the like
    if where == "study name":
        response = _post(client, "/studies", "admin", STUDY.replace("SLOTNAME", "s" + escaped).replace('"SLOT"', "0.5"))
    else:
        body = {
            "participant": "P",
            "metadata": {"m": "v"},
            "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}],
        }
        raw = json.dumps(body)
        raw = {
            "participant": raw.replace('"P"', f'"P{escaped}"'),
            "metadata value": raw.replace('"v"', f'"v{escaped}"'),
            "metadata key": raw.replace('"m"', f'"m{escaped}"'),
        }[where]
        response = _post(client, "/studies/fuzz/batches", "admin", raw)
    refusal_says_why(response)
    printable = all(c.isprintable() and not 0xD800 <= ord(c) <= 0xDFFF for c in text)
    if not printable and not (where == "metadata value" and set(text) <= set("\t\n\r")):
        assert response.status_code == 422, response.text
