"""Partial observability (thesis 3.1.4, 6.1): parsing ``known``, and alpha_range, beta_range and
robust_verdict against brute force on the thesis world.

The brute force knows nothing of the method: it enumerates every open-loop action sequence
(in a deterministic world with one start these are all the deterministic time-indexed
policies), takes E_v of each on a grid of the box, and reads M = max, T = min over the
sequences that complete the task, W = min. The grids are rational with step 1/12: every
breakpoint of the thesis world (where two sequences' returns cross, counts being at most 2)
lies on them, so the grid extremes are the true extremes.
"""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
import torch

from prefeval.environments import build_environment, load_spec
from prefeval.errors import ConfigError, EvaluationError
from prefeval.observability import (
    _Box,
    _model_minimum,
    parse_knowledge,
    reward_ranges,
)
from prefeval.planning import evaluate_policy
from prefeval.solution import solve_environment
from prefeval.threads import threads_for
from prefeval.verdict import StudyOptions

SPEC = load_spec("examples/thesis/environment.yaml")
TRUE = {"quarter": 25.0, "dime": 10.0, "nickel": 5.0, "stay_penalty": -1.0, "terminal_reward": 100.0}
LETTERS = {"quarter": "Q", "dime": "D", "nickel": "N"}
TERMS = tuple(TRUE)
ADAPTABLE = ("Down", "Up", "Right", "Left")  # dime then quarter: 135, α = 0.9
UNADAPTABLE = ("Down", "Up", "Stay", "Stay")  # 8, α = 0.053
OPTIMAL = ("Up", "Down", "Right", "Left")  # 150
TOLERANCE = StudyOptions().verdict_tolerance


def knowing(**ranges):
    """``known`` with every term true except the ranges given."""
    return {term: ({"range": list(ranges[term])} if term in ranges else True) for term in TERMS}


def options(known, **more):
    return StudyOptions(reward_observability="partial", known=known, **more)


@pytest.fixture(scope="module")
def mdp():
    return build_environment(SPEC)


def policies(mdp, *sequences):
    """[T, S, P]: at step t every state takes the sequence's t-th action (open loop)."""
    columns = []
    for sequence in sequences:
        a = torch.tensor([mdp.action_names.index(x) for x in sequence], dtype=torch.int8)
        columns.append(a[:, None].expand(len(sequence), mdp.n_states))
    return torch.stack(columns, dim=2).contiguous()


def spec_with(values, spec=SPEC):
    spec = copy.deepcopy(spec)
    for term, value in values.items():
        if term in LETTERS:
            spec["coins"][LETTERS[term]]["value"] = float(value)
        else:
            spec[term] = float(value)
    return spec


def ranges_of(mdp, known, *sequences, spec=SPEC, **more):
    opts = options(known, **more)
    return reward_ranges(
        spec=spec,
        knowledge=parse_knowledge(known=known, spec=spec),
        learned_actions=policies(mdp, *sequences),
        options=opts,
    )


# -- the brute force ----------------------------------------------------------------------------


class Brute:
    """Every open-loop sequence's return, as exact affine functions of the terms."""

    def __init__(self, spec):
        self.spec = spec
        self.true = {**TRUE, **{t: float(spec[t]) for t in ("stay_penalty", "terminal_reward") if t in spec}}
        self.mdp = mdp = build_environment(spec)
        self.sequences = list(itertools.product(range(mdp.n_actions), repeat=mdp.horizon))
        seq = torch.tensor(self.sequences, dtype=torch.int8).T  # [T, N]
        self.actions = seq[:, None, :].expand(mdp.horizon, mdp.n_states, len(self.sequences)).contiguous()
        self.completes = np.array([mdp.goal[self._final(s)] for s in self.sequences])
        base = self.returns_at({t: 0.0 for t in TERMS})
        self.base = base
        self.units = np.stack([self.returns_at({**{u: 0.0 for u in TERMS}, t: 1.0}) - base for t in TERMS])
        # The distinct affine functions (most sequences share one): of all, and of the completing.
        pieces = np.concatenate([self.units.T, base[:, None]], axis=1)
        self.every = np.unique(pieces, axis=0)
        self.completing = np.unique(pieces[self.completes], axis=0)

    def _final(self, sequence):
        s = 0
        for a in sequence:
            if self.mdp.terminal[s]:
                break
            s = int(self.mdp.successors[s, int(np.argmax(self.mdp.probabilities[s, a]))])
        return s

    def returns_at(self, values):
        """[N] returns of every sequence in the world built with ``values`` (the rest true)."""
        world = build_environment(spec_with(values, self.spec))
        with threads_for(0):
            return evaluate_policy(mdp=world, actions=self.actions).numpy()

    def index(self, names):
        return self.sequences.index(tuple(self.mdp.action_names.index(x) for x in names))

    def on(self, ranges, sequence, step=1 / 12):
        """On the rational grid of the box: the sequence's return, M, T and W, each [G]."""
        axes = [np.arange(round((hi - lo) / step) + 1) * step + lo for lo, hi in ranges.values()]
        points = np.array(list(itertools.product(*axes)))
        full = np.tile(np.array([self.true[t] for t in TERMS]), (len(points), 1))
        for j, term in enumerate(ranges):
            full[:, TERMS.index(term)] = points[:, j]
        full = np.concatenate([full, np.ones((len(points), 1))], axis=1)
        every, completing = full @ self.every.T, full @ self.completing.T
        i = self.index(sequence)
        learned = full[:, :-1] @ self.units[:, i] + self.base[i]
        return learned, every.max(1), completing.min(1), every.min(1)


