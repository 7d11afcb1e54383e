"""Comparisons through the evaluation: the learner setting, both losses together, simulated
comparers and the suggestions' ranking."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from prefeval.active_queries import suggest_pairs
from prefeval.comparisons import (
    ComparisonConfig,
    bradley_terry_loss,
    cross_entropy,
    learn_from_comparisons,
    preference_probability,
    state_inputs,
)
from prefeval.demonstrations import (
    Comparison,
    DemonstrationError,
    DemonstrationSet,
    parse_demonstration_sets,
    resolve_batch,
)
from prefeval.environments import build_environment, load_environment, load_spec
from prefeval.environments.coinworld import CoinWorldSpec
from prefeval.errors import ConfigError
from prefeval.evaluation import Evaluation, EvaluationConfig, evaluate
from prefeval.irl import BatchedRewardNetwork, IRLConfig, demonstration_gradient
from prefeval.simulation import answer_pairs, answer_worlds, candidate_pool, parse_teachers, simulate
from prefeval.solution import solve_environment

ROOT = Path(__file__).resolve().parents[2]
THESIS_ENV = ROOT / "examples" / "thesis" / "environment.yaml"
ADAPTABLE = ["Down", "Up", "Right", "Left"]  # 135
OPTIMAL = ["Up", "Down", "Right", "Left"]  # 150
QUITS = ["Down", "Up", "Stay", "Stay"]  # 8


@pytest.fixture(scope="module")
def thesis():
    mdp = load_environment(THESIS_ENV)
    return mdp, solve_environment(mdp=mdp)


def answer(a, b, preferred):
    return {"a": {"actions": a}, "b": {"actions": b}, "preferred": preferred}


def resolved(mdp, *sets):
    return resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(list(sets)))


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"learner": "votes"}, "'learner' must be one of demonstrations, comparisons, both, got 'votes'"),
        ({"comparisons": {"ensemble": 3}}, "'comparisons' settings are read only by learner comparisons or both"),
        ({"learner": "comparisons", "comparisons": {"ensemble": 0}}, "comparisons: 'ensemble' must be at least 1"),
        ({"learner": "both", "comparisons": {"comparison_weight": -1}}, "'comparison_weight' must be a finite number"),
        ({"learner": "both", "comparisons": {"query_ties_first": "yes"}}, "'query_ties_first' must be true or false"),
        ({"learner": "comparisons", "comparisons": {"members": 3}}, "comparisons: unknown key 'members'"),
    ],
)
def test_learner_settings_are_checked(data, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        EvaluationConfig.from_dict(data)


def test_a_demonstrations_study_keeps_its_configuration_and_a_comparisons_one_round_trips():
    assert "learner" not in EvaluationConfig().to_dict() and "comparisons" not in EvaluationConfig().to_dict()
    config = EvaluationConfig.from_dict({"learner": "both", "comparisons": {"ensemble": 3, "query_ties_first": True}})
    again = EvaluationConfig.from_dict(config.to_dict())
    assert again == config and again.comparisons.ensemble == 3 and again.learner == "both"


def test_a_set_without_what_the_learner_needs_is_refused_naming_every_participant(thesis):
    mdp, _ = thesis
    sets = resolved(
        mdp,
        {"participant": "P1", "comparisons": [answer(OPTIMAL, QUITS, "a")]},
        {"participant": "P2", "trajectories": [{"actions": OPTIMAL}]},
    )
    with pytest.raises(DemonstrationError) as info:
        evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"learner": "comparisons"}))
    assert [str(p) for p in info.value.problems] == [
        "participant P2: learner comparisons needs comparisons; this set has none (give it 'comparisons', "
        "or set 'learner: demonstrations' in the study file)"
    ]
    with pytest.raises(DemonstrationError, match="participant P1: learner both needs demonstrations"):
        evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"learner": "both"}))


def test_a_comparisons_evaluation_says_what_it_learned_from(thesis):
    mdp, solution = thesis
    answers = [answer(OPTIMAL, ADAPTABLE, "a"), answer(ADAPTABLE, QUITS, "a"), answer(QUITS, ["Stay"] * 4, "a"),
               answer(OPTIMAL, ["Right", "Left", "Up", "Down"], "equal")]
    sets = resolved(mdp, {"participant": "P1", "comparisons": answers})
    config = EvaluationConfig.from_dict({"learner": "comparisons", "comparisons": {"iterations": 120, "ensemble": 3}})
    (e,) = evaluate(mdp=mdp, demonstrations=sets, config=config, solution=solution)
    assert e.learner == "comparisons" and e.demonstration_returns == []
    assert e.comparison_accuracy == 1.0 and e.ensemble_disagreement is not None and e.ensemble_disagreement >= 0
    assert e.member_rewards is not None and e.member_rewards.shape == (3, mdp.n_states)
    assert np.allclose(e.member_rewards.mean(axis=0), e.learned_reward)
    assert len(e.training_curve.comparison_loss) == 120 and e.training_curve.loss == e.training_curve.comparison_loss
    assert e.training_curve.comparison_loss[-1] < e.training_curve.comparison_loss[0]
    # The two ways through the tie of R were answered equal, as R says: no preference shown.
    assert e.preference_case == "no_preference"
    summary = e.summary()
    assert summary["learner"] == "comparisons" and summary["final_comparison_loss"] == e.training_curve.loss[-1]


def test_a_strict_answer_at_a_tie_of_r_is_a_tie_breaking_preference_and_one_against_r_a_new_tie(thesis):
    mdp, solution = thesis
    config = EvaluationConfig.from_dict(
        {"learner": "comparisons", "comparisons": {"iterations": 50, "ensemble": 1, "bootstrap": False}}
    )
    tie_break = {"participant": "T", "comparisons": [answer(OPTIMAL, ["Right", "Left", "Up", "Down"], "a")]}
    against = {"participant": "N", "comparisons": [answer(QUITS, OPTIMAL, "a")]}
    levelled = {"participant": "E", "comparisons": [answer(QUITS, OPTIMAL, "equal")]}
    # By R three times, then once against it on the same pair: the other answers outvote it.
    outvoted = {"participant": "M", "comparisons": [answer(OPTIMAL, QUITS, "a")] * 3 + [answer(QUITS, OPTIMAL, "a")]}
    sets = resolved(mdp, tie_break, against, levelled, outvoted)
    t, n, e, m = evaluate(mdp=mdp, demonstrations=sets, config=config, solution=solution)

    def learned_return(evaluation, trajectory):  # R̂ paid on arrival, summed by hand (no discount here)
        return sum(evaluation.learned_reward[s] for s in trajectory.states[1:])

    assert t.preference_case == "tie_breaking"
    quits, optimal = sets[1].comparisons[0].a, sets[1].comparisons[0].b
    assert learned_return(n, quits) > learned_return(n, optimal)  # R̂ kept the answer against R
    assert n.preference_case == "new_ties"
    # An equal answer has no direction for R̂: it counts where π̂ departs from R.
    assert e.preference_case == ("new_ties" if e.alpha < 1 - 1e-9 else "no_preference")
    last = sets[3].comparisons[-1]
    assert learned_return(m, last.b) > learned_return(m, last.a)  # R̂ orders the mistaken pair R's way
    assert m.preference_case == "no_preference" and not m.demonstrations_optimal


def test_without_random_answers_the_loss_stays_finite():
    difference = torch.tensor([[-200.0], [0.0], [200.0]], dtype=torch.float32)
    label = torch.tensor([1.0, 0.5, 1.0])
    loss = bradley_terry_loss(difference, label, 0.0)
    assert torch.isfinite(loss).all() and float(loss[0]) == pytest.approx(200.0) and float(loss[2]) == 0.0
    # With random answers it is the same cross-entropy as before.
    assert torch.allclose(
        bradley_terry_loss(difference, label, 0.1),
        cross_entropy(preference_probability(difference, random_answer_rate=0.1), label),
    )


def test_both_descends_on_the_demonstration_likelihood_plus_weighted_comparisons(thesis):
    mdp, _ = thesis
    (demo,) = resolved(mdp, {
        "participant": "P1", "trajectories": [{"actions": ADAPTABLE}],
        "comparisons": [answer(OPTIMAL, ADAPTABLE, "a"), answer(QUITS, ADAPTABLE, "b")],
    })
    irl = IRLConfig(dtype="float64")
    settings = ComparisonConfig(ensemble=2, iterations=1, comparison_weight=2.5)
    (alone,) = learn_from_comparisons(mdp=mdp, comparison_sets=[demo], config=settings, dtype=torch.float64)
    (both,) = learn_from_comparisons(
        mdp=mdp, comparison_sets=[demo], config=settings, dtype=torch.float64, demonstrations=[demo], irl=irl
    )
    # Same initial networks: the comparison part of the first iteration is the comparison learner's.
    assert both.loss == pytest.approx(alone.loss)
    inputs = state_inputs(mdp, torch.float64, standardize_features=True)
    network = BatchedRewardNetwork(n_participants=1, n_features=inputs.shape[1], hidden_sizes=(32, 32), seed=0,
                                   dtype=torch.float64, members=2)
    _, nll = demonstration_gradient(mdp=mdp, demonstrations=[demo, demo], config=irl)(network(inputs))
    assert both.demonstration_loss == pytest.approx([float(nll.mean())])
    config = EvaluationConfig.from_dict({"learner": "both", "irl": {"dtype": "float64"},
                                         "comparisons": {"ensemble": 2, "iterations": 1, "comparison_weight": 2.5}})
    (e,) = evaluate(mdp=mdp, demonstrations=[demo], config=config)
    assert e.training_curve.loss == pytest.approx([both.demonstration_loss[0] + 2.5 * both.loss[0]])
    # Weight 0: the answers no longer matter; weight 2.5: they do.
    flipped = resolved(mdp, {
        "participant": "P1", "trajectories": [{"actions": ADAPTABLE}],
        "comparisons": [answer(OPTIMAL, ADAPTABLE, "b"), answer(QUITS, ADAPTABLE, "a")],
    })
    for weight, same in ((0.0, True), (2.5, False)):
        rewards = [
            learn_from_comparisons(
                mdp=mdp, comparison_sets=s, demonstrations=s, irl=irl, dtype=torch.float64,
                config=ComparisonConfig(ensemble=2, iterations=20, comparison_weight=weight, bootstrap=False),
            )[0].learned_reward
            for s in ([demo], flipped)
        ]
        assert np.allclose(rewards[0], rewards[1]) == same


def simulated(mdp, spec, teachers, seed=0):
    return simulate(spec=spec, mdp=mdp, teachers=parse_teachers(data=teachers), seed=seed)


def test_noiseless_comparers_on_the_thesis_sample_give_the_verdict_they_deserve(thesis):
    mdp, solution = thesis
    spec = load_spec(THESIS_ENV)
    simulation = simulated(mdp, spec, [
        {"kind": "optimal", "participants": 6, "demonstrations": 0, "comparisons": 60},
        {"kind": "thesis", "participants": 3, "demonstrations": 0, "comparisons": 60, "threshold": 15,
         "prefer": ["dime", "quarter", "nickel"]},
    ])
    sets = resolve_batch(mdp=mdp, raw_sets=list(simulation.sets))
    evaluations = evaluate(
        mdp=mdp, demonstrations=sets, config=EvaluationConfig.from_dict({"learner": "comparisons"}), solution=solution
    )
    optimal = [e for e in evaluations if e.metadata["teacher"] == "optimal"]
    assert np.mean([e.alpha for e in optimal]) >= 0.9 and sum(e.alpha == pytest.approx(1.0) for e in optimal) >= 4
    assert all(e.comparison_accuracy is not None and e.comparison_accuracy >= 0.9 for e in evaluations)
    matched = sum(e.verdict == e.metadata["expected_verdict"] for e in evaluations)
    assert matched >= 8
    # The thesis teacher answers by R̄: equal where R differs, so its answers show new ties.
    assert all(e.preference_case == "new_ties" for e in evaluations if e.metadata["teacher"] == "thesis")


COINS_5X5 = {  # bench/comparisons.py's larger world: 294 states, optimal = a quarter and the dime
    "kind": "coinworld", "name": "coins-5x5", "grid": [".Q...", "..#..", "N.B.D", ".....", "...Q."],
    "coins": {"N": {"name": "nickel", "value": 5}, "D": {"name": "dime", "value": 10},
              "Q": {"name": "quarter", "value": 25}},
    "n_coins": 2, "horizon": 10, "slip": 0.0,
}


@pytest.mark.slow
def test_noiseless_comparers_asked_what_the_ensemble_suggests_teach_a_larger_coin_world():
    """Christiano et al.'s loop: 10 uniform pairs of the pool, then five times the 10 pairs the
    last ensemble disagrees on most (its members' and π̂'s rollouts among them); 60 answers by R."""
    mdp = build_environment(COINS_5X5)
    solution = solve_environment(mdp=mdp)
    participants, per_round = 10, 10
    entry = {"kind": "optimal", "participants": participants, "demonstrations": 0, "comparisons": 1}
    (teacher,) = parse_teachers(data=[entry])
    metadata = [s.metadata for s in simulated(mdp, COINS_5X5, [entry]).sets]
    worlds = answer_worlds(mdp=mdp, teacher=teacher, coinworld=CoinWorldSpec.from_dict(COINS_5X5))
    rngs = [np.random.default_rng([7, p]) for p in range(participants)]
    answered: list[list[Comparison]] = [[] for _ in range(participants)]
    evaluations: list[Evaluation] = []
    for round_ in range(6):
        for p, rng in enumerate(rngs):
            if round_ == 0:
                pool = candidate_pool(mdp=mdp, solution=solution, rng=rng)
                first = rng.integers(len(pool), size=per_round)
                second = (first + rng.integers(1, len(pool), size=per_round)) % len(pool)
                pairs = [(pool[a].trajectory, pool[b].trajectory) for a, b in zip(first, second)]
            else:
                suggested = suggest_pairs(mdp=mdp, solution=solution, member_rewards=evaluations[p].member_rewards,
                                          comparisons=answered[p], n=per_round, seed=int(rng.integers(2**31)))
                (shown,) = resolved(mdp, {"participant": "shown", "comparisons": [
                    {"a": s.a, "b": s.b, "preferred": "equal"} for s in suggested]})
                pairs = [(c.a, c.b) for c in shown.comparisons]
            labels = answer_pairs(teacher=teacher, worlds=worlds, pairs=pairs, rng=rng)
            answered[p] += [Comparison(a=a, b=b, preferred=label) for (a, b), label in zip(pairs, labels)]
        sets = [DemonstrationSet(participant=f"optimal-{p + 1}", trajectories=(), metadata=metadata[p],
                                 comparisons=tuple(answered[p])) for p in range(participants)]
        # One seed: the learner's own seed comes first, so α, R̂ and the members are those of
        # a three-seed run; the seeds' interval is not what this loop checks, and triples the work.
        evaluations = evaluate(mdp=mdp, demonstrations=sets, solution=solution,
                               config=EvaluationConfig.from_dict({"learner": "comparisons", "seed_ensemble": 1}))
    assert all(len(a) == 60 for a in answered)
    alphas = [e.alpha for e in evaluations]
    assert np.mean(alphas) >= 0.95, alphas


def test_suggestions_rank_ties_first_then_by_disagreement_and_are_seeded(thesis):
    mdp, solution = thesis
    members = np.random.default_rng(3).normal(size=(4, mdp.n_states))
    ranked = suggest_pairs(mdp=mdp, solution=solution, member_rewards=members, n=40, seed=1)
    disagreement = [s.disagreement for s in ranked]
    assert disagreement == sorted(disagreement, reverse=True) and disagreement[0] > 0
    ties = suggest_pairs(mdp=mdp, solution=solution, member_rewards=members, n=40, seed=1, query_ties_first=True)
    flags = [s.tie for s in ties]
    assert flags[0] and flags == sorted(flags, reverse=True) and not all(flags)  # every tie before any other
    for s in ties:
        assert s.tie == (s.true_returns[0] == pytest.approx(s.true_returns[1]))
    tied = [s.disagreement for s in ties if s.tie]
    assert tied == sorted(tied, reverse=True)
    again = suggest_pairs(mdp=mdp, solution=solution, member_rewards=members, n=40, seed=1, query_ties_first=True)
    assert [s.to_json() for s in again] == [s.to_json() for s in ties]


def test_suggestions_at_a_cold_start_and_after_answers(thesis):
    mdp, solution = thesis
    cold = suggest_pairs(mdp=mdp, solution=solution, n=5, seed=0)
    assert len(cold) == 5 and all(s.disagreement == 0.0 for s in cold)
    first = cold[0]
    (answered,) = resolved(mdp, {"participant": "P", "comparisons": [{"a": first.b, "b": first.a, "preferred": "a"}]})
    later = suggest_pairs(mdp=mdp, solution=solution, comparisons=answered.comparisons, n=200, seed=0)
    assert all({str(s.a), str(s.b)} != {str(first.a), str(first.b)} for s in later)
    with pytest.raises(ValueError, match="n must be at least 1"):
        suggest_pairs(mdp=mdp, solution=solution, n=0)


def test_both_batched_equals_one_at_a_time(thesis):
    mdp, _ = thesis
    sets = resolved(
        mdp,
        {"participant": "P1", "trajectories": [{"actions": ADAPTABLE}], "comparisons": [answer(OPTIMAL, QUITS, "a")]},
        {"participant": "P2", "trajectories": [{"actions": QUITS}, {"actions": OPTIMAL}],
         "comparisons": [answer(OPTIMAL, ADAPTABLE, "b"), answer(QUITS, ADAPTABLE, "equal")]},
    )
    settings = ComparisonConfig(ensemble=2, iterations=10)
    irl = IRLConfig(dtype="float64")

    def run(batch):
        return learn_from_comparisons(
            mdp=mdp, comparison_sets=batch, demonstrations=batch, config=settings, irl=irl, dtype=torch.float64
        )

    for together, s in zip(run(sets), sets):
        (alone,) = run([s])
        assert np.allclose(alone.learned_reward, together.learned_reward, atol=1e-8)
        assert alone.demonstration_loss == pytest.approx(together.demonstration_loss, rel=1e-9)
