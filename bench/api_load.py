"""Load test of the HTTP API: concurrent study apps posting participants to a real
``prefeval serve``, learned by real ``prefeval worker`` processes.

What it measures
    Everything runs on the services of this machine: a scratch PostgreSQL database of its own
    (bench_api_<pid>, dropped at the end), a Redis queue of its own (bench-api-<pid> on Redis
    db 11 unless --redis-url; its keys are deleted at the end), a local sqlite MLflow store in
    a temporary folder, one ``prefeval serve`` process on a free localhost port, and W worker
    processes (``prefeval worker --concurrency 1`` each, default 2, stopped with SIGTERM).

    Over HTTP only (httpx), as a study app would: the admin token (PREFEVAL_ADMIN_TOKEN, made
    up here) creates the thesis study with POST /studies (examples/thesis/environment.yaml
    inline, its default IRL settings) and a submit token with POST /studies/{name}/tokens.
    Then C clients (default 8, quick 4) start together, each with its own connection, and each
    posts its N participants (default 50, quick 10) to POST /studies/{name}/batches: by
    default ONE POST PER PARTICIPANT (one demonstration set, as a study app posts a
    participant when they finish), back to back (--think-time adds a pause between a
    client's posts; --sets-per-post K posts K sets at once). Participants are the three of
    examples/thesis/participants.jsonl in turn under unique ids, "c3-p17-P03-optimal".

    Submit latency: each POST, from the request to the whole 202 response read, in the
    client (median, p90, p99, max over every post). Throughput: participants per second from
    the first POST to the last job's ``finished_at`` (its evaluation committed in SQL: "to
    succeeded"), and to the last evaluation's MLflow ``logged_at`` ("to MLflow").

    Before timing, a warm-up study goes through the same API, from C concurrent clients, until
    every worker process has run a job (the first MLflow use, torch start-up and the server
    opening its pooled database connections are not counted; --no-warm-up counts them).
    Then the check, printed PASS/FAIL: every post answered 202 with one new job per
    set and published; in SQL exactly the C x N expected participants, each with one
    demonstration set and exactly one evaluation; one evaluation per demonstration set; every
    job succeeded at its first attempt (no job attempted twice); the job ids the API returned
    are the study's jobs; and (_pipeline.exactly_once) one MLflow run per evaluation. The
    script exits 1 when the check fails. Waiting gives up after --timeout (600 s), or sooner
    when no job changed state for --stall seconds (90 s: a stuck queue fails fast). The code
    the server and workers import is hashed before and after the run, and a change (someone
    editing service/ meanwhile) is reported, since the processes may then run mixed versions.

Rerun
    .venv/bin/python bench/api_load.py --quick     # 4 clients x 10 participants, ~40 s
    .venv/bin/python bench/api_load.py             # 8 clients x 50 participants, ~1.5 min at 472f46c
    .venv/bin/python bench/api_load.py --sets-per-post 5 --think-time 0.5
    .venv/bin/python bench/api_load.py --worker-nice 0   # workers at the API's CPU priority
    Needs PostgreSQL (--pg-url, default postgresql://postgres@127.0.0.1, a user that may create
    databases) and Redis (--redis-url, default redis://127.0.0.1:6379/11). The caller's
    PREFEVAL_* and MLFLOW_* variables are not used. Output goes to stdout and
    bench/results/api_load[-quick].txt and .json (--out, --no-save); --keep leaves the
    database, the temporary folder (server and worker logs, MLflow store) and the Redis keys.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="4 clients x 10 participants")
    p.add_argument("--clients", type=int, default=None, help="concurrent clients (default 8, quick 4)")
    p.add_argument("--participants", type=int, default=None, help="participants per client (default 50, quick 10)")
    p.add_argument("--sets-per-post", type=int, default=1, help="demonstration sets in one POST (default 1: one per participant)")
    p.add_argument("--think-time", type=float, default=0.0, help="seconds a client waits between its posts (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (each --concurrency 1)")
    p.add_argument("--serve-workers", type=int, default=1, help="API processes (prefeval serve --workers)")
    p.add_argument("--worker-nice", type=int, default=None, choices=range(20), metavar="0-19",
                   help="the workers' PREFEVAL_WORKER_NICE (default: unset, their default 10)")
    p.add_argument("--no-warm-up", action="store_true", help="count the workers' first jobs too")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds the jobs may take after the last post")
    p.add_argument("--stall", type=float, default=90.0, help="give up when no job changed state for this long (default 90 s)")
    p.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1", help="PostgreSQL server (no database)")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    p.add_argument("--keep", action="store_true", help="leave the database, temp folder and Redis keys")
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.clients is None:
        args.clients = 4 if args.quick else 8
    if args.participants is None:
        args.participants = 10 if args.quick else 50
    if min(args.clients, args.participants, args.sets_per_post, args.workers, args.serve_workers) < 1 or args.think_time < 0:
        p.error("--clients, --participants, --sets-per-post, --workers and --serve-workers must be positive")
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # this process only reads SQL and posts; keep it off the workers' cores
    pin_threads(1)

import asyncio  # noqa: E402
import json  # noqa: E402
import secrets  # noqa: E402
import shlex  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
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
)

from tests.harness import Process, Worker, command_environment, free_port  # noqa: E402

THESIS = REPO_ROOT / "examples" / "thesis"
CODE_DIRS = ("prefeval", "service", "workers", "cli")
STUDY = "thesis-load"
WARM_UP_STUDY = "thesis-load-warmup"


# -- the API server ------------------------------------------------------------------------------
class Server(Process):
    """One ``prefeval serve`` process on 127.0.0.1:``port``, its output in ``log``."""

    def __init__(self, *, env: dict[str, str], cwd: Path, log: Path, processes: int = 1) -> None:
        super().__init__(log=log, env=env, cwd=cwd)
        self.processes = processes
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self) -> Server:
        self.spawn([
            sys.executable, "-m", "cli.main", "serve", "--host", "127.0.0.1", "--port", str(self.port),
            "--workers", str(self.processes),
        ])
        return self

    def wait_healthy(self, timeout: float) -> float:
        """Seconds until GET /health answered 200; raises if the server exited or took too long."""
        begin = time.perf_counter()
        last = None
        while time.perf_counter() - begin < timeout:
            if self.process.poll() is not None:
                raise RuntimeError(f"prefeval serve exited with {self.process.returncode}:\n{self.tail()}")
            try:
                r = httpx.get(self.url + "/health", timeout=5)
                if r.status_code == 200:
                    return time.perf_counter() - begin
                last = f"{r.status_code} {r.text[:300]}"
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.2)
        raise RuntimeError(f"prefeval serve not healthy after {timeout:.0f} s (last: {last}):\n{self.tail()}")

    def problems(self) -> list[str]:
        """Log lines at WARNING or above, tracebacks, and access-log lines of non-2xx answers."""
        keep = []
        for line in self.text().splitlines():
            if line.startswith(("WARNING", "ERROR", "CRITICAL", "Traceback")):
                keep.append(line.strip())
            elif '" ' in line and "HTTP/1.1" in line:
                status = line.rsplit('" ', 1)[-1].split(" ", 1)[0]
                if status.isdigit() and not status.startswith("2"):
                    keep.append(line.strip())
        return keep


# -- the run -------------------------------------------------------------------------------------
class Bench:
    """The scratch database, queue, MLflow store, server and workers of one run, and their clean-up."""

    def __init__(self, args, out: Tee) -> None:
        self.args, self.out = args, out
        self.tag = str(os.getpid())
        self.db_name = f"bench_api_{self.tag}"
        self.queue = f"bench-api-{self.tag}"
        self.folder = Path(tempfile.mkdtemp(prefix="prefeval-bench-api-"))
        self.tracking_uri = f"sqlite:///{self.folder / 'mlflow.db'}"
        self.admin_token = secrets.token_hex(24)
        self.workers: list[Worker] = []
        self.server: Server | None = None
        self.redis_before: set[bytes] = set()
        self.database_url: str | None = None
        self.db = None
        self.cleanup: dict = {}

    def __enter__(self) -> Bench:
        try:
            return self._set_up()
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise

    def _set_up(self) -> Bench:
        self.redis_before = redis_keys(self.args.redis_url)
        self.database_url = create_database(self.args.pg_url, self.db_name)
        self.env = {
            "PREFEVAL_DATABASE_URL": self.database_url,
            "PREFEVAL_BROKER_URL": self.args.redis_url,
            "PREFEVAL_QUEUE": self.queue,
            "MLFLOW_TRACKING_URI": self.tracking_uri,
        }
        if self.args.worker_nice is not None:
            self.env["PREFEVAL_WORKER_NICE"] = str(self.args.worker_nice)
        from service.settings import Settings
        from service.store.db import Database, upgrade

        self.settings = Settings.from_env(self.env, cwd=self.folder)
        upgrade(self.settings)
        self.db = Database(self.settings)
        # MLflow puts a new experiment's artifacts under ./mlruns of the process that makes it
        # (the server makes the study's experiment): every process runs in the temp folder.
        env = command_environment(self.env)
        for i in range(self.args.workers):
            self.workers.append(Worker(env=env, cwd=self.folder, log=self.folder / f"worker-{i + 1}.log").start())
        self.server = Server(
            env={**env, "PREFEVAL_ADMIN_TOKEN": self.admin_token}, cwd=self.folder, log=self.folder / "serve.log",
            processes=self.args.serve_workers,
        ).start()
        return self

    def __exit__(self, *exc) -> None:
        if self.server is not None:
            self.server.stop()
        for worker in self.workers:
            worker.stop()
        if self.db is not None:
            self.db.dispose()
        if self.args.keep:
            self.cleanup = {"kept": True, "database": self.db_name, "folder": str(self.folder), "queue": self.queue}
            return
        try:
            self.cleanup = {"redis": cleanup_redis(self.args.redis_url, self.queue, [w.hostname for w in self.workers], self.redis_before)}
            self.cleanup["redis_new_keys_left"] = sorted(
                k.decode(errors="replace") for k in redis_keys(self.args.redis_url) - self.redis_before
            )
        finally:
            if self.database_url is not None:
                drop_database(self.args.pg_url, self.db_name)
                self.cleanup["database_dropped"] = self.db_name
            shutil.rmtree(self.folder, ignore_errors=True)


def wait_for_jobs(db, sid: int, n_jobs: int, *, timeout: float, stall: float, poll: float = 0.2) -> dict:
    """Poll until the study's ``n_jobs`` jobs have ended (succeeded or failed) and every
    succeeded one is in MLflow; gives up after ``timeout``, or after ``stall`` seconds in which
    no job changed state and no evaluation reached MLflow (a stuck queue fails fast)."""
    from sqlalchemy import text

    query = text(
        "SELECT (SELECT count(*) FILTER (WHERE state = 'queued') FROM jobs WHERE study_id = :s),"
        "       (SELECT count(*) FILTER (WHERE state = 'running') FROM jobs WHERE study_id = :s),"
        "       (SELECT count(*) FILTER (WHERE state = 'succeeded') FROM jobs WHERE study_id = :s),"
        "       (SELECT count(*) FILTER (WHERE state = 'failed') FROM jobs WHERE study_id = :s),"
        "       (SELECT count(*) FROM evaluations WHERE study_id = :s AND in_mlflow)"
    )
    begin = time.perf_counter()
    last, last_change = None, begin
    while True:
        with db.engine.connect() as c:
            queued, running, succeeded, failed, logged = c.execute(query, {"s": sid}).one()
        now = time.perf_counter()
        counts = {"queued": queued, "running": running, "succeeded": succeeded, "failed": failed, "in_mlflow": logged}
        if tuple(counts.values()) != last:
            last, last_change = tuple(counts.values()), now
        if succeeded + failed >= n_jobs and logged >= succeeded:
            return {"finished": True, "timed_out": False, "stalled": False, "counts": counts}
        if now - begin > timeout:
            return {"finished": False, "timed_out": True, "stalled": False, "counts": counts}
        if now - last_change > stall:
            return {"finished": False, "timed_out": False, "stalled": True, "counts": counts}
        time.sleep(poll)


def code_state() -> dict:
    """``git status`` of the code the server and workers run, and a hash of its files: another
    engineer editing them during a run would mix versions (the server and the workers import
    them at different times)."""
    import hashlib

    digest = hashlib.sha256()
    for d in CODE_DIRS:
        for path in sorted((REPO_ROOT / d).rglob("*.py")):
            digest.update(str(path.relative_to(REPO_ROOT)).encode())
            digest.update(path.read_bytes())
    try:
        status = subprocess.run(["git", "status", "--porcelain", "--", *CODE_DIRS], cwd=REPO_ROOT, capture_output=True,
                                text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        status = ["?"]
    return {"hash": digest.hexdigest()[:16], "uncommitted": [line for line in status if line.strip()]}


def _terminate(signum, _frame):
    raise SystemExit(128 + signum)  # so that the clean-up of ``with Bench`` runs


def study_document(name: str) -> dict:
    return {
        "name": name,
        "description": "bench/api_load.py: the thesis sample study under load",
        "environment": yaml.safe_load((THESIS / "environment.yaml").read_text()),
        "reward_observability": "full",
    }


def admin_set_up(url: str, admin_token: str, name: str) -> str:
    """Create the study and a submit token over HTTP; returns the token."""
    admin = {"Authorization": f"Bearer {admin_token}"}
    with httpx.Client(base_url=url, timeout=120) as client:
        made = client.post("/studies", json=study_document(name), headers=admin)
        if made.status_code != 201:
            raise RuntimeError(f"POST /studies: {made.status_code} {made.text[:500]}")
        token = client.post(f"/studies/{name}/tokens", json={"scope": "submit", "label": "bench/api_load"}, headers=admin)
        if token.status_code != 201:
            raise RuntimeError(f"POST /studies/{name}/tokens: {token.status_code} {token.text[:500]}")
        return token.json()["token"]


def participant_sets(tag: str, clients: int, per_client: int) -> list[list[dict]]:
    """Each client's demonstration sets: the thesis participants in turn, under unique ids."""
    base = [json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines() if line.strip()]
    out = []
    for c in range(clients):
        sets = []
        for i in range(per_client):
            b = base[(c * per_client + i) % len(base)]
            sets.append({
                "participant": f"{tag}c{c}-p{i:02d}-{b['participant']}",
                "metadata": {**b.get("metadata", {}), "client": c},
                "trajectories": b["trajectories"],
            })
        out.append(sets)
    return out


