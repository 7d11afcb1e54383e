"""Time of ONE Deep MaxEnt IRL training iteration against state count, prefeval vs imitation.

What it measures
    A ``kind: gridworld`` of N×N states (5 actions, slip 0.3, 8 random features), horizon 50,
    one participant with 16 demonstrations of 50 steps (uniform random policy).

    prefeval: ``learn_rewards`` with ``IRLConfig(iterations=k+1, tolerance=0)`` (reward network
    (32, 32), float32 unless --dtype); its ``progress`` callback time-stamps the end of every
    iteration, and the interval between two stamps is exactly one training iteration: Adam
    step, network forward, soft value iteration over the horizon, policy propagation, the
    closed-form gradient's backward pass and the log-likelihood bookkeeping. The first
    iteration (which also holds the set-up) is not counted; the median of the k others is.

    imitation 1.0.1 (``imitation.algorithms.mce_irl``, the tabular MCE IRL of the HumanCompat
    ``imitation`` library): ``MCEIRL._train_step`` — reward net forward (BasicRewardNet,
    hidden (32, 32), state only), ``mce_occupancy_measures`` (which runs ``mce_partition_fh``
    then propagates), backward and Adam step — on the same gridworld as a dense float64
    S×A×S ``transition_matrix`` (T[s, a, successors[s, u]] += probabilities[s, a, u]) and the
    standardised features as ``observation_matrix``, same horizon. It only runs while the
    dense array fits (--max-dense-gib, default 16 GiB, and the memory available now); beyond
    that the table says "does not fit". imitation pays the reward in the current state and
    prefeval on arrival: the same amount of work, so the times compare.

    Also printed: a breakdown of prefeval's iteration by component (same computation, timed
    piece by piece), the RSS growth of each measurement (a sampling thread; approximate), a
    cross-check that prefeval's ``expected_visitation`` and imitation's
    ``mce_occupancy_measures`` agree for the same time-indexed policy, and with --profile a
    cProfile of prefeval's iterations at the largest size.

    Targets: >= 100x faster than imitation at 4,096 states; <= 1.5 s per iteration at 10^6 (issue 12);
    >= 300x at 4,096 and >= 3,000x at 16,384 in one run, <= 0.9 s of CPU at 10^6 (issue 22).

Rerun
    make bench                                  # every script, in .venv-bench
    .venv-bench/bin/python bench/irl_iteration.py --quick        # 1,024 - 16,384 states, ~2 min
    .venv-bench/bin/python bench/irl_iteration.py                # 1,024 - 10^6 states
    .venv-bench/bin/python bench/irl_iteration.py --sizes 32 64 --threads 2 --profile
    (.venv/bin/python works too: without imitation installed, prefeval is reported alone.)

    Output goes to stdout and bench/results/irl_iteration[-quick].txt (--out, --no-save).
    --threads (default 1) sets torch's and BLAS's threads for both libraries: on this
    2-core machine other processes make 2 OpenMP threads up to 10x slower, so 1 is the
    reproducible default.
"""

from __future__ import annotations

import argparse
import os
import sys

