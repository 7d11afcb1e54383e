"""Verdict recovery: does the evaluation give simulated participants the verdict they deserve?

What it measures
    Simulated participants (prefeval.simulation, thesis 3.1) whose own reward is known, so the
    α of the policy optimal under it (``expected_alpha``, exact) and the verdict that deserves
    (``expected_verdict``) are known before IRL runs: π*'s (α 1) for teachers whose reward is
    R, however noisy their behaviour (its α is ``behaviour_alpha``). Each is evaluated by
    ``prefeval.evaluation.evaluate`` from its demonstrations: Deep MaxEnt IRL -> R̂ -> greedy
    π̂ -> α -> verdict, R̂ learned from ``--seed-ensemble`` seeds (the evaluation key
    ``seed_ensemble``). Reported per world, teacher kind, learner, reward input and number of
    demonstrations per participant:

      accuracy   the share of participants whose verdict (over every seed and every tie of R̂:
                 adaptable, unadaptable or depends) equals expected_verdict; a ``depends`` is a miss;
      |Δα|       the mean |α − expected_alpha| of the point α (the learner's seed);
      spread     α's seed spread: max − min of ``seed_alphas``, per participant, averaged;
      unshown    participants expected adaptable none of whose demonstrations reaches a goal:
                 their data look like quitting, so no learner can give them their verdict
                 (marked "k never complete", with the accuracy over the rest).

    Worlds (the coin world rules of DESIGN.md):
      thesis     examples/thesis/environment.yaml: 31 states, horizon 4, β = 0.767;
      coins-9x9  COIN_WORLD below: a 9×9 map, 4 coin types (penny 1, nickel 5, dime 10,
                 quarter 25; two quarters), 2 coins to collect, horizon 16: 1,453 states,
                 β = 0.667. The optimum is both quarters, which the horizon 16 just allows;
      slip-5x5   SLIP_WORLD: a 5×5 map, two quarters and two dimes two steps from the base,
                 2 coins, slip 0.1, horizon 10 (8 complete: 2 spare): 317 states, β = 0.781;
      corridor   CORRIDOR: one row "Q...B.D..N", 2 coins, horizon 16 (12 complete: 4 spare,
                 spent free by moving or at −1 by Stay): 44 states, β = 0.837.

    Teachers (TEACHERS below; ``--participants`` each, default 20):
      optimal    π*, ties at random per participant                  expected α = 1;
      thesis     R̄ with every coin within 15 of the next one value (each world's coins are one
                 group, so R̄ ties every coin); the preference decides: thesis world
                 dime > quarter > nickel (a dime and a quarter, α = 0.9); 9×9
                 nickel > penny > dime > quarter (a nickel and a penny, α = 0.707 > β);
                 slip-5x5 dime > quarter (two dimes, α = 0.792); corridor nickel > dime >
                 quarter (the nickel and the dime, α = 0.852);
      boltzmann  π ∝ exp(0.1 · Q*)                                    expected α = 1;
      noisy      π* with a random action 10% of the time, 25% of trajectories not submitted
                                                                      expected α = 1;
      quits      one coin back to base, then Stay (the thesis's P02)     unadaptable.

    Learners: deep = IRLConfig defaults (hidden (32, 32), 100 iterations, tolerance 1e-3);
    linear = the same with hidden_sizes [] (linear MaxEnt over the same state features).
    Reward inputs (``--reward-inputs``, the evaluation key ``reward_inputs``): state r(s),
    state_action r(s, a), transition r(s, a, s′). All participants of one (world, learner,
    input, demonstrations, seed) are one ``evaluate`` call.

Rerun
    .venv/bin/python bench/verdict_recovery.py --quick    # 5 participants, 4 demos, 20 iterations, deep
    .venv/bin/python bench/verdict_recovery.py            # the full table
    .venv/bin/python bench/verdict_recovery.py --worlds thesis corridor --reward-inputs state --participants 40
    Output: stdout, bench/results/verdict_recovery[-quick].txt and .json (--out, --no-save),
    and the figure docs/images/verdict_recovery.png (quick: bench/results/verdict_recovery-quick.png).
    --threads (default 1): on a shared 2-core machine one thread is several times faster.
"""

