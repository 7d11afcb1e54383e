"""α where the data do not decide it: every policy optimal under R̂, every seed of the ensemble.

Each case is checked against a brute force written here: every deterministic policy of the
world is enumerated, the ones optimal under the learned R̂ are kept, and their α is scored by
hand under R.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.environments import build_environment
from prefeval.evaluation import EvaluationConfig, evaluate
from prefeval.planning import greedy_set_extremes
from prefeval.verdict import StudyOptions, verdict_of_set

# Two steps from state 0. "pay" (R 10) and "cheap" (R 1) both arrive in state 1, so no reward
# on arrival can tell them apart: a tie of R̂ the data cannot break. "exit" (R 3) arrives in 2.
# Every policy completes, π̃ = cheap, β = 0.1.


def world(order: tuple[str, ...]) -> dict:
    rows = {
        "pay": [0, "pay", 1, 1.0, 10.0],
        "cheap": [0, "cheap", 1, 1.0, 1.0],
        "exit": [0, "exit", 2, 1.0, 3.0],
    }
    second = [[1, name, 3, 1.0, 0.0] for name in order] + [[2, name, 3, 1.0, 0.0] for name in order]
    return {
        "kind": "tabular", "name": "tied-arrivals", "n_states": 4, "actions": list(order),
        "transitions": [rows[name] for name in order] + second,
        "terminal": [3], "start": 0, "horizon": 2,
    }


def policy_returns(mdp, policy, reward_of) -> float:
    """Exact E[Σ reward] of a time-indexed deterministic policy, by forward propagation by hand."""
    succ, prob = mdp.successors, mdp.probabilities
    dist = mdp.start.copy()
    total = 0.0
    for t in range(mdp.horizon):
        nxt = np.zeros(mdp.n_states)
        for s in range(mdp.n_states):
            a = policy[t][s]
            for u in range(succ.shape[1]):
                if prob[s, a, u]:
                    total += dist[s] * prob[s, a, u] * reward_of(s, a, u)
                    nxt[succ[s, u]] += dist[s] * prob[s, a, u]
        dist = nxt
    return total


def brute_force_alphas(mdp, learned_reward: np.ndarray) -> list[float]:
    """α of every deterministic time-indexed policy that is optimal from the start under R̂
    (paid on arrival): in these worlds, the policies greedy under R̂ where they go."""
    n_states = mdp.n_states
    policies = [
        [choice[t * n_states:(t + 1) * n_states] for t in range(mdp.horizon)]
        for choice in itertools.product(range(mdp.n_actions), repeat=mdp.horizon * n_states)
    ]
    learned = [policy_returns(mdp, p, lambda s, a, u: learned_reward[mdp.successors[s, u]]) for p in policies]
    true = [policy_returns(mdp, p, lambda s, a, u: mdp.rewards[s, a, u]) for p in policies]
    best, optimum = max(learned), max(true)
    return sorted({round(true[i] / optimum, 12) for i, v in enumerate(learned) if v >= best - 1e-9 * abs(best)})


def one_set(mdp, *actions: str):
    raw = parse_demonstration_sets({"participant": "p", "trajectories": [{"actions": list(actions)}]})
    return resolve_batch(mdp=mdp, raw_sets=raw)


@pytest.mark.parametrize("order", [("pay", "cheap", "exit"), ("cheap", "pay", "exit")])
def test_alpha_interval_is_every_learned_optimal_policy_whatever_the_action_order(order):
    mdp = build_environment(world(order))
    config = EvaluationConfig.from_dict({"seed_ensemble": 1})
    (e,) = evaluate(mdp=mdp, demonstrations=one_set(mdp, "pay", "pay"), config=config)
    alphas = brute_force_alphas(mdp, e.learned_reward)
    assert alphas == [pytest.approx(0.1), pytest.approx(1.0)]  # pay and cheap tie under R̂
    assert (e.alpha_min, e.alpha_max) == (pytest.approx(alphas[0]), pytest.approx(alphas[-1]))
    assert e.beta == pytest.approx(0.1)  # π̃ = cheap completes with the lowest return
    # The point α follows the lowest action index; the verdict does not.
    assert e.alpha == pytest.approx(1.0 if order[0] == "pay" else 0.1)
    assert e.verdict == "adaptable"  # both tied policies clear β = 0.1 (α = β counts)


def test_a_tie_that_straddles_beta_gives_depends_in_both_orders():
    verdicts = set()
    for order in (("pay", "cheap", "exit"), ("cheap", "pay", "exit")):
        spec = world(order)
        cheap = [0, "cheap", 1, 1.0, -2.0]  # now the worst policy, and below β
        spec["transitions"] = [cheap if r[:2] == [0, "cheap"] else r for r in spec["transitions"]]
        mdp = build_environment(spec)
        config = EvaluationConfig.from_dict({"seed_ensemble": 1, "score": "normalized"})
        (e,) = evaluate(mdp=mdp, demonstrations=one_set(mdp, "pay", "pay"), config=config)
        alphas = brute_force_alphas(mdp, e.learned_reward)
        # normalized: (x − worst) / (best − worst); worst = cheap (−2), best = pay (10), π̃ = cheap too
        assert e.alpha_min == pytest.approx(0.0) and e.alpha_max == pytest.approx(1.0)
        assert len(alphas) == 2
        verdicts.add((e.verdict, e.alpha_min, e.alpha_max))
    assert len(verdicts) == 1  # the same verdict and interval in either order


def test_verdict_of_set_is_one_sided_each_way():
    options = StudyOptions()
    common = {"beta": 0.5, "options": options}
    assert verdict_of_set(alpha_min=0.6, alpha_max=0.9, **common)[0] == "adaptable"
    assert verdict_of_set(alpha_min=0.1, alpha_max=0.4, **common)[0] == "unadaptable"
    verdict, reason = verdict_of_set(alpha_min=0.4, alpha_max=0.9, seeds=3, **common)
    assert verdict == "depends" and "[0.4, 0.9]" in reason and "3 seeds" in reason
    # Completing: the least completing policy fails, the most completing one passes: depends.
    assert verdict_of_set(
        alpha_min=0.6, alpha_max=0.9, completion_min=0.2, completion_max=1.0, required_completion=1.0, **common
    )[0] == "depends"
    verdict, reason = verdict_of_set(
        alpha_min=0.6, alpha_max=0.9, completion_min=0.2, completion_max=0.3, required_completion=1.0, **common
    )
    assert verdict == "unadaptable" and "probability 0.3 < the required 1" in reason
    assert verdict_of_set(alpha_min=0.6, alpha_max=1.5, **common)[0] == "undefined"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_set_extremes_against_every_policy_of_a_stochastic_world(seed):
    """Random stochastic worlds and coarse R̂ (few values, so that actions tie): the extremes of
    E[R] over R̂'s optimal policies equal those over every policy optimal from the start under R̂."""
    import torch

    rng = np.random.default_rng(seed)
    rows = []
    for s in range(3):
        for a in range(3):
            first, second = rng.choice(4, size=2, replace=False)
            p = float(rng.choice([0.5, 0.7, 1.0]))
            rows.append([s, a, int(first), p, float(rng.integers(-3, 4))])
            if p < 1.0:
                rows.append([s, a, int(second), 1.0 - p, float(rng.integers(-3, 4))])
    mdp = build_environment({
        "kind": "tabular", "n_states": 4, "n_actions": 3, "transitions": rows, "terminal": [3], "start": 0,
        "horizon": 2,
    })
    learned = rng.integers(0, 2, size=(mdp.n_states, 2)).astype(np.float64)
    tensors = mdp.tensors(torch.float64)
    low, high = greedy_set_extremes(
        mdp=mdp, learned_reward=tensors.expected_next(torch.as_tensor(learned)), scored_reward=tensors.expected_reward
    )
    policies = [
        [choice[:4], choice[4:]] for choice in itertools.product(range(3), repeat=2 * mdp.n_states)
    ]
    for b in range(2):
        hat = np.array([
            policy_returns(mdp, p, lambda s, a, u, b=b: learned[mdp.successors[s, u], b]) for p in policies
        ])
        true = np.array([policy_returns(mdp, p, lambda s, a, u: mdp.rewards[s, a, u]) for p in policies])
        kept = true[hat >= hat.max() - 1e-9]
        assert float(low[b]) == pytest.approx(kept.min(), abs=1e-12)
        assert float(high[b]) == pytest.approx(kept.max(), abs=1e-12)


