"""The service's names and sizes, defined once: what the store, the API and the CLI share.

The lowest room of service/: it imports nothing of ours, so every other module may import it.
Metadata and settings become MLflow names here too (``flatten``, ``PARAM_KEY``): the input
checks, the MLflow client and the exports must agree on them.
"""

from __future__ import annotations

import re
from typing import Any
from urllib.parse import quote

JOB_STATES = ("queued", "running", "succeeded", "failed")
STUDY_STATES = ("preparing", "ready", "failed", "archived")
"""preparing: its environment is being solved by a job of its own; jobs submitted meanwhile wait.
archived: read-only, it takes no more submits."""
AUDIT_ACTIONS = ("withdraw", "exclude", "include", "archive", "delete")
SCOPES = ("submit", "read")
"""What a study's token allows: posting sets, or reading results."""
NAME_LENGTH = 200
"""The most characters of a study name, participant id or label."""
HASH_LENGTH = 64
"""SHA-256 hex digests identify environments, demonstration sets, batches and configurations."""

PARAM_KEY = re.compile(r"[/\w.\- :]*")
"""The characters MLflow accepts in a param or tag name (the API refuses metadata keys outside it)."""
PARAM_KEY_LENGTH = 250


def run_url(*, experiment_id: str, run_id: str, base: str) -> str:
    """One run's page in the MLflow UI at ``base`` (the report links its run ids there)."""
    return f"{base.rstrip('/')}/#/experiments/{quote(experiment_id)}/runs/{quote(run_id)}"


def flatten(data: dict[str, Any], *, prefix: str = "") -> dict[str, Any]:
    """``{"irl": {"learning_rate": 0.01}}`` → ``{"irl.learning_rate": 0.01}``; lists stay values."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, prefix=f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out
