"""preference_case (thesis 3.1): a departure from R counts as a preference (``new_ties``) only
where R̂ learned it, so that π̂ departs there too; execution noise of a participant whose reward
is R does not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prefeval.demonstrations import resolve_batch
from prefeval.environments import load_spec
from prefeval.evaluation import evaluate
from prefeval.simulation import parse_teachers, simulate
from prefeval.verdict import preference_case_of

ROOT = Path(__file__).resolve().parents[2]
THESIS = load_spec(ROOT / "examples" / "thesis" / "environment.yaml")


def r_optimal_actions(mdp, step: int, state: int) -> set[int]:
    """R-optimal actions at (step, state) by recursion over every future (no DP tables)."""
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
    """Every (step, state) the deterministic policy [T, S] gets to with positive probability."""
    out, frontier = set(), {int(s) for s in np.flatnonzero(mdp.start > 0)}
    for t in range(mdp.horizon):
        out |= {(t, s) for s in frontier}
        frontier = {
            int(mdp.successors[s, u])
            for s in frontier if not mdp.terminal[s]
            for u in np.flatnonzero(mdp.probabilities[s, int(policy[t, s])] > 0)
        }
    return out


def kept_by_hand(mdp, evaluation) -> bool:
    """Some place of ``new_ties`` that π̂ (``learned_policy``) reaches and where it is not
    optimal under R either."""
    reached = reached_by_hand(mdp, evaluation.learned_policy)
    return any(
        (e["step"], e["state"]) in reached
        and int(evaluation.learned_policy[e["step"], e["state"]]) not in r_optimal_actions(mdp, e["step"], e["state"])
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
    return simulation.mdp, evaluate(mdp=simulation.mdp, demonstrations=sets, solution=simulation.solution)


def test_noise_of_a_teacher_whose_reward_is_r_is_not_a_preference(evaluated):
    mdp, evaluations = evaluated
    noisy = [e for e in evaluations if e.metadata["teacher"] == "noisy"]
    # Every noisy teacher made mistakes (the places stay listed), yet π̂ is optimal for most.
    assert all(e.new_ties and not e.demonstrations_optimal for e in noisy)
    clean = [e for e in noisy if e.alpha == pytest.approx(1.0)]
    assert len(clean) >= 4
    for e in clean:
        assert not kept_by_hand(mdp, e)
        assert e.preference_case in ("no_preference", "tie_breaking")
    # The thesis start state is a tie of R (Up = Right): noise at it is still case 2a.
    assert any(e.preference_case == "tie_breaking" for e in clean)


def test_a_preference_that_pi_hat_keeps_is_new_ties(evaluated):
    mdp, evaluations = evaluated
    thesis = [e for e in evaluations if e.metadata["teacher"] == "thesis"]
    for e in thesis:
        assert e.alpha == pytest.approx(0.9)  # a dime and a quarter, as the teacher
        # A quarter, then Down for the dime where R says Right for the other quarter; π̂ too.
        assert e.learned_actions == ["Up", "Down", "Down", "Up"]
        (dime,) = e.new_ties
        assert (dime["step"], dime["taken"], dime["optimal"]) == (2, "Down", ["Right"])
        assert mdp.action_names[int(e.learned_policy[dime["step"], dime["state"]])] == "Down"
        assert kept_by_hand(mdp, e) and e.preference_case == "new_ties"


def test_the_case_follows_the_rule_for_every_participant(evaluated):
    mdp, evaluations = evaluated
    for e in evaluations:
        assert (e.preference_case == "new_ties") == kept_by_hand(mdp, e), e.participant


def test_preference_case_of():
    assert preference_case_of(preference_kept=True, reached_ties=True) == "new_ties"
    assert preference_case_of(preference_kept=False, reached_ties=True) == "tie_breaking"
    assert preference_case_of(preference_kept=False, reached_ties=False) == "no_preference"
    assert preference_case_of(preference_kept=True, reached_ties=True, unknown=True) == "undefined"
