"""The reading commands start without the heavy libraries: ``config``, ``status``, ``results``,
``study list``, ``study show`` and ``report`` run (each in a fresh interpreter, against a small
SQLite study with three evaluated participants) and never import torch or MLflow."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.store.db import Database, upgrade
from service.studies import create_study, load_study_file
from tests.harness import command_environment
from tests.samples import ROOT, STUDY_FILE, evaluations_for, make_settings, thesis_sets

HEAVY = ("torch", "mlflow")
# The command runs as `prefeval` does; at exit (sys.exit included) it prints what it imported.
WRAPPER = (
    "import atexit, json, sys\n"
    "atexit.register(lambda: sys.stderr.write('MODULES ' + json.dumps(sorted(set(sys.modules))) + '\\n'))\n"
    "sys.argv = ['prefeval', *sys.argv[1:]]\n"
    "from cli.main import main\n"
    "main()\n"
)


@pytest.fixture(scope="module")
def evaluated_study(tmp_path_factory):
    """(environment, study name): a SQLite study whose three participants are evaluated."""
    folder = tmp_path_factory.mktemp("fast-start")
    settings, environ = make_settings(folder)
    upgrade(settings)
    db = Database(settings)
    try:
        study, _ = create_study(db, load_study_file(STUDY_FILE))
        submitted = submit_batch(db, study=study.name, raw_sets=thesis_sets())
        claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
        finish_jobs(db, claim=claim, evaluations=evaluations_for(db, study.name, claim))
    finally:
        db.dispose()
    return command_environment(environ), study.name


def run_command(env: dict[str, str], *args: str) -> tuple[subprocess.CompletedProcess, set[str]]:
    result = subprocess.run(
        [sys.executable, "-c", WRAPPER, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=180
    )
    lines = [line for line in result.stderr.splitlines() if line.startswith("MODULES ")]
    assert lines, result.stderr
    return result, set(json.loads(lines[-1][len("MODULES "):]))


@pytest.mark.parametrize(
    "args",
    [
        ("config",),
        ("config", "--json"),
        ("status", "{study}"),
        ("status", "{study}", "--json"),
        ("results", "{study}"),
        ("results", "{study}", "--format", "json"),
        ("results", "{study}", "--format", "csv"),
        ("study", "list"),
        ("study", "show", "{study}"),
        ("report", "{study}", "--json"),
    ],
    ids=" ".join,
)
def test_reading_commands_import_neither_torch_nor_mlflow(evaluated_study, args):
    env, name = evaluated_study
    result, modules = run_command(env, *(a.format(study=name) for a in args))
    assert result.returncode == 0, result.stderr
    assert not [m for m in HEAVY if m in modules], f"{args} imported {[m for m in HEAVY if m in modules]}"
    if args[0] == "results" and "json" in args:  # the command did its work: every participant, one line each
        text = result.stdout.strip()  # one JSON array, or JSON Lines
        rows = json.loads(text) if text.startswith("[") else [json.loads(line) for line in text.splitlines()]
        assert sorted(r["participant"] for r in rows) == sorted(s.participant for s in thesis_sets())


def test_the_wrapper_sees_torch_when_a_command_needs_it(evaluated_study):
    """The check above can fail: a command that learns (solve) does import torch."""
    env, _ = evaluated_study
    result, modules = run_command(env, "solve", "--env", str(ROOT / "examples" / "thesis" / "environment.yaml"))
    assert result.returncode == 0, result.stderr
    assert "torch" in modules
