"""Throughput of the study pipeline: jobs through the Celery queue to real workers, against the
same task code run in-process (the embedded mode).

What it measures
    Everything runs on the services of this machine: scratch PostgreSQL databases of its own
    (bench_qt_<pid> for the queue, bench_qt_<pid>_embedded for the embedded rows, so the
    workers' lease sweep never sees those; both dropped at the end), a Redis queue of its own
    (bench-<pid> on Redis db 13 unless --redis-url; its keys are deleted at the end), a local
    sqlite MLflow store in a temporary folder, and real worker processes (``prefeval worker
    --concurrency 1``, one per worker, stopped with SIGTERM). Jobs are submitted in this
    process through the service functions (``submit_batch`` then ``publish``), as
    ``prefeval submit`` does.

    1. Queue overhead. A 2-state ``kind: tabular`` MDP with ``irl: {iterations: 1}``, so
       learning costs next to nothing: N jobs (default 200, quick 48), one set each, published
       in chunks of 16 and of 1 (PREFEVAL_CHUNK_SIZE: the jobs one task takes) to 2 workers,
       and the same jobs in the embedded mode (no broker: ``publish`` runs every chunk here
       with ``Task.apply``, one after the other in this one process).
    2. End to end. The thesis study (examples/thesis/study.yaml, its default IRL settings), its
       3 participants replicated under new ids to P participants (default 64, quick 32), with
       2 workers, then with 1 worker (--no-one-worker skips it), and embedded. With the default
       chunk of 16 a batch of P sets is P / 16 tasks: fewer tasks than workers leave some idle.
    3. Lost jobs. A job is lost when a worker takes its message and claims nothing (the
       claim's SELECT ... FOR UPDATE SKIP LOCKED ran while ``publish`` was still marking the
       jobs published, after sending): the job stays queued with no message, and only the
       sweep republishes it, PREFEVAL_REQUEUE_AFTER_SECONDS (600 s) later. A try of a row
       that loses jobs is detected (3 s with jobs queued, none running, no message of the
       queue in Redis) and done again with a new study (--tries, default 3); the last try has
       its lost jobs published again by this script (marked * in the table). The probe
       submits --probe single-job batches (default 10, quick 6) to idle workers and counts
       the lost ones.

    Every job of every row logs to MLflow, as the workers always do. Times run from the
    submit (before ``submit_batch``) to the last job's ``finished_at`` ("to succeeded": the
    evaluation is committed in SQL) and to the last evaluation's ``logged_at`` ("to MLflow":
    its MLflow run is filled); rates use the latter. "learn" sums, over the chunks, claim ->
    commit (reading the study, IRL, storing), "MLflow" sums commit -> the chunk's runs logged;
    "busy" is (learn + MLflow) over (to MLflow x processes): the rest is queue, dispatch,
    submit and idle time. "CPU s" is the user + system CPU the job-running processes (the
    workers with their pool processes, or this process) used during the row: well under
    learn + MLflow means they waited, not computed; "CPU wait s" is the part of it they were
    runnable but had no core (/proc/<pid>/task/*/schedstat), the rest is blocking (locks,
    Postgres round trips, the disk). Ratios compare rows of this one run (machines are
    noisy).

    4. Against the baseline. The thesis row with --workers workers of --baseline (default
       752482e, the commit issue 12 measured at 10.2 participants/s), run in the same run, right
       after this tree's thesis row: that commit's own bench/queue_throughput.py, from a
       ``git archive`` of it in a temporary folder (its code first on the path of the script
       and of its workers), with a scratch database, Redis queue, MLflow store and workers of
       its own, and the same participants, chunk size and exactly-once check.
       "now / baseline" is this tree's participants/s over that one's; --no-baseline skips it.

    Before timing, each worker pool process and this process run a few jobs of each world, so
    no row pays for the first MLflow import and store set-up (reported as the warm-up).
    Each row checks, in SQL and in the MLflow store, that every set was evaluated exactly
    once: one job per set, succeeded at its first attempt, one evaluation per job and set,
    one MLflow run per evaluation. The script exits 1 when a row fails that check.

Rerun
    .venv/bin/python bench/queue_throughput.py --quick     # 48 jobs, 32 participants, 1-2.5 min
    .venv/bin/python bench/queue_throughput.py             # 200 jobs, 64 participants, 3.5-5 min
    .venv/bin/python bench/queue_throughput.py --chunk-sizes 16 --no-one-worker --participants 32
    .venv/bin/python bench/queue_throughput.py --chunk-sizes 16 --jobs 16 --no-one-worker --no-embedded --probe 0
                                                           # the thesis rows, now and at 752482e, ~3 min
    Needs PostgreSQL (--pg-url, default postgresql://postgres@127.0.0.1, a user that may create
    databases) and Redis (--redis-url, default redis://127.0.0.1:6379/13). The caller's
    PREFEVAL_* and MLFLOW_* variables are not used. Output goes to stdout and
    bench/results/queue_throughput[-quick].txt and .json (--out, --no-save); --keep leaves the
    database, the temporary folder (worker logs, MLflow store) and the Redis keys for a look.
"""

