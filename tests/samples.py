"""What the tests share that is not a fixture: the thesis sample in its forms, and small checks.

Plain functions and constants, so that no test module imports another (a test module's
import runs its collection again under a second name).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import yaml
from click.testing import CliRunner, Result
from sqlalchemy import func, select

ROOT = Path(__file__).resolve().parents[1]
THESIS = ROOT / "examples" / "thesis"
STUDY_FILE = THESIS / "study.yaml"
THESIS_SETS = [json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines()]
"""P01, P02, P03 as the JSON objects a client posts."""
POSTGRES = os.environ.get("PREFEVAL_TEST_POSTGRES", "postgresql://postgres@127.0.0.1:5432")
REDIS = os.environ.get("PREFEVAL_TEST_REDIS", "redis://127.0.0.1:6379")
ADMIN = "admin-secret-for-tests"


def unterminated_escapes(pairs: int) -> bytes:
    """Issue 19's hostile body: an unterminated string of escaped quotes (each ``"`` was a new
    start for the old nesting regex, quadratic)."""
    return b'{"participant": "' + b'\\"' * pairs


def thesis_batch(count: int) -> bytes:
    """A legal batch body: ``count`` participants of 100 thesis-map trajectories each."""
    one = [{"actions": ["Down", "Up", "Right", "Left"]}] * 100
    return json.dumps([{"participant": f"p{i}", "trajectories": one} for i in range(count)]).encode()


def make_settings(tmp_path: Path, **overrides):
    """Settings for a test: everything under tmp_path unless overridden (environment variable
    names). The MLflow store there starts as a copy of an initialised one (``mlflow_store``)."""
    from service.settings import Settings

    environ = {
        "PREFEVAL_DATABASE_URL": f"sqlite:///{tmp_path / 'prefeval.db'}",
        "MLFLOW_TRACKING_URI": mlflow_store(tmp_path / "mlflow.db"),
        "PREFEVAL_QUEUE": f"test-{uuid.uuid4().hex[:8]}",
    }
    environ.update({k: str(v) for k, v in overrides.items()})
    return Settings.from_env(environ, cwd=tmp_path), environ


_templates: dict[str, Path] = {}


def _template_folder() -> Path:
    if "folder" not in _templates:
        _templates["folder"] = Path(tempfile.mkdtemp(prefix="prefeval-test-templates-"))
        atexit.register(shutil.rmtree, _templates["folder"], True)
    return _templates["folder"]


def mlflow_store(path: Path) -> str:
    """``sqlite:///path``, an MLflow store at its schema's head: a copy of one made once per
    process. MLflow creates a new store by running its own ~50 migrations (seconds); a test
    of ours needs the store, not its creation. Experiments name their artifact location
    themselves (service.tracking), so nothing in the copy points at the template."""
    if "mlflow" not in _templates:
        from mlflow.tracking import MlflowClient

        template = _template_folder() / "mlflow.db"
        MlflowClient(tracking_uri=f"sqlite:///{template}").search_experiments()
        _templates["mlflow"] = template
    if not path.exists():
        shutil.copyfile(_templates["mlflow"], path)
    return f"sqlite:///{path}"


def thesis_sets(prefix: str = "P", copies: int = 1):
    """The thesis participants as parsed sets, ``copies`` times over with distinct ids."""
    from prefeval.demonstrations import read_demonstration_file

    base = read_demonstration_file(THESIS / "participants.jsonl")
    return [
        dataclasses.replace(s, participant=f"{prefix}{k}-{s.participant}", source=None)
        for k in range(copies)
        for s in base
    ]


def study_document(name: str = "thesis-sample", **extra) -> dict:
    """The thesis study as the API's POST /studies body."""
    return {
        "name": name,
        "environment": yaml.safe_load((THESIS / "environment.yaml").read_text()),
        "reward_observability": "full",
        **extra,
    }


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def row_counts(db) -> dict[str, int]:
    """Rows per table: what "nothing was written" is checked against."""
    from service.store.models import Base

    with db.reading() as session:
        return {
            name: session.scalar(select(func.count()).select_from(table))
            for name, table in Base.metadata.tables.items()
        }


def evaluations_for(db, name: str, claim):
    """The evaluations of a claim's jobs, computed in this process from the stored study."""
    from prefeval.demonstrations import resolve_batch
    from prefeval.evaluation import evaluate
    from service.store.models import Study
    from service.studies import mdp_of, solution_of

    with db.reading() as session:
        row = session.scalar(select(Study).where(Study.name == name))
        mdp, solution = mdp_of(row.environment), solution_of(row.solution)
    sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs], pad_with_stay=False)
    return evaluate(mdp=mdp, demonstrations=sets, solution=solution)


