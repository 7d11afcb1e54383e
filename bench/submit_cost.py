"""What one submit costs the API server: its CPU per POST and one client's latency (issue 22).

What it measures
    For each code under test (this checkout, and each --code DIR: another checkout, say a git
    worktree of a baseline), one ``prefeval serve`` process on a scratch PostgreSQL database of
    its own (bench_submit_<pid>_<i>, dropped at the end), Redis db 11 (its queue's keys deleted
    at the end) and a local MLflow store; no worker runs, so the machine is otherwise idle and
    the jobs stay queued. Over HTTP, as a study app would: the admin creates the thesis study
    and a submit token; --warm-up posts are not counted (the pool's connections, the study's
    environment built once per process); then ONE client posts N participants (default 200),
    one set per POST, back to back on one keep-alive connection.

    Server CPU per post: the server process's user + system CPU (/proc/<pid>/stat) before and
    after the N posts, divided by N. Latency: each POST, from the request to the whole 202 read,
    in the client (p50, p90, p99). The codes run one after the other with --rounds rounds
    (default 2) interleaved, so a slow spell of the machine falls on both; the table keeps each
    round's row. The target (issue 22): at most 2 ms CPU and a p50 of at most 10 ms.

Rerun
    .venv/bin/python bench/submit_cost.py
    git worktree add /tmp/before main && .venv/bin/python bench/submit_cost.py --code /tmp/before
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (the repository on sys.path)
import httpx
import yaml
from _common import Tee, machine_header, results_path, table
from _pipeline import cleanup_redis, create_database, drop_database, redis_keys

from service.store.db import upgrade
from tests.harness import ApiServer, command_environment, quantile
from tests.samples import ADMIN, THESIS, THESIS_SETS, bearer, make_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--posts", type=int, default=200, help="timed posts per round (default 200)")
    parser.add_argument("--warm-up", type=int, default=20, help="posts before the timed ones (default 20)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds, each code once per round (default 2)")
    parser.add_argument("--code", type=Path, action="append", default=[], help="also serve this checkout's code")
    parser.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1", help="PostgreSQL server (no database)")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    parser.add_argument("--out", help="where to save the output (under bench/results/)")
    parser.add_argument("--no-save", action="store_true")
    args = parser.parse_args()
    if min(args.posts, args.rounds) < 1 or args.warm_up < 0:
        parser.error("--posts and --rounds must be positive, --warm-up at least 0")
    out = Tee()
    out(machine_header())
    codes: list[Path | None] = [None, *args.code]
    rows = []
    for round_ in range(args.rounds):
        for i, code in enumerate(codes):
            cpu_ms, latencies = run(args, code, f"bench_submit_{os.getpid()}_{i}_{round_}")
            rows.append([
                "this checkout" if code is None else str(code), round_ + 1, len(latencies), f"{cpu_ms:.2f}",
                *(f"{quantile(latencies, q) * 1e3:.1f}" for q in (0.5, 0.9, 0.99)),
            ])
    out(f"one client, {args.posts} posts of one participant each, no worker running (load {os.getloadavg()[0]:.1f})")
    out(table(["code", "round", "posts", "server CPU ms/post", "p50 ms", "p90 ms", "p99 ms"], rows))
    out.save(results_path("submit_cost", False, args.out, args.no_save))


def run(args, code: Path | None, database: str) -> tuple[float, list[float]]:
    """One server on a scratch database: (server CPU ms per timed post, each timed post's seconds)."""
    with tempfile.TemporaryDirectory(prefix="prefeval-submit-") as folder:
        tmp = Path(folder)
        url = create_database(args.pg_url, database)
        settings, environ = make_settings(
            tmp, PREFEVAL_ADMIN_TOKEN=ADMIN, PREFEVAL_BROKER_URL=args.redis_url, PREFEVAL_DATABASE_URL=url,
        )
        keys_before = redis_keys(args.redis_url)
        server = None
        try:
            upgrade(settings)
            env = command_environment(environ)
            if code is not None:
                env["PYTHONPATH"] = str(code.resolve())
            server = ApiServer(env=env, cwd=tmp, log=tmp / "api.log").start()
            return posts(server, args.warm_up, args.posts)
        finally:
            if server is not None:
                server.stop()
            drop_database(args.pg_url, database)
            cleanup_redis(args.redis_url, settings.queue, (), keys_before)


def posts(server: ApiServer, warm_up: int, n: int) -> tuple[float, list[float]]:
    environment = yaml.safe_load((THESIS / "environment.yaml").read_text())
    with httpx.Client(base_url=server.url, timeout=60) as client:
        made = client.post("/studies", json={"name": "a", "environment": environment, "reward_observability": "full"},
                           headers=bearer(ADMIN))
        assert made.status_code == 201, made.text[:300]
        token = client.post("/studies/a/tokens", json={"scope": "submit"}, headers=bearer(ADMIN)).json()["token"]
        latencies = []
        for i in range(warm_up + n):
            if i == warm_up:
                cpu0 = server.cpu_seconds()
            body = {**THESIS_SETS[i % len(THESIS_SETS)], "participant": f"p{i:05d}"}
            started = time.perf_counter()
            answer = client.post("/studies/a/batches", json=body, headers=bearer(token))
            seconds = time.perf_counter() - started
            assert answer.status_code == 202 and answer.json()["published"], (answer.status_code, answer.text[:300])
            if i >= warm_up:
                latencies.append(seconds)
        return 1e3 * (server.cpu_seconds() - cpu0) / n, sorted(latencies)


if __name__ == "__main__":
    main()
