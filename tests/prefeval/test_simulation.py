"""Simulated participants (prefeval.simulation): their policies, exact expected α, sampling."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from prefeval.demonstrations import read_demonstration_file, resolve_batch
from prefeval.environments import build_environment, load_spec
from prefeval.environments.coinworld import CoinWorldSpec, coinworld_states
from prefeval.errors import ConfigError
from prefeval.evaluation import evaluate
from prefeval.simulation import (
    intermediate_values,
    parse_teachers,
    preference_weights,
    simulate,
)
from prefeval.verdict import StudyOptions, verdict_agreement

ROOT = Path(__file__).resolve().parents[2]
THESIS = load_spec(ROOT / "examples" / "thesis" / "environment.yaml")
OPTIMAL_SEQUENCES = (["Up", "Down", "Right", "Left"], ["Right", "Left", "Up", "Down"])
SLIPPERY = {
    "kind": "coinworld",
    "name": "slippery",
    "grid": ["Q..#", "NB.Q", "#D.."],
    "coins": {
        "Q": {"name": "quarter", "value": 25},
        "D": {"name": "dime", "value": 10},
        "N": {"name": "nickel", "value": 5},
    },
    "n_coins": 2,
    "horizon": 8,
    "slip": 0.2,
}
GRID = {"kind": "gridworld", "name": "grid", "size": 4, "slip": 0.2, "discount": 0.8, "seed": 3}


def teacher(kind: str, participants: int = 1, demonstrations: int = 1, **options) -> dict:
    return {"kind": kind, "participants": participants, "demonstrations": demonstrations, **options}


def run(spec, *entries, seed=0, options=StudyOptions()):
    return simulate(spec=spec, teachers=parse_teachers(data=list(entries)), seed=seed, options=options)


def resolved(simulation):
    return resolve_batch(mdp=simulation.mdp, raw_sets=list(simulation.sets))


def collected_rewards(mdp, trajectory) -> list[float]:
    s, a, s2 = trajectory.states[:-1], trajectory.actions, trajectory.states[1:]
    slot = np.argmax((mdp.successors[s] == s2[:, None]) & (mdp.probabilities[s, a] > 0), axis=1)
    return [float(r) for r in mdp.rewards[s, a, slot]]


# -- the thesis's intermediate reward R̄ -------------------------------------------------------

def test_intermediate_values_chain_groups():
    assert intermediate_values(values=[25, 10, 5], threshold=15) == pytest.approx([40 / 3] * 3)
    assert intermediate_values(values=[25, 10, 5], threshold=10) == pytest.approx([25, 7.5, 7.5])
    assert intermediate_values(values=[25, 10, 5], threshold=0) == [25, 10, 5]
    # Chained: 0-4 and 4-8 are within 5, 0-8 is not, and all three are one group.
    assert intermediate_values(values=[0, 4, 8, 20], threshold=5) == pytest.approx([4, 4, 4, 20])


def test_preference_weights_are_lexicographic():
    weights = preference_weights(coinworld=CoinWorldSpec.from_dict(THESIS), prefer=["dime", "quarter", "nickel"])
    # Two quarters and a nickel on the map, two coins per episode: one dime beats any of them.
    assert weights == {"dime": 6, "quarter": 2, "nickel": 1}
    assert weights["dime"] > 2 * weights["quarter"] and weights["quarter"] > 1 * weights["nickel"]


def test_thesis_teacher_dime_and_quarter_is_adaptable_at_0_9():
    sim = run(THESIS, teacher("thesis", threshold=15, prefer=["dime", "quarter", "nickel"]))
    [raw] = sim.sets
    assert raw.metadata["teacher"] == "thesis"
    assert raw.metadata["threshold"] == 15 and raw.metadata["prefer"] == ["dime", "quarter", "nickel"]
    assert raw.metadata["intermediate_reward"] == pytest.approx({"quarter": 40 / 3, "dime": 40 / 3, "nickel": 40 / 3})
    assert abs(raw.metadata["expected_alpha"] - 0.9) < 1e-12
    assert raw.metadata["behaviour_alpha"] == raw.metadata["expected_alpha"]  # R̄'s optimum is its policy
    assert raw.metadata["expected_verdict"] == "adaptable"
    [demo] = resolved(sim)
    [trajectory] = demo.trajectories
    rewards = collected_rewards(sim.mdp, trajectory)
    assert sorted(r for r in rewards if 0 < r < 100) == [10.0, 25.0]  # a dime and a quarter
    assert rewards[-1] == 100.0 and sum(rewards) == 135.0

    [evaluation] = evaluate(mdp=sim.mdp, demonstrations=[demo])
    assert evaluation.verdict == "adaptable"
    assert evaluation.alpha == pytest.approx(0.9)
    assert verdict_agreement([evaluation]) == (1, 1)


def test_thesis_teacher_without_new_ties_is_optimal():
    # Threshold 0 leaves R̄ = R; the preference then only breaks R's own tie (case 2a).
    sim = run(THESIS, teacher("thesis", threshold=0, prefer=["nickel"]), teacher("thesis", threshold=4))
    for raw in sim.sets:
        assert raw.metadata["expected_alpha"] == pytest.approx(1.0, abs=1e-12)
        assert raw.trajectories[0]["actions"] in OPTIMAL_SEQUENCES


def test_thesis_preference_only_breaks_ties_of_r_bar():
    # Threshold 10: nickel and dime are one value (7.5), the quarter stays 25. Preferring the
    # nickel cannot buy it over a quarter: two quarters, whatever the preference.
    sim = run(THESIS, teacher("thesis", threshold=10, prefer=["nickel", "dime", "quarter"]))
    [demo] = resolved(sim)
    assert sorted(r for r in collected_rewards(sim.mdp, demo.trajectories[0]) if 0 < r < 100) == [25.0, 25.0]
    assert sim.sets[0].metadata["expected_alpha"] == pytest.approx(1.0, abs=1e-12)


# -- optimal and quits ------------------------------------------------------------------------

def test_optimal_teachers_break_ties_at_random_per_participant():
    sim = run(THESIS, teacher("optimal", participants=20))
    sequences = [raw.trajectories[0]["actions"] for raw in sim.sets]
    assert all(raw.metadata["expected_alpha"] == pytest.approx(1.0, abs=1e-12) for raw in sim.sets)
    assert all(raw.metadata["expected_verdict"] == "adaptable" for raw in sim.sets)
    assert all(s in OPTIMAL_SEQUENCES for s in sequences)
    assert set(map(tuple, sequences)) == set(map(tuple, OPTIMAL_SEQUENCES))  # both ties appear


def test_quits_after_one_coin_is_unadaptable():
    sim = run(THESIS, teacher("quits", participants=4, coins=1), teacher("quits", coins=0), teacher("quits", coins=2))
    *one_coin, none, all_coins = sim.sets
    for raw in one_coin:
        assert raw.metadata["expected_verdict"] == "unadaptable"
        assert raw.metadata["expected_alpha"] == pytest.approx((25 - 2) / 150, abs=1e-12)  # a quarter, back, Stay, Stay
        assert raw.metadata["behaviour_alpha"] == raw.metadata["expected_alpha"]  # its truncated R's optimum
        assert raw.trajectories[0]["actions"][2:] == ["Stay", "Stay"]
    assert none.trajectories[0]["actions"] == ["Stay"] * 4
    assert none.metadata["expected_alpha"] == pytest.approx(-4 / 150, abs=1e-12)
    assert all_coins.metadata["expected_alpha"] == pytest.approx(1.0, abs=1e-12)


def test_coinworld_states_match_the_mdp():
    for spec in (THESIS, SLIPPERY):
        mdp = build_environment(spec)
        table = coinworld_states(CoinWorldSpec.from_dict(spec))
        assert np.array_equal(table.done, mdp.terminal)
        counts = mdp.features[:, [i for i, n in enumerate(mdp.feature_names) if n.startswith("count_")]]
        assert np.array_equal(table.collected, counts.sum(axis=1).astype(np.int64))
        assert not table.in_hand[0] and table.collected[0] == 0


# -- teachers whose reward is R: the truth is π*'s, the behaviour's α kept apart --------------

FORK = {
    # Horizon 3, slip-like outcomes, a trap (3) and a goal (4); no two actions tie anywhere,
    # so the noisy teacher's π* is one policy and the brute force below can follow it.
    "kind": "tabular", "name": "fork", "n_states": 5, "actions": ["go", "safe", "wait"],
    "transitions": [
        [0, "go", 1, 0.7, 0.0], [0, "go", 3, 0.3, -5.0], [0, "safe", 2, 1.0, 1.0], [0, "wait", 0, 1.0, -1.0],
        [1, "go", 4, 0.9, 10.0], [1, "go", 3, 0.1, -5.0], [1, "safe", 4, 1.0, 6.0], [1, "wait", 1, 1.0, -1.0],
        [2, "go", 4, 0.5, 9.0], [2, "go", 2, 0.5, -2.0], [2, "safe", 4, 1.0, 3.0], [2, "wait", 2, 1.0, -1.0],
    ],
    "terminal": [3, 4], "goal": [4], "start": 0, "horizon": 3,
}


def outcomes(mdp, s: int, a: int) -> list[tuple[int, float, float]]:
    """(next state, probability, reward) of (s, a), straight from the MDP's tables."""
    p = mdp.probabilities[s, a]
    return [(int(mdp.successors[s, u]), float(p[u]), float(mdp.rewards[s, a, u])) for u in np.flatnonzero(p > 0)]


