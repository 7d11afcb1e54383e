"""preference_case (thesis 3.1): a departure from R counts as a preference (``new_ties``) only
where R̂ learned it, so that π̂ departs there too; execution noise of a participant whose reward
is R does not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prefeval.demonstrations import resolve_batch
from prefeval.environments import load_spec
from prefeval.evaluation import EvaluationConfig, evaluate
from prefeval.simulation import parse_teachers, simulate
from prefeval.verdict import StudyOptions, preference_case_of

ROOT = Path(__file__).resolve().parents[2]
THESIS = load_spec(ROOT / "examples" / "thesis" / "environment.yaml")


def r_optimal_actions(mdp, solution, step: int, state: int) -> set[int]:
    """R-optimal actions at (step, state): by recursion over every future (no DP tables) with a
    horizon; without one, from one Bellman backup of the exact optimal values."""
    if mdp.horizon is None:
        v = solution.optimal.values[..., 0].numpy().reshape(-1)
        values = [
            sum(mdp.probabilities[state, a, u] * (mdp.rewards[state, a, u] + mdp.discount * v[mdp.successors[state, u]])
                for u in np.flatnonzero(mdp.probabilities[state, a] > 0))
            for a in range(mdp.n_actions)
        ]
        return {a for a, x in enumerate(values) if x >= max(values) - 1e-9 * max(1.0, abs(max(values)))}

    def q(s: int, left: int) -> list[float]:
        out = []
        for a in range(mdp.n_actions):
            total = 0.0
            for u in np.flatnonzero(mdp.probabilities[s, a] > 0):
                n = int(mdp.successors[s, u])
                future = 0.0 if mdp.terminal[n] or left == 1 else max(q(n, left - 1))
                total += mdp.probabilities[s, a, u] * (mdp.rewards[s, a, u] + future)
            out.append(total)
        return out

    values = q(state, mdp.horizon - step)
    return {a for a, v in enumerate(values) if v >= max(values) - 1e-9}


def reached_by_hand(mdp, policy) -> set[tuple[int, int]]:
    """Every (step, state) the deterministic policy [T, S] gets to with positive probability
    (without a horizon: (0, state) for every state it ever gets to)."""
    def successors(states, t):
        return {
            int(mdp.successors[s, u])
            for s in states if not mdp.terminal[s]
            for u in np.flatnonzero(mdp.probabilities[s, int(policy[t, s])] > 0)
        }

    frontier = {int(s) for s in np.flatnonzero(mdp.start > 0)}
    if mdp.horizon is None:
        seen = set(frontier)
        while frontier:
            frontier = successors(frontier, 0) - seen
            seen |= frontier
        return {(0, s) for s in seen}
    out = set()
    for t in range(mdp.horizon):
        out |= {(t, s) for s in frontier}
        frontier = successors(frontier, t)
    return out


def kept_by_hand(mdp, solution, evaluation) -> bool:
    """Some place of ``new_ties`` that π̂ (``learned_policy``) reaches and where it is not
    optimal under R either."""
    reached = reached_by_hand(mdp, evaluation.learned_policy)
    return any(
        (e["step"], e["state"]) in reached
        and int(evaluation.learned_policy[e["step"], e["state"]])
        not in r_optimal_actions(mdp, solution, e["step"], e["state"])
        for e in evaluation.new_ties
    )


@pytest.fixture(scope="module")
def evaluated():
    teachers = parse_teachers(data=[
        {"kind": "noisy", "participants": 6, "demonstrations": 6, "mistake_rate": 0.3},
        {"kind": "thesis", "participants": 2, "demonstrations": 2, "threshold": 15,
         "prefer": ["dime", "quarter", "nickel"]},
    ])
    simulation = simulate(spec=THESIS, teachers=teachers, seed=5)
    sets = resolve_batch(mdp=simulation.mdp, raw_sets=list(simulation.sets))
    return simulation, evaluate(mdp=simulation.mdp, demonstrations=sets, solution=simulation.solution)


def test_noise_of_a_teacher_whose_reward_is_r_is_not_a_preference(evaluated):
    simulation, evaluations = evaluated
    mdp, solution = simulation.mdp, simulation.solution
    noisy = [e for e in evaluations if e.metadata["teacher"] == "noisy"]
    # Every noisy teacher made mistakes (the places stay listed), yet π̂ is optimal for most.
    assert all(e.new_ties and not e.demonstrations_optimal for e in noisy)
    clean = [e for e in noisy if e.alpha == pytest.approx(1.0)]
    assert len(clean) >= 4
    for e in clean:
        assert not kept_by_hand(mdp, solution, e)
        assert e.preference_case in ("no_preference", "tie_breaking")
    # The thesis start state is a tie of R (Up = Right): noise at it is still case 2a.
    assert any(e.preference_case == "tie_breaking" for e in clean)


def test_a_preference_that_pi_hat_keeps_is_new_ties(evaluated):
    simulation, evaluations = evaluated
    mdp, solution = simulation.mdp, simulation.solution
    thesis = [e for e in evaluations if e.metadata["teacher"] == "thesis"]
    for e in thesis:
        assert e.alpha == pytest.approx(0.9)  # a dime and a quarter, as the teacher
        # A quarter, then Down for the dime where R says Right for the other quarter; π̂ too.
        assert e.learned_actions == ["Up", "Down", "Down", "Up"]
        (dime,) = e.new_ties
        assert (dime["step"], dime["taken"], dime["optimal"]) == (2, "Down", ["Right"])
        assert mdp.action_names[int(e.learned_policy[dime["step"], dime["state"]])] == "Down"
        assert kept_by_hand(mdp, solution, e) and e.preference_case == "new_ties"


def test_the_case_follows_the_rule_for_every_participant(evaluated):
    simulation, evaluations = evaluated
    mdp, solution = simulation.mdp, simulation.solution
    for e in evaluations:
        assert (e.preference_case == "new_ties") == kept_by_hand(mdp, solution, e), e.participant


def test_without_a_horizon_the_rule_reads_where_the_stationary_pi_hat_goes():
    grid = {"kind": "gridworld", "name": "grid", "size": 4, "slip": 0.2, "discount": 0.8, "seed": 3}
    teachers = parse_teachers(data=[{"kind": "noisy", "participants": 6, "demonstrations": 10, "mistake_rate": 0.1,
                                     "max_steps": 12}])
    simulation = simulate(spec=grid, teachers=teachers, seed=2, options=StudyOptions(score="normalized"))
    mdp, solution = simulation.mdp, simulation.solution
    sets = resolve_batch(mdp=mdp, raw_sets=list(simulation.sets))
    config = EvaluationConfig.from_dict({"score": "normalized"})
    evaluations = evaluate(mdp=mdp, demonstrations=sets, solution=solution, config=config)
    assert all(e.new_ties for e in evaluations)  # every one of them left R's optimum somewhere
    for e in evaluations:
        assert (e.preference_case == "new_ties") == kept_by_hand(mdp, solution, e), e.participant
    assert {e.preference_case for e in evaluations} != {"new_ties"}  # noise is not always a preference


def test_preference_case_of():
    assert preference_case_of(preference_kept=True, reached_ties=True) == "new_ties"
    assert preference_case_of(preference_kept=False, reached_ties=True) == "tie_breaking"
    assert preference_case_of(preference_kept=False, reached_ties=False) == "no_preference"
    assert preference_case_of(preference_kept=True, reached_ties=True, unknown=True) == "undefined"
