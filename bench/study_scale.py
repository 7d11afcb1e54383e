"""A study at crowd-sourcing scale: N simulated participants submitted through the API and the
command line to PostgreSQL, Redis and two workers; then the results, summary and report read back.

What it measures
    A scratch PostgreSQL database (bench_api_<pid>, dropped at the end), a Redis queue of its own
    (db 11 unless --redis-url; its keys deleted at the end), a local sqlite MLflow store, one
    ``prefeval serve`` process and W ``prefeval worker --concurrency 1`` processes (default 2),
    all started by tests/harness.py as in bench/api_load.py.

    Participants come from ``prefeval simulate`` (examples/thesis/teachers.yaml, its kinds in the
    same proportions, scaled to N; a 9x9 coin world of 3,223 states with optimal, Boltzmann and
    noisy teachers for --coin-participants). Half of the thesis participants (--cli-share) are
    submitted by ``prefeval submit`` processes, --cli-batch sets per file; the others and the coin
    world's are posted by --clients concurrent study apps, one participant per POST.

    Printed: submit throughput (API posts/s and CLI sets/s), time from the first submit to the
    last result committed in SQL and to the last evaluation in MLflow, the time of each read
    (GET results pages as JSON and CSV, the first and the last page; GET summary; GET report;
    ``prefeval results`` of the whole study as JSON and CSV), and the peak memory (VmHWM) of the
    server, each worker (its pool process included) and each command-line process.

Rerun
    .venv/bin/python bench/study_scale.py --quick                 # 200 + 20 participants, a few minutes
    .venv/bin/python bench/study_scale.py --participants 10000    # the full study: long on 2 cores
    Needs PostgreSQL (--pg-url) and Redis (--redis-url) as bench/api_load.py. Output goes to stdout
    and bench/results/study_scale[-quick].txt (--out, --no-save).
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="200 thesis and 20 coin-world participants")
    p.add_argument("--participants", type=int, default=None, help="thesis-sample participants (default 10000, quick 200)")
    p.add_argument("--coin-participants", type=int, default=None, help="9x9 coin-world participants (default N/50, quick 20)")
    p.add_argument("--clients", type=int, default=8, help="concurrent study apps posting over HTTP")
    p.add_argument("--cli-share", type=float, default=0.5, help="share of thesis participants sent by 'prefeval submit'")
    p.add_argument("--cli-batch", type=int, default=500, help="sets per 'prefeval submit' file")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--serve-workers", type=int, default=1)
    p.add_argument("--timeout", type=float, default=7200.0, help="seconds the jobs may take after the last submit")
    p.add_argument("--stall", type=float, default=300.0)
    p.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    p.add_argument("--keep", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.participants is None:
        args.participants = 200 if args.quick else 10000
    if args.coin_participants is None:
        args.coin_participants = 20 if args.quick else max(1, args.participants // 50)
    if min(args.participants, args.clients, args.cli_batch, args.workers) < 1 or not 0 <= args.cli_share <= 1:
        p.error("counts must be positive and --cli-share in [0, 1]")
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
ARGS = parse_args() if __name__ == "__main__" else None

import asyncio  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
from _common import REPO_ROOT, Tee, machine_header, results_path, seconds, table  # noqa: E402
from _pipeline import study_figures, study_id  # noqa: E402
from api_load import Bench, _terminate, load, wait_for_jobs  # noqa: E402

from tests.harness import command_environment  # noqa: E402

THESIS = REPO_ROOT / "examples" / "thesis"
COIN_WORLD = {  # bench/batched_participants.py's 9x9 world: 3,223 states, horizon 30
    "kind": "coinworld", "name": "scale-coins-9x9",
    "grid": [".........", ".Q.....D.", ".........", "....B....", ".........", ".N.....Q.", "....D....", ".........",
             "........."],
    "coins": {"Q": {"name": "quarter", "value": 25}, "D": {"name": "dime", "value": 10}, "N": {"name": "nickel", "value": 5}},
    "n_coins": 3, "horizon": 30, "slip": 0.1,
}
COIN_TEACHERS = [
    {"kind": "optimal", "share": 0.5, "demonstrations": 2},
    {"kind": "boltzmann", "share": 0.25, "demonstrations": 4, "rationality": 0.5},
    {"kind": "noisy", "share": 0.25, "demonstrations": 4, "mistake_rate": 0.1},
]


def peak_rss(pid: int) -> int:
    """VmHWM (peak resident memory) of a live process, bytes; 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def group_peaks(process) -> list[int]:
    """Peak memory of a harness process and of each of its children (a worker's pool process)."""
    pids = [process.pid]
    with contextlib.suppress(OSError):
        pids += [int(p) for p in Path(f"/proc/{process.pid}/task/{process.pid}/children").read_text().split()]
    return [peak_rss(p) for p in pids]


