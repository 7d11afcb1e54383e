"""Property-based fuzzing of the API against its own OpenAPI document (schemathesis).

Every operation gets generated requests, valid and invalid, with the admin token, with a
study's tokens and with none: no response may be a 500, and every refusal says why.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
import yaml
from hypothesis import HealthCheck, settings

from service.api import create_app
from service.db import Database, upgrade
from service.studies import create_study, parse_study
from service.tokens import create_token
from tests.conftest import THESIS, make_settings

ADMIN = "fuzz-admin-token"
_workdir = Path(tempfile.mkdtemp(prefix="prefeval-fuzz-"))
atexit.register(shutil.rmtree, _workdir, ignore_errors=True)
# A broker that refuses connections: submits are stored and answered 202 without running IRL.
_settings, _ = make_settings(
    _workdir, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_BROKER_URL="redis://127.0.0.1:1/0",
    MLFLOW_TRACKING_URI="http://127.0.0.1:1", PREFEVAL_TRACKING_TIMEOUT_SECONDS=1, PREFEVAL_MAX_BODY_BYTES=100_000,
)
upgrade(_settings)
_db = Database(_settings)
create_study(_db, parse_study({
    "name": "fuzz", "environment": yaml.safe_load((THESIS / "environment.yaml").read_text()), "reward_observability": "full",
}))
TOKENS = {"admin": ADMIN, **{scope: create_token(_db, study="fuzz", scope=scope)[0] for scope in ("submit", "read")}}
_db.dispose()

schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_settings))


def refusal_says_why(response) -> None:
    # 503 is a real answer here: this app's broker and tracking server are unreachable on purpose.
    assert response.status_code < 500 or response.status_code == 503, f"{response.status_code}: {response.text[:500]}"
    if response.status_code >= 400:
        body = response.json()
        reason = body.get("detail") or body.get("broker")  # /health names what is down
        assert isinstance(reason, str) and reason.strip(), f"a {response.status_code} without a reason"


@pytest.mark.slow
@pytest.mark.parametrize("who", ["admin", "submit", "read", "nobody"])
@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_error_and_every_refusal_says_why(case, who):
    headers = {} if who == "nobody" else {"Authorization": f"Bearer {TOKENS[who]}"}
    if case.path_parameters and "name" in case.path_parameters and who != "nobody" and case.path_parameters["name"] == "":
        case.path_parameters["name"] = "fuzz"
    response = case.call(headers=headers)
    refusal_says_why(response)