def brute_q(mdp, s: int, steps_left: int) -> list[float]:
    """Q*(s, ·) with ``steps_left`` steps to go, by recursion over every future (no DP tables)."""
    return [
        sum(p * (r + (0.0 if mdp.terminal[n] or steps_left == 1 else max(brute_q(mdp, n, steps_left - 1))))
            for n, p, r in outcomes(mdp, s, a))
        for a in range(mdp.n_actions)
    ]


def brute_expected_return(mdp, policy) -> float:
    """E[return] of ``policy(t, s) -> [A] probabilities``: every trajectory enumerated, each
    weighted by the product of its action and outcome probabilities."""
    total = 0.0

    def walk(t: int, s: int, weight: float, collected: float) -> None:
        nonlocal total
        if t == mdp.horizon or mdp.terminal[s]:
            total += weight * collected
            return
        for a, pa in enumerate(policy(t, s)):
            for n, p, r in outcomes(mdp, s, a) if pa > 0 else ():
                walk(t + 1, n, weight * pa * p, collected + r)

    for s0 in np.flatnonzero(mdp.start > 0):
        walk(0, int(s0), float(mdp.start[s0]), 0.0)
    return total


def boltzmann_brute(mdp, rationality: float):
    def policy(t, s):
        q = np.array(brute_q(mdp, s, mdp.horizon - t))
        w = np.exp(rationality * (q - q.max()))
        return w / w.sum()
    return policy