BASELINE = "752482e"
"""Issue 12's starting point: soft backups and propagation as torch ops, 3.95-4.14 s per
iteration at 10^6 states."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="grid sides N (S = N^2); default 32 64 128 256 512 1000")
    p.add_argument("--quick", action="store_true", help="sizes 32 64 128, fewer iterations")
    p.add_argument("--horizon", type=int, default=50)
    p.add_argument("--iterations", type=int, default=None, help="prefeval iterations timed per size (default 5, quick 3)")
    p.add_argument("--imitation-iterations", type=int, default=3, help="imitation steps timed per size (at most)")
    p.add_argument("--imitation-budget", type=float, default=60.0, help="stop timing imitation steps after this many seconds (>= 1 step)")
    p.add_argument("--max-dense-gib", type=float, default=16.0, help="largest dense S*A*S float64 array imitation may allocate")
    p.add_argument("--trajectories", type=int, default=16)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="prefeval's IRL dtype")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-imitation", action="store_true")
    p.add_argument("--no-breakdown", action="store_true")
    p.add_argument("--baseline", default=BASELINE, help="git revision timed against the current code at the largest size")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline (it needs this repository's git history)")
    p.add_argument("--baseline-rounds", type=int, default=2, help="child processes of each, taking turns (default 2)")
    p.add_argument("--profile", action="store_true", help="cProfile prefeval's iterations at the largest size")
    p.add_argument("--out", default=None, help="output file (under bench/results/)")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.sizes is None:
        args.sizes = [32, 64, 128] if args.quick else [32, 64, 128, 256, 512, 1000]
    if args.iterations is None:
        args.iterations = 3 if args.quick else 5
    return args


BENCH_DIR = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, BENCH_DIR)
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import cProfile  # noqa: E402
import gc  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import (  # noqa: E402
    REPO_ROOT,
    RESULTS_DIR,
    IterationClock,
    PeakRSS,
    Tee,
    available_memory,
    gib,
    machine_header,
    results_path,
    sample_demonstrations,
    seconds,
    table,
)

from prefeval.environments import build_environment  # noqa: E402
from prefeval.irl import IRLConfig, learn_rewards  # noqa: E402
from prefeval.planning import expected_visitation, soft_value_iteration  # noqa: E402

IMITATION_ERROR: str | None = None
try:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from imitation.algorithms import mce_irl
        from imitation.rewards import reward_nets
        from imitation.util import logger as imit_logger
        from seals import base_envs
except Exception as exc:  # report any import failure
    IMITATION_ERROR = f"{type(exc).__name__}: {exc}"


# -- prefeval --------------------------------------------------------------------------------------
def time_prefeval(mdp, demo, args):
    config = IRLConfig(iterations=args.iterations + 1, tolerance=0.0, dtype=args.dtype)
    clock = IterationClock()
    gc.collect()
    with PeakRSS() as mem:
        begin = time.perf_counter()
        learn_rewards(mdp=mdp, demonstrations=[demo], config=config, progress=clock)
        total = time.perf_counter() - begin
    intervals = clock.intervals()
    first = clock.stamps[0] - begin
    return {
        "per_iteration": float(np.median(intervals)), "cpu_per_iteration": float(np.median(clock.cpu_intervals())),
        "min": float(intervals.min()), "first": first, "total": total, "rss": mem.growth,
    }


def breakdown(mdp, demo, args, repeats=2):
    """The pieces of one learn_rewards iteration, timed separately (medians of ``repeats``)."""
    try:  # learn_rewards picks its thread count by problem size; do the same
        from prefeval.threads import threads_for
    except ImportError:
        return _breakdown(mdp, demo, args, repeats)
    with threads_for(mdp.n_states * mdp.n_actions):
        return _breakdown(mdp, demo, args, repeats)


def _breakdown(mdp, demo, args, repeats):
    from prefeval import irl as irl_module  # private helpers: the bench follows learn_rewards

    dtype = getattr(torch, args.dtype)
    features = irl_module.standardize(mdp.features, dtype)
    demos = irl_module._demos_as_tensors(mdp, [demo], dtype)
    net = irl_module.BatchedRewardNetwork(n_participants=1, n_features=mdp.n_features, hidden_sizes=(32, 32), seed=0, dtype=dtype)
    defaults = IRLConfig()
    opt = torch.optim.Adam(net.parameters(), lr=defaults.learning_rate, weight_decay=defaults.weight_decay)
    times = {k: [] for k in ("network forward", "soft value iteration", "policy propagation", "backward", "log-likelihood", "Adam step")}
    by_chunks = net.chunked(features)  # as learn_rewards goes on large CPU worlds
    soft = None
    for _ in range(repeats):
        t0 = time.process_time()
        reward = net.rewards(features) if by_chunks else net(features)
        t1 = time.process_time()
        with torch.no_grad():
            soft = soft_value_iteration(mdp=mdp, state_reward=reward.detach(), reuse=soft)
            t2 = time.process_time()
            visitation = irl_module._visitation(mdp, soft.policies, demos, 1)
        t3 = time.process_time()
        opt.zero_grad()
        if by_chunks:
            net.accumulate_gradient(features, visitation - demos.visitation)
        else:
            reward.backward(visitation - demos.visitation)
        t4 = time.process_time()
        with torch.no_grad():
            irl_module._negative_log_likelihood(mdp, soft, reward, demos, 1)
        t5 = time.process_time()
        opt.step()
        t6 = time.process_time()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
            times[key].append(dt)
        del visitation, reward
    return {k: float(np.median(v)) for k, v in times.items()}


def profile_prefeval(mdp, demo, args, top=18):
    config = IRLConfig(iterations=2, tolerance=0.0, dtype=args.dtype)
    learn_rewards(mdp=mdp, demonstrations=[demo], config=IRLConfig(iterations=1, tolerance=0.0, dtype=args.dtype))
    prof = cProfile.Profile()
    prof.enable()
    learn_rewards(mdp=mdp, demonstrations=[demo], config=config)
    prof.disable()
    stream = io.StringIO()
    pstats.Stats(prof, stream=stream).sort_stats("tottime").print_stats(top)
    lines = [ln for ln in stream.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if "ncalls" in ln)
    return [lines[0], *lines[start:]]


@contextmanager
def kernels_from(work: int):
    """Use prefeval's compiled kernels from ``work`` elements per backup (0: always, 1 << 62: never)."""
    import prefeval.planning as planning

    previous = planning.KERNEL_MIN_WORK
    planning.KERNEL_MIN_WORK = work
    try:
        yield
    finally:
        planning.KERNEL_MIN_WORK = previous