@pytest.fixture(scope="module")
def brute():
    return Brute(SPEC)


def test_the_brute_force_is_linear_and_agrees_with_building_the_world(brute):
    rng = np.random.default_rng(0)
    for _ in range(3):
        values = {t: TRUE[t] + rng.uniform(-20, 20) for t in TERMS}
        expected = np.array([values[t] for t in TERMS]) @ brute.units + brute.base
        np.testing.assert_allclose(brute.returns_at(values), expected, atol=1e-9)
    nominal = brute.returns_at({})
    assert nominal.max() == pytest.approx(150.0) and nominal[brute.completes].min() == pytest.approx(115.0)
    assert nominal[brute.index(ADAPTABLE)] == pytest.approx(135.0)


def brute_figures(brute, ranges, sequence, score="ratio"):
    learned, best, least, worst = brute.on(ranges, sequence)
    floor = worst if score == "normalized" else 0.0
    alpha = (learned - floor) / (best - floor)
    beta = (least - floor) / (best - floor)
    adaptable = alpha >= beta - TOLERANCE
    return alpha, beta, adaptable


def verdict_over(adaptable):
    return "adaptable" if adaptable.all() else "unadaptable" if not adaptable.any() else "depends"


def assert_matches_brute(mdp, brute, ranges, sequences):
    results = ranges_of(mdp, knowing(**ranges), *sequences, spec=brute.spec)
    for sequence, result in zip(sequences, results):
        alpha, beta, adaptable = brute_figures(brute, ranges, sequence)
        assert result.exact
        assert result.alpha_range == pytest.approx((alpha.min(), alpha.max()), abs=1e-9)
        assert result.beta_range == pytest.approx((beta.min(), beta.max()), abs=1e-9)
        assert result.robust_verdict == verdict_over(adaptable)
    return results


# -- parsing ------------------------------------------------------------------------------------


def test_every_form_of_known_and_letters_as_keys():
    knowledge = parse_knowledge(
        known={"Q": True, "dime": {"range": [5, 15]}, "N": {"known": True}, "stay_penalty": True,
               "terminal_reward": True},
        spec=SPEC,
    )
    assert not knowledge.unknown
    assert knowledge.ranged_terms == ("dime",)
    assert knowledge.term("dime").range == (5.0, 15.0) and knowledge.term("dime").letter == "D"
    assert knowledge.term("quarter").key == "Q" and knowledge.term("quarter").true_value == 25.0
    point = parse_knowledge(known=knowing(dime=(10, 10)), spec=SPEC)  # a point range is known
    assert point.ranged_terms == ()


@pytest.mark.parametrize("no_information", [False, {"known": False}])
def test_a_term_with_no_information_makes_r_unknown(mdp, no_information):
    known = {**knowing(quarter=(20, 30)), "nickel": no_information}
    knowledge = parse_knowledge(known=known, spec=SPEC)
    assert knowledge.unknown and knowledge.unknown_terms == ("nickel",)
    with pytest.raises(EvaluationError, match="no information on nickel"):
        reward_ranges(spec=SPEC, knowledge=knowledge, learned_actions=policies(mdp, ADAPTABLE), options=options(known))