async def client_run(c: int, url: str, token: str, name: str, sets: list[dict], per_post: int, think: float, clock0: float) -> list[dict]:
    """One study app: post its sets in order, ``per_post`` at a time; a record per post."""
    records = []
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=120) as client:
        for k in range(0, len(sets), per_post):
            part = sets[k:k + per_post]
            body = part[0] if len(part) == 1 else part  # one set as a study app sends it, or a list
            begin = time.perf_counter()
            record = {"client": c, "post": k // per_post, "sets": len(part), "participants": [s["participant"] for s in part],
                      "start_s": begin - clock0}
            try:
                response = await client.post(f"/studies/{name}/batches", json=body)
                record["latency_s"] = time.perf_counter() - begin
                record["status"] = response.status_code
                if response.status_code == 202:
                    doc = response.json()
                    record.update(job_ids=doc["job_ids"], new_job_ids=doc["new_job_ids"], published=doc["published"])
                else:
                    record["error"] = response.text[:500]
            except httpx.HTTPError as exc:
                record["latency_s"] = time.perf_counter() - begin
                record["status"] = None
                record["error"] = repr(exc)
            records.append(record)
            if think and k + per_post < len(sets):
                await asyncio.sleep(think)
    return records


async def load(url: str, token: str, name: str, per_client_sets: list[list[dict]], per_post: int, think: float, clock0: float) -> list[dict]:
    runs = [client_run(c, url, token, name, sets, per_post, think, clock0) for c, sets in enumerate(per_client_sets)]
    return [r for client in await asyncio.gather(*runs) for r in client]