from __future__ import annotations

import argparse
import os
import sys

WORLDS = ("thesis", "coins-9x9", "slip-5x5", "corridor")
REWARD_INPUTS = ("state", "state_action", "transition")
TEACHER_KINDS = ("optimal", "thesis", "boltzmann", "noisy", "quits")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="5 participants, 4 demonstrations, 20 iterations, deep only")
    p.add_argument("--worlds", nargs="+", choices=WORLDS, default=list(WORLDS))
    p.add_argument("--participants", type=int, default=None, help="per teacher kind (default 20, quick 5)")
    p.add_argument("--demos", type=int, nargs="+", default=None, help="demonstrations per participant (default 1 2 4 8, quick 4)")
    p.add_argument("--learners", nargs="+", choices=("deep", "linear"), default=None, help="default deep linear (quick deep)")
    p.add_argument("--reward-inputs", nargs="+", choices=REWARD_INPUTS, default=list(REWARD_INPUTS),
                   help="what R̂ is a function of (the evaluation key reward_inputs)")
    p.add_argument("--completion-probability", type=float, default=None,
                   help="the study's completion_probability (default: π*'s own); changes only worlds with slip")
    p.add_argument("--seed-ensemble", type=int, default=3,
                   help="seeds R̂ is learned from per participant (the evaluation key seed_ensemble)")
    p.add_argument("--iterations", type=int, default=None, help="IRL iteration cap (default IRLConfig's, quick 20)")
    p.add_argument("--teachers", nargs="+", choices=TEACHER_KINDS, default=list(TEACHER_KINDS),
                   help="teacher kinds to simulate (default all)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="the simulation's seed")
    p.add_argument("--out", default=None, help="text output path (under bench/results/)")
    p.add_argument("--figure", default=None, help="PNG path (default docs/images/verdict_recovery.png)")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    args.participants = args.participants or (5 if args.quick else 20)
    args.demos = args.demos or ([4] if args.quick else [1, 2, 4, 8])
    args.learners = args.learners or (["deep"] if args.quick else ["deep", "linear"])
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
from prefeval.simulation import parse_teachers, simulate  # noqa: E402
from prefeval.solution import solve_environment  # noqa: E402
from prefeval.verdict import DEFAULT_VERDICT_TOLERANCE, StudyOptions, verdict_agreement  # noqa: E402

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
SLIP_WORLD = {  # every coin two steps from the base; 8 steps complete, 2 spare
    "kind": "coinworld",
    "name": "slip-5x5",
    "grid": [".....", ".D#Q.", "..B..", ".Q#D.", "....."],
    "coins": {"Q": {"name": "quarter", "value": 25}, "D": {"name": "dime", "value": 10}},
    "n_coins": 2,
    "horizon": 10,
    "slip": 0.1,
}
CORRIDOR = {  # the dime and a quarter take 12 steps; 4 spare, free to spend moving
    "kind": "coinworld",
    "name": "corridor",
    "grid": ["Q...B.D..N"],
    "coins": {
        "Q": {"name": "quarter", "value": 25},
        "D": {"name": "dime", "value": 10},
        "N": {"name": "nickel", "value": 5},
    },
    "n_coins": 2,
    "horizon": 16,
}
KINDS = ("optimal", "thesis", "boltzmann", "noisy", "quits")
THESIS_PREFERENCE = {
    "thesis": ["dime", "quarter", "nickel"],
    "coins-9x9": ["nickel", "penny", "dime", "quarter"],
    "slip-5x5": ["dime", "quarter"],
    "corridor": ["nickel", "dime", "quarter"],
}
LEARNERS = {"deep": None, "linear": []}  # hidden_sizes: None keeps IRLConfig's default (32, 32)


def spec_of(world: str) -> dict:
    if world == "thesis":
        return load_spec(REPO_ROOT / "examples" / "thesis" / "environment.yaml")
    return {"coins-9x9": COIN_WORLD, "slip-5x5": SLIP_WORLD, "corridor": CORRIDOR}[world]


def teachers_of(world: str, participants: int, demonstrations: int, kinds=TEACHER_KINDS) -> list[dict]:
    common = {"participants": participants, "demonstrations": demonstrations}
    return [entry for entry in [
        {"kind": "optimal", **common},
        {"kind": "thesis", **common, "threshold": 15, "prefer": THESIS_PREFERENCE[world]},
        {"kind": "boltzmann", **common, "rationality": 0.1},
        {"kind": "noisy", **common, "mistake_rate": 0.1, "skip_rate": 0.25},
        {"kind": "quits", **common, "coins": 1},
    ] if entry["kind"] in kinds]


def describe(entry: dict) -> str:
    options = {k: v for k, v in entry.items() if k not in ("kind", "participants", "demonstrations")}
    if "prefer" in options:
        options["prefer"] = ">".join(options["prefer"])
    return entry["kind"] + (f" ({', '.join(f'{k} {v}' for k, v in options.items())})" if options else "")


def config_of(
    learner: str, iterations: int | None, reward_inputs: str, seeds: int, completion: float | None = None
) -> EvaluationConfig:
    irl: dict = {}
    if LEARNERS[learner] is not None:
        irl["hidden_sizes"] = LEARNERS[learner]
    if iterations is not None:
        irl["iterations"] = iterations
    return EvaluationConfig.from_dict(
        {"irl": irl, "reward_inputs": reward_inputs, "seed_ensemble": seeds, "completion_probability": completion}
    )


def cell_of(evaluations: list, sets: list, goal: np.ndarray, entry: dict, beta: float) -> dict:
    """One (teacher entry, world, learner, input, demonstrations) cell: one evaluation per
    participant, its verdict over every seed of the ensemble and every tie of R̂."""
    matched, total = verdict_agreement(evaluations)
    unshown = [
        e.metadata["expected_verdict"] == "adaptable" and s.reaching_a_goal(goal) == 0
        for e, s in zip(evaluations, sets)
    ]
    shown_matched, shown_total = verdict_agreement(e for e, hidden in zip(evaluations, unshown) if not hidden)
    expected = np.array([e.metadata["expected_alpha"] for e in evaluations])
    alphas = np.array([e.alpha for e in evaluations])  # the point α: the learner's seed, ties to the lowest index
    seed_alphas = np.array([e.seed_alphas for e in evaluations])  # [participants, seeds]
    # How far π̂ falls short of the completion the verdict requires (0 where it completes as required)
    gaps = np.array([
        0.0 if e.required_completion is None or e.learned_completion is None
        else max(0.0, e.required_completion - e.learned_completion)
        for e in evaluations
    ])
    return {
        "teacher": entry["kind"],
        "teacher_entry": describe(entry),
        "participants": len(evaluations),
        "expected_alpha_mean": float(expected.mean()),
        "behaviour_alpha_mean": float(np.mean([e.metadata["behaviour_alpha"] for e in evaluations])),
        "expected_verdicts": {
            v: sum(e.metadata["expected_verdict"] == v for e in evaluations) for v in ("adaptable", "unadaptable")
        },
        "matched": matched,
        "evaluations": total,
        "accuracy": matched / total,
        "never_complete": sum(unshown),
        "accuracy_where_shown": shown_matched / shown_total if shown_total else None,
        "depends": sum(e.verdict == "depends" for e in evaluations),
        "mean_abs_alpha_error": float(np.abs(alphas - expected).mean()),
        "seed_spread": float((seed_alphas.max(axis=1) - seed_alphas.min(axis=1)).mean()),
        "completion_gap_median": float(np.median(gaps)),
        "completion_gaps": gaps.tolist(),
        "at_beta": int(np.sum(np.abs(alphas - beta) <= DEFAULT_VERDICT_TOLERANCE)),
        "alphas": alphas.tolist(),
        "alpha_interval": [[e.alpha_min, e.alpha_max] for e in evaluations],
        "seed_alphas": seed_alphas.tolist(),
        "verdicts": [e.verdict for e in evaluations],
        "iterations": [e.iterations for e in evaluations],
    }


def run_world(world: str, args, out) -> tuple[dict, list[dict]]:
    spec = spec_of(world)
    mdp = build_environment(spec)
    solution = solve_environment(mdp=mdp, completion_probability=args.completion_probability)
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
        entries = teachers_of(world, args.participants, n_demos, args.teachers)
        simulation = simulate(
            spec=spec, teachers=parse_teachers(data=entries), seed=args.seed, mdp=mdp, solution=solution,
            options=StudyOptions(completion_probability=args.completion_probability),
        )
        sets = resolve_batch(mdp=mdp, raw_sets=list(simulation.sets))
        for learner in args.learners:
            for inputs in args.reward_inputs:
                begin = time.perf_counter()
                config = config_of(learner, args.iterations, inputs, args.seed_ensemble, args.completion_probability)
                evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config, solution=solution)
                elapsed = time.perf_counter() - begin
                matched_all, total_all = verdict_agreement(evaluations)
                out(f"  {n_demos} demonstration(s), {learner}, {inputs}: {len(sets)} participants × "
                    f"{args.seed_ensemble} seeds in {seconds(elapsed)} s, {matched_all}/{total_all} verdicts recovered")
                for k, entry in enumerate(entries):
                    part = slice(k * args.participants, (k + 1) * args.participants)
                    cell = cell_of(evaluations[part], sets[part], mdp.goal, entry, beta)
                    if cell["completion_gap_median"] > 0:
                        out(f"    {entry['kind']}: π̂'s completion short of the required by "
                            f"{cell['completion_gap_median']:.2g} (median), α {min(cell['alphas']):.3f}–"
                            f"{max(cell['alphas']):.3f}")
                    cells.append({
                        "world": world, "learner": learner, "reward_inputs": inputs, "demonstrations": n_demos,
                        "trajectories": sum(len(s.trajectories) for s in sets[part]),
                        "seconds_of_calls": elapsed, **cell,
                    })
    return info, cells


