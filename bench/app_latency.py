"""The study app from the last key press to the verdict: simulated participants in real browsers.

What it measures
    ``--participants`` simulated participants (default 20: the thesis's P01 and P02 and
    ``prefeval simulate`` teachers, of which ``--compare`` answer 3 comparison questions in a
    learner-both study; every third reloads mid-episode; tests/browser/participants.py) play
    the thesis map through ``prefeval serve``'s app in headless chromium, ``--browsers`` at a
    time, with two ``prefeval worker`` processes (queued mode: PostgreSQL and Redis). For each,
    the seconds from its last key press to its verdict being in ``prefeval results`` (read as
    the command reads it, ``results_page``, polled every 0.1 s); median, p95 and max. Then the
    same check as the browser test: one set per participant with the moves and answers given,
    one evaluation each, verdicts and α equal ``evaluate`` on the exported sets.

Run
    PREFEVAL_TEST_REDIS=redis://127.0.0.1:6379 python bench/app_latency.py
    (--pg-url: a PostgreSQL server whose user may create a database; --redis: the broker.)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import REPO_ROOT, machine_header


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--participants", type=int, default=20)
    p.add_argument("--compare", type=int, default=6, help="of them, in the comparisons study")
    p.add_argument("--browsers", type=int, default=2, help="participants playing at once")
    p.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1:5432")
    p.add_argument("--redis", default=os.environ.get("PREFEVAL_TEST_REDIS", "redis://127.0.0.1:6379") + "/11")
    return p.parse_args()


def main() -> None:
    args = parse_args()
    import yaml
    from sqlalchemy import create_engine, text

    from service.read.queries import results_page
    from service.store.db import Database
    from tests.browser.conftest import find_chromium
    from tests.browser.devtools import DevTools
    from tests.browser.participants import check, participants, play, study_files
    from tests.harness import ApiServer, Worker, command_environment, quantile
    from tests.samples import THESIS, make_settings

    chromium = os.environ.get("PREFEVAL_TEST_CHROMIUM") or find_chromium()
    assert chromium, "no chromium"
    name = f"prefeval_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(f"{args.pg_url}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    folder = Path(tempfile.mkdtemp(prefix="prefeval-app-latency-"))
    processes: list = []
    try:
        settings, environ = make_settings(
            folder, PREFEVAL_DATABASE_URL=f"{args.pg_url}/{name}", PREFEVAL_BROKER_URL=args.redis,
        )
        env = command_environment(environ)
        import subprocess

        def cli(*argv: str) -> None:
            subprocess.run([sys.executable, "-m", "cli.main", *argv], env=env, cwd=folder, check=True,
                           capture_output=True)

        cli("db", "upgrade")
        for study, data in study_files().items():
            path = folder / f"{study}.yaml"
            path.write_text(yaml.safe_dump({**data, "environment": str(THESIS / "environment.yaml")}))
            cli("study", "create", str(path))
        workers = [Worker(env=env, cwd=folder, log=folder / f"worker-{i}.log").start() for i in range(2)]
        processes += workers
        server = ApiServer(env=env, cwd=folder, log=folder / "serve.log").start()
        processes.append(server)
        for w in workers:
            w.wait_ready()
        db = Database(settings)
        chosen = participants(n_demos=args.participants - args.compare, n_compares=args.compare)
        seen: dict[str, float] = {}
        stop = threading.Event()

        def poll() -> None:  # what `prefeval results` reads, every 0.1 s
            while not stop.is_set():
                for study in {p.study for p in chosen}:
                    for row in results_page(db, study=study, count=False)[1]:
                        if row.get("verdict") is not None:
                            seen.setdefault(row["participant"], time.monotonic())
                time.sleep(0.1)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        queue = list(chosen)
        lock = threading.Lock()
        failures: list[BaseException] = []

        def browse() -> None:
            tools = DevTools(chromium, timeout=120)
            try:
                while True:
                    with lock:
                        if not queue:
                            return
                        p = queue.pop(0)
                    play(tools, server.url, p)
            except BaseException as exc:
                failures.append(exc)
            finally:
                tools.close()

        started = time.monotonic()
        threads = [threading.Thread(target=browse) for _ in range(args.browsers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if failures:
            raise failures[0]
        deadline = time.monotonic() + 600
        while len(seen) < len(chosen) and time.monotonic() < deadline:
            time.sleep(0.2)
        stop.set()
        poller.join()
        wall = time.monotonic() - started
        latencies = sorted(seen[p.pid] - p.last_key for p in chosen if p.pid in seen)
        counts = check(db, chosen)
        db.dispose()
        print(machine_header())
        print(f"app latency: {len(chosen)} participants ({args.compare} with {3} comparison questions), "
              f"{sum(1 for p in chosen if p.reload_at is not None or p.reload_question)} reloading, "
              f"{args.browsers} browsers at once, 2 workers, PostgreSQL + Redis; wall {wall:.1f} s")
        print(f"last key press -> verdict in `prefeval results`: median {quantile(latencies, 0.5):.2f} s, "
              f"p95 {quantile(latencies, 0.95):.2f} s, max {latencies[-1]:.2f} s (n={len(latencies)})")
        for p in chosen:
            print(f"  {p.pid:24s} {p.study:12s} {seen.get(p.pid, float('nan')) - p.last_key:6.2f} s")
        print(f"check: {counts}, lost {counts['participants'] - counts['sets']}, duplicated "
              f"{counts['evaluations'] - counts['sets']}; verdicts and α equal evaluate's")
    finally:
        for process in reversed(processes):
            process.stop()
        admin.dispose()
        engine = create_engine(f"{args.pg_url}/postgres", isolation_level="AUTOCOMMIT")
        with engine.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


if __name__ == "__main__":
    assert REPO_ROOT.exists()
    main()
