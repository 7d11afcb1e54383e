"""Throughput of learning many participants as one batch vs one after another.

What it measures
    P participants (default 32), each with their own demonstration set, learned by prefeval's
    Deep MaxEnt IRL (``learn_rewards``, default ``IRLConfig`` but ``tolerance=0`` and a fixed
    iteration count, so every participant does exactly the same work either way):

      batched     one ``learn_rewards`` call with the P demonstration sets;
      sequential  P ``learn_rewards`` calls with one set each.

    On the thesis sample (the size of a real user-study task) and two worlds of a few
    thousand states:
      thesis      examples/thesis/environment.yaml: 31 states, horizon 4;
      coinworld   a 9×9 open coin world (3 of 5 coins to collect, slip 0.1, horizon 30):
                  3,223 states, terminal states;
      gridworld   ``kind: gridworld`` 64×64 (4,096 states, slip 0.3, 8 features), horizon 50.

    Participants differ: each one's demonstrations (1 to 8 trajectories) are sampled from the
    soft-optimal (MaxEnt) policy of their own random state reward. Before timing, one
    1-iteration call warms the MDP's tensor cache so neither side pays for it.

    Reported per world: seconds each way, the throughput ratio sequential / batched (target
    >= 5x), participant-iterations per second, and the agreement of the learned rewards
    (max |R̂_batched − R̂_sequential| over states and participants, and relative to the
    rewards' scale) — a participant's result must not depend on who else is in the batch.

Rerun
    make bench
    .venv/bin/python bench/batched_participants.py --quick      # 5 iterations, ~1 min
    .venv/bin/python bench/batched_participants.py              # 50 iterations, a few minutes
    .venv/bin/python bench/batched_participants.py --worlds gridworld --participants 64 --iterations 20
    .venv/bin/python bench/batched_participants.py --lr 0.002     # a learning rate at which training is stable
    Output goes to stdout and bench/results/batched_participants[-quick].txt (--out, --no-save).
    --threads (default 1) as in irl_iteration.py; --dtype float64 for a tighter agreement check.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="5 iterations")
    p.add_argument("--worlds", nargs="+", choices=("thesis", "coinworld", "gridworld"), default=["thesis", "coinworld", "gridworld"])
    p.add_argument("--participants", type=int, default=32)
    p.add_argument("--iterations", type=int, default=None, help="default 50 (quick 5)")
    p.add_argument("--grid-size", type=int, default=64, help="gridworld side (S = N^2)")
    p.add_argument("--grid-horizon", type=int, default=50)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-float64-check", action="store_true", help="skip the float64 agreement rerun")
    p.add_argument("--float64-iterations", type=int, default=5, help="iterations of the (untimed) float64 agreement rerun")
    p.add_argument("--lr", type=float, default=None, help="learning rate (default: IRLConfig's)")
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.iterations is None:
        args.iterations = 5 if args.quick else 50
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import dataclasses  # noqa: E402
import gc  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import (  # noqa: E402
    PeakRSS,
    Tee,
    gib,
    machine_header,
    results_path,
    sample_demonstrations,
    seconds,
    table,
)

from prefeval.environments import build_environment, load_environment  # noqa: E402
from prefeval.irl import IRLConfig, learn_rewards  # noqa: E402
from prefeval.planning import arrival_reward, evaluate_policy, soft_value_iteration, value_iteration  # noqa: E402

COIN_WORLD = {
    "kind": "coinworld",
    "name": "bench-coins-9x9",
    "grid": [
        ".........",
        ".Q.....D.",
        ".........",
        "....B....",
        ".........",
        ".N.....Q.",
        "....D....",
        ".........",
        ".........",
    ],
    "coins": {"Q": {"name": "quarter", "value": 25}, "D": {"name": "dime", "value": 10}, "N": {"name": "nickel", "value": 5}},
    "n_coins": 3,
    "horizon": 30,
    "slip": 0.1,
}


def world(name: str, args):
    if name == "thesis":
        return load_environment(os.path.join(os.path.dirname(__file__), "..", "examples", "thesis", "environment.yaml"))
    if name == "coinworld":
        return build_environment(COIN_WORLD)
    return build_environment({"kind": "gridworld", "size": args.grid_size, "horizon": args.grid_horizon, "seed": args.seed})


def participants(mdp, n: int, rng: np.random.Generator):
    """n demonstration sets, each from the soft-optimal policy of its own random state reward."""
    length = mdp.horizon if mdp.finite_horizon else 20
    rewards = torch.as_tensor(rng.standard_normal((mdp.n_states, n)) * 2.0)
    policies = soft_value_iteration(mdp=mdp, state_reward=rewards).policies
    return [
        sample_demonstrations(
            mdp,
            n_trajectories=int(rng.integers(1, 9)),
            length=length,
            rng=rng,
            policies=policies,
            column=p,
            participant=f"P{p + 1:02d}",
        )
        for p in range(n)
    ]


def greedy_returns(mdp, rewards: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact true-reward return [P] and actions [T, S, P] of the greedy policies under R̂ [S, P]."""
    learned = torch.as_tensor(rewards, dtype=torch.float64)
    actions = value_iteration(mdp=mdp, expected_reward=arrival_reward(mdp, learned)).actions
    return evaluate_policy(mdp=mdp, actions=actions).numpy(), actions.numpy()