def run_measured(argv: list[str], *, env: dict, cwd: Path) -> tuple[int, float, int, str]:
    """(exit code, seconds, peak RSS bytes, output) of a command. The peak is its VmHWM, read
    every 20 ms while it runs (rusage's maximum would count this process's memory at the fork)."""
    begin = time.perf_counter()
    peak = 0
    with open(cwd / "cli.out", "wb") as out:
        process = subprocess.Popen(argv, env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT)
        while process.poll() is None:
            peak = max(peak, peak_rss(process.pid))
            time.sleep(0.02)
    return process.returncode, time.perf_counter() - begin, peak, (cwd / "cli.out").read_text(errors="replace")


def simulate(env_spec: dict, teachers: list[dict], n: int, *, folder: Path, tag: str, env: dict) -> list[dict]:
    """N participants of ``prefeval simulate``: the teachers' shares scaled to N, unique ids."""
    counts = [round(t["share"] * n) for t in teachers]
    counts[0] += n - sum(counts)
    entries = [
        {k: v for k, v in t.items() if k != "share"} | {"participants": c, "name": f"{tag}-{t.get('name', t['kind'])}"}
        for t, c in zip(teachers, counts) if c > 0
    ]
    (folder / f"{tag}-env.yaml").write_text(yaml.safe_dump(env_spec))
    (folder / f"{tag}-teachers.yaml").write_text(yaml.safe_dump(entries))
    out = folder / f"{tag}.jsonl"
    code, _took, _, text = run_measured(
        [sys.executable, "-m", "cli.main", "simulate", "--env", str(folder / f"{tag}-env.yaml"), "--teachers",
         str(folder / f"{tag}-teachers.yaml"), "--seed", "1", "--out", str(out)], env=env, cwd=folder)
    if code != 0:
        raise RuntimeError(f"prefeval simulate failed:\n{text[-2000:]}")
    sets = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    assert len(sets) == n, (len(sets), n)
    return sets


def thesis_teachers() -> list[dict]:
    entries = yaml.safe_load((THESIS / "teachers.yaml").read_text())
    total = sum(e["participants"] for e in entries)
    return [{**{k: v for k, v in e.items() if k != "participants"}, "share": e["participants"] / total} for e in entries]


def create_study(url: str, admin_token: str, name: str, environment: dict) -> dict[str, str]:
    """The study over HTTP (admin), and a submit token for it."""
    admin = {"Authorization": f"Bearer {admin_token}"}
    with httpx.Client(base_url=url, timeout=600) as client:
        made = client.post("/studies", headers=admin, json={
            "name": name, "environment": environment, "reward_observability": "full",
            "description": "bench/study_scale.py",
        })
        if made.status_code != 201:
            raise RuntimeError(f"POST /studies: {made.status_code} {made.text[:500]}")
        tokens = {}
        for scope in ("submit", "read"):
            answer = client.post(f"/studies/{name}/tokens", json={"scope": scope}, headers=admin)
            if answer.status_code != 201:
                raise RuntimeError(f"POST tokens: {answer.status_code} {answer.text[:300]}")
            tokens[scope] = answer.json()["token"]
    return tokens


