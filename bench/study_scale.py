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

    After the jobs, the reads are also timed in this process against the query code of --baseline
    (service/analysis.py, queries.py and reports.py as that commit had them, loaded from git), on
    the same database, alternately, best of 2: the summary, the report, a deep page by offset and
    by cursor, and the whole study as JSON; with each call's peak memory above what the process
    held before it (VmHWM, reset through /proc/self/clear_refs).

    Printed: submit throughput (API posts/s and CLI sets/s), time from the first submit to the
    last result committed in SQL and to the last evaluation in MLflow, the time of each read
    (GET results pages as JSON and CSV, the first and the last page; GET summary; GET report;
    ``prefeval results`` of the whole study as JSON and CSV), and the peak memory (VmHWM) of the
    server, each worker (its pool process included) and each command-line process.

Rerun
    .venv/bin/python bench/study_scale.py --quick                 # 200 + 20 participants, a few minutes
    .venv/bin/python bench/study_scale.py --participants 10000    # the full study: long on 2 cores
    .venv/bin/python bench/study_scale.py --participants 10000 --keep, then --database bench_api_<pid>
                                                                  # the reads again, on that database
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
    p.add_argument("--worker-nice", type=int, default=None, choices=range(20), metavar="0-19",
                   help="the workers' niceness (PREFEVAL_WORKER_NICE), as bench/api_load.py")
    p.add_argument("--timeout", type=float, default=7200.0, help="seconds the jobs may take after the last submit")
    p.add_argument("--stall", type=float, default=300.0)
    p.add_argument("--pg-url", default="postgresql://postgres@127.0.0.1")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/11")
    p.add_argument("--keep", action="store_true")
    p.add_argument("--database", default=None, metavar="NAME",
                   help="only the reads, on the database of an earlier run kept with --keep (bench_api_<pid>): "
                        "a server of its own, no workers, nothing submitted")
    p.add_argument("--baseline", default="dfbcdb7", metavar="REV",
                   help="the commit whose service/{analysis,queries,reports}.py the reads are compared against")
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
import re  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
from _common import REPO_ROOT, Tee, machine_header, results_path, seconds, table  # noqa: E402
from _pipeline import study_figures, study_id  # noqa: E402
from api_load import Bench, Server, _terminate, load, wait_for_jobs  # noqa: E402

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


def measure_reads(
    servers: list[tuple[str, str, bool]], read: str, n_thesis: int, *, env: dict, folder: Path,
    baseline: tuple[str, Path] | None = None,
) -> list[list]:
    """The reads of the thesis study over HTTP (``servers``: see http_reads) and by the command
    line (best of 2, its peak the larger): [label, seconds, status, kB, peak MiB]; ``baseline``
    (rev, its files): each command of that commit's too, in turn with today's."""
    reads = http_reads(servers, read, n_thesis)
    commands = [(f"prefeval results --format {fmt} (whole study)",
                 ["results", "thesis-scale", "--format", fmt, "--output", str(folder / f"results.{fmt}")])
                for fmt in ("json", "jsonl", "csv", "parquet")]
    commands.append(("prefeval report --json", ["report", "thesis-scale", "--json"]))
    for label, argv in commands:  # best of 2 each, the baseline's and today's in turn
        runs = [(f"{label}, {baseline[0]}", {**env, "PYTHONPATH": str(baseline[1])})] if baseline else []
        runs.append((label, env))
        best: dict[str, tuple[float, int, int]] = {}
        for _ in range(2):
            for name, run_env in runs:
                code, took, rss, _ = run_measured([sys.executable, "-m", "cli.main", *argv], env=run_env, cwd=folder)
                seen = best.get(name)
                best[name] = (min(took, seen[0]) if seen else took, code if not seen else max(code, seen[1]),
                              max(rss, seen[2]) if seen else rss)
        reads += [[name, f"{took:.2f}", code, "-", mib(rss)] for name, (took, code, rss) in best.items()]
    return reads