def agreement(mdp, demos, config: IRLConfig):
    """(max |R̂_b − R̂_s|, the same centred, max |R̂_s|) for one batched and one sequential run."""
    seq = np.stack([learn_rewards(mdp=mdp, demonstrations=[d], config=config)[0].learned_reward for d in demos], axis=1)
    bat = np.stack([r.learned_reward for r in learn_rewards(mdp=mdp, demonstrations=demos, config=config)], axis=1)
    centred = np.abs((seq - seq.mean(0)) - (bat - bat.mean(0))).max()
    return float(np.abs(seq - bat).max()), float(centred), float(np.abs(seq).max())


def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out(f"bench/batched_participants.py: {args.participants} participants as one batch vs one after another")
    out(machine_header())
    lr = f", learning_rate={args.lr}" if args.lr is not None else ""
    out(f"IRLConfig defaults but iterations={args.iterations}, tolerance=0, dtype={args.dtype}{lr}; threads {args.threads}")
    out("")
    config = IRLConfig(iterations=args.iterations, tolerance=0.0, dtype=args.dtype)
    if args.lr is not None:
        config = dataclasses.replace(config, learning_rate=args.lr)
    rows = []
    for name in args.worlds:
        mdp = world(name, args)
        rng = np.random.default_rng(args.seed)
        demos = participants(mdp, args.participants, rng)
        n_traj = sum(len(d.trajectories) for d in demos)
        learn_rewards(mdp=mdp, demonstrations=demos[:1], config=dataclasses.replace(config, iterations=1))

        gc.collect()
        with PeakRSS() as mem_seq:
            begin = time.perf_counter()
            sequential = [learn_rewards(mdp=mdp, demonstrations=[d], config=config)[0] for d in demos]
            t_seq = time.perf_counter() - begin
        gc.collect()
        with PeakRSS() as mem_batch:
            begin = time.perf_counter()
            batched = learn_rewards(mdp=mdp, demonstrations=demos, config=config)
            t_batch = time.perf_counter() - begin

        r_seq = np.stack([r.learned_reward for r in sequential], axis=1)
        r_batch = np.stack([r.learned_reward for r in batched], axis=1)
        diff = float(np.abs(r_seq - r_batch).max())
        scale = float(np.abs(r_seq).max())
        # MaxEnt is blind to a constant shift of R̂ when no state is terminal: the gradient of
        # the output bias is 0 up to rounding, and Adam turns that noise into full-size steps.
        centred = float(np.abs((r_seq - r_seq.mean(0)) - (r_batch - r_batch.mean(0))).max())
        same_iters = all(a.iterations == b.iterations == args.iterations for a, b in zip(sequential, batched))
        loss_diff = max(abs(a.curve.loss[-1] - b.curve.loss[-1]) for a, b in zip(sequential, batched))
        ret_seq, act_seq = greedy_returns(mdp, r_seq)
        ret_batch, act_batch = greedy_returns(mdp, r_batch)
        same_policy = int(sum(np.array_equal(act_seq[..., p], act_batch[..., p]) for p in range(act_seq.shape[-1])))
        check64 = None
        if not args.no_float64_check and args.dtype != "float64":
            check64 = agreement(mdp, demos, dataclasses.replace(config, iterations=args.float64_iterations, dtype="float64"))
        work = args.participants * args.iterations
        rows.append(
            {
                "world": f"{name} ({mdp.n_states:,} states, H={mdp.horizon})",
                "t_seq": t_seq,
                "t_batch": t_batch,
                "ratio": t_seq / t_batch,
                "pit_seq": work / t_seq,
                "pit_batch": work / t_batch,
                "diff": diff,
                "rel": diff / scale if scale > 0 else float("nan"),
                "centred": centred,
                "crel": centred / scale if scale > 0 else float("nan"),
                "loss_diff": loss_diff,
                "iters": same_iters,
                "rss_seq": mem_seq.growth,
                "rss_batch": mem_batch.growth,
                "n_traj": n_traj,
                "ret_diff": float(np.abs(ret_seq - ret_batch).max()),
                "ret_range": float(np.ptp(ret_seq)) if len(ret_seq) > 1 else 0.0,
                "same_policy": same_policy,
                "check64": check64,
            }
        )
        out(
            f"  {rows[-1]['world']}: {n_traj} trajectories; sequential {t_seq:.2f} s, batched {t_batch:.2f} s, "
            f"ratio {t_seq / t_batch:.1f}x, max |dR| {diff:.2e}"
        )
        del mdp, demos, sequential, batched
        gc.collect()

    out("")
    headers = [
        "world",
        "sequential s",
        "batched s",
        "throughput ratio",
        "part-it/s seq",
        "part-it/s batch",
        "max |R_b - R_s|",
        "relative",
        "centred",
        "relative",
        "max |dNLL|",
        "max |dE[R(pi)]|",
        "same greedy pi",
        "RSS+ GiB seq/batch",
    ]
    out(
        table(
            headers,
            [
                [
                    r["world"],
                    seconds(r["t_seq"]),
                    seconds(r["t_batch"]),
                    f"{r['ratio']:.1f}x",
                    f"{r['pit_seq']:.1f}",
                    f"{r['pit_batch']:.1f}",
                    f"{r['diff']:.2e}",
                    f"{r['rel']:.1e}",
                    f"{r['centred']:.2e}",
                    f"{r['crel']:.1e}",
                    f"{r['loss_diff']:.1e}",
                    f"{r['ret_diff']:.2e}",
                    f"{r['same_policy']}/{args.participants}",
                    f"{gib(r['rss_seq'])} / {gib(r['rss_batch'])}",
                ]
                for r in rows
            ],
        )
    )
    out("  throughput ratio = sequential s / batched s (same participants, same iterations); part-it/s: participant-iterations per second")
    out("  max |R_b - R_s|: largest difference of a learned state reward between the two runs; relative: over max |R_s|")
    out("  centred: the same after subtracting each participant's mean R̂ (a constant shift MaxEnt cannot see without terminal states)")
    out("  max |dNLL|: largest difference of a participant's final negative log-likelihood")
    out("  max |dE[R(pi)]|: largest difference of the exact true return of the greedy policy under R̂ (what alpha is made of);")
    out("  same greedy pi: participants whose greedy time-indexed policy is identical both ways")
    out("")
    for r in rows:
        verdict = "MET" if r["ratio"] >= 5 else "NOT MET"
        tol = 1e-4 if args.dtype == "float32" else 1e-9
        agree = "agree" if r["rel"] < tol else ("agree up to a constant shift" if r["crel"] < tol else "DISAGREE")
        out(f"  {r['world']}: throughput target >= 5x: {r['ratio']:.1f}x -> {verdict}; rewards {agree} "
            f"(raw {r['rel']:.1e}, centred {r['crel']:.1e} relative; tolerance {tol:.0e}); "
            f"every participant ran {args.iterations} iterations both ways: {r['iters']}")
        if r["check64"] is not None:
            raw, centred, scale = r["check64"]
            out(f"    float64 rerun ({args.float64_iterations} iterations, untimed): max |R_b - R_s| {raw:.1e} ({raw / scale:.1e} relative), centred {centred:.1e}")
    out.save(results_path("batched_participants", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