def noisy_brute(mdp, mistake_rate: float):
    def policy(t, s):
        q = np.array(brute_q(mdp, s, mdp.horizon - t))
        assert np.sum(q >= q.max() - 1e-9) == 1  # no tie: π* is one policy here
        return (1 - mistake_rate) * (q == q.max()) + mistake_rate / mdp.n_actions
    return policy


@pytest.mark.parametrize(
    "spec, entry, brute",
    [
        (THESIS, teacher("boltzmann", rationality=0.03), lambda mdp: boltzmann_brute(mdp, 0.03)),
        (FORK, teacher("boltzmann", rationality=0.3), lambda mdp: boltzmann_brute(mdp, 0.3)),
        (FORK, teacher("noisy", mistake_rate=0.3), lambda mdp: noisy_brute(mdp, 0.3)),
    ],
    ids=["thesis-boltzmann", "fork-boltzmann", "fork-noisy"],
)
def test_behaviour_alpha_is_the_exact_alpha_of_the_behaviour(spec, entry, brute):
    sim = run(spec, entry, seed=3)
    mdp = sim.mdp
    optimum = max(brute_q(mdp, int(np.argmax(mdp.start)), mdp.horizon))
    assert sim.solution.optimal_return == pytest.approx(optimum, abs=1e-9)
    behaviour = brute_expected_return(mdp, brute(mdp)) / optimum
    metadata = sim.sets[0].metadata
    assert metadata["behaviour_alpha"] == pytest.approx(behaviour, abs=1e-9)
    assert behaviour < 1 - 1e-3  # the noise costs something, and the truth does not pay it
    assert metadata["expected_alpha"] == 1.0 and metadata["expected_verdict"] == "adaptable"


