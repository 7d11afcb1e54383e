"""Time MLflow logging takes per participant evaluation: today's path against issue 12's
baseline, in one process, and against the time of evaluate().

What it measures
    P participant evaluations (default 32) on the thesis sample: the three demonstration sets
    of examples/thesis/participants.jsonl, replicated under new participant ids, evaluated as
    one batch by ``evaluate()`` (default ``EvaluationConfig``; the thesis sample's tensor
    cache warmed by one untimed call first). Then logged the way a worker does it, each path
    in a fresh local SQLite store of its own in a temporary folder (removed at the end):

      baseline  the path issue 12 measured (192 ms per evaluation): service/tracking.py and
                service/figures.py of commit 752482e, read from git and loaded into this
                process: a batch parent run, a nested run per evaluation, get_run, log_batch,
                log_artifacts through a temporary folder and the reward figure of that commit;
      now       service.tracking as it is: one top-level run per evaluation made with its tags,
                one log_batch (params and metrics, the curve as step metrics), the dataset
                input, the artifacts (environment.json, demonstrations.json, arrays,
                evaluation.json, reward.png) written straight into the store's mlruns/, and a
                store in WAL mode;
      now, no figure  the same with the MDP given without its grid: what the figure costs;
      now, server     (--server) an ``mlflow server`` started here on a free localhost port,
                SQLite backend, artifacts served by it; stopped at the end.

    The paths take turns, --rounds times (default 3), each round a new batch of P runs in
    each store, so that the machine's load falls on all of them alike; a path's figure is the
    median over the rounds. The stores' first use (MLflow creates and migrates the database)
    and the experiment (and, for the baseline, the batch run) are made before timing.
    "vs baseline" is the path's time per evaluation over the baseline's, "CPU vs baseline" the
    same for this process's CPU time (a server path's CPU is mostly the server's, not counted);
    "ratio to evaluate()" its time for the batch over evaluate()'s for the same batch.

Rerun
    .venv/bin/python bench/mlflow_logging.py                     # 32 evaluations x 3 rounds, ~1 min
    .venv/bin/python bench/mlflow_logging.py --server            # + an mlflow server
    .venv/bin/python bench/mlflow_logging.py --participants 96 --rounds 5
    Needs git and this repository's history for the baseline (--no-baseline skips it).
    Output goes to stdout and bench/results/mlflow_logging[-quick].txt (--out, --no-save).
    --quick: 9 evaluations, 2 rounds. --threads (default 1) as in the other benchmarks.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--participants", type=int, default=None, help="evaluations in the batch (default 32, quick 9)")
    p.add_argument("--quick", action="store_true", help="9 evaluations, 2 rounds")
    p.add_argument("--rounds", type=int, default=None, help="turns each path takes (default 3, quick 2)")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline path (no git history)")
    p.add_argument("--server", action="store_true", help="also against an mlflow server started here")
    p.add_argument("--server-start-timeout", type=float, default=90.0, help="seconds to wait for the server to answer")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.participants is None:
        args.participants = 9 if args.quick else 32
    if args.rounds is None:
        args.rounds = 2 if args.quick else 3
    if args.participants < 1 or args.rounds < 1:
        p.error("--participants and --rounds must be positive")
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import dataclasses  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from _common import REPO_ROOT, Tee, machine_header, results_path, table  # noqa: E402

from prefeval.demonstrations import read_demonstration_file, resolve_batch  # noqa: E402
from prefeval.environments import load_environment, load_spec, spec_hash  # noqa: E402
from prefeval.evaluation import EvaluationConfig, evaluate  # noqa: E402
from service.render.figures import RewardFigure  # noqa: E402
from service.sync import with_figures  # noqa: E402
from service.tracking import RunInput, Tracker, TrackingUnavailable  # noqa: E402
from tests.harness import Process, free_port  # noqa: E402

THESIS = REPO_ROOT / "examples" / "thesis"
STUDY = "bench-mlflow-logging"
BASELINE_COMMIT = "752482e"
"""The commit whose logging issue 12 measured (192 ms per evaluation, 131 ms of it the figure)."""


def participant_sets(mdp, n: int):
    """n demonstration sets, raw and resolved: the thesis sets, replicated under new participant ids."""
    base = read_demonstration_file(THESIS / "participants.jsonl")
    raw = [dataclasses.replace(base[i % len(base)], participant=f"{base[i % len(base)].participant}-{i + 1:03d}")
           for i in range(n)]
    return raw, resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=False)


def baseline_modules() -> tuple[types.ModuleType, types.ModuleType]:
    """(tracking, figures) of BASELINE_COMMIT, loaded from git into this process; the old
    tracking module imports the old figure module."""
    def source(path: str) -> str:
        return subprocess.run(
            ["git", "show", f"{BASELINE_COMMIT}:{path}"], cwd=REPO_ROOT, capture_output=True, text=True, check=True
        ).stdout

    figures = types.ModuleType("_baseline_figures")
    figures.__file__ = f"{BASELINE_COMMIT}:service/figures.py"
    sys.modules[figures.__name__] = figures  # dataclasses and typing look modules up by name
    exec(compile(source("service/figures.py"), figures.__file__, "exec"), figures.__dict__)
    text = source("service/tracking.py")
    assert "from service.figures import" in text
    tracking = types.ModuleType("_baseline_tracking")
    tracking.__file__ = f"{BASELINE_COMMIT}:service/tracking.py"
    sys.modules[tracking.__name__] = tracking
    exec(compile(text.replace("from service.figures import", "from _baseline_figures import"), tracking.__file__, "exec"),
         tracking.__dict__)
    return tracking, figures


class LoggingPath:
    """One way of logging: a tracker on its own store, and how it logs a batch."""

    def __init__(self, name: str, tracker, log_batch, mdp) -> None:
        self.name, self.tracker, self.log_batch, self.mdp = name, tracker, log_batch, mdp
        self.per_evaluation: list[float] = []
        self.cpu_per_evaluation: list[float] = []
        """This process's CPU time per evaluation: what the load of other processes changes least."""