def test_missing_terms_are_named_with_the_allowed_ones():
    with pytest.raises(ConfigError) as error:
        parse_knowledge(known={"quarter": True, "dime": True, "stay_penalty": True}, spec=SPEC)
    message = str(error.value)
    assert "known: missing term(s) nickel, terminal_reward" in message
    assert "dime (D), nickel (N), quarter (Q), stay_penalty, terminal_reward" in message


def test_a_range_that_excludes_the_truth_is_refused():
    with pytest.raises(ConfigError, match=r"known\.dime\.range: \[11, 15\] excludes the true value 10 of dime"):
        parse_knowledge(known=knowing(dime=(11, 15)), spec=SPEC)
    with pytest.raises(ConfigError, match=r"known\.stay_penalty\.range: .* excludes the true value -1"):
        parse_knowledge(known=knowing(stay_penalty=(0, 3)), spec=SPEC)


@pytest.mark.parametrize("bad", [[5], [15, 5], ["a", 20], [0, math.inf], [math.nan, 20], [True, 20], 12, None])
def test_a_bad_range_is_refused(bad):
    known = {**knowing(), "dime": {"range": bad}}
    with pytest.raises(ConfigError, match=r"known\.dime\.range: must be two finite numbers \[low, high\]"):
        parse_knowledge(known=known, spec=SPEC)


@pytest.mark.parametrize(
    "known, message",
    [
        ({**knowing(), "penny": True}, r"known\.penny: not a reward term of this coin world; allowed: dime \(D\)"),
        ({**knowing(), "dime": {"rnge": [5, 15]}}, r"known\.dime: unknown key 'rnge' \(did you mean 'range'\?\)"),
        ({**knowing(), "dime": {"known": True, "range": [5, 15]}}, r"known\.dime: give either 'known' or 'range'"),
        ({**knowing(), "dime": {"known": "yes"}}, r"known\.dime\.known: must be true or false"),
        ({**knowing(), "dime": 10}, r"known\.dime: must be true, false"),
        ({**knowing(), "D": True}, r"known\.D: dime is already given as known\.dime"),
    ],
)
def test_bad_keys_are_refused_by_name(known, message):
    with pytest.raises(ConfigError, match=message):
        parse_knowledge(known=known, spec=SPEC)


def test_partial_is_refused_for_worlds_without_named_terms():
    with pytest.raises(ConfigError, match="defined for coin worlds"):
        parse_knowledge(known={"reward": True}, spec={"kind": "gridworld", "size": 4})


def test_at_most_ten_ranged_terms():
    letters = "ACDEFGHIJ"  # nine coin types, plus stay_penalty and terminal_reward: 11 terms
    coins = {c: {"name": c.lower(), "value": 1} for c in letters}
    spec = {"kind": "coinworld", "grid": ["B" + letters], "coins": coins}
    known = {c.lower(): {"range": [0, 2]} for c in letters}
    known.update(stay_penalty={"range": [-2, 0]}, terminal_reward={"range": [0, 200]})
    with pytest.raises(ConfigError, match=r"11 terms have a range .* at most 10"):
        parse_knowledge(known=known, spec=spec)


# -- the figures against brute force --------------------------------------------------------------


def test_nothing_ranged_gives_the_thesis_figures(mdp):
    (result,) = ranges_of(mdp, knowing(), ADAPTABLE)
    assert result.alpha_range == pytest.approx((0.9, 0.9))
    assert result.beta_range == pytest.approx((115 / 150, 115 / 150))
    assert result.robust_verdict == "adaptable" and result.exact


def test_quarter_range_matches_brute_force(mdp, brute):
    adaptable, unadaptable, optimal = assert_matches_brute(
        mdp, brute, {"quarter": (20, 30)}, [ADAPTABLE, UNADAPTABLE, OPTIMAL]
    )
    assert adaptable.alpha_range == pytest.approx((140 / 160, 130 / 140))  # q + 110 over 2q + 100
    assert adaptable.alpha_range[0] <= 0.9 <= adaptable.alpha_range[1]  # the true value is inside
    assert adaptable.robust_verdict == "adaptable" and adaptable.unadaptable_at is None
    assert unadaptable.robust_verdict == "unadaptable" and unadaptable.adaptable_at is None
    assert optimal.alpha_range == pytest.approx((1.0, 1.0))