def against_the_bound(mdp, demo, args, repeats=3):
    """The soft value iteration (50 backups) and the policy propagation of one iteration, with
    the compiled kernels and with the torch ops (interleaved, best of ``repeats``), against
    what the memory traffic and the exponentials need at least on this machine: bytes
    moved / the copy bandwidth measured here, and S·A exp per backup at torch's vectorised
    exp rate measured here."""
    from prefeval import irl as irl_module

    dtype = getattr(torch, args.dtype)
    item = torch.finfo(dtype).bits // 8
    demos = irl_module._demos_as_tensors(mdp, [demo], dtype)
    reward = torch.randn(mdp.n_states, 1, dtype=dtype)
    best = {}
    previous = None
    for _ in range(repeats):
        for name, work in (("compiled", 0), ("torch ops", 1 << 62)):
            with kernels_from(work):
                begin = time.process_time()
                soft = soft_value_iteration(mdp=mdp, state_reward=reward, reuse=previous if name == "compiled" else None)
                middle = time.process_time()
                irl_module._visitation(mdp, soft.policies, demos, 1)
                end = time.process_time()
            if name == "compiled":
                previous = soft
            best[(name, "backward")] = min(best.get((name, "backward"), 1e9), middle - begin)
            best[(name, "forward")] = min(best.get((name, "forward"), 1e9), end - middle)
            del soft
    S, A, E, H = mdp.n_states, mdp.n_actions, mdp.executed.mix.shape[1], mdp.horizon
    source = np.ones(max(S * A, 1 << 22), dtype=np.float32)
    sink = np.empty_like(source)
    copy = min(timed(lambda: np.copyto(sink, source)) for _ in range(5))
    bandwidth = 2 * source.nbytes / copy  # read + write
    x = torch.zeros(S * A, dtype=dtype)
    exp_rate = S * A / min(timed(lambda: torch.exp(x, out=x)) for _ in range(5))
    # A backup forms r + γV_{t+1} (reads two arrays, writes one), reads the E int32 successor
    # indices and the target it gathers, and writes V_t; a propagation forms the same target,
    # reads the indices, the target, V_t and the mass, and writes the next mass. Each takes
    # S·A exponentials (the propagation recomputes π_t = exp(Q_t − V_t) instead of storing it).
    target_bytes = 3 * S * item
    backup_bytes = target_bytes + E * S * 4 + S * item + S * item
    propagate_bytes = target_bytes + E * S * 4 + 4 * S * item
    bound = {
        "backward": H * (backup_bytes / bandwidth + S * A / exp_rate),
        "forward": H * (propagate_bytes / bandwidth + S * A / exp_rate),
    }
    return best, bound, bandwidth, exp_rate


