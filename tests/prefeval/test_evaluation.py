"""The whole pipeline on the thesis sample (thesis 3.3), run, not quoted; and the study options."""

from __future__ import annotations

import numpy as np
import pytest

from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.environments import build_environment, load_environment
from prefeval.errors import ConfigError, EvaluationError
from prefeval.evaluation import EvaluationConfig, evaluate, solve
from prefeval.planning import evaluate_policy

from .test_coinworld import THESIS

ADAPTABLE = ["Down", "Up", "Right", "Left"]
UNADAPTABLE = ["Down", "Up", "Stay", "Stay"]
OPTIMAL = ["Up", "Down", "Right", "Left"]


def sets_for(mdp, *action_lists, pad=False):
    raw = parse_demonstration_sets(
        [{"participant": f"P{i}", "trajectories": [{"actions": a}]} for i, a in enumerate(action_lists)]
    )
    return resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=pad)


@pytest.fixture(scope="module")
def thesis_run():
    """The README's default: no configuration file at all."""
    mdp = load_environment("examples/thesis/environment.yaml")
    return mdp, evaluate(mdp=mdp, demonstrations=sets_for(mdp, ADAPTABLE, UNADAPTABLE, OPTIMAL))


def test_environment_side_of_the_thesis_sample(thesis_run):
    _, (adaptable, _, _) = thesis_run
    assert adaptable.optimal_return == pytest.approx(150.0)
    assert adaptable.has_ties and adaptable.ties[0]["actions"] == ["Up", "Right"]  # thesis 3.3.1
    assert adaptable.least_ideal_return == pytest.approx(115.0)
    assert adaptable.beta == pytest.approx(115 / 150)


def test_adaptable_participant_thesis_3_3_1(thesis_run):
    _, (adaptable, _, _) = thesis_run
    assert adaptable.learned_actions == ADAPTABLE
    assert adaptable.learned_return == pytest.approx(135.0)
    assert adaptable.alpha == pytest.approx(0.9)
    assert adaptable.verdict == "adaptable"
    assert adaptable.preference_case == "new_ties"  # below optimal: R̄ made a tie R lacks
    assert adaptable.demonstration_returns == [pytest.approx(135.0)]
    assert adaptable.evd == pytest.approx(15.0)


def test_unadaptable_participant_thesis_3_3_2(thesis_run):
    _, (_, unadaptable, _) = thesis_run
    assert unadaptable.learned_actions == UNADAPTABLE
    assert unadaptable.alpha == pytest.approx(8 / 150)
    assert unadaptable.verdict == "unadaptable"


def test_optimal_participant_breaks_the_tie(thesis_run):
    _, (_, _, optimal) = thesis_run
    assert optimal.alpha == pytest.approx(1.0)
    assert optimal.demonstrations_optimal
    assert optimal.preference_case == "tie_breaking"  # case 2a: R's own tie, broken
    assert optimal.verdict == "adaptable"


def test_learned_policy_is_scored_exactly_under_the_true_reward(thesis_run):
    mdp, evaluations = thesis_run
    for e in evaluations:
        assert e.learned_policy.shape == (mdp.horizon, mdp.n_states)
        assert e.learned_reward.shape == (mdp.n_states,)
        import torch

        replay = float(evaluate_policy(mdp=mdp, actions=torch.as_tensor(e.learned_policy)))
        assert replay == pytest.approx(e.learned_return)
        assert len(e.training_curve.loss) == e.iterations


def test_no_ties_means_no_preference():
    # One quarter, one coin to fetch: a single optimal path, no tie.
    mdp = build_environment({**THESIS, "grid": ["#Q#", "NBD", "#.#"], "n_coins": 1, "horizon": 2})
    solution = solve(mdp=mdp)
    assert not solution.has_ties
    best = ["Up", "Down"]
    (e,) = evaluate(mdp=mdp, demonstrations=sets_for(mdp, best), solution=solution)
    assert e.preference_case == "no_preference" and e.alpha == pytest.approx(1.0)


def test_alpha_equal_to_beta_is_adaptable():
    mdp = build_environment(THESIS)
    (e,) = evaluate(mdp=mdp, demonstrations=sets_for(mdp, ["Down", "Up", "Left", "Right"]))  # π̃ itself
    assert e.alpha == pytest.approx(e.beta)
    assert e.verdict == "adaptable"


