"""Build and solve a large coin world (`prefeval solve`'s work), against the code before the
fast builder and the compiled planning kernels.

What it measures
    examples/coinworld/large.yaml: 9×9, 16 coins, ``n_coins: 7``, horizon 50 (1,183,861
    reachable states). Each measurement is a child process that builds the environment and
    runs ``prefeval.evaluation.solve`` (π*, π̃, their exact returns, the completion
    probability, the ties), then prints its times and its peak resident memory (ru_maxrss):
    so every figure is one process's own, with nothing left over from another run.

    The baseline is the prefeval package as it was at BASELINE (``git archive`` into a
    temporary folder, put first on the child's path): the generic ``from_outcomes``
    construction and torch-op planning. Baseline and current run alternately, twice each,
    on a smaller version of the same map (``--small-coins``, default 4: 249,585 states)
    and the ratio of the faster of each pair is reported; the full-size world is measured
    once each (``--no-full-baseline`` skips the baseline there: about 90 s and 5.5 GiB).

    The current code's first run compiles its numba kernels into numba's cache; a warm-up
    child does that first, and its time is printed too (a fresh checkout pays it once).

    Targets (issue 12): the 1.18M-state world built and solved >= 4x faster than before, in
    <= 3 GiB. Issue 22: <= 10x a calibration (sorting 4e7 doubles, the child's first sort, just
    before: it touches fresh memory as the world's arrays do; a second, warm sort takes a third
    of the time on this VM and is printed too) and <= 2 GiB; the current code runs --full-runs
    times at full size (default 3) and the median ratio counts.

Rerun
    .venv/bin/python bench/coinworld_scale.py                  # ~8 min on 2 busy cores, 5.5 GiB
    .venv/bin/python bench/coinworld_scale.py --quick          # ~1 min: the ratio at n_coins 3
    .venv/bin/python bench/coinworld_scale.py --no-full-baseline
    Output: stdout and bench/results/coinworld_scale.txt (--out, --no-save).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import REPO_ROOT, Tee, gib, machine_header, results_path, table

BASELINE = "b37aed3"
"""The last commit before the fast coin-world construction and the compiled kernels."""
SPEC = REPO_ROOT / "examples" / "coinworld" / "large.yaml"

CHILD = r"""
import json, resource, sys, time
import torch, yaml
torch.set_num_threads(1)
from prefeval.environments import build_environment
from prefeval.evaluation import solve
import numpy as np
spec = yaml.safe_load(open(sys.argv[1]))
spec["n_coins"] = int(sys.argv[2])
# The calibration (issue 22): sorting 4e7 doubles in this fresh process, just before, as the
# issue timed it: its first sort touches its 320 MB output for the first time, as the world's
# arrays are (on this VM a first touch costs more than the sort); a second sort is kept too.
numbers = np.random.default_rng(0).standard_normal(40_000_000)
sorts = []
for _ in range(2):
    start = time.perf_counter()
    np.sort(numbers)
    sorts.append(time.perf_counter() - start)