def markdown(worlds: list[dict], cells: list[dict], args) -> list[str]:
    demos = args.demos
    lines = [
        "| world | teacher | expected α | behaviour α | expected verdict | learner | reward | "
        + " | ".join(f"{n} demo{'s' if n > 1 else ''}" for n in demos) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(demos),
    ]
    for w in worlds:
        for kind in KINDS:
            for learner in args.learners:
                for inputs in args.reward_inputs:
                    row = {
                        c["demonstrations"]: c for c in cells
                        if (c["world"], c["teacher"], c["learner"], c["reward_inputs"]) == (w["world"], kind, learner, inputs)
                    }
                    if not row:
                        continue
                    first = row[demos[0]]
                    expected = ", ".join(f"{v} {n}" for v, n in first["expected_verdicts"].items() if n)
                    values = " | ".join(
                        f"{row[n]['accuracy']:.0%} / {row[n]['mean_abs_alpha_error']:.3f} / {row[n]['seed_spread']:.3f}"
                        + (f" ({row[n]['at_beta']} at α = β)" if row[n]["at_beta"] else "")
                        + (f" ({row[n]['depends']} depends)" if row[n]["depends"] else "")
                        + (f" ({row[n]['never_complete']} never complete: {row[n]['accuracy_where_shown']:.0%} of the rest)"
                           if row[n]["never_complete"] else "")
                        for n in demos
                    )
                    lines.append(
                        f"| {w['world']} (β {w['beta']:.3f}) | {first['teacher_entry']} | {first['expected_alpha_mean']:.3f} | "
                        f"{first['behaviour_alpha_mean']:.3f} | {expected} | {learner} | {inputs} | {values} |"
                    )
    return lines