from __future__ import annotations

import argparse
import os
import sys

BASELINE_COMMIT = "752482e"
"""Issue 12's starting commit: 10.2 thesis participants/s with two workers, bound by MLflow logging."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="48 trivial jobs, 32 thesis participants, 6 probes")
    p.add_argument("--jobs", type=int, default=None, help="trivial jobs per row (default 200, quick 48)")
    p.add_argument("--participants", type=int, default=None, help="thesis participants per row (default 64, quick 32)")
    p.add_argument("--chunk-sizes", type=int, nargs="+", default=[16, 1], help="PREFEVAL_CHUNK_SIZE values of the trivial rows")
    p.add_argument("--thesis-chunk-size", type=int, default=16, help="PREFEVAL_CHUNK_SIZE of the thesis rows (the default)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (each --concurrency 1)")
    p.add_argument("--no-one-worker", action="store_true", help="skip the thesis row with one worker")
    p.add_argument("--no-embedded", action="store_true", help="skip the embedded rows")
    p.add_argument("--baseline", default=BASELINE_COMMIT, help="commit whose thesis row runs in the same run (default %(default)s)")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline commit's thesis row")
    p.add_argument("--tries", type=int, default=3, help="tries of a row while the queue loses jobs (the last is recovered)")
    p.add_argument("--probe", type=int, default=None, help="single-job batches of the lost-job probe (default 10, quick 6; 0 skips)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds one row may take before it counts as failed")
    p.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1", help="PostgreSQL server (no database)")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/13")
    p.add_argument("--keep", action="store_true", help="leave the database, temp folder and Redis keys")
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.jobs is None:
        args.jobs = 48 if args.quick else 200
    if args.participants is None:
        args.participants = 32 if args.quick else 64
    if args.probe is None:
        args.probe = 6 if args.quick else 10
    if args.workers < 1 or args.tries < 1 or args.jobs < 1 or args.participants < 1 or min(args.chunk_sizes) < 1:
        p.error("--workers, --tries, --jobs, --participants and --chunk-sizes must be positive")
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # one thread, as every worker pool process has (PREFEVAL_TORCH_THREADS)
    pin_threads(1)

import dataclasses  # noqa: E402
import json  # noqa: E402
import shlex  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from _common import REPO_ROOT, RESULTS_DIR, Tee, machine_header, results_path, seconds, table  # noqa: E402
from _pipeline import (  # noqa: E402
    cleanup_redis,
    create_database,
    drop_database,
    exactly_once,
    mlflow_runs,
    redis_keys,
    study_figures,
    study_id,
    wait_for_study,
)

from tests.harness import Worker, command_environment, run_queue_wait_seconds  # noqa: E402

EXAMPLES = REPO_ROOT / "examples"
TWO_STATES = {
    "kind": "tabular", "name": "bench-two-states", "n_states": 2, "actions": ["stay", "go"],
    "transitions": [[0, "stay", 0, 1.0, 0.0], [0, "go", 1, 1.0, 1.0], [1, "stay", 1, 1.0, 0.0], [1, "go", 0, 1.0, 0.0]],
    "start": 0, "horizon": 2,
}
TRIVIAL_TRAJECTORY = {"actions": ["go", "stay"]}


class Bench:
    """The scratch database, queue, MLflow store and workers of one run, and their clean-up."""

    def __init__(self, args, out: Tee) -> None:
        self.args, self.out = args, out
        self.tag = str(os.getpid())
        self.db_name = f"bench_qt_{self.tag}"
        self.embedded_db_name = f"bench_qt_{self.tag}_embedded"
        self.queue = f"bench-{self.tag}"
        self.folder = Path(tempfile.mkdtemp(prefix="prefeval-bench-queue-"))
        self.tracking_uri = f"sqlite:///{self.folder / 'mlflow.db'}"
        self.workers: list[Worker] = []
        self.stopped: list[Worker] = []
        self.settings_used: set = set()
        self.redis_before: set[bytes] = set()
        self.database_url: str | None = None
        self.embedded_database_url: str | None = None
        self.cleanup: dict = {}
        self.cwd = os.getcwd()

    # -- set-up --------------------------------------------------------------------------------
    def __enter__(self) -> Bench:
        try:
            return self._set_up()
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise

    def _set_up(self) -> Bench:
        self.redis_before = redis_keys(self.args.redis_url)
        self.database_url = create_database(self.args.pg_url, self.db_name)
        # The embedded rows get a database of their own: the workers' lease sweep republishes
        # queued jobs that were never published, which an embedded submit's jobs are until
        # their chunk's turn comes, and the workers would then run them too.
        self.embedded_database_url = create_database(self.args.pg_url, self.embedded_db_name)
        self.env = {
            "PREFEVAL_DATABASE_URL": self.database_url,
            "PREFEVAL_BROKER_URL": self.args.redis_url,
            "PREFEVAL_QUEUE": self.queue,
            "MLFLOW_TRACKING_URI": self.tracking_uri,
            # The CPU priority of the baseline's workers (and of this process), so that a
            # loaded machine shares its cores between the two rows alike.
            "PREFEVAL_WORKER_NICE": "0",
        }
        # MLflow puts a new experiment's artifacts under ./mlruns of the process that makes it.
        os.chdir(self.folder)
        from service.settings import Settings
        from service.store.db import database, upgrade

        self.settings = Settings.from_env(self.env, cwd=self.folder)
        upgrade(self.settings)
        self.db = database(self.settings)
        self.embedded_settings = self.settings.replace(broker_url=None, database_url=self.embedded_database_url)
        upgrade(self.embedded_settings)
        self.embedded_db = database(self.embedded_settings)
        self.settings_used |= {self.settings, self.embedded_settings}
        return self

    def start_workers(self, n: int) -> None:
        env = command_environment(self.env)
        for i in range(n):
            self.workers.append(Worker(env=env, cwd=self.folder, log=self.folder / f"worker-{i + 1}.log").start())

    def stop_worker(self) -> None:
        worker = self.workers.pop()
        worker.stop()
        self.stopped.append(worker)

    def __exit__(self, *exc) -> None:
        for worker in self.workers + self.stopped:
            worker.stop()
        for settings in self.settings_used:
            from service.store.db import database

            database(settings).dispose()
        os.chdir(self.cwd)
        if self.args.keep:
            self.cleanup = {"kept": True, "database": f"{self.db_name}, {self.embedded_db_name}", "folder": str(self.folder), "queue": self.queue}
            return
        hostnames = [w.hostname for w in self.workers + self.stopped]
        try:
            self.cleanup = {"redis": cleanup_redis(self.args.redis_url, self.queue, hostnames, self.redis_before)}
        finally:
            dropped = []
            for url, name in ((self.database_url, self.db_name), (self.embedded_database_url, self.embedded_db_name)):
                if url is not None:
                    drop_database(self.args.pg_url, name)
                    dropped.append(name)
            self.cleanup["database_dropped"] = ", ".join(dropped)
            shutil.rmtree(self.folder, ignore_errors=True)

    # -- studies and batches -------------------------------------------------------------------
    def trivial_study(self, name: str, embedded: bool = False) -> str:
        from service.studies import create_study, parse_study

        create_study(self.embedded_db if embedded else self.db, parse_study({
            "name": name, "environment": TWO_STATES, "reward_observability": "full", "irl": {"iterations": 1},
        }))
        return name

    def thesis_study(self, name: str, embedded: bool = False) -> str:
        from service.studies import create_study, load_study_file

        create_study(self.embedded_db if embedded else self.db, dataclasses.replace(load_study_file(EXAMPLES / "thesis" / "study.yaml"), name=name))
        return name

    def run(self, study: str, sets: list, *, chunk_size: int, embedded: bool, processes: int, recover: bool = False) -> dict:
        """Submit ``sets`` to ``study``, publish, wait; the row's figures and checks.

        Jobs the queue lost (their message consumed without a claim, see ``wait_for_study``)
        end the wait; with ``recover`` this process publishes them again and waits on, and the
        row's times include the stall.
        """
        from sqlalchemy import text

        from service.context import Context
        from service.dispatch import publish
        from service.jobs import submit_batch
        from service.store.models import utcnow

        settings = (self.embedded_settings if embedded else self.settings).replace(chunk_size=chunk_size)
        self.settings_used.add(settings)
        db = self.embedded_db if embedded else self.db
        context = Context(settings=settings, database=db)
        sid = study_id(db, study)
        cpu_before = self.cpu_seconds(embedded)
        t0 = utcnow()
        begin = time.perf_counter()
        submitted = submit_batch(db, study=study, raw_sets=sets, source=f"bench/queue_throughput {study}")
        submit_s = time.perf_counter() - begin
        if len(submitted.new_job_ids) != len(sets):
            raise RuntimeError(f"{study}: {len(sets)} sets made {len(submitted.new_job_ids)} new jobs")
        messages = publish(context, job_ids=submitted.new_job_ids)
        publish_s = time.perf_counter() - begin - submit_s
        broker = {} if embedded else {"redis_url": self.args.redis_url, "queue": self.queue}
        lost, republished = 0, 0
        while True:
            state = wait_for_study(db, sid, len(sets), timeout=max(1.0, self.args.timeout - (time.perf_counter() - begin)), **broker)
            lost = lost or state["lost"]
            if not (state["lost"] and recover and republished < 3):
                break
            with db.engine.connect() as c:
                stuck = [r[0] for r in c.execute(text("SELECT id FROM jobs WHERE study_id = :s AND state = 'queued' ORDER BY id"), {"s": sid})]
            messages += publish(context, job_ids=stuck)
            republished += 1
        cpu_after = self.cpu_seconds(embedded)
        cpu, cpu_wait = cpu_after[0] - cpu_before[0], cpu_after[1] - cpu_before[1]
        figures = study_figures(db, sid, t0)
        mlflow = mlflow_runs(self.tracking_uri, figures["mlflow_experiment_id"])
        once, once_line = exactly_once(figures, len(sets), mlflow)
        total = figures["all_in_mlflow_s"] if state["finished"] else None
        busy = figures["learn_s"] + figures["mlflow_s"]
        return {
            "study": study, "mode": "embedded" if embedded else "queue", "processes": processes,
            "chunk_size": chunk_size, "sets": len(sets), "tasks": messages,
            "submit_s": submit_s, "publish_s": publish_s, **figures, **{"mlflow_" + k: v for k, v in mlflow.items()},
            "finished": state["finished"], "timed_out": state["timed_out"], "lost": lost, "republished_by_bench": republished,
            "per_s": len(sets) / total if total else None,
            "per_s_to_succeeded": len(sets) / figures["all_succeeded_s"] if state["finished"] and figures["all_succeeded_s"] else None,
            "busy": busy / (total * processes) if total else None,
            "cpu_s": cpu, "cpu_wait_s": cpu_wait, "cpu_over_busy": cpu / busy if busy else None,
            "load_average_after": os.getloadavg()[0],
            "exactly_once": once and state["finished"], "exactly_once_line": once_line,
        }

    def cpu_seconds(self, embedded: bool) -> tuple[float, float]:
        """(CPU used, time waited for a CPU) of the processes that run the jobs: this one
        (embedded) or the workers with their pool processes."""
        if embedded:
            return time.process_time(), run_queue_wait_seconds(os.getpid())
        return sum(w.cpu_seconds() for w in self.workers), sum(w.run_queue_wait_seconds() for w in self.workers)

    def measure(self, name: str, world: str, n: int, *, chunk_size: int, embedded: bool, processes: int) -> dict:
        """One table row: tries again, with a new study and new participants, while the queue
        loses jobs (up to --tries); the last try has its lost jobs published again."""
        make_study = self.trivial_study if world == "trivial" else self.thesis_study
        make_sets = trivial_sets if world == "trivial" else thesis_sets
        lost_tries = []
        for attempt in range(1, self.args.tries + 1):
            study = make_study(name if attempt == 1 else f"{name}-try{attempt}", embedded)
            last = attempt == self.args.tries
            r = self.run(study, make_sets(f"{name}-{attempt}", n), chunk_size=chunk_size, embedded=embedded, processes=processes, recover=last)
            if not r["lost"] or last:
                r["lost_tries"] = lost_tries
                return r
            lost_tries.append({"study": study, "lost": r["lost"], "sets": n})
        raise AssertionError("unreachable")

    def probe(self, n: int) -> dict:
        """``n`` single-job batches, each submitted once the last one ended, to idle workers
        (``prefeval submit`` of one small batch): how many the queue loses."""
        lost = []
        for i in range(n):
            r = self.run(self.trivial_study(f"probe-{i + 1:02d}"), trivial_sets(f"probe{i + 1}", 1), chunk_size=16, embedded=False, processes=len(self.workers))
            if r["lost"]:
                lost.append(r["study"])
            elif not r["exactly_once"]:
                raise RuntimeError(f"probe {r['study']}: {r['exactly_once_line']}")
        return {"batches": n, "lost": len(lost), "lost_studies": lost}


def trivial_sets(tag: str, n: int) -> list:
    from prefeval.demonstrations import RawDemonstrationSet

    return [
        RawDemonstrationSet(participant=f"{tag}-{i:04d}", trajectories=(TRIVIAL_TRAJECTORY,), metadata={"bench": tag})
        for i in range(n)
    ]


def thesis_sets(tag: str, n: int) -> list:
    from prefeval.demonstrations import read_demonstration_file

    base = read_demonstration_file(EXAMPLES / "thesis" / "participants.jsonl")
    return [dataclasses.replace(base[i % len(base)], participant=f"{base[i % len(base)].participant}-{tag}-{i:03d}") for i in range(n)]


def warm_up(bench: Bench, args) -> dict:
    """Embedded jobs here (while the workers start), then single-job tasks until every worker
    pool process has run one, in both worlds; what it took."""
    from sqlalchemy import text

    report = {"lost": 0}
    begin = time.perf_counter()
    bench.run(bench.trivial_study("warmup-embedded-trivial", True), trivial_sets("warm", 4), chunk_size=2, embedded=True, processes=1)
    bench.run(bench.thesis_study("warmup-embedded-thesis", True), thesis_sets("warm", 2), chunk_size=2, embedded=True, processes=1)
    report["embedded_s"] = time.perf_counter() - begin
    ready = [w.wait_ready(120) for w in bench.workers]
    report["workers_ready_s"] = max(ready) + report["embedded_s"]
    for world, make_study, make_sets in (("trivial", bench.trivial_study, trivial_sets), ("thesis", bench.thesis_study, thesis_sets)):
        study = make_study(f"warmup-queue-{world}")
        sid = study_id(bench.db, study)
        begin = time.perf_counter()
        for round_ in range(4):
            r = bench.run(study, make_sets(f"warm{round_}", 2 * args.workers), chunk_size=1, embedded=False, processes=args.workers)
            report["lost"] += r["lost"]
            with bench.db.engine.connect() as c:
                seen = c.execute(text("SELECT count(DISTINCT worker) FROM jobs WHERE study_id = :s"), {"s": sid}).scalar()
            if seen >= args.workers:
                break
            study = make_study(f"warmup-queue-{world}-{round_ + 2}")  # a lost job would stall the next round's wait
            sid = study_id(bench.db, study)
        report[f"queue_{world}_s"] = time.perf_counter() - begin
        report[f"queue_{world}_processes"] = seen
    return report


def baseline_row(args, commit: str) -> dict:
    """The thesis row with ``args.workers`` workers of ``commit``'s own bench/queue_throughput.py,
    run from a ``git archive`` of the commit: its own database, queue, MLflow store and workers
    (its tests/harness.py puts the archive first on their path); the row as its JSON gives it,
    with the commit's exactly-once check and the trivial row and warm-up it reported."""
    with tempfile.TemporaryDirectory(prefix="prefeval-bench-baseline-") as tmp:
        root = Path(tmp)
        archive = subprocess.run(["git", "archive", commit], cwd=REPO_ROOT, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        (root / "bench" / "results").mkdir(parents=True, exist_ok=True)
        # The commit logs a chunk to MLflow in one go after its commit; on a loaded machine that
        # takes longer than the 15 s its wait allows without progress, so it gets --timeout.
        pipeline = root / "bench" / "_pipeline.py"
        text = pipeline.read_text()
        assert "stall: float = 15.0" in text, f"{commit}'s bench/_pipeline.py has no 15 s stall limit to raise"
        pipeline.write_text(text.replace("stall: float = 15.0", f"stall: float = {args.timeout!r}"))
        saved = root / "bench" / "results" / "baseline.txt"
        argv = [
            sys.executable, str(root / "bench" / "queue_throughput.py"), "--participants", str(args.participants),
            "--workers", str(args.workers), "--thesis-chunk-size", str(args.thesis_chunk_size), "--chunk-sizes", "16",
            "--jobs", "1", "--no-embedded", "--no-one-worker", "--probe", "0", "--tries", str(args.tries),
            "--timeout", str(args.timeout), "--pg-url", args.pg_url, "--redis-url", args.redis_url, "--out", str(saved),
        ]
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFEVAL_", "MLFLOW_"))}
        env["PYTHONPATH"] = tmp  # the commit's packages, not this tree's (installed in the venv as editable)
        done = subprocess.run(argv, cwd=tmp, env=env, capture_output=True, text=True, timeout=20 * args.timeout)
        result = saved.with_suffix(".json")
        if not result.exists():
            raise SystemExit(f"the baseline run of {commit} failed ({done.returncode}):\n{(done.stdout + done.stderr)[-3000:]}")
        data = json.loads(result.read_text())
    row = find(data["end_to_end"], "queue", processes=args.workers)
    if row is None:
        raise SystemExit(f"the baseline run of {commit} has no thesis row with {args.workers} workers")
    return {**row, "mode": f"queue at {commit}", "study": f"{row['study']} at {commit}", "machine": data["machine"], "warm_up": data["warm_up"],
            "lost_tries": row.get("lost_tries", []), "errors": row.get("errors", [])}


HEADERS = ["mode", "procs", "chunk", "sets", "tasks", "submit s", "to succeeded s", "to MLflow s", "per s", "learn s", "MLflow s", "busy", "CPU s", "CPU wait s", "once"]


def row_cells(r: dict) -> list:
    mark = " *" if r["republished_by_bench"] else ""
    return [
        r["mode"], r["processes"], r["chunk_size"], r["sets"], r["tasks"], seconds(r["submit_s"]),
        seconds(r["all_succeeded_s"]) + mark, (seconds(r["all_in_mlflow_s"]) + mark) if r["finished"] else "unfinished",
        f"{r['per_s']:.1f}" if r["per_s"] else "-", seconds(r["learn_s"]), seconds(r["mlflow_s"]),
        f"{100 * r['busy']:.0f}%" if r["busy"] else "-", seconds(r["cpu_s"]), seconds(r["cpu_wait_s"]), "yes" if r["exactly_once"] else "NO",
    ]


def ratio(a: dict | None, b: dict | None, key: str = "per_s") -> float | None:
    if not a or not b or not a.get(key) or not b.get(key):
        return None
    return a[key] / b[key]


def fmt_ratio(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"


def find(rows, mode, chunk=None, processes=None):
    for r in rows:
        if r["mode"] == mode and (chunk is None or r["chunk_size"] == chunk) and (processes is None or r["processes"] == processes):
            return r
    return None


def main(args) -> int:
    out = Tee()
    save_to = results_path("queue_throughput", args.quick, args.out, args.no_save)
    python = os.path.relpath(sys.executable, REPO_ROOT) if sys.executable.startswith(str(REPO_ROOT)) else sys.executable
    command = " ".join(shlex.quote(a) for a in [python, *sys.argv])
    out(f"queue_throughput: {command}")
    out(machine_header())
    rows_trivial, rows_thesis, ratios, probe = [], [], {}, None
    with Bench(args, out) as bench:
        out(f"PostgreSQL {bench.database_url} (embedded rows: {bench.embedded_db_name}), Redis {args.redis_url} queue {bench.queue}, MLflow {bench.tracking_uri}")
        bench.start_workers(args.workers)
        warm = warm_up(bench, args)
        out(
            f"warm-up (not timed below): {args.workers} worker(s) ready {warm['workers_ready_s']:.1f} s after start; first jobs "
            f"in every pool process {warm['queue_trivial_s']:.1f} s (trivial, {warm['queue_trivial_processes']} processes seen) and "
            f"{warm['queue_thesis_s']:.1f} s (thesis); embedded warm-up {warm['embedded_s']:.1f} s; jobs lost {warm['lost']}"
        )
        out("")
        W = args.workers
        for chunk in args.chunk_sizes:  # 1. queue overhead
            rows_trivial.append(bench.measure(f"trivial-c{chunk}-queue", "trivial", args.jobs, chunk_size=chunk, embedded=False, processes=W))
            if not args.no_embedded:
                rows_trivial.append(bench.measure(f"trivial-c{chunk}-embedded", "trivial", args.jobs, chunk_size=chunk, embedded=True, processes=1))
        c = args.thesis_chunk_size  # 2. end to end
        rows_thesis.append(bench.measure(f"thesis-queue-{W}w", "thesis", args.participants, chunk_size=c, embedded=False, processes=W))
        baseline = None
        if not args.no_baseline:  # next to this tree's row, so that both see the same load
            baseline = baseline_row(args, args.baseline)
        if not args.no_embedded:
            rows_thesis.append(bench.measure("thesis-embedded", "thesis", args.participants, chunk_size=c, embedded=True, processes=1))
        if args.probe:
            probe = bench.probe(args.probe)
        if not args.no_one_worker and W > 1:
            bench.stop_worker()
            rows_thesis.append(bench.measure("thesis-queue-1w", "thesis", args.participants, chunk_size=c, embedded=False, processes=1))
        empty_claims = sum(w.text().count("'claimed': 0") for w in bench.workers + bench.stopped)
        problems = [f"worker {w.pid}: {line}" for w in bench.workers + bench.stopped for line in w.problems()]

    out(f"1. queue overhead: 2-state tabular MDP, irl.iterations 1, {args.jobs} jobs per row; queue = {W} workers x 1 process")
    out(table(HEADERS, [row_cells(r) for r in rows_trivial]))
    for chunk in args.chunk_sizes:
        q, e = find(rows_trivial, "queue", chunk), find(rows_trivial, "embedded", chunk)
        ratios[f"trivial_c{chunk}_queue_over_embedded"] = ratio(q, e)
        ratios[f"trivial_c{chunk}_queue_over_embedded_per_worker"] = None if ratio(q, e) is None else ratio(q, e) / W
        ratios[f"trivial_c{chunk}_queue_over_embedded_to_succeeded"] = ratio(q, e, "per_s_to_succeeded")
    out(
        "   jobs/s queue / embedded: "
        + ", ".join(f"chunk {c_} {fmt_ratio(ratios[f'trivial_c{c_}_queue_over_embedded'])} "
                    f"({fmt_ratio(ratios[f'trivial_c{c_}_queue_over_embedded_per_worker'])} per worker)" for c_ in args.chunk_sizes)
    )
    if len(args.chunk_sizes) > 1:
        big, small = max(args.chunk_sizes), min(args.chunk_sizes)
        for mode in ("queue", "embedded"):
            ratios[f"trivial_{mode}_c{big}_over_c{small}"] = ratio(find(rows_trivial, mode, big), find(rows_trivial, mode, small))
        out(f"   jobs/s chunk {big} / chunk {small}: queue {fmt_ratio(ratios[f'trivial_queue_c{big}_over_c{small}'])}, "
            f"embedded {fmt_ratio(ratios[f'trivial_embedded_c{big}_over_c{small}'])}")
    out("")
    out(f"2. end to end: thesis study (default IRL), {args.participants} participants per row, chunk {c}, MLflow logging included")
    out(table(HEADERS, [row_cells(r) for r in rows_thesis + ([baseline] if baseline else [])]))
    q2, q1, e = find(rows_thesis, "queue", processes=W), find(rows_thesis, "queue", processes=1) if W > 1 else None, find(rows_thesis, "embedded")
    ratios["thesis_participants_per_s"] = q2["per_s"] if q2 else None
    ratios["thesis_queue_over_embedded"] = ratio(q2, e)
    ratios[f"thesis_{W}w_over_1w"] = ratio(q2, q1)
    ratios["thesis_1w_over_embedded"] = ratio(q1, e)
    out(f"   participants/s with {W} workers: {q2['per_s']:.2f}" if q2 and q2["per_s"] else "   participants/s: -")
    out(f"   {W} workers / 1 worker {fmt_ratio(ratios[f'thesis_{W}w_over_1w'])}, {W} workers / embedded "
        f"{fmt_ratio(ratios['thesis_queue_over_embedded'])}, 1 worker / embedded {fmt_ratio(ratios['thesis_1w_over_embedded'])}")
    if baseline is not None:
        ratios["thesis_now_over_baseline"] = ratio(q2, baseline)
        ratios["thesis_baseline_participants_per_s"] = baseline["per_s"]
        out(f"   {W} workers, now / {args.baseline}: {fmt_ratio(ratios['thesis_now_over_baseline'])} participants/s; "
            f"CPU per participant {q2['cpu_s'] / q2['sets'] * 1e3:.0f} ms against {baseline['cpu_s'] / baseline['sets'] * 1e3:.0f} ms; "
            f"load average after the rows {q2['load_average_after']:.1f} and {baseline['load_average_after']:.1f}"
            if q2 and q2["per_s"] else f"   now / {args.baseline}: -")
    all_rows = rows_trivial + rows_thesis + ([baseline] if baseline else [])
    few = [r["study"] for r in all_rows if r["tasks"] < r["processes"]]
    if few:
        out(f"   fewer tasks than workers (some workers had nothing to do): {', '.join(few)}")
    out("   (procs: processes that learn; per s: sets per second to MLflow; busy: (learn + MLflow) / (to MLflow x procs);"
        " CPU s: user + system CPU of those processes during the row (Postgres and Redis not included), CPU wait s: time they"
        " were runnable but waited for a core;"
        " * includes a stall: jobs the queue lost, published again by this script)")
    out("")
    ok = all(r["exactly_once"] for r in all_rows)
    out("exactly once (SQL: one job per set, succeeded at attempt 1, one evaluation per job and set; MLflow store: one run per evaluation):")
    for r in all_rows:
        line = f"   {r['study']}: {r['exactly_once_line']}"
        if not r["finished"]:
            line += " (timed out)" if r["timed_out"] else " (MLflow logging stopped)" if not r["lost"] else ""
        if r["errors"]:
            line += f"; errors: {r['errors'][:3]}"
        out(line)
    out(f"   => {'every set of every row was evaluated exactly once' if ok else 'SOME ROW FAILED THE CHECK'}")
    lost_tries = [t for r in all_rows for t in r["lost_tries"]]
    recovered = [r for r in all_rows if r["republished_by_bench"]]
    lost_total = warm["lost"] + sum(t["lost"] for t in lost_tries) + sum(r["lost"] for r in recovered) + (probe["lost"] if probe else 0)
    out(f"lost jobs (a task consumed the message and claimed nothing; the job stays queued): {lost_total} in all; "
        f"{empty_claims} task(s) in the worker logs claimed nothing")
    if probe:
        out(f"   probe: {probe['lost']} of {probe['batches']} single-job batches submitted to idle workers were lost")
    if lost_tries:
        out("   rows tried again: " + ", ".join(f"{t['study']} ({t['lost']} of {t['sets']} lost)" for t in lost_tries))
    if recovered:
        out("   rows whose lost jobs this script published again (*): " + ", ".join(f"{r['study']} ({r['lost']} lost)" for r in recovered))
    if warm["lost"]:
        out(f"   warm-up: {warm['lost']} lost")
    mlflow_notes = [f"{r['study']}: {r['mlflow_nested']} evaluation run(s) under a parent" for r in all_rows if r.get("mlflow_nested")] + [
        f"{r['study']}: under {r['mlflow_parents']} batch run(s), as that commit made them"
        for r in all_rows if r.get("mlflow_parents")
    ]
    out("MLflow runs: " + ("every evaluation run directly in its experiment" if not mlflow_notes else "; ".join(mlflow_notes)))
    out(f"worker log warnings/errors: {len(problems)}" + "".join(f"\n   {p_[:300]}" for p_ in problems[:10]))
    cleanup = bench.cleanup
    if cleanup.get("kept"):
        out(f"kept (--keep): database {cleanup['database']}, folder {cleanup['folder']}, queue {cleanup['queue']}")
    else:
        redis = cleanup["redis"]
        out(f"cleaned up: workers stopped, database {cleanup['database_dropped']} dropped, {redis['deleted_keys']} Redis key(s) "
            f"and {redis['removed_members']} shared-set member(s) removed" + (f", LEFT: {redis['left']}" if redis["left"] else ""))
    out.save(save_to)
    if save_to is not None:
        json_path = Path(save_to).resolve().with_suffix(".json")
        if RESULTS_DIR not in json_path.parents:
            raise SystemExit(f"refusing to write {json_path}: results go under {RESULTS_DIR}")
        json_path.write_text(json.dumps({
            "command": command, "machine": machine_header(), "args": vars(args), "warm_up": warm,
            "queue_overhead": rows_trivial, "end_to_end": rows_thesis, "baseline": baseline, "ratios": ratios, "probe": probe,
            "lost_jobs": lost_total, "empty_claims": empty_claims,
            "exactly_once": ok, "worker_problems": problems, "cleanup": cleanup,
        }, indent=2, default=str) + "\n")
        print(f"(saved to {json_path.relative_to(REPO_ROOT)})", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
