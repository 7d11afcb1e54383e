"""The verdict's rules: β ≤ α ≤ 1 only where it means something, a non-exact π* refused or
reported, and the tie analysis that shows what the participant preferred (thesis 3.1)."""

from __future__ import annotations

import pytest

from prefeval.environments import build_environment, load_environment
from prefeval.errors import ConfigError, EvaluationError
from prefeval.evaluation import EvaluationConfig, evaluate, solve, thresholds
from prefeval.verdict import StudyOptions, verdict_of

from .test_evaluation import ADAPTABLE, OPTIMAL, UNADAPTABLE, sets_for

FEW_EPISODES = {"solver": "q_learning", "q_learning": {"episodes": 3, "seed": 1}}
FAST_IRL = {"irl": {"iterations": 20}}


@pytest.fixture(scope="module")
def thesis():
    return load_environment("examples/thesis/environment.yaml")


@pytest.mark.parametrize(
    "alpha, beta, expected",
    [
        (0.9, 0.7667, "adaptable"),
        (0.7667, 0.7667, "adaptable"),  # α = β is adaptable
        (0.5, 0.7667, "unadaptable"),
        (1.0 + 1e-9, 0.7667, "adaptable"),  # within the tolerance of α ≤ 1
        (1.2, 0.7667, "undefined"),
        (0.9, 1.5, "undefined"),
    ],
)
def test_a_verdict_only_where_beta_and_alpha_are_at_most_one(alpha, beta, expected):
    verdict, reason = verdict_of(alpha=alpha, beta=beta, options=StudyOptions())
    assert verdict == expected
    assert (reason is None) == (expected != "undefined")
    if expected == "undefined":
        assert ("β" in reason) if beta > 1 else ("α" in reason)


def test_unknown_reward_is_undefined_with_the_thesis_reason():
    verdict, reason = verdict_of(alpha=0.9, beta=0.5, options=StudyOptions(reward_observability="unknown"))
    assert verdict == "undefined" and "3.1.3" in reason


def test_the_tolerance_is_the_study_s():
    loose = StudyOptions(verdict_tolerance=0.1)
    assert verdict_of(alpha=0.7, beta=0.75, options=loose)[0] == "adaptable"
    assert verdict_of(alpha=0.7, beta=0.75, options=StudyOptions())[0] == "unadaptable"
    with pytest.raises(ConfigError, match="verdict_tolerance"):
        EvaluationConfig.from_dict({"verdict_tolerance": -1})


def test_a_q_learning_pi_star_far_from_the_optimum_is_refused_saying_what_to_change(thesis):
    with pytest.raises(EvaluationError) as caught:
        solve(mdp=thesis, config=EvaluationConfig.from_dict(FEW_EPISODES))
    message = str(caught.value)
    assert "optimality_gap" in message and "q_learning.episodes (now 3)" in message
    assert "learning_rate" in message and "value_iteration" in message


def test_a_non_optimal_pi_star_never_gives_a_verdict_with_beta_above_one(thesis):
    # Let it through (the study raised the tolerance): the gap is reported and no verdict given.
    config = EvaluationConfig.from_dict({**FEW_EPISODES, **FAST_IRL, "max_optimality_gap": 10.0})
    solution = solve(mdp=thesis, config=config)
    assert solution.optimality_gap > 0
    assert solution.optimal_return + solution.optimality_gap == pytest.approx(150.0)
    evaluations = evaluate(mdp=thesis, demonstrations=sets_for(thesis, ADAPTABLE, UNADAPTABLE, OPTIMAL), config=config)
    for e in evaluations:
        assert e.optimality_gap == pytest.approx(solution.optimality_gap)
        if e.beta > 1 + config.study.verdict_tolerance or e.alpha > 1 + config.study.verdict_tolerance:
            assert e.verdict == "undefined" and e.verdict_reason
        else:
            assert e.verdict in ("adaptable", "unadaptable")
    assert thresholds(solution=solution, options=config.study).beta > 1  # this case is the one in question
    assert all(e.verdict == "undefined" for e in evaluations)


def test_exact_solver_has_no_gap(thesis):
    solution = solve(mdp=thesis)
    assert solution.optimality_gap == 0.0


