"""/health latency while hostile and large legal bodies are posted (issue 19's probe).

What it measures
    One ``prefeval serve`` process (its own SQLite database in a temporary folder, or
    --postgres: a scratch database bench_health_<pid>, dropped at the end; Redis db 11; a local
    MLflow store), the thesis study, a submit token. Then, for each body below, a second
    process polls GET /health every 10 ms from 0.2 s before the POST to 0.2 s after its answer
    (tests.harness.latencies_while), and the table gives the POST's status and time and
    /health's p50, p99 and max. The baseline row polls while nothing is posted, in the same
    run; "p99 / idle" is the ratio to its p99.

    Bodies (issue 19): 80 KB and 9.8 MB of ``\\"`` pairs (an unterminated string: 422);
    9.8 MB list of small integers (422: not demonstration sets); 1,000 sets x 100
    trajectories, 4.6 MB (202). The target is a p99 under 100 ms.

Rerun
    .venv/bin/python bench/health_under_load.py            # SQLite, ~40 s
    .venv/bin/python bench/health_under_load.py --postgres # PostgreSQL on 127.0.0.1:5432
    git worktree add /tmp/before 5f57413 && .venv/bin/python bench/health_under_load.py --code /tmp/before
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
from _common import Tee, results_path, table

from service.store.db import upgrade
from tests.harness import ApiServer, command_environment, latencies_while, quantile
from tests.samples import ADMIN, THESIS, bearer, make_settings, thesis_batch, unterminated_escapes

BODIES = {
    '80 KB of \\"': (lambda: unterminated_escapes(40_000), 422),
    '9.8 MB of \\"': (lambda: unterminated_escapes(4_900_000), 422),
    "9.8 MB list of integers": (lambda: b"[" + b"1," * 4_900_000 + b"1]", 422),
    "1000 sets x 100 trajectories": (lambda: thesis_batch(1000), 202),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--postgres", action="store_true", help="a scratch PostgreSQL database, not SQLite")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    parser.add_argument("--code", type=Path, help="serve another checkout's code (a git worktree of a baseline)")
    parser.add_argument("--out", help="where to save the output (under bench/results/)")
    parser.add_argument("--no-save", action="store_true")
    args = parser.parse_args()
    out = Tee()
    with tempfile.TemporaryDirectory(prefix="prefeval-health-") as folder:
        tmp = Path(folder)
        overrides = {"PREFEVAL_ADMIN_TOKEN": ADMIN, "PREFEVAL_BROKER_URL": args.redis_url}
        scratch = None
        if args.postgres:
            import psycopg

            scratch = f"bench_health_{os.getpid()}"
            with psycopg.connect("postgresql://postgres@127.0.0.1:5432/postgres", autocommit=True) as admin:
                admin.execute(f"CREATE DATABASE {scratch}")
            overrides["PREFEVAL_DATABASE_URL"] = f"postgresql+psycopg://postgres@127.0.0.1:5432/{scratch}"
        try:
            settings, environ = make_settings(tmp, **overrides)
            upgrade(settings)
            rows = run(settings, environ, tmp, code=args.code)
        finally:
            if scratch:
                with psycopg.connect("postgresql://postgres@127.0.0.1:5432/postgres", autocommit=True) as admin:
                    admin.execute(f"DROP DATABASE IF EXISTS {scratch} WITH (FORCE)")
    out(f"/health while bodies are posted ({'PostgreSQL' if args.postgres else 'SQLite'}; load {os.getloadavg()[0]:.1f})")
    out(table(["body", "answer", "post s", "polls", "p50 ms", "p99 ms", "max ms", "p99 / idle"], rows))
    out.save(results_path(f"health_under_load{'-postgres' if args.postgres else ''}", False, args.out, args.no_save))


def run(settings, environ, tmp: Path, code: Path | None) -> list[list]:
    env = command_environment(environ)
    if code:
        env["PYTHONPATH"] = str(code.resolve())
    server = ApiServer(env=env, cwd=tmp, log=tmp / "api.log").start()
    try:
        base = server.url
        environment = yaml.safe_load((THESIS / "environment.yaml").read_text())
        study = {"name": "a", "environment": environment, "reward_observability": "full"}
        assert httpx.post(f"{base}/studies", json=study, headers=bearer(ADMIN), timeout=60).status_code == 201
        token = httpx.post(f"{base}/studies/a/tokens", json={"scope": "submit"}, headers=bearer(ADMIN)).json()["token"]
        headers = {**bearer(token), "Content-Type": "application/json"}
        _, idle = latencies_while(f"{base}/health", lambda: time.sleep(2))
        rows = [["(nothing posted: the baseline)", "", "", len(idle), *ms(idle), "1.0"]]
        for name, (make, status) in BODIES.items():
            body = make()

            def post(body=body):
                started = time.perf_counter()
                answer = httpx.post(f"{base}/studies/a/batches", content=body, headers=headers, timeout=300)
                return answer, time.perf_counter() - started

            (answer, seconds), latencies = latencies_while(f"{base}/health", post)
            assert answer.status_code == status, (name, answer.status_code, answer.text[:300])
            rows.append([name, answer.status_code, f"{seconds:.2f}", len(latencies), *ms(latencies),
                         f"{quantile(latencies, 0.99) / quantile(idle, 0.99):.1f}"])
        return rows
    finally:
        server.stop()


def ms(latencies: list[float]) -> list[str]:
    return [f"{quantile(latencies, q) * 1000:.0f}" for q in (0.5, 0.99, 1.0)]


if __name__ == "__main__":
    main()