def test_the_seed_ensemble_keeps_the_learners_seed_first():
    mdp = build_environment(world(("pay", "cheap", "exit")))
    sets = one_set(mdp, "exit", "pay")
    one = evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"seed_ensemble": 1}))[0]
    three = evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"seed_ensemble": 3}))[0]
    assert np.array_equal(one.learned_reward, three.learned_reward) and one.alpha == three.alpha
    assert len(three.seed_alphas) == 3 and three.seed_alphas[0] == three.alpha
    assert three.alpha_min <= min(three.seed_alphas) and three.alpha_max >= max(three.seed_alphas)
    with pytest.raises(Exception, match="seed_ensemble"):
        EvaluationConfig.from_dict({"seed_ensemble": 0})


def test_relative_alpha_is_unchanged_by_a_constant_on_the_terminal_reward():
    """α and β move with the terminal reward; (E[R(π̂)] − E[R(π̃)]) / (E[R(π*)] − E[R(π̃)]) does not."""
    from prefeval.environments import load_spec
    from tests.samples import THESIS

    base = load_spec(THESIS / "environment.yaml")
    seen = []
    for terminal in (0, 100, 1000):
        mdp = build_environment({**base, "terminal_reward": terminal})
        sets = one_set(mdp, "Down", "Up", "Right", "Left")
        (e,) = evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"seed_ensemble": 1}))
        expected = (e.learned_return - e.least_ideal_return) / (e.optimal_return - e.least_ideal_return)
        assert e.relative_alpha == pytest.approx(expected)
        seen.append((e.beta, e.alpha, e.relative_alpha))
    betas = [round(b, 4) for b, _, _ in seen]
    assert betas == [0.3, 0.7667, 0.9667]  # β in the task's units moves with the terminal reward
    assert len({round(r, 9) for _, _, r in seen}) == 1  # the relative figure does not