def test_teachers_with_reward_r_are_expected_adaptable_at_alpha_one_however_noisy():
    # On the thesis sample these behaviours score below β = 0.767 (the old "truth" called
    # them unadaptable), but their reward is R: a correct learner's π̂ is π*.
    sim = run(
        THESIS,
        teacher("boltzmann", participants=3, rationality=0.03),
        teacher("noisy", participants=3, mistake_rate=0.3),
        teacher("optimal", participants=2),
    )
    beta = sim.solution.least_ideal_return / sim.solution.optimal_return
    assert beta == pytest.approx(115 / 150)
    for raw in sim.sets:
        assert raw.metadata["expected_alpha"] == 1.0 and raw.metadata["expected_verdict"] == "adaptable"
    noisy_behaviour = [raw.metadata["behaviour_alpha"] for raw in sim.sets[:6]]
    assert all(a < beta for a in noisy_behaviour), noisy_behaviour
    assert [raw.metadata["behaviour_alpha"] for raw in sim.sets[6:]] == pytest.approx([1.0, 1.0], abs=1e-12)
    # A fixed β above 1 leaves no verdict to expect, α 1 or not.
    fixed = run(THESIS, teacher("noisy", mistake_rate=0.3), options=StudyOptions(beta=1.5))
    assert fixed.sets[0].metadata["expected_verdict"] == "undefined"


# -- stochastic teachers: exact expected α against Monte Carlo --------------------------------

def monte_carlo_alpha(sim, optimal_return: float) -> tuple[float, float]:
    [demo] = resolved(sim)
    returns = demo.true_returns(sim.mdp)
    return returns.mean() / optimal_return, returns.std(ddof=1) / math.sqrt(len(returns)) / optimal_return


@pytest.mark.parametrize(
    "spec, entry",
    [
        (THESIS, teacher("boltzmann", demonstrations=4000, rationality=0.1)),
        (THESIS, teacher("noisy", demonstrations=4000, mistake_rate=0.3)),
        (SLIPPERY, teacher("boltzmann", demonstrations=3000, rationality=0.2)),
        (SLIPPERY, teacher("noisy", demonstrations=3000, mistake_rate=0.2)),
    ],
    ids=["thesis-boltzmann", "thesis-noisy", "slip-boltzmann", "slip-noisy"],
)
def test_stochastic_behaviour_alpha_matches_monte_carlo(spec, entry):
    sim = run(spec, entry, seed=7)
    expected = sim.sets[0].metadata["behaviour_alpha"]
    estimate, standard_error = monte_carlo_alpha(sim, sim.solution.optimal_return)
    assert 0 < expected < 1 - 1e-3  # the noise costs something
    assert abs(estimate - expected) < 4 * standard_error, (estimate, expected, standard_error)


