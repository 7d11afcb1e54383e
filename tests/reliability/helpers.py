"""What the fault tests share: study files, URLs through a proxy, and the checks of "once"."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from urllib.parse import urlsplit

from tests.reliability.servers import MlflowServer, TcpProxy
from tests.samples import THESIS


def through(proxy: TcpProxy, url: str) -> str:
    """The same URL with its host and port replaced by the proxy's (its address and port)."""
    parts = urlsplit(url)
    user = f"{parts.username}@" if parts.username else ""
    if parts.password:
        user = f"{parts.username}:{parts.password}@"
    return parts._replace(netloc=f"{user}{proxy.host}:{proxy.port}").geturl()


def study_file(folder: Path, name: str, irl: dict | None = None) -> Path:
    """A study on the thesis sample, named ``name``, with IRL settings overridden by ``irl``."""
    path = folder / f"{name}.yaml"
    text = f"name: {name}\nenvironment: {THESIS / 'environment.yaml'}\nreward_observability: full\n"
    if irl:
        text += "irl: {" + ", ".join(f"{k}: {v}" for k, v in irl.items()) + "}\n"
    path.write_text(text)
    return path


SLOW_IRL = {"iterations": 1500, "tolerance": 0.0}
"""No early stop: a chunk of the thesis sample learns for seconds, long enough to break things under it."""


def assert_once_each(p, jobs, n_sets: int) -> None:
    """Every job succeeded and every demonstration set has exactly one evaluation."""
    assert [j.state for j in jobs] == ["succeeded"] * n_sets, p.job_states()
    per_set = p.evaluations_per_set()
    assert sorted(per_set) == sorted(j.demonstration_set_id for j in jobs)
    assert set(per_set.values()) == {1}, per_set


def assert_one_run_each(server: MlflowServer, study: str, results: list[dict]) -> None:
    """One finished MLflow run per evaluation, the one whose id SQL holds."""
    runs = server.evaluation_runs(study)
    per_participant = Counter(r.data.tags.get("mlflow.runName") for r in runs)  # the run is named after it
    assert per_participant == Counter(r["participant"] for r in results), per_participant
    assert {r.info.run_id for r in runs} == {r["mlflow_run_id"] for r in results}
    assert all(r["in_mlflow"] for r in results)
    assert all(r.info.status == "FINISHED" and "alpha" in r.data.metrics for r in runs)