def timed(fn) -> float:
    begin = time.process_time()
    fn()
    return time.process_time() - begin


# -- the baseline commit ----------------------------------------------------------------------------
CHILD = r"""
import json, re, sys, time
import numpy as np, torch

def peak_rss():  # this process's own high-water mark: ru_maxrss keeps the forking parent's across exec
    return int(re.search(r"VmHWM:\s+(\d+) kB", open("/proc/self/status").read()).group(1)) * 1024

torch.set_num_threads(1)
sys.path.insert(1, sys.argv[1])
import prefeval
from prefeval.environments import build_environment
from prefeval.irl import IRLConfig, learn_rewards
from _common import sample_demonstrations
size, iterations, horizon, n_trajectories, dtype = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
mdp = build_environment({"kind": "gridworld", "size": size, "horizon": horizon, "seed": 0})
demo = sample_demonstrations(mdp, n_trajectories=n_trajectories, length=horizon, rng=np.random.default_rng(0))
learn_rewards(mdp=mdp, demonstrations=[demo], config=IRLConfig(iterations=1, tolerance=0.0, dtype=dtype))  # compiles
wall, cpu = [], []
def stamp(iteration, n_active):
    wall.append(time.perf_counter())
    cpu.append(time.process_time())
config = IRLConfig(iterations=iterations + 1, tolerance=0.0, dtype=dtype)
result = learn_rewards(mdp=mdp, demonstrations=[demo], config=config, progress=stamp)
print(json.dumps({
    "wall": float(np.median(np.diff(wall))), "cpu": float(np.median(np.diff(cpu))), "loss": result[0].curve.loss,
    "peak_rss": peak_rss(), "prefeval": prefeval.__file__,
}))
"""


