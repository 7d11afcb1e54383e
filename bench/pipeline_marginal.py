"""What one more participant costs the embedded pipeline over bare ``evaluate`` (issue 22).

What it measures
    In one process, for N = --small and --large simulated thesis-sample participants (the
    teachers of examples/thesis/teachers.yaml, repeated to N), the wall and CPU time of
      evaluate  ``prefeval.evaluation.evaluate`` over the N sets, the study's settings and its
                stored solution: what ``prefeval evaluate`` does past reading its files;
      pipeline  ``service.submission.submit_and_publish`` of the same N sets to a fresh study
                on a fresh SQLite database and local MLflow store in the embedded mode (no
                broker): what ``prefeval submit --wait`` does past reading its files. Checking
                and storing the batch, learning in chunks, storing each result, its MLflow run
                and its figure.
      MLflow floor  the three MLflow calls every run needs, on a fresh local store of the same
                kind (the Tracker's, WAL mode), for the runs the pipeline path just logged, read
                back from its store untimed: ``create_run`` with the run's tags, one
                ``log_batch`` with its params and every metric value (the curve's steps
                included), ``set_terminated``. No figure, no artifact, no dataset input, no SQL:
                what MLflow's own store costs to hold these values, the floor under the
                pipeline's overhead for as long as every result goes to MLflow.
    The marginal cost of a participant is (t(large) − t(small)) / (large − small) per path, so
    what does not grow with N (a study's set-up, the solution, imports, the first MLflow
    calls) cancels; the pipeline's overhead is its marginal cost minus evaluate's. The paths
    take turns over --rounds rounds, each round with new databases; the table keeps each
    round's figures and the median. The target (issue 22): an overhead of at most 30 ms.

    --profile: one more pipeline run at --large under cProfile, its time split by where the
    functions come from (prefeval's learning, SQL, MLflow, matplotlib, the rest).

Rerun
    .venv/bin/python bench/pipeline_marginal.py
    .venv/bin/python bench/pipeline_marginal.py --small 16 --large 64 --rounds 3 --profile
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (the repository on sys.path)
import yaml
from _common import REPO_ROOT, Tee, machine_header, results_path, table

EXAMPLES = REPO_ROOT / "examples" / "thesis"


def simulated_sets(n: int, seed: int) -> list:
    """n raw demonstration sets of the thesis sample's simulated teachers."""
    from prefeval.environments import load_environment, load_spec
    from prefeval.simulation import parse_teachers, simulate

    entries = yaml.safe_load((EXAMPLES / "teachers.yaml").read_text())
    per_entry = -(-n // len(entries))
    teachers = parse_teachers(data=[{**e, "participants": per_entry} for e in entries])
    spec = load_spec(EXAMPLES / "environment.yaml")
    simulation = simulate(spec=spec, teachers=teachers, seed=seed, mdp=load_environment(EXAMPLES / "environment.yaml"))
    return list(simulation.sets)[:n]


class Scratch:
    """A fresh SQLite database and MLflow store with the thesis study, embedded mode."""

    def __init__(self, name: str) -> None:
        from service.context import Context
        from service.store.db import database, upgrade
        from service.studies import create_study, load_study_file
        from tests.samples import make_settings

        self.folder = Path(tempfile.mkdtemp(prefix=f"bench-marginal-{name}-"))
        settings, _ = make_settings(self.folder)
        upgrade(settings)
        self.context = Context(settings=settings, database=database(settings))
        self.study = dataclasses.replace(load_study_file(EXAMPLES / "study.yaml"), name=name)
        create_study(self.context.database, self.study)

    def close(self) -> None:
        self.context.database.engine.dispose()
        shutil.rmtree(self.folder, ignore_errors=True)


def timed(call) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    call()
    return time.perf_counter() - wall, time.process_time() - cpu


def evaluate_path(scratch: Scratch, sets: list) -> tuple[float, float]:
    from sqlalchemy import select

    from prefeval.demonstrations import resolve_batch
    from prefeval.evaluation import evaluate
    from service.store.models import Study
    from service.studies import config_of, mdp_of, solution_of

    with scratch.context.database.reading() as session:  # what a worker reads of the study
        study = session.execute(select(Study).where(Study.name == scratch.study.name)).scalar_one()
        assert study.solution is not None  # create_study solved it
        mdp, solution, config = mdp_of(study.environment), solution_of(study.solution), config_of(study)
    resolved = resolve_batch(mdp=mdp, raw_sets=sets)
    return timed(lambda: evaluate(mdp=mdp, demonstrations=resolved, config=config, solution=solution))


def pipeline_path(scratch: Scratch, sets: list) -> tuple[float, float]:
    from service.submission import submit_and_publish

    def run() -> None:
        submitted = submit_and_publish(scratch.context, study=scratch.study.name, raw_sets=sets, source="bench")
        if len(submitted.new_job_ids) != len(sets):
            raise RuntimeError(f"{len(sets)} sets made {len(submitted.new_job_ids)} new jobs")

    return timed(run)


def logged_runs(scratch: Scratch) -> list[dict]:
    """The MLflow runs the pipeline logged into ``scratch``'s store: run name, the tags it was
    made with (not those MLflow adds), params and every metric value (each curve's steps)."""
    from mlflow.entities import Param, RunTag

    from service.tracking import Tracker

    client = Tracker(tracking_uri=scratch.context.settings.tracking_uri)._client
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs = []
    for run in client.search_runs(experiments, max_results=50_000):
        metrics = [m for key in run.data.metrics for m in client.get_metric_history(run.info.run_id, key)]
        runs.append({
            "name": run.info.run_name,
            "tags": [RunTag(k, v) for k, v in run.data.tags.items() if k not in MLFLOW_ADDED_TAGS],
            "params": [Param(k, v) for k, v in run.data.params.items()],
            "metrics": metrics,
        })
    return runs


MLFLOW_ADDED_TAGS = {"mlflow.runName", "mlflow.user", "mlflow.source.name", "mlflow.source.type"}


def mlflow_floor_path(scratch: Scratch, runs: list[dict]) -> tuple[float, float]:
    from service.tracking import Tracker

    client = Tracker(tracking_uri=scratch.context.settings.tracking_uri)._client  # the Tracker's store set-up
    experiment = client.create_experiment("floor")

    def run() -> None:
        for logged in runs:
            made = client.create_run(experiment, run_name=logged["name"], tags={t.key: t.value for t in logged["tags"]})
            client.log_batch(made.info.run_id, metrics=logged["metrics"], params=logged["params"])
            client.set_terminated(made.info.run_id, status="FINISHED")

    return timed(run)


def stored_once(scratch: Scratch, n: int) -> None:
    """Every set evaluated once and logged to MLflow once: the pipeline did its whole work."""
    from sqlalchemy import text

    with scratch.context.database.engine.connect() as c:
        evaluations = c.execute(text("SELECT count(*), count(mlflow_run_id) FROM evaluations")).one()
    if tuple(evaluations) != (n, n):
        raise RuntimeError(f"{n} sets gave {evaluations[0]} evaluations, {evaluations[1]} in MLflow")


PHASES = (  # (what, file, function): cumulative time, each call counted once
    ("check the batch", "service/inputs.py", "check_demonstration_sets"),
    ("store the batch", "service/jobs.py", "submit_batch"),
    ("claim the jobs", "service/jobs.py", "claim_jobs"),
    ("learn (prefeval.evaluation.evaluate)", "prefeval/evaluation.py", "evaluate"),
    ("store the results", "service/jobs.py", "finish_jobs"),
    ("log to MLflow, figures included", "service/sync.py", "sync_evaluations"),
    ("  of it, draw the figures", "service/sync.py", "with_figures"),
)


def phases(stats: pstats.Stats) -> list[tuple[str, float]]:
    """Cumulative seconds of each phase's function, over every call of it."""
    seconds = []
    for what, filename, function in PHASES:
        seconds.append((what, sum(
            ct for (file, _line, name), (_cc, _nc, _tt, ct, _callers) in stats.stats.items()  # type: ignore[attr-defined]
            if name == function and file.endswith(filename)
        )))
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--small", type=int, default=16, help="participants of the small batch (default 16)")
    parser.add_argument("--large", type=int, default=64, help="participants of the large batch (default 64)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, each path once per size (default 3)")
    parser.add_argument("--profile", action="store_true", help="cProfile one more pipeline run at --large")
    parser.add_argument("--out", help="where to save the output (under bench/results/)")
    parser.add_argument("--no-save", action="store_true")
    args = parser.parse_args()
    if not 0 < args.small < args.large or args.rounds < 1:
        parser.error("need 0 < --small < --large and --rounds >= 1")
    import torch

    torch.set_num_threads(1)
    out = Tee()
    out(machine_header())
    sets = {n: simulated_sets(n, seed=n) for n in (args.small, args.large)}
    warm = Scratch("warm-up")  # imports, numba's cache, MLflow's first calls: not counted
    pipeline_path(warm, sets[args.small][:2])
    warm.close()
    paths = ("evaluate", "pipeline", "MLflow floor")
    rows, marginal = [], {path: [] for path in paths}
    for round_ in range(args.rounds):
        times: dict[tuple[str, int], tuple[float, float]] = {}
        logged: dict[int, list[dict]] = {}
        for n in (args.small, args.large):
            for path, run in (("evaluate", evaluate_path), ("pipeline", pipeline_path)):
                scratch = Scratch(f"r{round_}-{path}-{n}")
                try:
                    times[path, n] = run(scratch, sets[n])
                    if path == "pipeline":
                        stored_once(scratch, n)
                        logged[n] = logged_runs(scratch)
                finally:
                    scratch.close()
        for n in (args.small, args.large):
            scratch = Scratch(f"r{round_}-floor-{n}")
            try:
                times["MLflow floor", n] = mlflow_floor_path(scratch, logged[n])
            finally:
                scratch.close()
        for path in paths:
            (w_small, c_small), (w_large, c_large) = times[path, args.small], times[path, args.large]
            per = ((w_large - w_small) / (args.large - args.small), (c_large - c_small) / (args.large - args.small))
            marginal[path].append(per)
            rows.append([
                str(round_ + 1), path, f"{w_small:.2f}", f"{w_large:.2f}", f"{per[0] * 1e3:.1f}", f"{per[1] * 1e3:.1f}",
            ])
        out(f"  round {round_ + 1}: pipeline − evaluate = "
            f"{(marginal['pipeline'][-1][0] - marginal['evaluate'][-1][0]) * 1e3:.1f} ms a participant (wall)")
    out("")
    out(table(["round", "path", f"{args.small} sets s", f"{args.large} sets s", "ms / participant", "CPU ms / participant"], rows))
    median = {p: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for p, v in marginal.items()}
    overhead = median["pipeline"][0] - median["evaluate"][0]
    out("")
    out(f"median marginal cost: evaluate {median['evaluate'][0] * 1e3:.1f} ms, pipeline {median['pipeline'][0] * 1e3:.1f} ms "
        f"a participant (CPU {median['evaluate'][1] * 1e3:.1f} and {median['pipeline'][1] * 1e3:.1f} ms)")
    out(f"target (issue 22): the pipeline's overhead at most 30 ms a participant: {overhead * 1e3:.1f} ms -> "
        + ("MET" if overhead <= 0.030 else "NOT MET"))
    out(f"MLflow's floor (create_run, log_batch, set_terminated of the same runs): {median['MLflow floor'][0] * 1e3:.1f} ms "
        f"a participant (CPU {median['MLflow floor'][1] * 1e3:.1f} ms), "
        f"{median['MLflow floor'][0] / overhead:.0%} of the overhead")
    if args.profile:
        scratch = Scratch("profiled")
        profiler = cProfile.Profile()
        try:
            profiler.enable()
            pipeline_path(scratch, sets[args.large])
            profiler.disable()
        finally:
            scratch.close()
        stats = pstats.Stats(profiler)
        total = stats.total_tt  # type: ignore[attr-defined]
        out("")
        out(f"where one pipeline run of {args.large} participants spends its time (cProfile, cumulative; "
            f"{total:.2f} s in all, profiled):")
        out(table(["phase", "s", "ms / participant", "share"], [
            [what, f"{s:.2f}", f"{s / args.large * 1e3:.1f}", f"{s / total:.0%}"] for what, s in phases(stats)
        ], align="lrrr"))
    out.save(results_path("pipeline_marginal", False, args.out, args.no_save))


if __name__ == "__main__":
    main()