del numbers
begin = time.perf_counter()
mdp = build_environment(spec)
built = time.perf_counter()
solution = solve(mdp=mdp)
solved = time.perf_counter()
print(json.dumps({
    "states": mdp.n_states, "build": built - begin, "solve": solved - built, "total": solved - begin,
    "calibration": sorts[0], "warm_sort": sorts[1],
    "optimal_return": solution.optimal_return, "least_ideal_return": solution.least_ideal_return,
    "ties": len(solution.ties), "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    "prefeval": __import__("prefeval").__file__,
}))
"""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--small-coins", type=int, default=4, help="n_coins of the smaller world the ratio is measured on")
    p.add_argument("--quick", action="store_true", help="n_coins 3 for the ratio, no baseline at full size")
    p.add_argument("--no-full-baseline", action="store_true", help="skip the baseline at full size")
    p.add_argument("--baseline", default=BASELINE, help="git revision of the baseline")
    p.add_argument("--full-runs", type=int, default=3, help="runs of the current code at full size (the median counts)")
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.small_coins, args.no_full_baseline = 3, True
    return args


def run_child(path: Path | None, n_coins: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (path, REPO_ROOT) if p is not None)
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(SPEC), str(n_coins)], env=env, capture_output=True, text=True, check=False,
        cwd=path or REPO_ROOT,
    )
    if done.returncode != 0:
        raise SystemExit(f"child failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f}"


def main(args) -> None:
    out = Tee()
    out("bench/coinworld_scale.py: build + solve of a large coin world, current vs " + args.baseline)
    out(machine_header())
    with tempfile.TemporaryDirectory(prefix="prefeval-baseline-") as tmp:
        archive = subprocess.run(["git", "archive", args.baseline, "prefeval"], cwd=REPO_ROOT, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        baseline = Path(tmp)
        warm = run_child(None, 3)  # large enough for every kernel
        out(f"warm-up (compiles the kernels into numba's cache on a fresh checkout): {warm['total']:.1f} s, {load()}")

        rows, pairs = [], {"baseline": [], "current": []}
        for _ in range(2):
            for name, path in (("baseline", baseline), ("current", None)):
                result = run_child(path, args.small_coins)
                result["load"] = load()
                pairs[name].append(result)
                out(f"  {name}, n_coins {args.small_coins}: {result['states']:,} states, {result['total']:.1f} s, {result['load']}")
        small = {name: min(results, key=lambda r: r["total"]) for name, results in pairs.items()}
        assert small["baseline"]["states"] == small["current"]["states"]
        for key in ("optimal_return", "least_ideal_return", "ties"):  # the same solution, not just the same speed
            assert abs(small["baseline"][key] - small["current"][key]) <= 1e-9 * max(1.0, abs(small["baseline"][key])), key
        for name in ("baseline", "current"):
            r = small[name]
            rows.append([name, f"{r['states']:,}", f"{r['build']:.2f}", f"{r['solve']:.2f}", f"{r['total']:.2f}", gib(r["peak_rss"]), r["load"]])
        speed_small = small["baseline"]["total"] / small["current"]["total"]

        runs = []
        for _ in range(args.full_runs):
            result = run_child(None, 7)
            result["load"] = load()
            result["ratio"] = result["total"] / result["calibration"]
            runs.append(result)
            out(f"  current, n_coins 7: {result['total']:.1f} s = {result['ratio']:.1f}x its calibration "
                f"({result['calibration']:.2f} s; warm sort {result['warm_sort']:.2f} s), "
                f"{gib(result['peak_rss'])} GiB, {result['load']}")
        runs.sort(key=lambda r: r["ratio"])
        full = {"current": runs[len(runs) // 2]}  # the median run
        if not args.no_full_baseline:
            full["baseline"] = run_child(baseline, 7)
            full["baseline"]["load"] = load()
        for name in ("baseline", "current"):
            if name in full:
                r = full[name]
                rows.append([f"{name} (full)", f"{r['states']:,}", f"{r['build']:.2f}", f"{r['solve']:.2f}", f"{r['total']:.2f}", gib(r["peak_rss"]), r["load"]])

    out("")
    out(table(["code", "states", "build s", "solve s", "total s", "peak RSS GiB", "load (1 min) after"], rows, align="lrrrrrl"))
    out("")
    out(f"same process pairs, n_coins {args.small_coins}: current is {speed_small:.1f}x faster "
        f"(peak RSS {small['current']['peak_rss'] / small['baseline']['peak_rss']:.2f}x the baseline's)")
    c = full["current"]
    out("Targets:")
    if "baseline" in full:
        ratio = full["baseline"]["total"] / c["total"]
        out(f"  >= 4x faster at {c['states']:,} states: {ratio:.1f}x -> {'MET' if ratio >= 4 else 'NOT MET'}")
    else:
        out(f"  >= 4x faster at {c['states']:,} states: not measured at full size (--no-full-baseline); {speed_small:.1f}x on the smaller world")
    out(f"  <= 3 GiB peak RSS at {c['states']:,} states: {gib(c['peak_rss'])} GiB -> {'MET' if c['peak_rss'] <= 3 * 2**30 else 'NOT MET'}")
    out("Targets (issue 22), the median of the current code's full-size runs:")
    ratios = ", ".join(f"{r['ratio']:.1f}" for r in runs)
    out(f"  <= 10x the calibration (sorting 4e7 doubles, {c['calibration']:.2f} s): {c['ratio']:.1f}x "
        f"(runs {ratios}) -> {'MET' if c['ratio'] <= 10 else 'NOT MET'}")
    worst = max(r["peak_rss"] for r in runs)
    out(f"  <= 2 GiB peak RSS: {gib(worst)} GiB (the largest of the runs) -> {'MET' if worst <= 2 * 2**30 else 'NOT MET'}")
    out.save(results_path("coinworld_scale", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(parse_args())