def invoke(environ: dict[str, str], *args: str) -> Result:
    """``prefeval ARGS`` in this process, with ``environ`` as its environment."""
    from cli.main import cli

    return CliRunner().invoke(cli, list(args), env=environ, catch_exceptions=False)


def submit_conditions(environ: dict[str, str], folder: Path) -> None:
    """The thesis study with two conditions: A, 5 participants like P01; B, 3 like P02 and 2
    optimal (like P03), each with ``metadata.condition``."""
    p01, p02, p03 = THESIS_SETS
    like = [("A", p01)] * 5 + [("B", p02)] * 3 + [("B", p03)] * 2
    sets = [
        {**base, "participant": f"{condition}-{i:02d}", "metadata": {"condition": condition}}
        for i, (condition, base) in enumerate(like)
    ]
    path = folder / "conditions.jsonl"
    path.write_text("\n".join(json.dumps(s) for s in sets))
    assert invoke(environ, "submit", "thesis-sample", str(path)).exit_code == 0


SIMULATED_TEACHERS = [
    {"kind": "optimal", "participants": 80, "demonstrations": 1},
    {"kind": "thesis", "name": "thesis-15", "participants": 40, "demonstrations": 1, "threshold": 15,
     "prefer": ["dime", "quarter", "nickel"]},
    {"kind": "quits", "participants": 40, "demonstrations": 1, "coins": 1},
    {"kind": "noisy", "participants": 40, "demonstrations": 2, "mistake_rate": 0.1},
]
"""200 simulated participants of the thesis study: adaptable (α 1 and 0.9) and unadaptable ones."""


def simulated_study(environ: dict[str, str], *, teachers=SIMULATED_TEACHERS, seed: int = 1) -> list:
    """The thesis study of ``environ`` (``thesis_study``'s) with ``prefeval simulate``'s
    participants, evaluated here and stored without MLflow (logging 200 runs takes longer than
    learning them); returns the simulated sets."""
    from prefeval.environments import load_spec
    from prefeval.simulation import parse_teachers, simulate
    from service.jobs import claim_jobs, finish_jobs, submit_batch
    from service.settings import Settings
    from service.store.db import Database

    simulation = simulate(spec=load_spec(THESIS / "environment.yaml"), teachers=parse_teachers(data=teachers),
                          seed=seed)
    sets = list(simulation.sets)
    settings = Settings.from_env(environ)
    db = Database(settings)
    try:
        submitted = submit_batch(db, study="thesis-sample", raw_sets=sets)
        claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings, worker="test:1")
        finish_jobs(db, claim=claim, evaluations=evaluations_for(db, "thesis-sample", claim))
    finally:
        db.dispose()
    return list(simulation.sets)


def analysis_row(verdict: str, alpha: float, *, condition: str, batch: str = "b1", case: str = "new_ties") -> dict:
    """One evaluation as the study statistics read it, on the thesis world (β 115/150)."""
    return {
        "participant": f"{condition}-{alpha}-{verdict}", "metadata": {"condition": condition}, "batch": batch,
        "verdict": verdict, "preference_case": case, "alpha": alpha, "beta": 115 / 150,
        "optimal_return": 150.0, "least_ideal_return": 115.0, "learned_return": 150 * alpha, "evd": 150 * (1 - alpha),
    }


# The thesis study with two conditions: A has 5 participants like P01 (α 0.9, adaptable); B has 3 like
# P02 (α 8/150, unadaptable) and 2 optimal ones (α 1, adaptable).
ANALYSIS_STUDY = [analysis_row("adaptable", 0.9, condition="A") for _ in range(5)] + [
    analysis_row("unadaptable", 8 / 150, condition="B") for _ in range(3)
] + [analysis_row("adaptable", 1.0, condition="B", batch="b2", case="tie_breaking") for _ in range(2)]


@contextlib.contextmanager
def serving(app) -> Iterator[str]:
    """The app served by a real uvicorn on a free port, in a thread; yields its base URL."""
    import threading
    import time

    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        yield f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)


def holds_in_a_round(measure, holds, *, what: str, rounds: int = 3):
    """The first of up to ``rounds`` measurements for which ``holds`` is true, for checks of
    time on a shared machine: what the check is after (quadratic work, a timing oracle) shows
    in every round, a burst of load in one at most. Fails naming every round's measurement."""
    seen = []
    for _ in range(rounds):
        seen.append(measure())
        if holds(seen[-1]):
            return seen[-1]
    raise AssertionError(f"{what} in every round: {seen}")
