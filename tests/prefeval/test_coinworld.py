"""The coin world against the rules of docs/design.md, and exact planning against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from prefeval.environments import build_environment
from prefeval.environments.coinworld import CoinWorldSpec, build_coinworld
from prefeval.errors import SpecError
from prefeval.planning import action_sequence, evaluate_policy
from prefeval.solution import solve_environment

from .coinworld_reference import ReferenceWorld

THESIS = {
    "kind": "coinworld",
    "name": "thesis-sample",
    "grid": ["#Q#", "NBQ", "#D#"],
    "coins": {
        "Q": {"name": "quarter", "value": 25},
        "D": {"name": "dime", "value": 10},
        "N": {"name": "nickel", "value": 5},
    },
    "n_coins": 2,
    "horizon": 4,
}


def world(**changes):
    spec = {**THESIS, **changes}
    return build_environment(spec)


def reference(spec):
    values = {letter: (c["value"] if isinstance(c, dict) else c) for letter, c in spec["coins"].items()}
    n_on_map = sum(ch in values for row in spec["grid"] for ch in row)
    return ReferenceWorld(
        grid=tuple(spec["grid"]),
        values=values,
        n_coins=spec.get("n_coins", n_on_map),
        horizon=spec["horizon"],
        stay_penalty=spec.get("stay_penalty", -1.0),
        terminal_reward=spec.get("terminal_reward", 100.0),
        slip=spec.get("slip", 0.0),
    )


def follow(mdp, actions):
    """States and rewards of an action sequence from the start (deterministic world)."""
    s, states, rewards = 0, [0], []
    for name in actions:
        a = mdp.action_names.index(name)
        u = int(np.argmax(mdp.probabilities[s, a]))
        rewards.append(float(mdp.rewards[s, a, u]))
        s = int(mdp.successors[s, u])
        states.append(s)
    return states, rewards


def test_thesis_sample_rules_step_by_step():
    mdp = world()
    states, rewards = follow(mdp, ["Down", "Up", "Right", "Left"])
    assert rewards == [10.0, 0.0, 25.0, 100.0]  # dime, back to base, quarter, home with 2 coins
    assert mdp.terminal[states[-1]] and mdp.goal[states[-1]]
    assert not mdp.terminal[states[-2]]
    # Features: (x, y, coin type printed on the cell, count of dime, nickel, quarter, in hand,
    # done): coin types by letter (D, N, Q), whatever order the file gives them in.
    assert mdp.feature_names == (
        "x", "y", "coin_type", "count_dime", "count_nickel", "count_quarter", "in_hand", "done"
    )
    assert mdp.features[states[1]].tolist() == [1, 2, 1, 1, 0, 0, 1, 0]  # on the dime cell, one dime in hand
    assert mdp.features[states[3]].tolist() == [2, 1, 3, 1, 0, 1, 1, 0]  # right quarter, a dime and a quarter
    assert mdp.features[states[4]].tolist() == [1, 1, 0, 1, 0, 1, 0, 1]  # home, done

    _, rewards = follow(mdp, ["Down", "Up", "Stay", "Stay"])
    assert rewards == [10.0, 0.0, -1.0, -1.0]
    _, rewards = follow(mdp, ["Down", "Down", "Left", "Stay"])
    assert rewards == [10.0, -1.0, -1.0, -1.0]  # walls cost the stay penalty


def test_coin_in_hand_blocks_the_next_coin_and_collected_coins_pay_nothing():
    # Two adjacent coins: with a coin in hand the second is not collected.
    mdp = build_environment({"kind": "coinworld", "grid": ["BQD"], "coins": {"Q": 25, "D": 10}, "horizon": 6})
    _, rewards = follow(mdp, ["Right", "Right", "Left", "Left", "Right", "Right"])
    assert rewards == [25.0, 0.0, 0.0, 0.0, 0.0, 10.0]
    _, rewards = follow(mdp, ["Right", "Left", "Right", "Right", "Left", "Left"])
    assert rewards == [25.0, 0.0, 0.0, 10.0, 0.0, 100.0]


def test_done_is_absorbing_and_default_horizon_is_the_fewest_steps():
    mdp = world(horizon=None)
    assert mdp.horizon == 4
    mdp = world(n_coins=1, horizon=None)
    assert mdp.horizon == 2
    mdp = world(horizon=6)
    states, _ = follow(mdp, ["Up", "Down", "Right", "Left"])
    done = states[-1]
    assert mdp.terminal[done] and mdp.probabilities[done].sum() == 0  # no way out, no reward


def test_states_are_only_those_reachable_within_the_horizon():
    small, large = world(horizon=2), world(horizon=6)
    assert small.n_states < large.n_states
    ref = reference({**THESIS, "horizon": 2})
    reachable = {s for _, _, _, path in ref.sequences() for s in path}
    assert small.n_states == len(reachable)


@pytest.mark.parametrize(
    "spec",
    [
        THESIS,
        {**THESIS, "horizon": 5},
        {**THESIS, "horizon": 6, "n_coins": 3},
        {**THESIS, "n_coins": 1, "horizon": 3, "stay_penalty": -4, "terminal_reward": 7},
        {**THESIS, "horizon": 5, "coins": {"Q": 25, "D": 30, "N": 5}},
        {"kind": "coinworld", "grid": ["B.Q", "D.#"], "coins": {"Q": 40, "D": 15}, "horizon": 6, "terminal_reward": 20},
        {"kind": "coinworld", "grid": ["QBD", ".N."], "coins": {"Q": 3, "D": 2, "N": 1}, "n_coins": 2, "horizon": 6,
         "stay_penalty": 0, "terminal_reward": 1},
        {"kind": "coinworld", "grid": ["BQD"], "coins": {"Q": 25, "D": 10}, "horizon": 6, "stay_penalty": -2},
    ],
    ids=["thesis", "h5", "three-coins", "penalty", "dime-rich", "floor", "no-penalty", "adjacent-coins"],
)
def test_returns_match_brute_force_over_every_action_sequence(spec):
    mdp = build_environment(spec)
    solution = solve_environment(mdp=mdp)
    runs = list(reference(spec).sequences())
    best = max(total for _, total, _, _ in runs)
    completing = [total for _, total, done, _ in runs if done]
    assert solution.optimal_return == pytest.approx(best)
    assert solution.least_ideal_return == pytest.approx(min(completing))
    assert solution.worst_return == pytest.approx(min(total for _, total, _, _ in runs))
    assert solution.completion_probability == 1.0

    # A tie is two optimal continuations that differ: more than one distinct optimal path.
    optimal_paths = {path for _, total, _, path in runs if abs(total - best) < 1e-9}
    assert solution.has_ties == (len(optimal_paths) > 1)

    # The greedy π* and π̃ replay to their returns along the brute-force rules.
    for policy, target in ((solution.optimal, best), (solution.least_ideal, min(completing))):
        actions = action_sequence(mdp=mdp, actions=policy.actions)
        returns = {tuple(a[: len(actions)]): total for a, total, _, _ in runs}
        assert returns[tuple(actions)] == pytest.approx(target)


@pytest.mark.parametrize("slip", [0.1, 0.4])
def test_stochastic_returns_match_exact_expectimax(slip):
    spec = {**THESIS, "horizon": 5, "slip": slip}
    mdp = build_environment(spec)
    solution = solve_environment(mdp=mdp)
    ref = reference(spec)
    least, success = ref.least_ideal_value()
    assert solution.optimal_return == pytest.approx(ref.optimal_value())
    assert solution.least_ideal_return == pytest.approx(least)
    assert solution.completion_probability == pytest.approx(success)
    assert not mdp.deterministic
    assert np.allclose(mdp.probabilities[~mdp.terminal].sum(-1), 1.0)


def test_policy_evaluation_is_exact_against_sampling():
    mdp = build_environment({**THESIS, "horizon": 5, "slip": 0.3})
    solution = solve_environment(mdp=mdp)
    exact = float(evaluate_policy(mdp=mdp, actions=solution.optimal.actions)[0])
    rng = np.random.default_rng(0)
    returns = []
    for _ in range(4000):
        s, total = 0, 0.0
        for t in range(mdp.horizon):
            if mdp.terminal[s]:
                break
            a = int(solution.optimal.actions[t, s, 0])
            u = rng.choice(mdp.successors.shape[1], p=mdp.probabilities[s, a])
            total += mdp.rewards[s, a, u]
            s = int(mdp.successors[s, u])
        returns.append(total)
    assert exact == pytest.approx(np.mean(returns), abs=4 * np.std(returns) / np.sqrt(len(returns)))


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"grid": ["#Q#", "NXQ"]}, "row 1, column 1"),
        ({"grid": ["#Q#", "NQQ"]}, "exactly one base"),
        ({"n_coins": 9}, "n_coins is 9"),
        ({"slip": 2}, "'slip'"),
        ({"colour": "red"}, "unknown key"),
        ({"coins": {"Q": {"name": "quarter"}}}, "needs a 'value'"),
    ],
)
def test_bad_maps_are_refused_with_where(spec, message):
    with pytest.raises(SpecError, match=message):
        build_environment({**THESIS, **spec})


def test_a_task_that_cannot_be_done_is_refused():
    with pytest.raises(SpecError, match="cannot be completed"):
        build_environment({"kind": "coinworld", "grid": ["B#Q"], "coins": {"Q": 1}})


@pytest.mark.slow
def test_a_million_state_coin_world_fits():
    spec = CoinWorldSpec.from_dict({
        "kind": "coinworld", "name": "large",
        "grid": ["QDNQD", "NQ.DN", "DQBNQ", "NQ.DQ", "QDNQD"],
        "coins": {"Q": 25, "D": 10, "N": 5},
        "n_coins": 10, "horizon": 40,
    })
    mdp = build_coinworld(spec)
    assert mdp.n_states >= 1_000_000
    assert mdp.successors.shape[1] <= 5  # five actions reach at most five states
    # Every successor is a real state, and the start is index 0.
    assert mdp.successors.max() < mdp.n_states and mdp.start[0] == 1.0
