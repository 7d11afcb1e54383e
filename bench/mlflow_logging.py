"""Time MLflow logging takes per participant evaluation, against the time of evaluate().

What it measures
    P participant evaluations (default 32) on the thesis sample: the three demonstration sets
    of examples/thesis/participants.jsonl, replicated under new participant ids, evaluated as
    one batch by ``evaluate()`` (default ``EvaluationConfig``; the thesis sample's tensor
    cache warmed by one untimed call first). Then logged the way a worker does it, with
    ``service.tracking.Tracker``:

      create  ``create_evaluation_runs``: one nested run per evaluation (one search request
              for runs an earlier attempt made, then one create_run each);
      log     ``log_evaluation_runs``: per run a get_run, one log_batch (params, tags,
              scalar metrics and the training curve as step metrics), the artifacts
              (learned_reward.npy, learned_policy.npy, evaluation.json and the reward.png
              figure) and set_terminated.

    Against, each in a fresh store in a temporary folder (removed at the end):
      sqlite              a local SQLite store (``sqlite:///…/mlflow.db``), artifacts on disk;
      sqlite, no figure   the same without reward.png (the MDP given without its grid), to
                          show what the figure costs;
      server              (--server) an ``mlflow server`` process started here on a free
                          localhost port, SQLite backend, artifacts served by it; stopped at
                          the end.
    The store's first use (MLflow creates and migrates the database) and the experiment and
    batch run are done before timing and reported apart. "ratio" is logging time over the
    time evaluate() took for the same batch in this process.

Rerun
    .venv/bin/python bench/mlflow_logging.py                     # 32 evaluations, sqlite, ~30 s
    .venv/bin/python bench/mlflow_logging.py --server            # + an mlflow server, ~1 min
    .venv/bin/python bench/mlflow_logging.py --participants 96 --server
    Output goes to stdout and bench/results/mlflow_logging[-quick].txt (--out, --no-save).
    --quick: 9 evaluations. --threads (default 1) as in the other benchmarks.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--participants", type=int, default=None, help="evaluations in the batch (default 32, quick 9)")
    p.add_argument("--quick", action="store_true", help="9 evaluations")
    p.add_argument("--server", action="store_true", help="also against an mlflow server started here")
    p.add_argument("--server-start-timeout", type=float, default=90.0, help="seconds to wait for the server to answer")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.participants is None:
        args.participants = 9 if args.quick else 32
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import dataclasses  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from _common import REPO_ROOT, Tee, machine_header, results_path, seconds, table  # noqa: E402

from prefeval.demonstrations import read_demonstration_file, resolve_batch  # noqa: E402
from prefeval.environments import load_environment, load_spec, spec_hash  # noqa: E402
from prefeval.evaluation import EvaluationConfig, evaluate  # noqa: E402
from service.figures import RewardFigure  # noqa: E402
from service.tracking import RunInput, Tracker, TrackingUnavailable  # noqa: E402
from tests.harness import Process, free_port  # noqa: E402

THESIS = REPO_ROOT / "examples" / "thesis"
STUDY = "bench-mlflow-logging"


def participant_sets(mdp, n: int):
    """n demonstration sets: the thesis sets, replicated under new participant ids."""
    base = resolve_batch(mdp=mdp, raw_sets=read_demonstration_file(THESIS / "participants.jsonl"), pad_with_stay=False)
    return [
        dataclasses.replace(base[i % len(base)], participant=f"{base[i % len(base)].participant}-{i + 1:03d}")
        for i in range(n)
    ]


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


def measure(name: str, uri: str, mdp, items, t_evaluate: float, out, *, setup: float | None = None) -> dict:
    """Create and log the batch on ``uri``; every figure in seconds."""
    begin = time.perf_counter()
    tracker = Tracker(tracking_uri=uri, timeout_seconds=30)  # a local store is made and migrated here
    tracker.check()
    first_use = time.perf_counter() - begin if setup is None else setup
    begin = time.perf_counter()
    experiment_id = tracker.experiment_id(study=STUDY)
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id=items[0].batch_id, study=STUDY, n_sets=len(items))
    t_parent = time.perf_counter() - begin
    begin = time.perf_counter()
    run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items)
    t_create = time.perf_counter() - begin
    begin = time.perf_counter()
    tracker.log_evaluation_runs(runs=list(zip(run_ids, items)), mdp=mdp)
    t_log = time.perf_counter() - begin
    n = len(items)
    row = {
        "store": name,
        "first_use": first_use,
        "parent": t_parent,
        "create": t_create / n,
        "log": t_log / n,
        "total": (t_create + t_log) / n,
        "batch": t_create + t_log,
        "ratio": (t_create + t_log) / t_evaluate,
    }
    out(f"  {name}: create {row['create'] * 1e3:.1f} ms + log {row['log'] * 1e3:.1f} ms per evaluation; "
        f"batch {row['batch']:.2f} s = {row['ratio']:.2f}x evaluate()")
    return row


def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out(f"bench/mlflow_logging.py: MLflow logging of {args.participants} thesis-sample evaluations vs evaluate()")
    out(machine_header())
    import matplotlib
    import mlflow

    out(f"mlflow {mlflow.__version__}, matplotlib {matplotlib.__version__}; threads {args.threads}")
    out("")

    mdp = load_environment(THESIS / "environment.yaml")
    config = EvaluationConfig()
    sets = participant_sets(mdp, args.participants)
    begin = time.perf_counter()
    evaluate(mdp=mdp, demonstrations=sets[:1], config=config)  # warms torch and the MDP's tensor cache
    t_cold = time.perf_counter() - begin
    begin = time.perf_counter()
    evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config)
    t_evaluate = time.perf_counter() - begin
    iterations = sum(e.iterations for e in evaluations) / len(evaluations)
    out(f"  evaluate(): {t_evaluate:.2f} s for {len(evaluations)} evaluations ({t_evaluate / len(evaluations) * 1e3:.1f} ms each; "
        f"{iterations:.0f} IRL iterations on average); the process's first evaluate() of one set took {t_cold:.2f} s")

    environment_hash = spec_hash(load_spec(THESIS / "environment.yaml"))
    batch_id = "bench-" + os.urandom(6).hex()

    def items_for(tag: str):
        return [
            RunInput(evaluation=e, evaluation_id=i + 1, environment_hash=environment_hash, config=config.to_dict(),
                     batch_id=f"{batch_id}-{tag}")
            for i, e in enumerate(evaluations)
        ]

    figure = RewardFigure(mdp)
    figure.render(evaluations[0])  # the first draw builds the figure
    begin = time.perf_counter()
    for e in evaluations:
        figure.render(e)
    t_figure = (time.perf_counter() - begin) / len(evaluations)
    out(f"  reward.png alone: {t_figure * 1e3:.1f} ms per evaluation (figure already built)")

    folder = Path(tempfile.mkdtemp(prefix="prefeval-bench-mlflow-"))
    cwd = os.getcwd()
    rows, server = [], None
    try:
        os.chdir(folder)  # MLflow's default artifact root for a local store is ./mlruns
        no_grid = dataclasses.replace(mdp, cells=None, grid_shape=None)
        rows.append(measure("sqlite", f"sqlite:///{folder / 'figures.db'}", mdp, items_for("a"), t_evaluate, out))
        rows.append(measure("sqlite, no figure", f"sqlite:///{folder / 'plain.db'}", no_grid, items_for("b"), t_evaluate, out))
        if args.server:
            server, uri, startup = start_server(folder, args.server_start_timeout)
            rows.append(measure("server (sqlite backend)", uri, mdp, items_for("c"), t_evaluate, out, setup=startup))
    finally:
        os.chdir(cwd)
        if server is not None:
            server.stop(timeout=15)
        shutil.rmtree(folder, ignore_errors=True)

    out("")
    out(
        table(
            ["store", "create ms/eval", "log ms/eval", "total ms/eval", f"batch of {args.participants} s", "ratio to evaluate()",
             "first use s", "experiment + batch run s"],
            [
                [r["store"], f"{r['create'] * 1e3:.1f}", f"{r['log'] * 1e3:.1f}", f"{r['total'] * 1e3:.1f}", seconds(r["batch"]),
                 f"{r['ratio']:.2f}x", seconds(r["first_use"]), seconds(r["parent"])]
                for r in rows
            ],
        )
    )
    out(f"  evaluate(): {t_evaluate:.2f} s for the batch ({t_evaluate / len(evaluations) * 1e3:.1f} ms per evaluation; "
        f"a process's first call, one set: {t_cold:.2f} s); reward.png alone: {t_figure * 1e3:.1f} ms per evaluation")
    out("  create: create_evaluation_runs; log: log_evaluation_runs (params, metrics, curve, artifacts, figure); per evaluation")
    out("  ratio: (create + log) of the batch / evaluate() of the batch, same process")
    out("  first use: the store's first request (a new database is created and migrated; for the server, its start-up)")
    out.save(results_path("mlflow_logging", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
