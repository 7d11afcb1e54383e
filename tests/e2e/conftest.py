"""The embedded mode as a fresh user has it, for the end-to-end tests that run the CLI."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from cli.main import cli
from tests.conftest import THESIS


def invoke(environ: dict[str, str], *args: str) -> Result:
    return CliRunner().invoke(cli, list(args), env=environ, catch_exceptions=False)


def submit_conditions(environ: dict[str, str], folder: Path) -> None:
    """The thesis study with two conditions: A, 5 participants like P01; B, 3 like P02 and 2
    optimal (like P03), each with ``metadata.condition``."""
    p01, p02, p03 = (json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines())
    like = [("A", p01)] * 5 + [("B", p02)] * 3 + [("B", p03)] * 2
    sets = [
        {**base, "participant": f"{condition}-{i:02d}", "metadata": {"condition": condition}}
        for i, (condition, base) in enumerate(like)
    ]
    path = folder / "conditions.jsonl"
    path.write_text("\n".join(json.dumps(s) for s in sets))
    assert invoke(environ, "submit", "thesis-sample", str(path)).exit_code == 0


@pytest.fixture
def thesis_study(tmp_path, monkeypatch) -> Callable[..., dict[str, str]]:
    """``thesis_study(**variables)`` creates the thesis study in tmp_path in the embedded mode
    (SQLite, a local MLflow store, none of the caller's PREFEVAL_ variables; ``variables`` set
    more) and returns the environment the CLI then runs with."""
    for key in list(os.environ):
        if key.startswith("PREFEVAL_"):
            monkeypatch.delenv(key)

    def create(**variables: str) -> dict[str, str]:
        environ = {
            "PREFEVAL_DATABASE_URL": f"sqlite:///{tmp_path / 'p.db'}",
            "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'm.db'}",
            **variables,
        }
        assert invoke(environ, "db", "upgrade").exit_code == 0
        assert invoke(environ, "study", "create", str(THESIS / "study.yaml")).exit_code == 0
        return environ

    return create