def test_infinite_horizon_behaviour_alpha_matches_monte_carlo():
    # No horizon: trajectories run to max_steps (γ^150 is negligible); normalized scoring.
    options = StudyOptions(score="normalized")
    sim = run(GRID, teacher("boltzmann", demonstrations=3000, rationality=2.0, max_steps=150), seed=2, options=options)
    solution = sim.solution
    [demo] = resolved(sim)
    returns = demo.true_returns(sim.mdp)
    span = solution.optimal_return - solution.worst_return
    estimate = (returns.mean() - solution.worst_return) / span
    standard_error = returns.std(ddof=1) / math.sqrt(len(returns)) / span
    expected = sim.sets[0].metadata["behaviour_alpha"]
    assert abs(estimate - expected) < 4 * standard_error, (estimate, expected, standard_error)
    assert sim.sets[0].metadata["expected_alpha"] == 1.0  # its reward is R
    assert all(len(t["actions"]) == 150 for t in sim.sets[0].trajectories)


def test_noisy_skip_rate_keeps_at_least_one():
    sim = run(THESIS, teacher("noisy", participants=5, demonstrations=6, mistake_rate=0.1, skip_rate=1.0),
              teacher("noisy", participants=5, demonstrations=40, mistake_rate=0.1, skip_rate=0.5))
    assert [len(raw.trajectories) for raw in sim.sets[:5]] == [1] * 5
    kept = [len(raw.trajectories) for raw in sim.sets[5:]]
    assert all(5 < k < 35 for k in kept) and len(set(kept)) > 1


# -- determinism and the file format ---------------------------------------------------------

ALL_KINDS = (
    teacher("optimal", participants=3, demonstrations=2),
    teacher("thesis", participants=2, threshold=15, prefer=["dime", "quarter"]),
    teacher("boltzmann", participants=2, demonstrations=3, rationality=0.5),
    teacher("noisy", participants=2, demonstrations=3, mistake_rate=0.2, skip_rate=0.3),
    teacher("quits", participants=2, coins=1),
)


def text_of(sim) -> str:
    return "".join(json.dumps(raw.to_json()) + "\n" for raw in sim.sets)


def test_same_seed_same_sets_other_seed_other_sets():
    first, again, other = (text_of(run(SLIPPERY, *ALL_KINDS, seed=s)) for s in (5, 5, 6))
    assert first == again
    assert first != other


@pytest.mark.parametrize("spec", [THESIS, SLIPPERY, GRID], ids=["thesis", "slip", "gridworld"])
def test_every_simulated_file_round_trips(tmp_path, spec):
    entries = ALL_KINDS if spec["kind"] == "coinworld" else ALL_KINDS[:1] + ALL_KINDS[2:4]
    options = StudyOptions(score="normalized") if spec["kind"] == "gridworld" else StudyOptions()
    sim = run(spec, *entries, seed=1, options=options)
    path = tmp_path / "simulated.jsonl"
    path.write_text(text_of(sim))
    raw_sets = read_demonstration_file(path)
    sets = resolve_batch(mdp=sim.mdp, raw_sets=raw_sets)
    assert [s.participant for s in sets] == [raw.participant for raw in sim.sets]
    assert len({s.participant for s in sets}) == len(sets)
    for raw in raw_sets:
        assert {"teacher", "expected_alpha", "expected_verdict", "behaviour_alpha"} <= set(raw.metadata)
        key = "actions" if spec is THESIS else "states"  # names alone only in a deterministic world
        assert all(set(t) == ({"actions"} if key == "actions" else {"states", "actions"}) for t in raw.trajectories)