def figure(worlds: list[dict], cells: list[dict], args, path: Path) -> None:
    """Accuracy (top) and mean |Δα| (bottom) against demonstrations, one column per world.

    Line style: the learner; marker: the reward input. Many lines coincide (several kinds at
    100 % or 0 %): each kind is shifted a little sideways so that all of them stay visible.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(KINDS, ("tab:blue", "tab:green", "tab:orange", "tab:red", "tab:purple")))
    markers = dict(zip(REWARD_INPUTS, ("o", "s", "^")))
    styles = {"deep": "-", "linear": "--"}
    fig, axes = plt.subplots(2, len(worlds), figsize=(5.0 * len(worlds), 7.4), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": (3, 2)})
    for column, w in enumerate(worlds):
        for k, kind in enumerate(KINDS):
            for learner in args.learners:
                for i, inputs in enumerate(args.reward_inputs):
                    points = sorted(
                        (c["demonstrations"], c["accuracy"], c["mean_abs_alpha_error"]) for c in cells
                        if (c["world"], c["teacher"], c["learner"], c["reward_inputs"]) == (w["world"], kind, learner, inputs)
                    )
                    if not points:
                        continue
                    n, accuracy, error = zip(*points)
                    shift = 0.05 * (k - 2) + 0.012 * i + (0.006 if learner == "linear" else 0.0)
                    x = [v * 2 ** shift for v in n]
                    for row, y in ((0, accuracy), (1, error)):
                        axes[row][column].plot(x, y, linestyle=styles[learner], marker=markers[inputs], color=colours[kind],
                                               markersize=5, label=f"{kind}, {learner}, {inputs}", alpha=0.85)
        axes[0][column].set_title(f"{w['world']}: {w['n_states']:,} states, horizon {w['horizon']}, β {w['beta']:.2f}",
                                  fontsize=9)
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
    fig.legend(handles, labels, loc="center right", fontsize=7, frameon=False)
    fig.suptitle(f"Verdict recovery, {args.participants} simulated participants × {args.seed_ensemble} IRL seeds per point "
                 "(deep MaxEnt solid, linear dashed; marker: reward input; kinds shifted sideways)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.9, 0.96))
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
        f"reward inputs {args.reward_inputs}; IRL seed ensemble {args.seed_ensemble}; IRL iterations {iterations}; "
        f"threads {args.threads}; simulation seed {args.seed}")
    out("")
    for inputs in args.reward_inputs:  # refuse a key this tree's EvaluationConfig lacks before anything runs
        config_of(args.learners[0], args.iterations, inputs, args.seed_ensemble)
    begin = time.perf_counter()
    worlds, cells = [], []
    for world in args.worlds:
        info, world_cells = run_world(world, args, out)
        worlds.append(info)
        cells.extend(world_cells)
    runtime = time.perf_counter() - begin
    out("")
    out("accuracy / mean |α − expected_alpha| / α's seed spread, by demonstrations per participant")
    out("(the verdict over every seed and tie of R̂, the point α; expected α: the optimum of the teacher's own reward;")
    out("behaviour α: the teacher's own policy's):")
    out("")
    for line in markdown(worlds, cells, args):
        out(line)
    out("")
    out(f"runtime {runtime:.0f} s (simulation, IRL, planning; "
        f"{len(cells) // len(KINDS)} evaluate calls)")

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
    figure_path = Path(args.figure).resolve() if args.figure else default_figure
    figure(worlds, cells, args, figure_path)
    print(f"(figure saved to {figure_path.relative_to(REPO_ROOT) if REPO_ROOT in figure_path.resolve().parents else figure_path})")


if __name__ == "__main__":
    main(ARGS)
