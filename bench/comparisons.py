"""Comparisons against demonstrations: how many answers a verdict needs, and what active queries save.

What it measures
    Simulated participants (prefeval.simulation) whose α and verdict are known, evaluated by
    ``prefeval.evaluation.evaluate`` with each learner. Per world, teacher and learner:

      accuracy   the share of participants whose verdict equals expected_verdict;
      |Δα|       the mean |α − expected_alpha|.

    learner comparisons:    10, 20, 40, 80 comparisons per participant (pairs drawn uniformly
                            from the candidate pool: rollouts of π*, π* with random actions,
                            π̃ and random policies), Bradley–Terry ensemble of 5;
    learner demonstrations: 1, 2, 4, 8 demonstrations (Deep MaxEnt IRL, IRLConfig defaults);
    learner both:           2 demonstrations plus 10, 20, 40, 80 comparisons, one reward.

    Active against random queries (learner comparisons): rounds of 10 answers; after each
    round the ensemble is retrained; ``active`` asks the next 10 pairs that
    ``prefeval.active_queries.suggest_pairs`` ranks first (with the last round's members), ``random``
    10 more uniform pairs of the pool. Reported: |Δα| after each round, and the answers active
    queries need to reach the |Δα| random ones end with.

    Worlds (slip 0):
      thesis     examples/thesis/environment.yaml: 31 states, horizon 4, β = 0.767;
      coins-5x5  COIN_WORLD below: 5×5 map, nickel 5, dime 10, two quarters 25, 2 coins,
                 horizon 10: 294 states.
    Teachers: optimal (labels by R, no noise: expected α = 1) and thesis (R̄ with every coin
    within 15 one value, ties broken by the preference dime > quarter > nickel: its preference
    shows only where R̄ ties).

Rerun
    .venv/bin/python bench/comparisons.py --quick     # 3 participants per teacher, fewer points
    .venv/bin/python bench/comparisons.py             # the full table (see docs/benchmarks.md for the time)
    Output: stdout, bench/results/comparisons[-quick].txt, a markdown table, and the figure
    docs/images/comparisons.png (quick: bench/results/comparisons-quick.png).
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="3 participants per teacher, 2 points per curve, 4 rounds")
    p.add_argument("--worlds", nargs="+", choices=("thesis", "coins-5x5"), default=["thesis", "coins-5x5"])
    p.add_argument("--participants", type=int, default=None, help="per teacher (default 10, quick 3)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="text output path (under bench/results/)")
    p.add_argument("--figure", default=None, help="PNG path (default docs/images/comparisons.png)")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    args.participants = args.participants or (3 if args.quick else 10)
    args.comparisons = [10, 40] if args.quick else [10, 20, 40, 80]
    args.demos = [1, 4] if args.quick else [1, 2, 4, 8]
    args.rounds = 4 if args.quick else 8
    return args


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _threads import pin_threads  # noqa: E402

ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:  # before numpy and torch load, so BLAS and OpenMP see it
    pin_threads(ARGS.threads)

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _common import REPO_ROOT, RESULTS_DIR, Tee, machine_header, results_path, seconds  # noqa: E402

from prefeval.active_queries import suggest_pairs  # noqa: E402
from prefeval.demonstrations import Comparison, DemonstrationSet, resolve_batch  # noqa: E402
from prefeval.environments import build_environment, load_spec  # noqa: E402
from prefeval.environments.coinworld import CoinWorldSpec  # noqa: E402
from prefeval.evaluation import EvaluationConfig, evaluate  # noqa: E402
from prefeval.simulation import answer_pairs, answer_worlds, candidate_pool, parse_teachers, simulate  # noqa: E402
from prefeval.solution import solve_environment  # noqa: E402
from prefeval.verdict import verdict_agreement  # noqa: E402

COIN_WORLD = {
    "kind": "coinworld",
    "name": "coins-5x5",
    "grid": [".Q...", "..#..", "N.B.D", ".....", "...Q."],
    "coins": {
        "N": {"name": "nickel", "value": 5},
        "D": {"name": "dime", "value": 10},
        "Q": {"name": "quarter", "value": 25},
    },
    "n_coins": 2,
    "horizon": 10,
    "slip": 0.0,
}
TEACHERS = ("optimal", "thesis")
ROUND = 10
"""Answers per round of the active-against-random comparison."""


def spec_of(world: str) -> dict:
    return load_spec(REPO_ROOT / "examples" / "thesis" / "environment.yaml") if world == "thesis" else COIN_WORLD


def teachers(participants: int, demonstrations: int, comparisons: int) -> list[dict]:
    common = {"participants": participants, "demonstrations": demonstrations, "comparisons": comparisons}
    return [
        {"kind": "optimal", **common},
        {"kind": "thesis", "name": "thesis", **common, "threshold": 15, "prefer": ["dime", "quarter", "nickel"]},
    ]


def config(learner: str) -> EvaluationConfig:
    return EvaluationConfig.from_dict({} if learner == "demonstrations" else {"learner": learner})


def scores(evaluations, participants: int) -> list[dict]:
    out = []
    for k, kind in enumerate(TEACHERS):
        group = evaluations[k * participants : (k + 1) * participants]
        matched, total = verdict_agreement(group)
        expected = np.array([e.metadata["expected_alpha"] for e in group])
        alphas = np.array([e.alpha for e in group])
        out.append({
            "teacher": kind, "accuracy": matched / total, "error": float(np.abs(alphas - expected).mean()),
            "expected_alpha": float(expected.mean()),
        })
    return out


def sweep(world: str, mdp, solution, args, out) -> list[dict]:
    """Verdict accuracy and |Δα| per learner and amount of input."""
    spec = spec_of(world)
    cells = []
    plan = [("comparisons", 0, n) for n in args.comparisons]
    plan += [("demonstrations", n, 0) for n in args.demos]
    plan += [("both", 2, n) for n in args.comparisons]
    for learner, n_demos, n_comparisons in plan:
        simulation = simulate(
            spec=spec, teachers=parse_teachers(data=teachers(args.participants, n_demos, n_comparisons)),
            seed=args.seed, mdp=mdp, solution=solution,
        )
        sets = resolve_batch(mdp=mdp, raw_sets=list(simulation.sets))
        begin = time.perf_counter()
        evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config(learner), solution=solution)
        elapsed = time.perf_counter() - begin
        amount = n_comparisons if learner != "demonstrations" else n_demos
        for cell in scores(evaluations, args.participants):
            cells.append({"world": world, "learner": learner, "amount": amount, **cell})
        out(f"  {learner}: {n_demos} demonstration(s), {n_comparisons} comparisons, {len(sets)} participants "
            f"in {seconds(elapsed)} s")
    return cells


def active_against_random(world: str, mdp, solution, args, out) -> list[dict]:
    """|Δα| after each round of ROUND answers, for suggested and for uniform pairs."""
    spec = spec_of(world)
    coinworld = CoinWorldSpec.from_dict(dict(spec))
    entries = parse_teachers(data=teachers(args.participants, 0, 1))
    simulation = simulate(spec=spec, teachers=entries, seed=args.seed, mdp=mdp, solution=solution)
    metadata = [s.metadata for s in simulation.sets]
    people = [(entry, p) for entry in entries for p in range(args.participants)]
    worlds = {entry.entry: answer_worlds(mdp=mdp, teacher=entry, coinworld=coinworld) for entry in entries}
    curves = []
    for mode in ("random", "active"):
        rngs = [np.random.default_rng([args.seed, entry.entry, p]) for entry, p in people]
        answered: list[list[Comparison]] = [[] for _ in people]
        members: list[np.ndarray | None] = [None] * len(people)
        begin = time.perf_counter()
        for round_ in range(1, args.rounds + 1):
            for i, (entry, _p) in enumerate(people):
                if mode == "active":
                    # The suggestions in submitted form, resolved as the service would.
                    suggested = suggest_pairs(
                        mdp=mdp, solution=solution, member_rewards=members[i], comparisons=answered[i], n=ROUND,
                        seed=int(rngs[i].integers(2**31)),
                    )
                    (shown,) = resolve_batch(mdp=mdp, raw_sets=_as_raw(suggested))
                    pairs = [(c.a, c.b) for c in shown.comparisons]
                else:
                    pool = candidate_pool(mdp=mdp, solution=solution, rng=rngs[i])
                    first = rngs[i].integers(len(pool), size=ROUND)
                    second = (first + rngs[i].integers(1, len(pool), size=ROUND)) % len(pool)
                    pairs = [(pool[a].trajectory, pool[b].trajectory) for a, b in zip(first, second)]
                labels = answer_pairs(teacher=entry, worlds=worlds[entry.entry], pairs=pairs, rng=rngs[i])
                answered[i] += [Comparison(a=a, b=b, preferred=label) for (a, b), label in zip(pairs, labels)]
            sets = [
                DemonstrationSet(participant=f"{entry.prefix}-{p + 1}", trajectories=(), metadata=metadata[i],
                                 comparisons=tuple(answered[i]))
                for i, (entry, p) in enumerate(people)
            ]
            evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config("comparisons"), solution=solution)
            members = [e.member_rewards for e in evaluations]
            for cell in scores(evaluations, args.participants):
                curves.append({"world": world, "mode": mode, "answers": round_ * ROUND, **cell})
        out(f"  {mode} queries: {args.rounds} rounds of {ROUND} in {seconds(time.perf_counter() - begin)} s")
    return curves


def _as_raw(suggestions):
    from prefeval.demonstrations import parse_demonstration_sets

    # The label is irrelevant here: only the two trajectories are resolved.
    return parse_demonstration_sets(
        {"participant": "shown", "comparisons": [{"a": s.a, "b": s.b, "preferred": "equal"} for s in suggestions]}
    )


def needed(curves: list[dict], world: str, teacher: str) -> tuple[float, int, int | None]:
    """(random's final |Δα|, answers random used, the fewest answers active needs to be as close)."""
    random = [c for c in curves if c["world"] == world and c["teacher"] == teacher and c["mode"] == "random"]
    active = [c for c in curves if c["world"] == world and c["teacher"] == teacher and c["mode"] == "active"]
    target = random[-1]["error"]
    reached = next((c["answers"] for c in active if c["error"] <= target + 1e-12), None)
    return target, random[-1]["answers"], reached


def markdown(worlds: list[dict], cells: list[dict], curves: list[dict], args) -> list[str]:
    lines = [
        "| world | teacher | learner: input | " + " | ".join(
            f"{a} comparisons / {b} demos" for a, b in zip(args.comparisons, args.demos)) + " |",
        "|---|---|---|" + "---|" * len(args.comparisons),
    ]
    for w in worlds:
        for teacher in TEACHERS:
            for learner, amounts, unit in (("comparisons", args.comparisons, "comparisons"),
                                           ("demonstrations", args.demos, "demonstrations"),
                                           ("both", args.comparisons, "2 demonstrations + comparisons")):
                row = {c["amount"]: c for c in cells
                       if c["world"] == w["world"] and c["teacher"] == teacher and c["learner"] == learner}
                values = " | ".join(f"{row[n]['accuracy']:.0%} / {row[n]['error']:.3f}" for n in amounts)
                lines.append(f"| {w['world']} (β {w['beta']:.3f}) | {teacher} | {unit} | {values} |")
    lines += ["", "| world | teacher | random queries: answers, final mean \\|Δα\\| | active queries: answers to reach it |",
              "|---|---|---|---|"]
    for w in worlds:
        for teacher in TEACHERS:
            target, used, reached = needed(curves, w["world"], teacher)
            lines.append(f"| {w['world']} | {teacher} | {used}, {target:.3f} | "
                         f"{reached if reached is not None else f'not within {used}'} |")
    return lines


def figure(worlds: list[dict], cells: list[dict], curves: list[dict], args, path: Path) -> None:
    """Top: |Δα| against input per learner; bottom: |Δα| against answers, active and random."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"optimal": "tab:blue", "thesis": "tab:green"}
    fig, axes = plt.subplots(2, len(worlds), figsize=(5.8 * len(worlds), 7.6), squeeze=False)
    for column, w in enumerate(worlds):
        top, bottom = axes[0][column], axes[1][column]
        for teacher in TEACHERS:
            for learner, style, marker in (("comparisons", "-", "o"), ("both", ":", "^"), ("demonstrations", "--", "s")):
                points = sorted((c["amount"], c["error"]) for c in cells if c["world"] == w["world"]
                                and c["teacher"] == teacher and c["learner"] == learner)
                # Demonstrations on the same axis as comparisons: the k-th point against the k-th.
                x = args.comparisons[: len(points)]
                top.plot(x, [e for _, e in points], linestyle=style, marker=marker, color=colours[teacher],
                         label=f"{teacher}, {learner}")
            for mode, style in (("random", "--"), ("active", "-")):
                points = [(c["answers"], c["error"]) for c in curves if c["world"] == w["world"]
                          and c["teacher"] == teacher and c["mode"] == mode]
                bottom.plot(*zip(*points), linestyle=style, marker="o", color=colours[teacher],
                            label=f"{teacher}, {mode}")
        top.set_xscale("log", base=2)
        top.set_xticks(args.comparisons, [f"{a}\n{b} d" for a, b in zip(args.comparisons, args.demos)])
        top.set_title(f"{w['world']}: {w['n_states']:,} states, horizon {w['horizon']}, β {w['beta']:.2f}")
        top.set_ylabel("mean |α − expected α|")
        top.set_xlabel("comparisons (both: + 2 demonstrations) / demonstrations")
        bottom.set_xlabel("answers (rounds of 10)")
        bottom.set_ylabel("mean |α − expected α|")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args) -> None:
    out = Tee()
    out(machine_header())
    out(f"participants per teacher {args.participants}, seed {args.seed}")
    worlds, cells, curves = [], [], []
    begin = time.perf_counter()
    for world in args.worlds:
        mdp = build_environment(dict(spec_of(world)))
        solution = solve_environment(mdp=mdp)
        beta = solution.least_ideal_return / solution.optimal_return
        worlds.append({"world": world, "n_states": mdp.n_states, "horizon": mdp.horizon, "beta": beta})
        out(f"{world}: {mdp.n_states:,} states, horizon {mdp.horizon}, E[R(π*)] {solution.optimal_return:g}, "
            f"β {beta:.3f}")
        cells += sweep(world, mdp, solution, args, out)
        curves += active_against_random(world, mdp, solution, args, out)
    out(f"total {seconds(time.perf_counter() - begin)} s")
    out()
    out("verdict accuracy / mean |α − expected_alpha| (columns: comparisons / demonstrations per participant)")
    for line in markdown(worlds, cells, curves, args):
        out(line)
    out()
    out("|Δα| after each round (random | active):")
    for w in worlds:
        for teacher in TEACHERS:
            pick = {m: [c["error"] for c in curves if c["world"] == w["world"] and c["teacher"] == teacher
                        and c["mode"] == m] for m in ("random", "active")}
            out(f"  {w['world']} {teacher}: " + "  ".join(f"{r:.3f}|{a:.3f}" for r, a in zip(pick["random"], pick["active"])))
    figure_path = Path(args.figure) if args.figure else (
        RESULTS_DIR / "comparisons-quick.png" if args.quick else REPO_ROOT / "docs" / "images" / "comparisons.png"
    )
    if not args.no_save:
        figure(worlds, cells, curves, args, figure_path)
        out(f"(figure {figure_path.relative_to(REPO_ROOT) if REPO_ROOT in figure_path.parents else figure_path})")
    out.save(results_path("comparisons", args.quick, args.out, args.no_save))


if __name__ == "__main__":
    main(ARGS)