def run_child(tree: Path | None, size: int, args) -> dict:
    """One iteration timing in a child process, with the package of ``tree`` (None: this one)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (tree, REPO_ROOT) if p is not None)
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(BENCH_DIR), str(size), str(args.iterations), str(args.horizon),
         str(args.trajectories), args.dtype],
        env=env, capture_output=True, text=True, check=False, cwd=tree or REPO_ROOT,
    )
    if done.returncode != 0:
        raise RuntimeError(f"child failed ({done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    expected = str(tree or REPO_ROOT)
    if not result["prefeval"].startswith(expected):
        raise RuntimeError(f"the child imported {result['prefeval']}, not the package under {expected}")
    return result


def against_the_baseline(size: int, args) -> tuple[dict, dict, list[str]]:
    """The current code and ``args.baseline`` (git archive in a temporary folder), one child
    process each per round, taking turns; the faster of each's rounds, and a line per run."""
    lines, runs = [], {"baseline": [], "current": []}
    with tempfile.TemporaryDirectory(prefix="prefeval-baseline-") as tmp:
        archive = subprocess.run(["git", "archive", args.baseline, "prefeval"], cwd=REPO_ROOT, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        for _ in range(args.baseline_rounds):
            for name, tree in (("baseline", Path(tmp)), ("current", None)):
                result = run_child(tree, size, args)
                result["load"] = os.getloadavg()[0]
                runs[name].append(result)
                lines.append(
                    f"  {name}: {result['wall']:.2f} s/it wall, {result['cpu']:.2f} s/it CPU, "
                    f"peak RSS {gib(result['peak_rss'])} GiB, load {result['load']:.1f}"
                )
    best = {name: min(results, key=lambda r: r["cpu"]) for name, results in runs.items()}
    # The same computation, not only the same speed: the first iteration's loss agrees (the same
    # network on the same demonstrations). The later ones may not: in a world that slips the
    # step is now the exact gradient of the likelihood (issue 17), the baseline's μ_D − E[μ] not.
    np.testing.assert_allclose(best["current"]["loss"][0], best["baseline"]["loss"][0], rtol=1e-4)
    return best["baseline"], best["current"], lines


# -- imitation -------------------------------------------------------------------------------------
def dense_bytes(n_states: int, n_actions: int) -> int:
    return n_states * n_actions * n_states * 8


def dense_transitions(mdp) -> np.ndarray:
    S, A, U = mdp.probabilities.shape
    T = np.zeros((S, A, S), dtype=np.float64)
    s = np.broadcast_to(np.arange(S)[:, None, None], (S, A, U))
    a = np.broadcast_to(np.arange(A)[None, :, None], (S, A, U))
    s2 = np.broadcast_to(mdp.successors[:, None, :], (S, A, U))
    np.add.at(T, (s.reshape(-1), a.reshape(-1), s2.reshape(-1)), mdp.probabilities.reshape(-1))
    return T


def imitation_demo_occupancy(demo, n_states: int) -> np.ndarray:
    """imitation's demo_state_om from trajectories: visits of s_0 ... s_H averaged over trajectories."""
    om = np.zeros(n_states)
    for traj in demo.trajectories:
        np.add.at(om, traj.states, 1.0)
    return om / len(demo.trajectories)


def standardized(features: np.ndarray) -> np.ndarray:
    x = features.astype(np.float64)
    std = x.std(axis=0)
    return ((x - x.mean(axis=0)) / np.where(std > 0, std, 1.0)).astype(np.float32)


def time_imitation(mdp, demo, args):
    with PeakRSS() as mem:
        t0 = time.perf_counter()
        T = dense_transitions(mdp)
        obs = standardized(mdp.features)
        state_reward = mdp.rewards[np.arange(mdp.n_states), 4, 4]  # r(s) of the gridworld (stay slot of Stay)
        env = base_envs.TabularModelPOMDP(
            transition_matrix=T,
            observation_matrix=obs,
            reward_matrix=state_reward,
            horizon=mdp.horizon,
            initial_state_dist=mdp.start.copy(),
        )
        build = time.perf_counter() - t0
        net = reward_nets.BasicRewardNet(env.observation_space, env.action_space, use_action=False, hid_sizes=(32, 32))
        logger = imit_logger.configure(folder=RESULTS_DIR / "imitation-logs", format_strs=[])
        trainer = mce_irl.MCEIRL(
            imitation_demo_occupancy(demo, mdp.n_states),
            env,
            net,
            rng=np.random.default_rng(0),
            optimizer_kwargs={"lr": 0.05},
            log_interval=None,
            custom_logger=logger,
        )
        obs_th = torch.as_tensor(env.observation_matrix, dtype=net.dtype)
        steps = []
        spent = 0.0
        while len(steps) < args.imitation_iterations + 1 and (not steps or spent < args.imitation_budget):
            begin = time.perf_counter()
            trainer._train_step(obs_th)
            steps.append(time.perf_counter() - begin)
            spent += steps[-1]
    timed = steps[1:] if len(steps) > 1 else steps  # drop the warm-up step when there are more
    result = {"per_iteration": float(np.median(timed)), "n": len(timed), "build": build, "rss": mem.growth}
    del trainer, env, T
    gc.collect()
    return result


def cross_check(mdp, args, compiled: bool = False) -> float:
    """max |Δ| of prefeval's vs imitation's visitation for one time-indexed policy (states 1..H);
    ``compiled``: prefeval's soft value iteration and propagation in its numba kernels."""
    torch.manual_seed(0)
    r = torch.randn(mdp.n_states, 1, dtype=torch.float64)
    with kernels_from(0 if compiled else 1 << 62):
        policies = soft_value_iteration(mdp=mdp, state_reward=r).policies
        start = torch.as_tensor(mdp.start, dtype=torch.float64)[:, None]
        ours = expected_visitation(mdp=mdp, policies=policies, start=start, n_steps=mdp.horizon)[:, 0].numpy()
    pi = torch.stack([p[:, :, 0] for p in policies]).numpy()
    env = base_envs.TabularModelPOMDP(
        transition_matrix=dense_transitions(mdp),
        observation_matrix=np.zeros((mdp.n_states, 1), dtype=np.float32),
        reward_matrix=np.zeros(mdp.n_states),
        horizon=mdp.horizon,
        initial_state_dist=mdp.start.copy(),
    )
    D, _ = mce_irl.mce_occupancy_measures(env, pi=pi)
    return float(np.abs(D[1:].sum(axis=0) - ours).max())


# -- main ------------------------------------------------------------------------------------------
def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out("bench/irl_iteration.py: seconds per Deep MaxEnt IRL iteration, prefeval vs imitation MCE IRL")
    out(machine_header())
    out(
        f"gridworld slip 0.3, 5 actions, 8 features, horizon {args.horizon}, 1 participant, "
        f"{args.trajectories} demonstrations x {args.horizon} steps; reward net (32, 32); prefeval {args.dtype}, "
        f"imitation float64 MDP / float32 net; threads {args.threads}"
    )
    use_imitation = not args.no_imitation and IMITATION_ERROR is None
    if IMITATION_ERROR is not None and not args.no_imitation:
        out(f"imitation is not available ({IMITATION_ERROR}); reporting prefeval alone.")
        out("  install it with: make bench  (creates .venv-bench with the 'bench' extra, imitation==1.0.1)")
    out("")

    rows, breakdown_rows, notes = [], [], []
    rng = np.random.default_rng(0)
    for size in args.sizes:
        n_states = size * size
        begin = time.perf_counter()
        mdp = build_environment({"kind": "gridworld", "size": size, "horizon": args.horizon, "seed": 0})
        built = time.perf_counter() - begin
        demo = sample_demonstrations(mdp, n_trajectories=args.trajectories, length=args.horizon, rng=rng)
        ours = time_prefeval(mdp, demo, args)
        row = {
            "S": n_states,
            "N": size,
            "build": built,
            "prefeval": ours["per_iteration"],
            "prefeval_cpu": ours["cpu_per_iteration"],
            "prefeval_first": ours["first"],
            "prefeval_rss": ours["rss"],
            "imitation": None,
            "imitation_note": "skipped" if not use_imitation else "",
            "imitation_rss": None,
            "imitation_build": None,
        }
        if use_imitation:
            need = dense_bytes(n_states, mdp.n_actions)
            avail = available_memory()
            if need > args.max_dense_gib * 2**30 or need * 1.1 + 2**30 > avail:
                row["imitation_note"] = f"does not fit ({need / 2**30:.0f} GiB dense)"
            else:
                try:
                    theirs = time_imitation(mdp, demo, args)
                    row["imitation"] = theirs["per_iteration"]
                    row["imitation_n"] = theirs["n"]
                    row["imitation_rss"] = theirs["rss"]
                    row["imitation_build"] = theirs["build"]
                    if n_states <= 4096:
                        notes.append(
                            f"S={n_states}: visitation cross-check prefeval vs imitation, max |diff| = {cross_check(mdp, args):.2e} "
                            f"(torch ops), {cross_check(mdp, args, compiled=True):.2e} (compiled kernels)"
                        )
                except MemoryError:
                    row["imitation_note"] = "MemoryError"
                except Exception as exc:  # report, keep measuring prefeval
                    row["imitation_note"] = f"failed: {type(exc).__name__}"
                    notes.append(f"S={n_states}: imitation failed:\n" + traceback.format_exc())
        rows.append(row)
        speed = f"{row['imitation'] / row['prefeval']:.0f}x" if row["imitation"] else "-"
        out(
            f"  S={n_states:>9,}: prefeval {seconds(row['prefeval'])} s/it (first {seconds(row['prefeval_first'])} s), "
            f"imitation {seconds(row['imitation']) + ' s/it' if row['imitation'] else row['imitation_note']}, speed-up {speed}"
        )
        if not args.no_breakdown:
            try:
                parts = breakdown(mdp, demo, args)
                breakdown_rows.append((n_states, parts))
            except Exception as exc:  # private helpers may change under us
                notes.append(f"breakdown unavailable ({type(exc).__name__}: {exc})")
                args.no_breakdown = True
        del mdp, demo
        gc.collect()

    out("")
    headers = ["states", "grid", "prefeval s/it", "prefeval CPU s/it", "imitation s/it", "speed-up", "prefeval RSS+ GiB", "imitation RSS+ GiB", "build s (ours / dense)"]
    table_rows = []
    for r in rows:
        imit = seconds(r["imitation"]) if r["imitation"] is not None else r["imitation_note"]
        if r["imitation"] is not None and r.get("imitation_n", 1) == 1:
            imit += " (1 step)"
        table_rows.append(
            [
                f"{r['S']:,}",
                f"{r['N']}x{r['N']}",
                seconds(r["prefeval"]),
                seconds(r["prefeval_cpu"]),
                imit,
                f"{r['imitation'] / r['prefeval']:.0f}x" if r["imitation"] else "-",
                gib(r["prefeval_rss"]),
                gib(r["imitation_rss"]),
                f"{seconds(r['build'])} / {seconds(r['imitation_build'])}",
            ]
        )
    out(table(headers, table_rows, align="lrrrrrrrr"))
    out(
        "  s/it: median seconds of one training iteration; CPU s/it: the process's CPU seconds in it (one thread: on an "
        "idle machine the two agree); RSS+: peak resident-memory growth during the run (sampled)"
    )

    out("")
    out("Targets:")
    by_states = {r["S"]: r for r in rows}
    r4096 = by_states.get(4096)
    if r4096 and r4096["imitation"]:
        ratio = r4096["imitation"] / r4096["prefeval"]
        out(f"  >= 100x faster than imitation at 4,096 states: {ratio:.0f}x -> {'MET' if ratio >= 100 else 'NOT MET'}")
    else:
        out("  >= 100x faster than imitation at 4,096 states: not measured (needs --sizes 64 and imitation)")
    largest = max(rows, key=lambda r: r["S"])
    if largest["S"] >= 10**6:
        ok = largest["prefeval"] <= 1.5
        out(
            f"  <= 1.5 s per iteration at 10^6 states: {largest['prefeval']:.2f} s -> {'MET' if ok else 'NOT MET'} "
            f"({largest['prefeval_cpu']:.2f} s of CPU, {'MET' if largest['prefeval_cpu'] <= 1.5 else 'NOT MET'} "
            f"on an idle machine; load {os.getloadavg()[0]:.1f})"
        )
    else:
        out(f"  <= 1.5 s per iteration at 10^6 states: not measured (largest run: {largest['S']:,} states, {largest['prefeval']:.2f} s)")
    out("Targets (issue 22):")
    for states, wanted in ((4096, 300), (16384, 3000)):
        row = by_states.get(states)
        if row and row["imitation"]:
            ratio = row["imitation"] / row["prefeval"]
            out(f"  >= {wanted:,}x imitation at {states:,} states: {ratio:,.0f}x -> {'MET' if ratio >= wanted else 'NOT MET'}")
        else:
            out(f"  >= {wanted:,}x imitation at {states:,} states: not measured (needs that size and imitation)")
    if largest["S"] >= 10**6:
        ok = largest["prefeval_cpu"] <= 0.9
        out(f"  <= 0.9 s of CPU per iteration at 10^6 states: {largest['prefeval_cpu']:.2f} s -> {'MET' if ok else 'NOT MET'}")

    if not args.no_baseline:
        size = max(args.sizes)
        out("")
        out(f"Against {args.baseline} (issue 12's start) at {size * size:,} states, child processes taking turns:")
        try:
            before, now, lines = against_the_baseline(size, args)
        except (RuntimeError, subprocess.CalledProcessError, AssertionError) as exc:
            out(f"  not measured: {type(exc).__name__}: {str(exc)[-600:]}")
        else:
            for line in lines:
                out(line)
            out(table(
                ["code", "s/it wall", "s/it CPU", "peak RSS GiB"],
                [[name, seconds(r["wall"]), seconds(r["cpu"]), gib(r["peak_rss"])] for name, r in (
                    (args.baseline, before), ("current", now))],
                align="lrrr",
            ))
            out(
                f"  current / {args.baseline}: {now['cpu'] / before['cpu']:.2f}x the CPU time per iteration "
                f"({before['cpu'] / now['cpu']:.1f}x faster), {now['peak_rss'] / before['peak_rss']:.2f}x the peak RSS; "
                "the faster round of each by CPU time, the first iteration's loss equal to 1e-4 (the later "
                "ones follow the exact gradient with slip, the baseline's step not)"
            )

    if breakdown_rows:
        out("")
        out("prefeval iteration by component (CPU seconds, each timed alone; the sum is close to CPU s/it):")
        keys = list(breakdown_rows[0][1])
        brows = []
        for n_states, parts in breakdown_rows:
            total = sum(parts.values())
            brows.append([f"{n_states:,}"] + [f"{seconds(parts[k])} ({100 * parts[k] / total:.0f}%)" for k in keys] + [seconds(total)])
        out(table(["states", *keys, "sum"], brows))

    if notes:
        out("")
        for n in notes:
            out(n)

    largest_size = max(args.sizes)
    mdp = build_environment({"kind": "gridworld", "size": largest_size, "horizon": args.horizon, "seed": 0})
    demo = sample_demonstrations(mdp, n_trajectories=args.trajectories, length=args.horizon, rng=np.random.default_rng(1))
    best, bound, bandwidth, exp_rate = against_the_bound(mdp, demo, args)
    out("")
    out(
        f"Against the bound at {mdp.n_states:,} states (copy bandwidth here {bandwidth / 1e9:.1f} GB/s, torch exp "
        f"{exp_rate / 1e9:.2f} G/s; load {os.getloadavg()[0]:.2f}):"
    )
    brows = []
    for part, what in (("backward", f"soft value iteration, {args.horizon} backups"), ("forward", f"propagation, {args.horizon} steps")):
        c, t = best[("compiled", part)], best[("torch ops", part)]
        brows.append([what, seconds(t), seconds(c), f"{t / c:.1f}x", seconds(bound[part]), f"{c / bound[part]:.1f}x"])
    out(table(["part of one iteration", "torch ops s", "compiled s", "speed-up", "bound s", "compiled / bound"], brows, align="lrrrrr"))
    out("  bound: bytes a backup or propagation must move / the copy bandwidth, plus S*A exp at torch's rate; every time here in CPU seconds")
    del mdp, demo
    gc.collect()

    if args.profile:
        size = max(args.sizes)
        mdp = build_environment({"kind": "gridworld", "size": size, "horizon": args.horizon, "seed": 0})
        demo = sample_demonstrations(mdp, n_trajectories=args.trajectories, length=args.horizon, rng=rng)
        out("")
        out(f"cProfile of learn_rewards(iterations=2) at {size * size:,} states (set-up included; divide by 2 for one iteration):")
        for line in profile_prefeval(mdp, demo, args):
            out("  " + line)

    out.save(results_path("irl_iteration", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