def http_reads(servers: list[tuple[str, str, bool]], read: str, n_thesis: int) -> list[list]:
    """GET results pages (JSON, CSV; the first, the last by offset and by cursor), summary and
    report of each server (label, url, whether it takes a cursor), one after the other on each
    GET so that they share the load: [label, best seconds of 3, status, kB, "-"]."""
    reads = []
    clients = [(label, httpx.Client(base_url=url, timeout=600), with_cursor) for label, url, with_cursor in servers]
    last = max(0, n_thesis - 1000)
    before_last = clients[0][1].get(f"/studies/thesis-scale/results?limit=1&offset={max(0, last - 1)}",
                                    headers={"Authorization": f"Bearer {read}"}).json()
    cursor = before_last["results"][0]["job"] if before_last.get("results") and last else None
    for name, path in (
        ("results JSON, first page of 1000", "/studies/thesis-scale/results?limit=1000"),
        (f"results JSON, last page (offset {last})", f"/studies/thesis-scale/results?limit=1000&offset={last}"),
        ("results JSON, last page (cursor)", "/studies/thesis-scale/results?limit=1000"
         + (f"&cursor={cursor}" if cursor is not None else "")),
        ("results CSV, first page of 1000", "/studies/thesis-scale/results?limit=1000&format=csv"),
        ("results JSON, verdict filter, 100", "/studies/thesis-scale/results?limit=100&verdict=unadaptable"),
        ("summary", "/studies/thesis-scale/summary"),
        ("report", "/studies/thesis-scale/report"),
    ):
        for label, client, with_cursor in clients:
            if "cursor" in name and not with_cursor:
                continue
            took, status, size = timed_get(client, path, read)
            reads.append([name + label, f"{took:.3f}", status, f"{size / 1e3:.1f}", "-"])
    for _, client, _ in clients:
        client.close()
    return reads