def sql_check(db, sid: int, expected: set[str], records: list[dict]) -> tuple[bool, list[str], dict]:
    """Exactly one evaluation per participant and per set, every job succeeded at attempt 1."""
    from sqlalchemy import text

    with db.engine.connect() as c:
        per_participant = c.execute(text(
            "SELECT p.external_id, count(DISTINCT d.id), count(e.id) FROM participants p"
            " LEFT JOIN demonstration_sets d ON d.participant_id = p.id"
            " LEFT JOIN evaluations e ON e.demonstration_set_id = d.id"
            " WHERE p.study_id = :s GROUP BY p.external_id"), {"s": sid}).all()
        per_set = c.execute(text(
            "SELECT d.id, count(e.id) FROM demonstration_sets d LEFT JOIN evaluations e ON e.demonstration_set_id = d.id"
            " WHERE d.study_id = :s GROUP BY d.id"), {"s": sid}).all()
        jobs = c.execute(text("SELECT id, state, attempts FROM jobs WHERE study_id = :s"), {"s": sid}).all()
    n = len(expected)
    seen = {r[0] for r in per_participant}
    wrong_participants = [r for r in per_participant if r[1] != 1 or r[2] != 1]
    sets_not_once = [r for r in per_set if r[1] != 1]
    not_succeeded = [r for r in jobs if r[1] != "succeeded"]
    retried = [r for r in jobs if r[2] != 1]
    returned = [j for r in records for j in r.get("job_ids", [])]
    new = [j for r in records for j in r.get("new_job_ids", [])]
    bad_posts = [r for r in records if r["status"] != 202 or not r.get("published") or len(r.get("new_job_ids", [])) != r["sets"]]
    checks = [
        (f"every post 202, published, one new job per set ({len(records)} posts)", not bad_posts, f"{len(bad_posts)} bad post(s)"),
        (f"{n} participants in SQL, the expected ids", seen == expected and len(per_participant) == n,
         f"{len(per_participant)} participants, {len(expected - seen)} missing, {len(seen - expected)} unexpected"),
        ("each participant: 1 demonstration set, 1 evaluation", not wrong_participants and per_participant != [],
         f"{len(wrong_participants)} participant(s) not (1, 1): {wrong_participants[:3]}"),
        (f"each demonstration set: exactly 1 evaluation ({len(per_set)} sets)", len(per_set) == n and not sets_not_once,
         f"{len(per_set)} sets, {len(sets_not_once)} not evaluated exactly once: {sets_not_once[:3]}"),
        (f"{n} jobs, all succeeded", len(jobs) == n and not not_succeeded,
         f"{len(jobs)} jobs, {len(not_succeeded)} not succeeded: {not_succeeded[:3]}"),
        ("no job attempted twice (attempts = 1)", not retried and jobs != [], f"{len(retried)} job(s) with attempts != 1: {retried[:3]}"),
        ("job ids the API returned = the study's jobs", sorted(returned) == sorted(new) == sorted(r[0] for r in jobs),
         f"{len(set(returned))} returned, {len(jobs)} in SQL"),
    ]
    lines = [f"{'PASS' if ok else 'FAIL'}  {what}" + ("" if ok else f" ({detail})") for what, ok, detail in checks]
    counts = {
        "participants": len(per_participant), "sets": len(per_set), "jobs": len(jobs),
        "evaluations": sum(r[1] for r in per_set), "bad_posts": len(bad_posts),
        "participants_not_once": len(wrong_participants), "sets_not_once": len(sets_not_once),
        "jobs_not_succeeded": len(not_succeeded), "jobs_retried": len(retried),
        "max_attempts": max((r[2] for r in jobs), default=None),
    }
    return all(ok for _, ok, _ in checks), lines, counts