def test_tie_analysis_on_the_thesis_sample(thesis):
    adaptable, unadaptable, optimal = evaluate(
        mdp=thesis, demonstrations=sets_for(thesis, ADAPTABLE, UNADAPTABLE, OPTIMAL)
    )
    # P03 took Up at the tie Up = Right of the start; R̂ ranks the one it took first.
    (tie,) = optimal.tie_preferences
    assert (tie["step"], tie["state"], tie["cell"]) == (0, 0, [1, 1])
    assert tie["tied"] == ["Up", "Right"] and tie["taken"] == ["Up"]
    assert tie["learned_first"] == "Up"
    assert tie["learned_values"]["Up"] > tie["learned_values"]["Right"]
    assert optimal.new_ties == [] and optimal.preference_case == "tie_breaking"
    # P01 went for the dime: a new tie of its own reward, 15 lost against a quarter.
    first = adaptable.new_ties[0]
    assert (first["step"], first["taken"], first["optimal"]) == (0, "Down", ["Up", "Right"])
    assert first["return_lost"] == pytest.approx(15.0)
    assert adaptable.preference_case == "new_ties"
    # P02 stayed at the base with a quarter on either side: 101 lost by the first Stay.
    lost = [t["return_lost"] for t in unadaptable.new_ties]
    assert lost == pytest.approx([15.0, 101.0, 26.0])


STOCHASTIC_TIE = {
    # From 0, "go" lands in 1 or 2 at random; 2 has a tie (x and y reach different goals for
    # the same reward), 1 has none.
    "kind": "tabular", "name": "tie-off-path", "n_states": 5, "actions": ["go", "x", "y"],
    "transitions": [
        [0, "go", 1, 0.5, 0.0], [0, "go", 2, 0.5, 0.0], [0, "x", 0, 1.0, -1.0], [0, "y", 0, 1.0, -1.0],
        [1, "go", 3, 1.0, 10.0], [1, "x", 1, 1.0, -1.0], [1, "y", 1, 1.0, -1.0],
        [2, "go", 2, 1.0, -1.0], [2, "x", 3, 1.0, 10.0], [2, "y", 4, 1.0, 10.0],
    ],
    "terminal": [3, 4], "start": 0, "horizon": 2,
}


def test_preference_case_uses_the_ties_the_participant_reached():
    mdp = build_environment(STOCHASTIC_TIE)
    solution = solve(mdp=mdp)
    assert solution.has_ties  # the world has a tie, in state 2
    from prefeval.demonstrations import parse_demonstration_sets, resolve_batch

    raw = parse_demonstration_sets([
        {"participant": "lucky", "trajectories": [{"states": [0, 1, 3], "actions": ["go", "go"]}]},
        {"participant": "tied", "trajectories": [{"states": [0, 2, 4], "actions": ["go", "y"]}]},
    ])
    lucky, tied = evaluate(
        mdp=mdp, demonstrations=resolve_batch(mdp=mdp, raw_sets=raw), config=EvaluationConfig.from_dict(FAST_IRL)
    )
    assert lucky.has_ties and lucky.tie_preferences == [] and lucky.preference_case == "no_preference"
    assert tied.preference_case == "tie_breaking"
    assert tied.tie_preferences[0]["state"] == 2 and tied.tie_preferences[0]["taken"] == ["y"]


def test_a_near_miss_in_a_world_that_slips_says_what_sets_the_bar():
    """π̂ that completes nearly as surely as π* is unadaptable by the default rule; the reason
    names completion_probability. One that never completes gets no such hint."""
    options = StudyOptions()
    verdict, reason = verdict_of(alpha=0.99, beta=0.78, options=options, completes=False, completion=(0.8351, 0.8357))
    assert verdict == "unadaptable"
    assert "0.8351 < the required 0.8357" in reason and "completion_probability sets" in reason
    verdict, reason = verdict_of(alpha=0.0, beta=0.78, options=options, completes=False, completion=(0.0, 0.8357))
    assert verdict == "unadaptable" and "completion_probability" not in reason
    _, reason = verdict_of(alpha=0.5, beta=0.78, options=options, completes=False, completion=(0.5, 1.0))
    assert "completion_probability" not in reason  # a deterministic world's bar is 1