def baseline_tree(rev: str, folder: Path) -> Path:
    """The files of commit ``rev`` (git archive: the repository itself is not touched), for its
    command line to run on the same database."""
    tree = folder / f"baseline-{rev}"
    tree.mkdir()
    archive = subprocess.run(["git", "archive", rev], cwd=REPO_ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree


BASELINE_MODULES = ("analysis", "queries", "reports")
MOVED = {
    "service.db": "service.store.db", "service.models": "service.store.models",
    "service.records": "service.store.records", "service.schema": "service.api.documents",
    "service.figures": "service.render.figures", "service.study_figures": "service.render.study_figures",
    "service.report_html": "service.render.report_html", "service.tracking import flatten": "service.vocabulary import flatten",
}
"""Where what an older commit's modules import is today (service/ in rooms, issue 18)."""


def baseline_modules(rev: str) -> dict[str, types.ModuleType]:
    """service/analysis.py, queries.py and reports.py as commit ``rev`` had them, as modules of
    their own (importing each other, and today's service for the rest, where it is now)."""
    modules = {}
    for name in BASELINE_MODULES:
        source = subprocess.run(["git", "show", f"{rev}:service/{name}.py"], cwd=REPO_ROOT, capture_output=True,
                                text=True, check=True).stdout
        for other in BASELINE_MODULES:
            source = source.replace(f"from service.{other} import", f"from _baseline_{other} import")
        for old, new in MOVED.items():
            source = re.sub(rf"\bfrom {re.escape(old)}\b", f"from {new}", source)
        if "    JOB_STATES,\n" in source:  # moved from the models to the vocabulary
            source = source.replace("    JOB_STATES,\n", "").replace(
                "from service.errors import", "from service.vocabulary import JOB_STATES\nfrom service.errors import", 1)
        module = types.ModuleType(f"_baseline_{name}")
        sys.modules[module.__name__] = module  # dataclasses look their module up
        exec(compile(source, f"{rev}:service/{name}.py", "exec"), module.__dict__)
        modules[name] = module
    return modules


def _memory(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


def timed_call(call, repeats: int = 2) -> tuple[float, int, object]:
    """(best seconds of ``repeats``, the most memory one call added to this process's resident
    memory, the last result)."""
    best, peak, result = float("inf"), 0, None
    for _ in range(repeats):
        result = None
        with contextlib.suppress(OSError):
            Path("/proc/self/clear_refs").write_text("5")  # VmHWM back to VmRSS
        before = _memory("VmRSS")
        begin = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - begin)
        peak = max(peak, _memory("VmHWM") - before)
    return best, peak, result


def _groups_agree(new: dict, old: dict) -> bool:
    """The report's groups and comparisons the same; the means of the returns to rounding (SQL sums them)."""
    means = ("optimal_return_mean", "least_ideal_return_mean", "learned_return_mean", "evd_mean")
    if new["comparisons"] != old["comparisons"] or len(new["groups"]) != len(old["groups"]):
        return False
    for a, b in zip(new["groups"], old["groups"]):
        if {k: v for k, v in a.items() if k not in means} != {k: v for k, v in b.items() if k not in means}:
            return False
        if not all((a[k] is None) == (b[k] is None) and (a[k] is None or abs(a[k] - b[k]) <= 1e-12 * abs(b[k]) + 1e-300)
                   for k in means):
            return False
    return True


def _settled(rows: list[dict]) -> list[dict]:
    """Rows without what the workers still change while they log to MLflow."""
    return [{k: v for k, v in r.items() if k not in ("mlflow_run_id", "in_mlflow")} for r in rows]


def compare_with_baseline(db, study: str, rev: str) -> str:
    """The reads in this process: --baseline's query code against today's, on the same database."""
    from service.read import queries, reports

    old = baseline_modules(rev)
    total = queries.results_page(db, study=study, limit=0)[0]
    deep = max(0, total - 1000)
    cursor = queries.results_page(db, study=study, limit=1, offset=deep - 1)[1][0]["job"] if deep else None

    def whole_json_old():
        return len(json.dumps(old["queries"].study_results(db, study=study, current=True)))

    def whole_json_new():  # the text prefeval results --format json writes, a page at a time
        pages = queries.iter_results(db, study=study, current=True)
        return 2 + sum(len(", ".join(json.dumps(r) for r in page)) + 2 for page in pages) - 2

    cases = [
        ("summary", lambda: old["reports"].study_summary(db, study=study), lambda: reports.study_summary(db, study=study)),
        ("report (every group, participants)", lambda: old["reports"].study_report(db, study=study),
         lambda: reports.study_report(db, study=study)),
        (f"a page of 1000 at offset {deep} / by cursor",
         lambda: old["queries"].results_page(db, study=study, limit=1000, offset=deep),
         lambda: queries.results_page(db, study=study, limit=1000, after=cursor)),
        ("the whole study as JSON (one list / pages)", whole_json_old, whole_json_new),
    ]
    rows, agree = [], {}
    for label, before, after in cases:
        old_s, old_peak, old_result = timed_call(before)
        new_s, new_peak, new_result = timed_call(after)
        if label.startswith("report"):
            agree[label] = _groups_agree(new_result, old_result) and (
                _settled(new_result["participants"]) == _settled(old_result["participants"]))
        elif label.startswith("a page"):
            agree[label] = _settled(old_result[1]) == _settled(new_result[1])
        elif label.startswith("the whole"):
            paged = [r for page in queries.iter_results(db, study=study, current=True) for r in page]
            agree[label] = _settled(paged) == _settled(old["queries"].study_results(db, study=study, current=True))
        else:
            agree[label] = old_result == new_result
        rows.append([label, f"{old_s:.2f}", f"{new_s:.2f}", f"{old_s / new_s:.1f}x", mib(old_peak), mib(new_peak),
                     "yes" if agree[label] else "NO"])
    load_now = os.getloadavg()[0]
    return (f"in process, {rev} against today (best of 2 each, alternately; load average {load_now:.1f}):\n"
            + table(["read", f"{rev} s", "today s", "speed-up", f"{rev} +MiB", "today +MiB", "same result"], rows))


def reads_only(args) -> int:
    """--database: the reads of a kept run again: a server of today's code and one of --baseline's on that
    database, side by side, no workers; the command lines of both."""
    import secrets

    from service.settings import Settings
    from service.store.db import Database

    out = Tee()
    save_to = results_path("study_scale-reads", args.quick, args.out, args.no_save)
    out(f"study_scale: {' '.join(shlex.quote(a) for a in sys.argv)}")
    out(machine_header())
    url = args.pg_url.rstrip("/") + "/" + args.database
    folder = Path(tempfile.mkdtemp(prefix="prefeval-bench-reads-"))
    admin = secrets.token_hex(24)
    settings_env = {"PREFEVAL_DATABASE_URL": url, "PREFEVAL_BROKER_URL": args.redis_url,
                    "PREFEVAL_QUEUE": f"bench-reads-{os.getpid()}", "MLFLOW_TRACKING_URI": f"sqlite:///{folder / 'mlflow.db'}"}
    env = command_environment(settings_env)
    db = Database(Settings.from_env(settings_env, cwd=folder))
    tree = baseline_tree(args.baseline, folder)
    server = Server(env={**env, "PREFEVAL_ADMIN_TOKEN": admin}, cwd=folder, log=folder / "serve.log").start()
    # The baseline's server on the same database, beside it: the same GETs, in turn (it has no cursor).
    old_server = Server(env={**env, "PREFEVAL_ADMIN_TOKEN": admin, "PYTHONPATH": str(tree)}, cwd=folder,
                        log=folder / "serve-baseline.log").start()
    try:
        server.wait_healthy(120)
        old_server.wait_healthy(120)
        with httpx.Client(base_url=server.url, timeout=60) as client:
            made = client.post("/studies/thesis-scale/tokens", json={"scope": "read"},
                               headers={"Authorization": f"Bearer {admin}"})
            made.raise_for_status()
            read = made.json()["token"]
        from service.read.queries import results_page

        n_thesis = results_page(db, study="thesis-scale", limit=0)[0]
        out(f"reads of database {args.database}: {n_thesis} thesis-scale evaluations")
        servers = [("", server.url, True), (f", {args.baseline}", old_server.url, False)]
        reads = measure_reads(servers, read, n_thesis, env=env, folder=folder, baseline=(args.baseline, tree))
        out("")
        out(table(["read", "seconds (best of 3 for HTTP)", "status / exit", "kB", "peak MiB"], reads))
        out("")
        out(table(["process", "peak RSS MiB"], [["prefeval serve", mib(max(group_peaks(server)))],
                                                 [f"prefeval serve, {args.baseline}", mib(max(group_peaks(old_server)))]]))
        out("")
        out(compare_with_baseline(db, "thesis-scale", args.baseline))
    finally:
        server.stop()
        old_server.stop()
        db.dispose()
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    out(f"load average at the end {os.getloadavg()[0]:.2f}")
    out.save(save_to)
    return 0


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

        from service.store.models import utcnow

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

        reads = measure_reads([("", bench.server.url, True)], tokens["thesis-scale"]["read"], n_thesis, env=env,
                              folder=folder, baseline=(args.baseline, baseline_tree(args.baseline, folder)))
        out("")
        out(table(["read", "seconds (best of 3 for HTTP)", "status / exit", "kB", "peak MiB"], reads))
        out("")
        out(compare_with_baseline(bench.db, "thesis-scale", args.baseline))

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
    sys.exit(reads_only(ARGS) if ARGS.database else main(ARGS))