# -- validation ------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "entries, message",
    [
        ({"kind": "optimal"}, "a non-empty list"),
        ([teacher("optimal"), "optimal"], "teachers entry 2: must be a mapping"),
        ([teacher("robot")], "teachers entry 1: 'kind' must be one of"),
        ([teacher("optimal"), teacher("noisy", mistake=0.1)], "teachers entry 2 (noisy): unknown key 'mistake'"),
        ([teacher("optimal", participants=0)], "teachers entry 1 (optimal): 'participants' must be an integer >= 1"),
        ([teacher("optimal", demonstrations="3")], "'demonstrations' must be an integer >= 0, got '3'"),
        ([{"kind": "optimal", "participants": 2}], "teachers entry 1 (optimal): missing 'demonstrations'"),
        ([teacher("boltzmann")], "teachers entry 1 (boltzmann): missing 'rationality'"),
        ([teacher("boltzmann", rationality=True)], "'rationality' must be a number >= 0"),
        ([teacher("noisy", mistake_rate=1.5)], "teachers entry 1 (noisy): 'mistake_rate' must be a number in [0, 1]"),
        ([teacher("noisy", skip_rate=-0.1)], "'skip_rate' must be a number in [0, 1]"),
        ([teacher("quits", coins=1.5)], "teachers entry 1 (quits): 'coins' must be an integer >= 0"),
        ([teacher("thesis", prefer="dime")], "'prefer' must be a non-empty list of distinct coin names"),
        ([teacher("thesis", threshold=-1)], "'threshold' must be a number >= 0"),
        ([teacher("optimal", name="")], "'name' must be a non-empty string"),
        (
            [teacher("optimal", name="p"), teacher("noisy", name="p")],
            "teachers entry 2 (noisy): participant ids 'p-…' are already used by entry 1",
        ),
    ],
)
def test_bad_teachers_say_which_entry_and_key(entries, message):
    with pytest.raises(ConfigError) as exc:
        parse_teachers(data=entries)
    assert message in str(exc.value)


@pytest.mark.parametrize(
    "spec, entry, message",
    [
        (GRID, teacher("thesis", threshold=5), "teachers entry 2 (thesis): this teacher needs a coin world"),
        (GRID, teacher("quits", coins=1), "teachers entry 2 (quits): this teacher needs a coin world"),
        (
            THESIS,
            teacher("optimal", max_steps=10),
            "teachers entry 2 (optimal): 'max_steps' is for worlds without a horizon",
        ),
        (
            THESIS,
            teacher("thesis", prefer=["dime", "penny"]),
            "teachers entry 2 (thesis): 'prefer' names unknown coin(s) 'penny'",
        ),
    ],
)
def test_teachers_that_do_not_fit_the_world(spec, entry, message):
    with pytest.raises(ConfigError) as exc:
        run(spec, teacher("optimal"), entry)
    assert message in str(exc.value)


def test_repeated_kinds_get_numbered_ids():
    sim = run(THESIS, teacher("optimal", participants=2), teacher("optimal"), teacher("quits", coins=1))
    ids = [raw.participant for raw in sim.sets]
    assert ids == ["s0-optimal1-01", "s0-optimal1-02", "s0-optimal2-01", "s0-quits-01"]


def test_ids_carry_the_seed_so_that_two_seeds_never_share_a_participant():
    entries = (teacher("optimal", participants=2), teacher("quits", coins=1))
    one, other = (run(THESIS, *entries, seed=seed) for seed in (7, 70))
    assert [raw.participant for raw in one.sets] == ["s7-optimal-01", "s7-optimal-02", "s7-quits-01"]
    assert not {raw.participant for raw in one.sets} & {raw.participant for raw in other.sets}


def test_verdict_agreement_counts_only_sets_with_an_expected_verdict():
    class Row:
        def __init__(self, verdict, metadata):
            self.verdict, self.metadata = verdict, metadata

    rows = [
        Row("adaptable", {"expected_verdict": "adaptable"}),
        Row("unadaptable", {"expected_verdict": "adaptable"}),
        Row("adaptable", {}),
        {"verdict": "unadaptable", "metadata": {"expected_verdict": "unadaptable"}},
    ]
    assert verdict_agreement(rows) == (2, 3)
    assert verdict_agreement([]) == (0, 0)
