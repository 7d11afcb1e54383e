"""Expected value difference on objectworld 32×32: Deep MaxEnt vs linear MaxEnt, by N.

What it measures
    Levine et al. (2011)'s objectworld (``kind: objectworld``, size 32, discount 0.9, infinite
    horizon, uniform start, 4 continuous distance features; true reward +5 / -10 / 0 paid on
    arrival). For every seed (world seed = sampling seed) the expert is the soft-optimal
    (MaxEnt) policy under the TRUE arrival reward (``soft_value_iteration``); 128 trajectories
    of 8 steps are sampled from uniform random start states, and the first N of them, for
    N = 4, 8, 16, 32, 64, 128, are N "participants" learned as one batch by
    ``prefeval.evaluation.evaluate`` (config ``{"score": "normalized", "irl": {...}}``).

    EVD = V*(start) − V^π̂(start) under the true reward with the uniform start distribution,
    where π̂ is greedy under R̂ (``Evaluation.evd``, exact, no sampling). Methods:
      deep     IRLConfig defaults (hidden (32, 32), its learning rate, weight decay 1e-4, 300
               iterations, tolerance 1e-3, standardised features, float32) unless overridden;
      linear   the same with hidden_sizes=() (Ziebart et al. 2008's linear MaxEnt).
    Reported: mean ± std of EVD over the seeds per (method, N), and the EVD of the expert's
    own stochastic policy and of a uniform random policy for scale (V* itself is printed too:
    the +5/−10 rewards and γ = 0.9 make EVDs about 5–10× those of a ±1 reward).

    --sweep also reruns deep MaxEnt with a few alternative settings (learning rate 0.05 and
    0.002, 30 iterations, weight decay 0.1, lr 0.002 with weight decay 0.1, no feature
    standardisation), to show what EVD depends on.

Rerun
    make bench
    .venv/bin/python bench/objectworld_evd.py --quick        # 2 seeds, N = 8, 32, 128
    .venv/bin/python bench/objectworld_evd.py                # 4 seeds, N = 4 ... 128, ~2-6 min
    .venv/bin/python bench/objectworld_evd.py --sweep          # + 6 alternative deep settings (~15-30 min)
    .venv/bin/python bench/objectworld_evd.py --lr 0.01 --iterations 1000 --methods deep
    Output goes to stdout and bench/results/objectworld_evd[-quick].txt (--out, --no-save).
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="2 seeds, N = 8 32 128")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 1 2 3 (quick: 0 1)")
    p.add_argument("--n", type=int, nargs="+", default=None, help="demonstration counts; default 4 8 16 32 64 128")
    p.add_argument("--length", type=int, default=8, help="steps per demonstration")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--methods", nargs="+", choices=("deep", "linear"), default=["deep", "linear"])
    p.add_argument("--hidden", type=int, nargs="*", default=[32, 32], help="deep MaxEnt's hidden layers")
    p.add_argument("--lr", type=float, default=None, help="learning rate (default: IRLConfig's)")
    p.add_argument("--iterations", type=int, default=None, help="iteration cap (default: IRLConfig's)")
    p.add_argument("--weight-decay", type=float, default=None)
    p.add_argument("--tolerance", type=float, default=None)
    p.add_argument("--no-standardize", action="store_true")
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default="float32",
        help="IRL dtype (IRLConfig's default float32; before prefeval 13fd7f8 float32 infinite-horizon soft "
        "value iteration often ran to its 10,000-backup cap and deep MaxEnt took ~10x longer)",
    )
    p.add_argument("--sweep", action="store_true", help="also deep MaxEnt with alternative settings")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    if args.seeds is None:
        args.seeds = [0, 1] if args.quick else [0, 1, 2, 3]
    if args.n is None:
        args.n = [8, 32, 128] if args.quick else [4, 8, 16, 32, 64, 128]
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import Tee, machine_header, results_path, sample_demonstrations, table  # noqa: E402

from prefeval.demonstrations import DemonstrationSet  # noqa: E402
from prefeval.environments import build_environment  # noqa: E402
from prefeval.evaluation import EvaluationConfig, evaluate, solve  # noqa: E402
from prefeval.planning import soft_value_iteration  # noqa: E402


def true_state_reward(mdp) -> np.ndarray:
    """r(s') from the arrival rewards R(s, a, successors[s, u]) = r(successors[s, u])."""
    r = np.full(mdp.n_states, np.nan)
    r[mdp.successors.reshape(-1)] = mdp.rewards[:, 0, :].reshape(-1)
    assert not np.isnan(r).any(), "some state is nobody's successor"
    assert np.allclose(mdp.rewards, r[mdp.successors][:, None, :]), "the reward is not a function of the arrival state"
    return r


def stochastic_policy_return(mdp, policy: torch.Tensor, tol: float = 1e-12) -> float:
    """Exact discounted return from the start distribution of a stationary stochastic policy [S, A, 1]."""
    tensors = mdp.tensors(torch.float64)
    pi = policy.to(torch.float64)
    dist = tensors.start[:, None].clone()
    total, weight = 0.0, 1.0
    bound = float(tensors.expected_reward.abs().max()) / (1 - mdp.discount)
    steps = int(np.ceil(np.log(tol / max(bound, 1e-300)) / np.log(mdp.discount))) + 1
    for _ in range(steps):
        flow = dist[:, None, :] * pi
        total += weight * float((flow[:, :, 0] * tensors.expected_reward).sum())
        dist = tensors.propagate(flow)
        weight *= mdp.discount
    return total


def irl_settings(args, **override) -> dict:
    irl = {"hidden_sizes": list(args.hidden), "dtype": args.dtype}
    if args.lr is not None:
        irl["learning_rate"] = args.lr
    if args.iterations is not None:
        irl["iterations"] = args.iterations
    if args.weight_decay is not None:
        irl["weight_decay"] = args.weight_decay
    if args.tolerance is not None:
        irl["tolerance"] = args.tolerance
    if args.no_standardize:
        irl["standardize_features"] = False
    irl.update(override)
    return irl


def describe(irl: dict) -> str:
    return ", ".join(f"{k}={tuple(v) if isinstance(v, list) else v}" for k, v in irl.items())


class World:
    """One seeded objectworld with its expert demonstrations and reference returns."""

    def __init__(self, seed: int, args):
        self.seed = seed
        self.mdp = build_environment({"kind": "objectworld", "size": args.size, "seed": seed})
        r = true_state_reward(self.mdp)
        expert = soft_value_iteration(mdp=self.mdp, state_reward=torch.as_tensor(r)[:, None], tolerance=1e-10).policies
        rng = np.random.default_rng(seed)
        demos = sample_demonstrations(
            self.mdp, n_trajectories=max(args.n), length=args.length, rng=rng, policies=expert
        )
        self.sets = [
            DemonstrationSet(participant=f"N={n}", trajectories=demos.trajectories[:n]) for n in args.n
        ]
        self.solution = solve(mdp=self.mdp, config=EvaluationConfig.from_dict({"score": "normalized"}))
        self.v_star = self.solution.optimal_return
        self.expert_evd = self.v_star - stochastic_policy_return(self.mdp, expert[0])
        uniform = torch.full((self.mdp.n_states, self.mdp.n_actions, 1), 1.0 / self.mdp.n_actions, dtype=torch.float64)
        self.random_evd = self.v_star - stochastic_policy_return(self.mdp, uniform)
        self.worst = self.solution.worst_return
        self.n_positive = int((r > 0).sum())
        self.n_negative = int((r < 0).sum())

    def run(self, irl: dict):
        config = EvaluationConfig.from_dict({"score": "normalized", "irl": irl})
        begin = time.perf_counter()
        results = evaluate(mdp=self.mdp, demonstrations=self.sets, config=config, solution=self.solution)
        elapsed = time.perf_counter() - begin
        scale = [float(np.abs(r.learned_reward).max()) for r in results]
        return [r.evd for r in results], [r.iterations for r in results], [r.converged for r in results], scale, elapsed


def mean_std(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():6.2f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:5.2f}"


def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out(f"bench/objectworld_evd.py: EVD on objectworld {args.size}x{args.size}, Deep MaxEnt vs linear MaxEnt")
    out(machine_header())
    out(f"seeds {args.seeds}; N = {args.n}; demonstrations of {args.length} steps from the soft-optimal policy, uniform starts; "
        f"IRL dtype {args.dtype}, threads {args.threads}")
    out("")

    begin = time.perf_counter()
    worlds = [World(seed, args) for seed in args.seeds]
    out("worlds (exact, discounted, uniform start):")
    out(
        table(
            ["seed", "+5 states", "-10 states", "V*", "worst V", "EVD expert (soft)", "EVD uniform random"],
            [
                [w.seed, w.n_positive, w.n_negative, f"{w.v_star:.2f}", f"{w.worst:.2f}", f"{w.expert_evd:.2f}", f"{w.random_evd:.2f}"]
                for w in worlds
            ],
        )
    )
    out(f"  (built and solved in {time.perf_counter() - begin:.1f} s)")
    out("")

    runs = []  # (label, irl dict)
    if "deep" in args.methods:
        runs.append(("deep", irl_settings(args)))
    if "linear" in args.methods:
        runs.append(("linear", irl_settings(args, hidden_sizes=[])))
    if args.sweep:
        runs += [
            ("deep lr=0.05", irl_settings(args, learning_rate=0.05)),
            ("deep lr=0.002", irl_settings(args, learning_rate=0.002)),
            ("deep 30 it", irl_settings(args, iterations=30)),
            ("deep wd=0.1", irl_settings(args, weight_decay=0.1)),
            ("deep lr=0.002 wd=0.1", irl_settings(args, learning_rate=0.002, weight_decay=0.1)),
            ("deep raw features", irl_settings(args, standardize_features=False)),
        ]

    results = {}
    for label, irl in runs:
        evds, iters, conv, scales, secs = [], [], [], [], 0.0
        for w in worlds:
            e, it, c, sc, s = w.run(irl)
            evds.append(e)
            iters.append(it)
            conv.append(c)
            scales.append(sc)
            secs += s
        results[label] = np.asarray(evds)  # [seeds, N]
        out(
            f"  {label}: {describe(irl)}: {secs:.1f} s; iterations used mean {np.mean(iters):.0f}, "
            f"converged {int(np.sum(conv))}/{np.size(conv)}; max |R̂| median {np.median(scales):.3g} (largest {np.max(scales):.3g})"
        )
        results[label + "#iters"] = np.asarray(iters)

    out("")
    out("EVD (mean ± std over seeds; lower is better):")
    labels = [label for label, _ in runs]
    rows = []
    for j, n in enumerate(args.n):
        rows.append([n] + [mean_std(results[label][:, j]) for label in labels])
    out(table(["N", *labels], rows))
    expert = np.mean([w.expert_evd for w in worlds])
    random_ = np.mean([w.random_evd for w in worlds])
    vstar = np.mean([w.v_star for w in worlds])
    out(f"  for scale: V* mean {vstar:.2f}; the expert's own soft policy has EVD {expert:.2f}; a uniform random policy {random_:.2f}")
    out("  published toolkit runs (±1-scale rewards): linear MaxEnt ~14-17 throughout, nonlinear methods ~1-2 by N = 64-128")

    if "deep" in results and "linear" in results:
        out("")
        out("per seed, EVD deep / linear:")
        out(
            table(
                ["seed"] + [f"N={n}" for n in args.n],
                [
                    [w.seed] + [f"{results['deep'][i, j]:.2f} / {results['linear'][i, j]:.2f}" for j in range(len(args.n))]
                    for i, w in enumerate(worlds)
                ],
            )
        )
        big = [j for j, n in enumerate(args.n) if n >= 64] or [len(args.n) - 1]
        d = results["deep"][:, big].mean()
        lin = results["linear"][:, big].mean()
        out("")
        out(
            f"verdict at N >= 64: deep {d:.2f} vs linear {lin:.2f} (ratio {d / lin:.2f}) -> "
            + ("deep MaxEnt clearly beats linear" if d < 0.5 * lin else "deep MaxEnt does NOT clearly beat linear")
            + " (clearly: under half linear's EVD)"
        )
    out.save(results_path("objectworld_evd", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
