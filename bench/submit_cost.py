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

    --pure-python: each round also serves this checkout with uvicorn's pure-Python event loop
    and HTTP parser (``uvicorn cli.pipeline:api_app --factory --loop asyncio --http h11``),
    what ``prefeval serve`` ran before uvloop and httptools were dependencies; its row says
    what the two take off.

    --floor: each round also serves a bare FastAPI app (bench/_submit_floor.py) on the same
    stack, whose route reads the same body and answers in two hops to a thread, as the submit
    does, and touches nothing else: what the HTTP stack alone costs a post, the floor under
    the submit's own work; with --pure-python, on asyncio and h11 too. The floor's rows differ
    by the stack alone, with none of the submit's noise (PostgreSQL, Redis, their caches).

Rerun
    .venv/bin/python bench/submit_cost.py
    git worktree add /tmp/before main && .venv/bin/python bench/submit_cost.py --code /tmp/before
    .venv/bin/python bench/submit_cost.py --rounds 3 --pure-python --floor
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (the repository on sys.path)
import httpx
import yaml
from _common import Tee, machine_header, results_path, table
from _pipeline import cleanup_redis, create_database, drop_database, redis_keys

from cli.pipeline import SERVE_HTTP, SERVE_LOOP
from service.store.db import upgrade
from tests.harness import ApiServer, command_environment, quantile
from tests.samples import ADMIN, THESIS, THESIS_SETS, bearer, make_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--posts", type=int, default=200, help="timed posts per round (default 200)")
    parser.add_argument("--warm-up", type=int, default=20, help="posts before the timed ones (default 20)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds, each code once per round (default 2)")
    parser.add_argument("--code", type=Path, action="append", default=[], help="also serve this checkout's code")
    parser.add_argument("--pure-python", action="store_true", help="also serve with asyncio's loop and h11's parser")
    parser.add_argument("--floor", action="store_true", help="also time a bare FastAPI route on the same stack")
    parser.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1", help="PostgreSQL server (no database)")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    parser.add_argument("--out", help="where to save the output (under bench/results/)")
    parser.add_argument("--no-save", action="store_true")
    args = parser.parse_args()
    if min(args.posts, args.rounds) < 1 or args.warm_up < 0:
        parser.error("--posts and --rounds must be positive, --warm-up at least 0")
    out = Tee()
    out(machine_header())
    stacks = [SERVED, *([PURE_PYTHON] if args.pure_python else [])]
    serves: list[tuple[str, Path | None, list[str] | None]] = [
        (f"this checkout, {stack_name(SERVED)}", None, None),  # prefeval serve itself
        *((str(code), code, None) for code in args.code),
        *((f"this checkout, {stack_name(stack)}", None, uvicorn_command("cli.pipeline:api_app", stack, "--factory"))
          for stack in stacks[1:]),
    ]
    rows = []
    for round_ in range(args.rounds):
        for i, (name, code, command) in enumerate(serves):
            cpu_ms, latencies = run(args, code, f"bench_submit_{os.getpid()}_{i}_{round_}", command)
            rows.append([name, round_ + 1, len(latencies), f"{cpu_ms:.2f}", *shown_quantiles(latencies)])
        for stack in stacks if args.floor else []:
            cpu_ms, latencies = floor(args, stack)
            rows.append([f"bare FastAPI route, {stack_name(stack)}", round_ + 1, len(latencies), f"{cpu_ms:.2f}",
                         *shown_quantiles(latencies)])
    out(f"one client, {args.posts} posts of one participant each, no worker running (load {os.getloadavg()[0]:.1f})")
    out(table(["code", "round", "posts", "server CPU ms/post", "p50 ms", "p90 ms", "p99 ms"], rows))
    out.save(results_path("submit_cost", False, args.out, args.no_save))


SERVED = (SERVE_LOOP, SERVE_HTTP)
"""(event loop, HTTP parser) of ``prefeval serve``."""
PURE_PYTHON = ("asyncio", "h11")
"""uvicorn's pure-Python event loop and HTTP parser."""


def stack_name(stack: tuple[str, str]) -> str:
    return " + ".join(stack)


def uvicorn_command(app: str, stack: tuple[str, str], *options: str) -> list[str]:
    """uvicorn serving ``app`` with ``prefeval serve``'s log level (and so its access log) on ``stack``."""
    loop, http = stack
    return [sys.executable, "-m", "uvicorn", *options, app, "--log-level", "info", "--loop", loop, "--http", http]


def shown_quantiles(latencies: list[float]) -> list[str]:
    return [f"{quantile(latencies, q) * 1e3:.1f}" for q in (0.5, 0.9, 0.99)]


def run(args, code: Path | None, database: str, command: list[str] | None = None) -> tuple[float, list[float]]:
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
            server = ApiServer(env=env, cwd=tmp, log=tmp / "api.log", command=command).start()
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
        return timed_posts(server, client, token, warm_up, n)


def floor(args, stack: tuple[str, str]) -> tuple[float, list[float]]:
    """The bare route of bench/_submit_floor.py, served as ``prefeval serve`` serves the app, on ``stack``."""
    with tempfile.TemporaryDirectory(prefix="prefeval-submit-floor-") as folder:
        command = uvicorn_command("_submit_floor:app", stack, "--app-dir", str(Path(__file__).resolve().parent))
        server = ApiServer(env=command_environment({}), cwd=Path(folder), log=Path(folder) / "api.log",
                           command=command).start()
        try:
            with httpx.Client(base_url=server.url, timeout=60) as client:
                return timed_posts(server, client, "unchecked", args.warm_up, args.posts)
        finally:
            server.stop()


def timed_posts(server: ApiServer, client: httpx.Client, token: str, warm_up: int, n: int) -> tuple[float, list[float]]:
    """warm_up + n posts of one thesis participant each: (server CPU ms per timed post, their seconds)."""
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