def timed_get(client: httpx.Client, path: str, token: str, repeats: int = 3) -> tuple[float, int, int]:
    """(best seconds of ``repeats``, status, bytes) of a GET."""
    best, status, size = float("inf"), 0, 0
    for _ in range(repeats):
        begin = time.perf_counter()
        answer = client.get(path, headers={"Authorization": f"Bearer {token}"})
        best = min(best, time.perf_counter() - begin)
        status, size = answer.status_code, len(answer.content)
    return best, status, size


def mib(n: int) -> str:
    return f"{n / 2**20:.0f}"


def main(args) -> int:
    signal.signal(signal.SIGTERM, _terminate)  # stopped: the clean-up of ``with Bench`` still runs
    signal.signal(signal.SIGHUP, _terminate)
    out = Tee()
    save_to = results_path("study_scale", args.quick, args.out, args.no_save)
    out(f"study_scale: {' '.join(shlex.quote(a) for a in sys.argv)}")
    out(machine_header())
    n_thesis, n_coins = args.participants, args.coin_participants
    n_cli = round(args.cli_share * n_thesis)
    with Bench(args, out) as bench:
        env = command_environment(bench.env)
        folder = bench.folder
        began = time.perf_counter()
        thesis_sets = simulate(yaml.safe_load((THESIS / "environment.yaml").read_text()), thesis_teachers(), n_thesis,
                               folder=folder, tag="thesis", env=env)
        coin_sets = simulate(COIN_WORLD, COIN_TEACHERS, n_coins, folder=folder, tag="coins", env=env) if n_coins else []
        out(f"simulated {n_thesis} thesis and {n_coins} coin-world participants in {time.perf_counter() - began:.1f} s")
        bench.server.wait_healthy(120)
        max(w.wait_ready(120) for w in bench.workers)
        tokens = {"thesis-scale": create_study(bench.server.url, bench.admin_token, "thesis-scale", yaml.safe_load((THESIS / "environment.yaml").read_text()))}
        if coin_sets:
            tokens["coins-scale"] = create_study(bench.server.url, bench.admin_token, "coins-scale", COIN_WORLD)
        out(f"load: {n_thesis - n_cli} thesis + {n_coins} coin-world participants posted by {args.clients} clients (one per POST), "
            f"{n_cli} thesis participants by 'prefeval submit' in files of {args.cli_batch}; {args.workers} workers")

        from service.models import utcnow

        t0 = utcnow()
        clock0 = time.perf_counter()
        by_api = [("thesis-scale", s) for s in thesis_sets[n_cli:]] + [("coins-scale", s) for s in coin_sets]
        records = []
        for name in tokens:
            mine = [s for study, s in by_api if study == name]
            if mine:
                per_client = [mine[c::args.clients] for c in range(args.clients)]
                records += asyncio.run(load(bench.server.url, tokens[name]["submit"], name, per_client, 1, 0.0, time.perf_counter()))
        api_s = time.perf_counter() - clock0
        cli_runs = []
        clock1 = time.perf_counter()
        for k in range(0, n_cli, args.cli_batch):
            path = folder / f"cli-{k}.jsonl"
            path.write_text("".join(json.dumps(s) + "\n" for s in thesis_sets[k:k + args.cli_batch]))
            cli_runs.append(run_measured([sys.executable, "-m", "cli.main", "submit", "thesis-scale", str(path)], env=env, cwd=folder))
        cli_s = time.perf_counter() - clock1
        bad_posts = [r for r in records if r["status"] != 202]
        bad_cli = [r for r in cli_runs if r[0] != 0]
        latencies = np.array([r["latency_s"] for r in records]) * 1e3
        out("")
        out(table(["submitted by", "participants", "seconds", "per second", "p50 ms", "p99 ms", "refused"], [
            ["API, one per POST", len(records), f"{api_s:.1f}", f"{len(records) / api_s:.1f}" if records else "-",
             f"{np.median(latencies):.0f}" if records else "-", f"{np.percentile(latencies, 99):.0f}" if records else "-", len(bad_posts)],
            [f"prefeval submit, {args.cli_batch} per file", n_cli, f"{cli_s:.1f}", f"{n_cli / cli_s:.1f}" if n_cli else "-",
             "-", "-", len(bad_cli)],
        ]))
        if bad_posts or bad_cli:
            out(f"refused: {bad_posts[:2]} {[r[3][-300:] for r in bad_cli[:2]]}")

        finished = {}
        for name, n in (("thesis-scale", n_thesis), ("coins-scale", n_coins)):
            if name in tokens:
                sid = study_id(bench.db, name)
                finished[name] = (wait_for_jobs(bench.db, sid, n, timeout=args.timeout, stall=args.stall), study_figures(bench.db, sid, t0))
        out("")
        out(table(["study", "participants", "succeeded", "failed", "to the last result s", "per second", "to MLflow s"], [
            [name, f["jobs"], f["succeeded"], f["failed"], seconds(f["all_succeeded_s"]),
             f"{f['succeeded'] / f['all_succeeded_s']:.1f}" if f["all_succeeded_s"] else "-", seconds(f["all_in_mlflow_s"])]
            for name, (state, f) in finished.items()
        ]))

        reads = []
        read = tokens["thesis-scale"]["read"]
        with httpx.Client(base_url=bench.server.url, timeout=600) as client:
            last = max(0, n_thesis - 1000)
            for label, path in (
                ("results JSON, first page of 1000", "/studies/thesis-scale/results?limit=1000"),
                (f"results JSON, last page (offset {last})", f"/studies/thesis-scale/results?limit=1000&offset={last}"),
                ("results CSV, first page of 1000", "/studies/thesis-scale/results?limit=1000&format=csv"),
                ("results JSON, verdict filter, 100", "/studies/thesis-scale/results?limit=100&verdict=unadaptable"),
                ("summary", "/studies/thesis-scale/summary"),
                ("report", "/studies/thesis-scale/report"),
            ):
                took, status, size = timed_get(client, path, read)
                reads.append([label, f"{took:.3f}", status, f"{size / 1e3:.1f}", "-"])
        for fmt in ("json", "csv"):
            code, took, rss, _ = run_measured([sys.executable, "-m", "cli.main", "results", "thesis-scale", "--format", fmt], env=env, cwd=folder)
            reads.append([f"prefeval results --format {fmt} (whole study)", f"{took:.2f}", code, "-", mib(rss)])
        code, took, rss, _ = run_measured([sys.executable, "-m", "cli.main", "report", "thesis-scale", "--json"], env=env, cwd=folder)
        reads.append(["prefeval report --json", f"{took:.2f}", code, "-", mib(rss)])
        out("")
        out(table(["read", "seconds (best of 3 for HTTP)", "status / exit", "kB", "peak MiB"], reads))

        memory = [["prefeval serve", mib(max(group_peaks(bench.server)))]]
        for i, w in enumerate(bench.workers):
            peaks = group_peaks(w)
            memory.append([f"worker {i + 1} (main / pool)", " / ".join(mib(p) for p in peaks)])
        memory.append([f"prefeval submit (max of {len(cli_runs)})", mib(max((r[2] for r in cli_runs), default=0))])
        out("")
        out(table(["process", "peak RSS MiB"], memory))
    out(f"load average at the end {os.getloadavg()[0]:.2f}")
    out.save(save_to)
    ok = not bad_posts and not bad_cli and all(state["finished"] for state, _ in finished.values())
    out(f"=> {'PASS' if ok else 'FAIL'}: every submit accepted and every job ended")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))