def warm_up(bench: Bench, token: str, sid: int) -> dict:
    """Posts through the API until every worker process has run a job (at most 4 rounds), from
    as many concurrent clients as the timed load: the server's pool then holds the connections
    it serves them with, as a server that has been running does."""
    from sqlalchemy import text

    begin = time.perf_counter()
    posted = 0
    seen = 0
    clients = bench.args.clients
    for round_ in range(4):
        sets = participant_sets(f"w{round_}", clients, -(-2 * bench.args.workers // clients))
        records = asyncio.run(load(bench.server.url, token, WARM_UP_STUDY, sets, 1, 0.0, time.perf_counter()))
        bad = [r for r in records if r["status"] != 202]
        if bad:
            raise RuntimeError(f"warm-up post refused: {bad[0]}")
        posted += len(records)
        state = wait_for_jobs(bench.db, sid, posted, timeout=bench.args.timeout, stall=bench.args.stall)
        if not state["finished"]:
            raise RuntimeError(f"warm-up jobs did not finish: {state}\n" + "\n".join(w.tail(8) for w in bench.workers))
        with bench.db.engine.connect() as c:
            seen = c.execute(text("SELECT count(DISTINCT worker) FROM jobs WHERE study_id = :s AND state = 'succeeded'"), {"s": sid}).scalar()
        if seen >= bench.args.workers:
            break
    return {"seconds": time.perf_counter() - begin, "posts": posted, "worker_processes": seen}


def job_timeline(db, sid: int) -> dict:
    """Median per-job claim -> commit ("learn") and commit -> MLflow logged, in ms, for the first
    and the last quarter of the study's jobs by finishing time (does MLflow slow as its store grows?)."""
    from sqlalchemy import text

    with db.engine.connect() as c:
        rows = c.execute(text(
            "SELECT j.started_at, j.finished_at, e.logged_at FROM jobs j JOIN evaluations e ON e.job_id = j.id"
            " WHERE j.study_id = :s AND j.finished_at IS NOT NULL AND e.logged_at IS NOT NULL ORDER BY j.finished_at"), {"s": sid}).all()
    learn = [(f - s).total_seconds() for s, f, _ in rows]
    logged = [(lg - f).total_seconds() for _, f, lg in rows]
    q = max(1, len(rows) // 4)

    def med(v):
        return float(np.median(v)) if v else None

    return {
        "jobs": len(rows), "quarter": q,
        "learn_first_s": med(learn[:q]), "learn_last_s": med(learn[-q:]), "learn_all_s": med(learn),
        "mlflow_first_s": med(logged[:q]), "mlflow_last_s": med(logged[-q:]), "mlflow_all_s": med(logged),
    }


def quantiles(values: list[float]) -> dict:
    if not values:
        return {k: None for k in ("min", "median", "p90", "p99", "max", "mean")}
    a = np.asarray(values)
    return {
        "min": float(a.min()), "median": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean()),
    }


def ms(x: float | None) -> str:
    return "-" if x is None else f"{1e3 * x:.0f}" if x >= 0.1 else f"{1e3 * x:.1f}"


def main(args) -> int:
    from service.store.models import utcnow

    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGHUP, _terminate)
    out = Tee()
    save_to = results_path("api_load", args.quick, args.out, args.no_save)
    exe = os.path.relpath(sys.executable, REPO_ROOT) if sys.executable.startswith(str(REPO_ROOT)) else sys.executable
    command = " ".join(shlex.quote(a) for a in [exe, *sys.argv])
    out(f"api_load: {command}")
    out(machine_header())
    code_before = code_state()
    out(f"code: {code_before['hash']}; uncommitted in {'/'.join(CODE_DIRS)}: " + (", ".join(code_before["uncommitted"]) or "none"))
    n = args.clients * args.participants
    posts_per_client = -(-args.participants // args.sets_per_post)
    with Bench(args, out) as bench:
        out(f"PostgreSQL {bench.database_url}, Redis {args.redis_url} queue {bench.queue}, MLflow {bench.tracking_uri}")
        healthy_s = bench.server.wait_healthy(120)
        ready_s = max(w.wait_ready(120) for w in bench.workers)
        out(f"prefeval serve at {bench.server.url} ({args.serve_workers} process(es)) healthy after {healthy_s:.1f} s; "
            f"{args.workers} worker(s) x --concurrency 1 ready after {ready_s:.1f} s; chunk size {bench.settings.chunk_size}")
        warm = None
        if not args.no_warm_up:
            warm_token = admin_set_up(bench.server.url, bench.admin_token, WARM_UP_STUDY)
            warm = warm_up(bench, warm_token, study_id(bench.db, WARM_UP_STUDY))
            out(f"warm-up (not timed below): {warm['posts']} posts through the API until {warm['worker_processes']} worker "
                f"process(es) had run a job, {warm['seconds']:.1f} s")
        token = admin_set_up(bench.server.url, bench.admin_token, STUDY)
        sid = study_id(bench.db, STUDY)
        per_client = participant_sets("", args.clients, args.participants)
        expected = {s["participant"] for sets in per_client for s in sets}
        assert len(expected) == n
        out(f"load: {args.clients} clients x {args.participants} participants = {n}, {args.sets_per_post} set(s) per POST "
            f"({posts_per_client} posts per client, {args.clients * posts_per_client} in all), think time {args.think_time:g} s")

        cpu0 = bench.server.cpu_seconds()
        t0 = utcnow()
        clock0 = time.perf_counter()
        records = asyncio.run(load(bench.server.url, token, STUDY, per_client, args.sets_per_post, args.think_time, clock0))
        post_phase_s = time.perf_counter() - clock0
        cpu1 = bench.server.cpu_seconds()
        server_cpu_s = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
        from sqlalchemy import text

        with bench.db.engine.connect() as c:
            done_at_posts = c.execute(text("SELECT count(*) FROM jobs WHERE study_id = :s AND state = 'succeeded'"), {"s": sid}).scalar()
        state = wait_for_jobs(bench.db, sid, n, timeout=args.timeout, stall=args.stall)
        figures = study_figures(bench.db, sid, t0)
        mlflow = mlflow_runs(bench.tracking_uri, figures["mlflow_experiment_id"])
        timeline = job_timeline(bench.db, sid)
        ok_sql, check_lines, counts = sql_check(bench.db, sid, expected, records)
        once, once_line = exactly_once(figures, n, {"runs": mlflow["runs"], "distinct_evaluations": mlflow["distinct_evaluations"]})
        server_problems = bench.server.problems()
        worker_problems = [f"worker {w.pid}: {line}" for w in bench.workers for line in w.problems()]

    code_after = code_state()
    latencies = [r["latency_s"] for r in records]
    lat = quantiles(latencies)
    lat_first = quantiles([r["latency_s"] for r in records if r["post"] == 0])
    lat_rest = quantiles([r["latency_s"] for r in records if r["post"] > 0])
    last_post_end = max(r["start_s"] + r["latency_s"] for r in records)
    to_succeeded = figures["all_succeeded_s"]
    to_mlflow = figures["all_in_mlflow_s"] if state["finished"] else None
    result = {
        "posts": len(records), "participants": n, "post_phase_s": post_phase_s, "last_post_end_s": last_post_end,
        "posts_per_s": len(records) / post_phase_s, "succeeded_when_posts_ended": done_at_posts,
        "server_cpu_s": server_cpu_s, "server_cpu_ms_per_post": None if server_cpu_s is None else 1e3 * server_cpu_s / len(records),
        "job_timeline": timeline,
        "latency_s": lat, "latency_first_post_s": lat_first, "latency_other_posts_s": lat_rest,
        "to_succeeded_s": to_succeeded, "to_mlflow_s": to_mlflow,
        "participants_per_s_to_succeeded": n / to_succeeded if to_succeeded and state["finished"] else None,
        "participants_per_s_to_mlflow": n / to_mlflow if to_mlflow else None,
        "finished": state["finished"], "timed_out": state["timed_out"], "stalled": state["stalled"], "final_counts": state["counts"],
        "code_before": code_before, "code_after": code_after, "code_changed": code_before["hash"] != code_after["hash"],
    }
    passed = ok_sql and once and state["finished"]

    out("")
    out(f"submit latency, ms (client side, POST to whole 202 read), {len(records)} posts by {args.clients} concurrent clients")
    out(table(
        ["posts", "n", "min", "median", "p90", "p99", "max", "mean"],
        [[label, len(v), *(ms(q[k]) for k in ("min", "median", "p90", "p99", "max", "mean"))]
         for label, v, q in (("all", latencies, lat), ("each client's first", [r for r in records if r["post"] == 0], lat_first),
                             ("the others", [r for r in records if r["post"] > 0], lat_rest))],
    ))
    out("")
    out(f"end to end: {n} participants, {args.workers} workers x 1 process, chunk size {bench.settings.chunk_size} "
        f"({figures['chunks']} chunks claimed), from the first POST")
    out(table(
        ["posts done s", "posts/s", "succeeded by then", "to succeeded s", "participants/s", "to MLflow s", "participants/s (MLflow)", "learn s", "MLflow s"],
        [[seconds(post_phase_s), f"{result['posts_per_s']:.1f}", done_at_posts, seconds(to_succeeded) if state["finished"] else "unfinished",
          f"{result['participants_per_s_to_succeeded']:.2f}" if result["participants_per_s_to_succeeded"] else "-",
          seconds(to_mlflow), f"{result['participants_per_s_to_mlflow']:.2f}" if result["participants_per_s_to_mlflow"] else "-",
          seconds(figures["learn_s"]), seconds(figures["mlflow_s"])]],
    ))
    out("   learn s: sum over chunks of claim -> commit; MLflow s: commit -> the chunk's runs logged (both summed over workers)")
    if server_cpu_s is not None:
        out(f"   the API server used {server_cpu_s:.1f} CPU s in the {post_phase_s:.1f} s of posting "
            f"({100 * server_cpu_s / post_phase_s:.0f}% of one core, {result['server_cpu_ms_per_post']:.0f} ms per post)")
    if timeline["jobs"]:
        out(f"   per job (median, ms): claim -> commit {ms(timeline['learn_all_s'])} (first {timeline['quarter']} jobs "
            f"{ms(timeline['learn_first_s'])}, last {timeline['quarter']} {ms(timeline['learn_last_s'])}); commit -> in MLflow "
            f"{ms(timeline['mlflow_all_s'])} (first {ms(timeline['mlflow_first_s'])}, last {ms(timeline['mlflow_last_s'])})")
    out("")
    out("check (SQL, and MLflow store):")
    for line in check_lines:
        out(f"   {line}")
    out(f"   {'PASS' if once else 'FAIL'}  {once_line}")
    if not state["finished"]:
        why = "timed out" if state["timed_out"] else f"nothing changed for {args.stall:g} s"
        out(f"   FAIL  jobs did not finish ({why}): {state['counts']}")
    if figures["errors"]:
        out(f"   job errors: {figures['errors'][:3]}")
    out(f"=> {'PASS' if passed else 'FAIL'}: " + (f"each of the {n} participants has exactly one evaluation" if passed else "see above"))
    out(f"MLflow: {mlflow['runs']} evaluation run(s) for {len(records)} posts, {mlflow['nested']} of them under a parent run")
    out(f"server log warnings/errors/non-2xx: {len(server_problems)}" + "".join(f"\n   {p[:300]}" for p in server_problems[:10]))
    out(f"worker log warnings/errors: {len(worker_problems)}" + "".join(f"\n   {p[:300]}" for p in worker_problems[:10]))
    if result["code_changed"]:
        out(f"WARNING: the code under {'/'.join(CODE_DIRS)} changed during the run ({code_before['hash']} -> {code_after['hash']}): "
            "the server and the workers may have run different versions; rerun for figures of one version")
    cleanup = bench.cleanup
    if cleanup.get("kept"):
        out(f"kept (--keep): database {cleanup['database']}, folder {cleanup['folder']}, queue {cleanup['queue']}")
    else:
        redis = cleanup["redis"]
        left = redis["left"] + cleanup["redis_new_keys_left"]
        out(f"cleaned up: server and workers stopped, database {cleanup['database_dropped']} dropped, {redis['deleted_keys']} Redis key(s) "
            f"and {redis['removed_members']} shared-set member(s) removed" + (f", LEFT: {left}" if left else ", no new key left"))
    out.save(save_to)
    if save_to is not None:
        json_path = Path(save_to).resolve().with_suffix(".json")
        if RESULTS_DIR not in json_path.parents:
            raise SystemExit(f"refusing to write {json_path}: results go under {RESULTS_DIR}")
        json_path.write_text(json.dumps({
            "command": command, "machine": machine_header(), "args": vars(args), "warm_up": warm,
            "result": result, "figures": figures, "mlflow": mlflow, "check": {"passed": passed, "lines": [*check_lines, once_line], **counts},
            "server_problems": server_problems, "worker_problems": worker_problems, "cleanup": cleanup,
            "posts": [{k: v for k, v in r.items() if k != "participants"} for r in records],
        }, indent=2, default=str) + "\n")
        print(f"(saved to {json_path.relative_to(REPO_ROOT)})", flush=True)
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