def test_an_extreme_inside_the_range_is_found(mdp, brute):
    """Dime in [5, 40]: above 25 the dime beats a quarter, so M and T change piece inside the
    range and β peaks at dime = 25 (130 / 150), which no vertex shows."""
    (result,) = assert_matches_brute(mdp, brute, {"dime": (5, 40)}, [ADAPTABLE])
    assert result.beta_range[1] == pytest.approx(130 / 150, abs=1e-12)
    vertices_only = max(110 / 150, 130 / 165)
    assert result.beta_range[1] > vertices_only + 0.05
    assert result.alpha_range == pytest.approx((130 / 150, 1.0), abs=1e-12)  # α = 1 once the dime is worth 25


def test_depends_when_the_range_crosses_the_threshold(mdp, brute):
    """Down, Up, Stay, Stay earns 8 whatever the terminal reward; the least ideal policy earns
    T + 15: it is adaptable for T ≤ −7 and not above."""
    (result,) = assert_matches_brute(mdp, brute, {"terminal_reward": (-10, 100)}, [UNADAPTABLE])
    assert result.robust_verdict == "depends"
    assert result.adaptable_at == {"terminal_reward": -10.0} and result.unadaptable_at == {"terminal_reward": 100.0}


@pytest.mark.slow
def test_two_ranged_terms(mdp, brute):
    box = _Box(
        spec=SPEC,
        knowledge=parse_knowledge(known=knowing(quarter=(20, 30), dime=(5, 40)), spec=SPEC),
        options=options(knowing(quarter=(20, 30), dime=(5, 40))),
        mdp=mdp,
    )
    corners = {tuple(p.values) for p in box.vertices}
    assert corners == {(5, 20), (40, 20), (5, 30), (40, 30), (10, 25)}  # (dime, quarter): 2^2 vertices and the truth
    ranges = {"quarter": (20, 30), "dime": (5, 40)}
    assert_matches_brute(mdp, brute, ranges, [ADAPTABLE, UNADAPTABLE, OPTIMAL])
    ranges = {"dime": (5, 40), "terminal_reward": (-10, 100)}
    (depends,) = assert_matches_brute(mdp, brute, ranges, [UNADAPTABLE])
    assert depends.robust_verdict == "depends"


def test_participants_are_columns_of_one_batch(mdp):
    known = knowing(dime=(5, 40), terminal_reward=(-10, 100))
    together = ranges_of(mdp, known, ADAPTABLE, UNADAPTABLE, OPTIMAL)
    alone = [ranges_of(mdp, known, s)[0] for s in (ADAPTABLE, UNADAPTABLE, OPTIMAL)]
    for a, b in zip(together, alone):
        assert a.alpha_range == pytest.approx(b.alpha_range, abs=1e-12)
        assert a.beta_range == pytest.approx(b.beta_range, abs=1e-12)
        assert a.robust_verdict == b.robust_verdict


def test_a_fixed_beta(mdp, brute):
    ranges = {"terminal_reward": (-10, 100)}
    (result,) = ranges_of(mdp, knowing(**ranges), UNADAPTABLE, beta=0.1)
    alpha, _, _ = brute_figures(brute, ranges, UNADAPTABLE)
    assert result.beta_range == (0.1, 0.1)
    assert result.alpha_range == pytest.approx((alpha.min(), alpha.max()), abs=1e-9)
    # α = 8 / M goes from 8 / 150 (T = 100) to 8 / 49 (T ≤ −1: two quarters and a stay beat finishing)
    assert result.alpha_range == pytest.approx((8 / 150, 8 / 49))
    for beta, expected in ((0.1, "depends"), (0.2, "unadaptable"), (0.05, "adaptable")):
        (result,) = ranges_of(mdp, knowing(**ranges), UNADAPTABLE, beta=beta)
        assert result.robust_verdict == verdict_over(alpha >= beta - TOLERANCE) == expected


@pytest.mark.slow
def test_normalized_score_is_an_inner_approximation_with_an_exact_verdict(mdp, brute):
    ranges = {"dime": (5, 40)}
    results = ranges_of(mdp, knowing(**ranges), ADAPTABLE, UNADAPTABLE, score="normalized")
    for sequence, result in zip((ADAPTABLE, UNADAPTABLE), results):
        alpha, beta, adaptable = brute_figures(brute, ranges, sequence, score="normalized")
        assert not result.exact
        for (low, high), truth in ((result.alpha_range, alpha), (result.beta_range, beta)):
            assert truth.min() - 1e-9 <= low <= truth.min() + 0.01  # attained values, from a grid
            assert truth.max() - 0.01 <= high <= truth.max() + 1e-9
        assert result.robust_verdict == verdict_over(adaptable)


