"""Verdict recovery: does the evaluation give simulated participants the verdict they deserve?

What it measures
    Simulated participants (prefeval.simulation, thesis 3.1) whose policy is known, so the α of
    their own policy under R (``expected_alpha``, exact) and their verdict (``expected_verdict``)
    are known before IRL runs. Each is evaluated by ``prefeval.evaluation.evaluate`` from its
    demonstrations: Deep MaxEnt IRL -> R̂ -> greedy π̂ -> α -> verdict. Reported per world,
    teacher kind, learner and number of demonstrations per participant:

      accuracy   the share of participants whose verdict equals expected_verdict;
      |Δα|       the mean |α − expected_alpha|.

    Worlds (slip 0, the coin world rules of DESIGN.md):
      thesis     examples/thesis/environment.yaml: 31 states, horizon 4, β = 0.767;
      coins-9x9  COIN_WORLD below: a 9×9 map, 4 coin types (penny 1, nickel 5, dime 10,
                 quarter 25; two quarters), 2 coins to collect, horizon 16: 1,453 states,
                 β = 0.667. The optimum is both quarters, which the horizon 16 just allows.

    Teachers (TEACHERS below; ``--participants`` each, default 20):
      optimal    π*, ties at random per participant                  expected α = 1;
      thesis     R̄ with every coin within 15 of the next one value (5, 10, 25 and 1, 5, 10, 25
                 are each one group, so R̄ ties every coin); the preference decides: thesis
                 world dime > quarter > nickel (a dime and a quarter, α = 0.9); 9×9
                 nickel > penny > dime > quarter (a nickel and a penny, α = 0.707 > β);
      boltzmann  π ∝ exp(0.1 · Q*);
      noisy      π* with a random action 10% of the time, 25% of trajectories not submitted;
      quits      one coin back to base, then Stay (the thesis's P02)     unadaptable.

    Learners: deep = IRLConfig defaults (hidden (32, 32), 100 iterations, tolerance 1e-3);
    linear = the same with hidden_sizes [] (linear MaxEnt over the same state features).
    All participants of one (world, learner, demonstrations) are one ``evaluate`` call.

Rerun
    .venv/bin/python bench/verdict_recovery.py --quick    # 5 participants, 1 and 4 demos, 20 iterations
    .venv/bin/python bench/verdict_recovery.py            # the full table: about 3 min on 2 busy cores
    .venv/bin/python bench/verdict_recovery.py --worlds thesis --participants 40
    Output: stdout, bench/results/verdict_recovery[-quick].txt and .json (--out, --no-save),
    and the figure docs/images/verdict_recovery.png (quick: bench/results/verdict_recovery-quick.png).
    --threads (default 1): on a shared 2-core machine one thread is several times faster.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="5 participants, 1 and 4 demonstrations, 20 iterations")
    p.add_argument("--worlds", nargs="+", choices=("thesis", "coins-9x9"), default=["thesis", "coins-9x9"])
    p.add_argument("--participants", type=int, default=None, help="per teacher kind (default 20, quick 5)")
    p.add_argument("--demos", type=int, nargs="+", default=None, help="demonstrations per participant (default 1 2 4 8)")
    p.add_argument("--learners", nargs="+", choices=("deep", "linear"), default=["deep", "linear"])
    p.add_argument("--iterations", type=int, default=None, help="IRL iteration cap (default IRLConfig's, quick 20)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="text output path (under bench/results/)")
    p.add_argument("--figure", default=None, help="PNG path (default docs/images/verdict_recovery.png)")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    args.participants = args.participants or (5 if args.quick else 20)
    args.demos = args.demos or ([1, 4] if args.quick else [1, 2, 4, 8])
    if args.iterations is None and args.quick:
        args.iterations = 20
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import REPO_ROOT, RESULTS_DIR, Tee, machine_header, results_path, seconds  # noqa: E402

from prefeval.demonstrations import resolve_batch  # noqa: E402
from prefeval.environments import build_environment, load_spec  # noqa: E402
from prefeval.evaluation import EvaluationConfig, evaluate  # noqa: E402
from prefeval.planning import solve_environment  # noqa: E402
from prefeval.simulation import parse_teachers, simulate  # noqa: E402
from prefeval.verdict import verdict_agreement  # noqa: E402

COIN_WORLD = {
    "kind": "coinworld",
    "name": "coins-9x9",
    "grid": [
        "....Q....",
        ".#.....#.",
        ".........",
        "...N.....",
        ".P..B..D.",
        ".........",
        ".........",
        ".#.....#.",
        "....Q....",
    ],
    "coins": {
        "P": {"name": "penny", "value": 1},
        "N": {"name": "nickel", "value": 5},
        "D": {"name": "dime", "value": 10},
        "Q": {"name": "quarter", "value": 25},
    },
    "n_coins": 2,
    "horizon": 16,
    "slip": 0.0,
}
KINDS = ("optimal", "thesis", "boltzmann", "noisy", "quits")
THESIS_PREFERENCE = {"thesis": ["dime", "quarter", "nickel"], "coins-9x9": ["nickel", "penny", "dime", "quarter"]}
LEARNERS = {"deep": None, "linear": []}  # hidden_sizes: None keeps IRLConfig's default (32, 32)


def spec_of(world: str) -> dict:
    if world == "thesis":
        return load_spec(REPO_ROOT / "examples" / "thesis" / "environment.yaml")
    return COIN_WORLD


def teachers_of(world: str, participants: int, demonstrations: int) -> list[dict]:
    common = {"participants": participants, "demonstrations": demonstrations}
    return [
        {"kind": "optimal", **common},
        {"kind": "thesis", **common, "threshold": 15, "prefer": THESIS_PREFERENCE[world]},
        {"kind": "boltzmann", **common, "rationality": 0.1},
        {"kind": "noisy", **common, "mistake_rate": 0.1, "skip_rate": 0.25},
        {"kind": "quits", **common, "coins": 1},
    ]


def describe(entry: dict) -> str:
    options = {k: v for k, v in entry.items() if k not in ("kind", "participants", "demonstrations")}
    if "prefer" in options:
        options["prefer"] = ">".join(options["prefer"])
    return entry["kind"] + (f" ({', '.join(f'{k} {v}' for k, v in options.items())})" if options else "")


def config_of(learner: str, iterations: int | None) -> EvaluationConfig:
    irl = {}
    if LEARNERS[learner] is not None:
        irl["hidden_sizes"] = LEARNERS[learner]
    if iterations is not None:
        irl["iterations"] = iterations
    return EvaluationConfig.from_dict({"irl": irl})


def run_world(world: str, args, out) -> tuple[dict, list[dict]]:
    spec = spec_of(world)
    mdp = build_environment(spec)
    solution = solve_environment(mdp=mdp)
    beta = solution.least_ideal_return / solution.optimal_return
    info = {
        "world": world,
        "n_states": mdp.n_states,
        "horizon": mdp.horizon,
        "optimal_return": solution.optimal_return,
        "least_ideal_return": solution.least_ideal_return,
        "beta": beta,
        "spec": spec,
    }
    out(f"{world}: {mdp.n_states:,} states, horizon {mdp.horizon}, E[R(π*)] {solution.optimal_return:g}, "
        f"E[R(π̃)] {solution.least_ideal_return:g}, β {beta:.3f}")
    cells = []
    for n_demos in args.demos:
        entries = teachers_of(world, args.participants, n_demos)
        simulation = simulate(spec=spec, teachers=parse_teachers(data=entries), seed=args.seed, mdp=mdp, solution=solution)
        sets = resolve_batch(mdp=mdp, raw_sets=list(simulation.sets))
        for learner in args.learners:
            begin = time.perf_counter()
            evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config_of(learner, args.iterations), solution=solution)
            elapsed = time.perf_counter() - begin
            matched_all, total_all = verdict_agreement(evaluations)
            out(f"  {n_demos} demonstration(s), {learner}: {len(sets)} participants in {seconds(elapsed)} s, "
                f"{matched_all}/{total_all} verdicts recovered")
            for k, entry in enumerate(entries):
                group = evaluations[k * args.participants : (k + 1) * args.participants]
                matched, total = verdict_agreement(group)
                expected = np.array([e.metadata["expected_alpha"] for e in group])
                alphas = np.array([e.alpha for e in group])
                cells.append({
                    "world": world,
                    "learner": learner,
                    "demonstrations": n_demos,
                    "teacher": entry["kind"],
                    "teacher_entry": describe(entry),
                    "participants": len(group),
                    "trajectories": sum(len(s.trajectories) for s in sets[k * args.participants : (k + 1) * args.participants]),
                    "expected_alpha_mean": float(expected.mean()),
                    "expected_verdicts": {v: sum(e.metadata["expected_verdict"] == v for e in group) for v in ("adaptable", "unadaptable")},
                    "matched": matched,
                    "accuracy": matched / total,
                    "mean_abs_alpha_error": float(np.abs(alphas - expected).mean()),
                    "alphas": alphas.tolist(),
                    "verdicts": [e.verdict for e in group],
                    "iterations": [e.iterations for e in group],
                    "seconds_of_call": elapsed,
                })
    return info, cells


def markdown(worlds: list[dict], cells: list[dict], args) -> list[str]:
    demos = args.demos
    lines = [
        "| world | teacher | expected α | expected verdict | learner | "
        + " | ".join(f"{n} demo{'s' if n > 1 else ''}" for n in demos) + " |",
        "|---|---|---|---|---|" + "---|" * len(demos),
    ]
    for w in worlds:
        for kind in KINDS:
            for learner in args.learners:
                row = {c["demonstrations"]: c for c in cells if c["world"] == w["world"] and c["teacher"] == kind and c["learner"] == learner}
                if not row:
                    continue
                first = row[demos[0]]
                expected = ", ".join(f"{v} {n}" for v, n in first["expected_verdicts"].items() if n)
                values = " | ".join(f"{row[n]['accuracy']:.0%} / {row[n]['mean_abs_alpha_error']:.3f}" for n in demos)
                lines.append(
                    f"| {w['world']} (β {w['beta']:.3f}) | {first['teacher_entry']} | {first['expected_alpha_mean']:.3f} | "
                    f"{expected} | {learner} | {values} |"
                )
    return lines


def figure(worlds: list[dict], cells: list[dict], args, path: Path) -> None:
    """Accuracy (top) and mean |Δα| (bottom) against demonstrations, one column per world.

    Many lines coincide (several kinds at 100 % or 0 %): each kind is shifted a little
    sideways so that all of them stay visible.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(KINDS, ("tab:blue", "tab:green", "tab:orange", "tab:red", "tab:purple")))
    fig, axes = plt.subplots(2, len(worlds), figsize=(5.6 * len(worlds), 7.4), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": (3, 2)})
    for column, w in enumerate(worlds):
        for k, kind in enumerate(KINDS):
            for learner, style, marker in (("deep", "-", "o"), ("linear", "--", "s")):
                points = sorted(
                    (c["demonstrations"], c["accuracy"], c["mean_abs_alpha_error"]) for c in cells
                    if c["world"] == w["world"] and c["teacher"] == kind and c["learner"] == learner
                )
                if not points:
                    continue
                n, accuracy, error = zip(*points)
                x = [v * 2 ** (0.05 * (k - 2) + (0.015 if learner == "linear" else 0.0)) for v in n]
                for row, y in ((0, accuracy), (1, error)):
                    axes[row][column].plot(x, y, linestyle=style, marker=marker, color=colours[kind], markersize=5,
                                           label=f"{kind}, {learner}", alpha=0.85)
        axes[0][column].set_title(f"{w['world']}: {w['n_states']:,} states, horizon {w['horizon']}, β {w['beta']:.2f}")
        axes[0][column].set_ylim(-0.04, 1.04)
        axes[1][column].set_xlabel("demonstrations per participant")
        for row in (0, 1):
            ax = axes[row][column]
            ax.set_xscale("log", base=2)
            ax.set_xticks(args.demos, [str(n) for n in args.demos])
            ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("verdict accuracy\n(verdict = expected_verdict)")
    axes[1][0].set_ylabel("mean |α − expected_alpha|")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=8, frameon=False)
    fig.suptitle(f"Verdict recovery, {args.participants} simulated participants per point "
                 "(deep MaxEnt solid, linear MaxEnt dashed; kinds shifted sideways)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.84, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args) -> None:
    torch.set_num_threads(args.threads)
    out = Tee()
    out("bench/verdict_recovery.py: verdicts of simulated participants against the verdicts they deserve")
    out(machine_header())
    iterations = args.iterations if args.iterations is not None else "IRLConfig's default"
    out(f"{args.participants} participants per teacher kind; demonstrations {args.demos}; learners {args.learners}; "
        f"IRL iterations {iterations}; threads {args.threads}; seed {args.seed}")
    out("")
    begin = time.perf_counter()
    worlds, cells = [], []
    for world in args.worlds:
        info, world_cells = run_world(world, args, out)
        worlds.append(info)
        cells.extend(world_cells)
    runtime = time.perf_counter() - begin
    out("")
    out("accuracy / mean |α − expected_alpha| by demonstrations per participant:")
    out("")
    for line in markdown(worlds, cells, args):
        out(line)
    out("")
    out(f"runtime {runtime:.0f} s (simulation, IRL, planning; {len(cells) // len(KINDS)} evaluate calls)")

    text_path = results_path("verdict_recovery", args.quick, args.out, args.no_save)
    out.save(text_path)
    if args.no_save:
        return
    json_path = (text_path or RESULTS_DIR / "verdict_recovery.txt").with_suffix(".json")
    json_path.write_text(json.dumps({
        "bench": "verdict_recovery",
        "machine": machine_header(),
        "arguments": {k: v for k, v in vars(args).items()},
        "runtime_s": runtime,
        "worlds": worlds,
        "cells": cells,
    }, indent=1))
    print(f"(saved to {json_path.relative_to(REPO_ROOT) if REPO_ROOT in json_path.parents else json_path})")
    default_figure = RESULTS_DIR / "verdict_recovery-quick.png" if args.quick else REPO_ROOT / "docs" / "images" / "verdict_recovery.png"
    figure_path = Path(args.figure) if args.figure else default_figure
    figure(worlds, cells, args, figure_path)
    print(f"(figure saved to {figure_path.relative_to(REPO_ROOT) if REPO_ROOT in figure_path.resolve().parents else figure_path})")


if __name__ == "__main__":
    main(ARGS)