def now_path(name: str, uri: str, mdp, make_items, demonstrations) -> LoggingPath:
    tracker = Tracker(tracking_uri=uri, timeout_seconds=30)
    experiment_id = tracker.experiment_id(study=STUDY, description="bench/mlflow_logging.py")

    def log_batch(tag: str) -> None:
        items = make_items(tag)
        run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, items=items)
        drawn = with_figures(items, mdp, demonstrations)  # as sync draws them
        tracker.log_evaluation_runs(runs=list(zip(run_ids, drawn)))

    return LoggingPath(name, tracker, log_batch, mdp)


def baseline_path(uri: str, mdp, evaluations, environment_hash: str, config: dict, tracking) -> LoggingPath:
    tracker = tracking.Tracker(tracking_uri=uri, timeout_seconds=30)
    experiment_id = tracker.experiment_id(study=STUDY)

    def log_batch(tag: str) -> None:
        items = [
            tracking.RunInput(evaluation=e, evaluation_id=i + 1, environment_hash=environment_hash, config=config,
                              batch_id=f"baseline-{tag}")
            for i, e in enumerate(evaluations)
        ]
        parent = tracker.batch_run(experiment_id=experiment_id, batch_id=items[0].batch_id, study=STUDY, n_sets=len(items))
        run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items)
        tracker.log_evaluation_runs(runs=list(zip(run_ids, items)), mdp=mdp)

    return LoggingPath(f"baseline ({BASELINE_COMMIT})", tracker, log_batch, mdp)


def start_server(folder: Path, timeout: float) -> tuple[Process, str, float]:
    """An mlflow server on a free localhost port with a SQLite backend, in its own process
    group (so that stopping it stops its workers); returns it, its URI and its start-up time."""
    port = free_port()
    mlflow_cli = Path(sys.executable).with_name("mlflow")
    server = Process(log=folder / "server.log", cwd=folder)
    server.spawn([
        str(mlflow_cli) if mlflow_cli.exists() else "mlflow", "server",
        "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
        "--backend-store-uri", f"sqlite:///{folder / 'server.db'}",
        "--artifacts-destination", str(folder / "server-artifacts"),
    ])
    uri = f"http://127.0.0.1:{port}"
    begin = time.perf_counter()
    probe = Tracker(tracking_uri=uri, timeout_seconds=5)
    while True:
        try:
            probe.check()  # the server migrates its new database before it answers
            return server, uri, time.perf_counter() - begin
        except TrackingUnavailable:
            if server.poll() is not None or time.perf_counter() - begin > timeout:
                server.stop(timeout=15)
                raise SystemExit(f"mlflow server did not start within {timeout:.0f} s:\n{server.tail()}") from None
            time.sleep(0.5)


def figure_time(figure_class, mdp, evaluations) -> float:
    """Seconds per render of reward.png, the figure already built."""
    figure = figure_class(mdp)
    figure.render(evaluations[0])
    begin = time.perf_counter()
    for e in evaluations:
        figure.render(e)
    return (time.perf_counter() - begin) / len(evaluations)