def test_an_unadaptable_reward_strictly_inside_the_box_is_found(mdp):
    """The thesis world with terminal_reward 0 and quarter in [0, 50]: Up, Up, Down, Left
    (a quarter, a stay, home, the nickel) is adaptable at both ends of the range but not for
    a quarter worth 5: the minimum of the convex margin is inside, where no vertex looks."""
    brute = Brute({**SPEC, "terminal_reward": 0})
    sequence = ("Up", "Up", "Down", "Left")
    ranges = {"quarter": (0, 50)}
    _, _, adaptable = brute_figures(brute, ranges, sequence)
    assert adaptable[0] and adaptable[-1] and not adaptable.all()
    (result,) = assert_matches_brute(brute.mdp, brute, ranges, [sequence])
    assert result.robust_verdict == "depends"
    assert result.adaptable_at == {"quarter": 0.0} and 0 < result.unadaptable_at["quarter"] < 50


def test_a_slippery_world_against_solving_a_grid():
    """With slip the returns are expectations, still linear in the terms: the method holds."""
    spec = {**SPEC, "slip": 0.2, "horizon": 6}
    world = build_environment(spec)
    sequences = [("Down", "Up", "Right", "Left", "Stay", "Stay"), ("Up", "Down", "Up", "Down", "Left", "Right")]
    results = ranges_of(world, knowing(dime=(5, 40)), *sequences, spec=spec)
    alphas, betas = [], []
    with threads_for(0):
        for dime in np.linspace(5, 40, 36):
            grid_world = build_environment(spec_with({"dime": dime}, spec))
            solution = solve_environment(mdp=grid_world)
            learned = evaluate_policy(mdp=grid_world, actions=policies(world, *sequences)).numpy()
            alphas.append(learned / solution.optimal_return)
            betas.append(solution.least_ideal_return / solution.optimal_return)
    alphas, betas = np.array(alphas), np.array(betas)
    for p, result in enumerate(results):
        assert result.exact
        for (low, high), grid in ((result.alpha_range, alphas[:, p]), (result.beta_range, betas)):
            assert low <= grid.min() + 1e-12 and high >= grid.max() - 1e-12  # exact contains the grid
            assert (low, high) == pytest.approx((grid.min(), grid.max()), abs=0.01)
        assert result.robust_verdict == verdict_over(alphas[:, p] >= betas - TOLERANCE)


def test_ratio_scoring_that_fails_inside_the_ranges_is_refused(mdp):
    # With every coin worth nothing, the terminal reward alone makes E[R(π*)] > 0; a range
    # of it reaching below 0 would leave π* at 0 (Stay ... costs, no coins): ratio means nothing.
    known = {"quarter": {"range": [0, 25]}, "dime": {"range": [0, 10]}, "nickel": {"range": [0, 5]},
             "stay_penalty": True, "terminal_reward": {"range": [-100, 100]}}
    with pytest.raises(EvaluationError, match="means nothing"):
        ranges_of(mdp, known, ADAPTABLE)


# -- the cutting-plane programme ----------------------------------------------------------------


def test_the_model_minimum_is_the_minimum_over_a_fine_grid():
    rng = np.random.default_rng(1)
    low, high = np.array([-1.0, 2.0]), np.array([3.0, 5.0])
    xs = np.stack(np.meshgrid(np.linspace(-1, 3, 401), np.linspace(2, 5, 301)), -1).reshape(-1, 2)
    for _ in range(20):
        slope = rng.normal(size=2)
        pools = [[(rng.normal(size=2), float(rng.normal())) for _ in range(rng.integers(1, 8))] for _ in range(2)]
        weights = [float(w) for w in rng.uniform(0.1, 2, size=2)]
        v, value = _model_minimum(slope=slope, offset=0.5, weights=weights, pools=pools, low=low, high=high)

        def model(x, pools=pools, slope=slope, weights=weights):  # this iteration's programme
            pieces = [np.max([x @ g + g0 for g, g0 in pool], axis=0) for pool in pools]
            return x @ slope + 0.5 + sum(w * piece for w, piece in zip(weights, pieces))

        assert np.all(v >= low - 1e-12) and np.all(v <= high + 1e-12)
        assert model(v[None])[0] == pytest.approx(value, abs=1e-9)
        assert value <= model(xs).min() + 1e-12
        assert value >= model(xs).min() - 0.05  # the grid's spacing