def test_study_options_unknown_fixed_beta_and_normalized_score():
    mdp = build_environment(THESIS)
    demos = sets_for(mdp, ADAPTABLE)
    (unknown,) = evaluate(
        mdp=mdp, demonstrations=demos, config=EvaluationConfig.from_dict({"reward_observability": "unknown"})
    )
    assert unknown.verdict == "undefined" and unknown.preference_case == "undefined"
    (fixed,) = evaluate(mdp=mdp, demonstrations=demos, config=EvaluationConfig.from_dict({"beta": 0.95}))
    assert fixed.beta == 0.95 and fixed.verdict == "unadaptable"
    (normalized,) = evaluate(mdp=mdp, demonstrations=demos, config=EvaluationConfig.from_dict({"score": "normalized"}))
    worst = -4.0  # Stay four times
    assert normalized.alpha == pytest.approx((135 - worst) / (150 - worst))
    assert normalized.beta == pytest.approx((115 - worst) / (150 - worst))


def test_ratio_with_a_non_positive_optimal_return_is_refused():
    mdp = build_environment({**THESIS, "coins": {"Q": -25, "D": -10, "N": -5}, "terminal_reward": 0})
    with pytest.raises(EvaluationError, match="score: normalized"):
        evaluate(mdp=mdp, demonstrations=sets_for(mdp, ADAPTABLE))
    (e,) = evaluate(mdp=mdp, demonstrations=sets_for(mdp, ADAPTABLE),
                    config=EvaluationConfig.from_dict({"score": "normalized"}))
    assert 0.0 <= e.alpha <= 1.0


def test_q_learning_solver_reaches_the_value_iteration_return():
    mdp = build_environment(THESIS)
    config = EvaluationConfig.from_dict({"solver": "q_learning", "q_learning": {"episodes": 3000, "seed": 1}})
    solution = solve(mdp=mdp, config=config)
    assert solution.optimal_return == pytest.approx(150.0)
    (e,) = evaluate(mdp=mdp, demonstrations=sets_for(mdp, ADAPTABLE), config=config, solution=solution)
    assert e.learned_return == pytest.approx(135.0) and e.verdict == "adaptable"


def test_q_learning_keeps_only_visited_states():
    from prefeval.qlearning import QLearningConfig, q_learning

    mdp = build_environment({**THESIS, "horizon": 6})
    result = q_learning(mdp=mdp, config=QLearningConfig(episodes=50, seed=0))
    assert 0 < len(result.q_table) < mdp.n_states
    assert all(not mdp.terminal[s] for s in result.q_table)


def test_padding_with_stay_is_a_study_option():
    mdp = build_environment(THESIS)
    with pytest.raises(Exception, match=r"set 'pad_with_stay: true' in the study file"):
        sets_for(mdp, ["Down", "Up"])
    (e,) = evaluate(mdp=mdp, demonstrations=sets_for(mdp, ["Down", "Up"], pad=True))
    assert e.learned_actions == UNADAPTABLE


def test_stochastic_coin_world_evaluates_with_cells():
    mdp = build_environment({**THESIS, "slip": 0.1, "horizon": 5})
    raw = parse_demonstration_sets(
        [{"participant": "P", "trajectories": [{"cells": [[2, 1], [1, 1], [1, 2], [1, 1]]}]}]
    )
    (e,) = evaluate(mdp=mdp, demonstrations=resolve_batch(mdp=mdp, raw_sets=raw))
    assert e.learned_actions is None  # no single action sequence in a stochastic world
    assert 0 < e.alpha <= 1 and np.isfinite(e.evd)


@pytest.mark.parametrize(
    "data, message",
    [({"solver": "policy_iteration"}, "'solver'"), ({"score": "z"}, "'score'"),
     ({"reward_observability": "some"}, "reward_observability"), ({"irl": {"lr": 1}}, "unknown key"),
     ({"beta": "high"}, "'beta'"), ({"q_learning": {"epsilon": 2.0}}, "epsilon")],
)
def test_bad_configuration_names_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        EvaluationConfig.from_dict(data)


def test_configuration_round_trips():
    config = EvaluationConfig.from_dict(
        {"irl": {"hidden_sizes": [8], "iterations": 7}, "beta": 0.5, "score": "normalized"}
    )
    assert EvaluationConfig.from_dict(config.to_dict()) == config