def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out(f"bench/mlflow_logging.py: MLflow logging of {args.participants} thesis-sample evaluations, {args.rounds} rounds")
    out(machine_header())
    import matplotlib
    import mlflow

    out(f"mlflow {mlflow.__version__}, matplotlib {matplotlib.__version__}; threads {args.threads}")
    out("")

    mdp = load_environment(THESIS / "environment.yaml")
    config = EvaluationConfig()
    raw, sets = participant_sets(mdp, args.participants)
    begin = time.perf_counter()
    evaluate(mdp=mdp, demonstrations=sets[:1], config=config)  # warms torch and the MDP's tensor cache
    t_cold = time.perf_counter() - begin
    begin = time.perf_counter()
    evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config)
    t_evaluate = time.perf_counter() - begin
    n = len(evaluations)
    out(f"  evaluate(): {t_evaluate:.2f} s for {n} evaluations ({t_evaluate / n * 1e3:.1f} ms each); "
        f"the process's first evaluate() of one set took {t_cold:.2f} s")

    spec = load_spec(THESIS / "environment.yaml")
    environment_hash = spec_hash(spec)
    batch_id = "bench-" + os.urandom(6).hex()

    def make_items(tag: str):
        return [
            RunInput(evaluation=e, evaluation_id=i + 1, environment_hash=environment_hash, config=config.to_dict(),
                     batch_id=f"{batch_id}-{tag}", set_hash=r.content_hash(), demonstrations=r.to_json(),
                     environment=spec)
            for i, (e, r) in enumerate(zip(evaluations, raw, strict=True))
        ]

    drawn = [s.trajectories for s in sets]  # what sync draws: the resolved form stored on each set's row
    baseline = None if args.no_baseline else baseline_modules()
    figures = {"now": figure_time(RewardFigure, mdp, evaluations)}
    if baseline is not None:
        figures["baseline"] = figure_time(baseline[1].RewardFigure, mdp, evaluations)
    out("  reward.png alone: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in figures.items()) + " per evaluation")

    folder = Path(tempfile.mkdtemp(prefix="prefeval-bench-mlflow-"))
    cwd = os.getcwd()
    server = None
    paths: list[LoggingPath] = []
    try:
        os.chdir(folder)  # the baseline's local store puts its artifacts in ./mlruns
        if baseline is not None:
            paths.append(baseline_path(f"sqlite:///{folder / 'baseline.db'}", mdp, evaluations, environment_hash,
                                       config.to_dict(), baseline[0]))
        paths.append(now_path("now", f"sqlite:///{folder / 'now' / 'mlflow.db'}", mdp, make_items, drawn))
        no_grid = dataclasses.replace(mdp, cells=None, grid_shape=None)
        plain = f"sqlite:///{folder / 'plain' / 'mlflow.db'}"
        paths.append(now_path("now, no figure", plain, no_grid, make_items, drawn))
        if args.server:
            server, uri, startup = start_server(folder, args.server_start_timeout)
            out(f"  mlflow server answered after {startup:.1f} s")
            paths.append(now_path("now, server (sqlite backend)", uri, mdp, make_items, drawn))
        for path in paths:  # the first batch of each store pays its first writes: untimed
            path.log_batch("warm-up")
        for round_ in range(args.rounds):
            for path in paths:
                begin, cpu = time.perf_counter(), time.process_time()
                path.log_batch(f"r{round_}")
                path.per_evaluation.append((time.perf_counter() - begin) / n)
                path.cpu_per_evaluation.append((time.process_time() - cpu) / n)
            out(f"  round {round_ + 1}: " + ", ".join(f"{p.name} {p.per_evaluation[-1] * 1e3:.1f} ms" for p in paths)
                + f"; load {os.getloadavg()[0]:.2f}")
    finally:
        os.chdir(cwd)
        if server is not None:
            server.stop(timeout=15)
        shutil.rmtree(folder, ignore_errors=True)

    base = statistics.median(paths[0].per_evaluation) if baseline is not None else None
    base_cpu = statistics.median(paths[0].cpu_per_evaluation) if baseline is not None else None
    rows = []
    for path in paths:
        median = statistics.median(path.per_evaluation)
        rows.append([
            path.name, f"{median * 1e3:.1f}", f"{min(path.per_evaluation) * 1e3:.1f}",
            f"{statistics.median(path.cpu_per_evaluation) * 1e3:.1f}",
            f"{median / base:.3f}" if base else "-",
            f"{statistics.median(path.cpu_per_evaluation) / base_cpu:.3f}" if base_cpu else "-",
            f"{median * n / t_evaluate:.2f}x",
        ])
    out("")
    out(table(["path", "ms per evaluation (median)", "min", "CPU ms", "vs baseline", "CPU vs baseline",
               "ratio to evaluate()"], rows))
    out(f"  evaluate(): {t_evaluate / n * 1e3:.1f} ms per evaluation (batch of {n}); reward.png alone: "
        + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in figures.items()))
    out("  per evaluation: runs made, params, metrics, curve, dataset input, artifacts and figure, run finished")
    out(f"  load average at the end {os.getloadavg()[0]:.2f} (other processes slow every timing; the paths took turns)")
    out.save(results_path("mlflow_logging", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
