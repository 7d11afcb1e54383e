"""Partial observability of R (thesis 3.1.4 and 6.1): what participants knew of each reward
term, and α, β and the verdict over every reward consistent with it.

A study with ``reward_observability: partial`` says in ``known:`` what participants knew of
each reward term of a coin world: each coin type's value (by coin name or letter), and
``stay_penalty`` and ``terminal_reward``. A term is ``true`` (known exactly), ``false`` (no
information) or ``{range: [low, high]}`` (they knew the value lies there). Thesis figure 3.2:

- rightmost branch: a term with no information at all is treated as if R were unknown (thesis
  3.1.3): ``RewardKnowledge.unknown``, and the verdict is ``undefined``;
- left branches: the participants knew a range. Then "evaluation is always required" (thesis
  3.1.4), and thesis 6.1 leaves open how. Here: α, β and the verdict are computed for every
  reward R_v consistent with the ranges (v in the box B of the ranged terms' values, the other
  terms at their true values), and reported as ``alpha_range``, ``beta_range`` and
  ``robust_verdict``: ``adaptable`` if π̂ is adaptable under every such R_v, ``unadaptable`` if
  under none, ``depends`` otherwise. π̂ does not change with v (it comes from R̂); only its
  score does.

The method, and why it is exact
-------------------------------
Linearity. A coin world's reward is linear in its terms: R_v(s, a) = R_0(s, a) + Σ_j v_j R_j(s, a)
where R_j counts term j (a coin of that type collected, a stay, the finish), and neither the
states, their order nor the transitions depend on v (checked for every world built here). So
every fixed policy π has E_v(π) = c_π · v + d_π (expected counts times values, slip or not):
E_v(π̂) is linear in v, the optimal return M(v) = max_π E_v(π) is convex, the least ideal return
T(v) = min over completing policies (a set that does not depend on v) is concave, and the
worst return W(v) = min_π E_v(π) is concave; all three are piecewise linear with finitely many
pieces (one per deterministic time-indexed policy).

Vertices. Every vertex of B (2^k worlds for k ranged terms) and the true values are built
(``build_environment`` on the spec with those values), solved (``solve_environment``: its own
π*, π̃ and worst return) and scored with ``prefeval.verdict.scoring`` and ``verdict_of``.
With ratio scoring, α(v) = E_v(π̂) / M(v). For λ ≥ 0, E_v(π̂) − λ M(v) is concave, so its
minimum over B is at a vertex; with λ the smallest α at the vertices it is ≥ 0 at every
vertex, hence everywhere: min α over B is attained at a vertex whenever α ≥ 0 there
(equivalently, α = min_π E_v(π̂) / E_v(π) is a minimum of linear-fractional functions, each
extremal at vertices). The verdict: α ≥ β − tol ⇔ h(v) = E_v(π̂) − T(v) + tol·(M(v) − F(v)) ≥ 0
(F = 0 for ratio, W for normalized scoring), and h is linear minus concave plus convex: convex.
The maximum of a convex function over a box is at a vertex, so "unadaptable for every reward"
is decided exactly by the vertices.

What vertices alone do not decide: max α (the maximum of E_v(π̂) − λ M(v), a concave function),
the extremes of β = T / M (max β for β ≥ 0; both when β < 0), "adaptable for every reward"
(the minimum of the convex h: a reward inside B can make π̂ unadaptable while every vertex
finds it adaptable), and whether M > 0 (ratio) or M > W (normalized) holds inside B.

Exact beyond the vertices. Each of these is the minimum over B of a convex piecewise linear
function φ = affine + Σ c_X X with c_X ≥ 0 and X ∈ {M, −T, −W}, or reduces to it:

- Kelley's cutting planes (1960), with exact dynamic programming as the oracle: the world
  solved at v gives π*_v, π̃_v and the worst policy, and their expected counts c_π give affine
  pieces of M, −T and −W that are exact at v and below the function everywhere (M ≥ E_v(π)
  for every π, T ≤ E_v(π) for every completing π). The linear programme "min over B of the
  model made of the pieces found so far" bounds min φ from below; its minimiser is solved
  next. Each round either closes the gap (the bound is met by a point actually solved) or
  adds a piece not found before; there are finitely many, so it ends, exactly. These pieces
  are the breakpoints of M, T and W, found only where they matter.
- Ratio extremes by Dinkelbach's method (1967): λ* = min_v N(v)/D(v) (D > 0) iff
  min_v N(v) − λ* D(v) = 0; each round minimises N − λD at the current λ (by the vertices when
  it is concave, by Kelley when convex) and moves λ to the ratio at the minimiser.

So with ratio scoring α's range is always exact (N − λD = E_v(π̂) − λM is concave for λ ≥ 0
and convex for λ ≤ 0), β's whenever β ≥ 0 at every vertex (then it is ≥ 0 everywhere), and the
robust verdict always; with slip too (the oracle is an exact expectation). Exact means up to
1e-9 relative (``RELATIVE_TOLERANCE``); ``RewardRanges.exact`` says whether ``alpha_range``
and ``beta_range`` are.

Not exact. N − λD is a difference of convex functions for β under ratio scoring where β < 0
somewhere, and for α and β under ``score: normalized`` ((x − W)/(M − W)); those ranges come from the
vertices plus a grid of about ``GRID_POINTS`` points over B (an inner approximation: every
value reported is attained, the true range may be wider; ``exact`` is False). The
robust verdict stays exact for normalized scoring with eq. 3.1's β (h is convex); with a
fixed ``beta`` strictly between 0 and 1 and normalized scoring h is not convex, and it is
decided by a bound (min of the convex part plus min of the concave part), conservatively:
``adaptable`` only when that proves it, ``depends`` when neither verdict is proven.

Only coin worlds have named reward terms; the other kinds' rewards are a fixed rule (object
and binary worlds) or a table (gridworld, tabular), so ``partial`` is refused for them.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch
from scipy.optimize import linprog

from prefeval.environments import build_environment
from prefeval.environments.coinworld import CoinWorldSpec
from prefeval.errors import ConfigError, EvaluationError, unknown_keys
from prefeval.mdp import TabularMDP
from prefeval.planning import evaluate_policy, value_iteration
from prefeval.solution import solve_environment
from prefeval.threads import threads_for
from prefeval.verdict import Scoring, StudyOptions, scoring, verdict_of

MAX_RANGED_TERMS = 10
"""At most this many terms with a range: 2^k vertex worlds are built and solved."""
REWARD_TERMS = ("stay_penalty", "terminal_reward")
"""The coin world's reward terms besides its coin values."""
GRID_POINTS = 257
"""Points of the grid over the box where a figure is not exact (normalized scoring)."""
RELATIVE_TOLERANCE = 1e-9
"""Slack of the exact comparisons, relative to the largest |return| at the vertices."""
MAX_ROUNDS = 500
"""Rounds of Kelley's and Dinkelbach's methods before a figure is marked not exact."""


# -- what participants knew -------------------------------------------------------------------


@dataclass(frozen=True)
class TermKnowledge:
    """What participants knew of one reward term."""

    term: str
    """The coin's name, or ``stay_penalty`` / ``terminal_reward``."""
    key: str
    """The key the study used (a coin's name or letter)."""
    letter: str | None
    """The coin's letter on the map; None for stay_penalty and terminal_reward."""
    true_value: float
    known: bool
    """False: no information at all (thesis figure 3.2, rightmost branch)."""
    range: tuple[float, float] | None = None
    """(low, high) they knew the value lies in; None when known exactly or not at all."""

    @property
    def ranged(self) -> bool:
        return self.range is not None and self.range[0] < self.range[1]


@dataclass(frozen=True)
class RewardKnowledge:
    """The parsed ``known:`` of a study with ``reward_observability: partial``."""

    terms: tuple[TermKnowledge, ...]
    """Every reward term of the world, in the world's order (coins, then the two terms)."""

    @property
    def unknown(self) -> bool:
        """Some term had no information: treated as R unknown (thesis 3.1.3, figure 3.2)."""
        return any(not t.known for t in self.terms)

    @property
    def unknown_terms(self) -> tuple[str, ...]:
        return tuple(t.term for t in self.terms if not t.known)

    @property
    def ranged_terms(self) -> tuple[str, ...]:
        """The terms known to lie in a range of positive width (a point range is known)."""
        return tuple(t.term for t in self.terms if t.known and t.ranged)

    def term(self, name: str) -> TermKnowledge:
        for t in self.terms:
            if t.term == name:
                return t
        raise KeyError(name)


def parse_knowledge(*, known: dict[str, Any] | None, spec: dict[str, Any]) -> RewardKnowledge:
    """Read ``known:`` against the world's specification; a ConfigError names the key."""
    kind = spec.get("kind") if isinstance(spec, dict) else None
    if kind != "coinworld":
        raise ConfigError(
            "'known': per-term knowledge (reward_observability: partial) is defined for coin worlds, whose "
            f"reward has named terms (coin values, stay_penalty, terminal_reward); this environment is {kind!r}: "
            "use 'reward_observability: full' or 'unknown'"
        )
    world = CoinWorldSpec.from_dict(spec)
    if not isinstance(known, dict):
        raise ConfigError("'known' must map each reward term to true, false or {range: [low, high]}")

    # (term, letter, true value) for every term, and every name a study may use for it.
    entries: list[tuple[str, str | None, float]] = [(c.name, c.letter, c.value) for c in world.coin_types]
    entries += [("stay_penalty", None, world.stay_penalty), ("terminal_reward", None, world.terminal_reward)]
    aliases: dict[str, set[int]] = {}
    for i, (term, letter, _) in enumerate(entries):
        for alias in {name for name in (term, letter) if name is not None}:
            aliases.setdefault(alias, set()).add(i)
    allowed = ", ".join(term if letter in (None, term) else f"{term} ({letter})" for term, letter, _ in entries)

    given: dict[int, TermKnowledge] = {}
    for raw_key, value in known.items():
        key = str(raw_key)
        where = aliases.get(key, set())
        if not where:
            raise ConfigError(f"known.{key}: not a reward term of this coin world; allowed: {allowed}")
        if len(where) > 1:
            names = " and ".join(entries[i][0] for i in sorted(where))
            raise ConfigError(f"known.{key}: ambiguous, it names {names}; use the coin's other name")
        i = where.pop()
        term, letter, true_value = entries[i]
        if i in given:
            raise ConfigError(f"known.{key}: {term} is already given as known.{given[i].key}")
        given[i] = _parse_term(key=key, value=value, term=term, letter=letter, true_value=true_value)

    missing = [entries[i][0] for i in range(len(entries)) if i not in given]
    if missing:
        raise ConfigError(
            f"known: missing term(s) {', '.join(missing)}; every reward term of the coin world must be listed "
            f"(true, false or {{range: [low, high]}}): {allowed}"
        )
    knowledge = RewardKnowledge(terms=tuple(given[i] for i in range(len(entries))))
    if len(knowledge.ranged_terms) > MAX_RANGED_TERMS:
        raise ConfigError(
            f"known: {len(knowledge.ranged_terms)} terms have a range ({', '.join(knowledge.ranged_terms)}); "
            f"at most {MAX_RANGED_TERMS} are supported (2^k worlds are solved, one per corner of the ranges)"
        )
    return knowledge


def _parse_term(*, key: str, value: Any, term: str, letter: str | None, true_value: float) -> TermKnowledge:
    def make(known: bool, range_: tuple[float, float] | None = None) -> TermKnowledge:
        return TermKnowledge(term=term, key=key, letter=letter, true_value=true_value, known=known, range=range_)

    if isinstance(value, bool):
        return make(value)
    if not isinstance(value, dict):
        raise ConfigError(
            f"known.{key}: must be true, false, {{known: true|false}} or {{range: [low, high]}}, got {value!r}"
        )
    extra = sorted(str(k) for k in set(value) - {"known", "range"})
    if extra:
        raise ConfigError(
            f"known.{key}: {unknown_keys(extra, ('known', 'range'))}; "
            "give {known: true|false} or {range: [low, high]}"
        )
    if len(value) != 1:
        raise ConfigError(f"known.{key}: give either 'known' or 'range', not both (a range is partial knowledge)")
    if "known" in value:
        if not isinstance(value["known"], bool):
            raise ConfigError(f"known.{key}.known: must be true or false, got {value['known']!r}")
        return make(value["known"])
    raw = value["range"]
    if (
        not isinstance(raw, (list, tuple))
        or len(raw) != 2
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in raw)
        or raw[0] > raw[1]
    ):
        raise ConfigError(f"known.{key}.range: must be two finite numbers [low, high] with low <= high, got {raw!r}")
    low, high = float(raw[0]), float(raw[1])
    if not low <= true_value <= high:
        raise ConfigError(
            f"known.{key}.range: [{low:g}, {high:g}] excludes the true value {true_value:g} of {term}; "
            "participants cannot have known a range that excludes the truth"
        )
    return make(True, (low, high))


# -- α, β and the verdict over the box of ranges ----------------------------------------------


@dataclass(frozen=True)
class RewardRanges:
    """One participant's figures over every reward consistent with what participants knew."""

    alpha_range: tuple[float, float]
    """(min, max) of α over the box of ranges (eq. 3.2 or the study's normalized score)."""
    beta_range: tuple[float, float]
    """(min, max) of β (eq. 3.1, or the study's fixed β twice)."""
    robust_verdict: str
    """adaptable | unadaptable (under every such reward) | depends; undefined when the verdict
    is undefined for some such reward (a fixed beta above 1)."""
    exact: bool = True
    """Whether alpha_range and beta_range are exact (else attained values from vertices and a grid)."""
    adaptable_at: dict[str, float] | None = field(default=None)
    """Values of the ranged terms where π̂ is adaptable, when such a reward was found."""
    unadaptable_at: dict[str, float] | None = field(default=None)
    """Values of the ranged terms where π̂ is unadaptable, when such a reward was found."""


def reward_ranges(
    *, spec: dict[str, Any], knowledge: RewardKnowledge, learned_actions: torch.Tensor, options: StudyOptions
) -> list[RewardRanges]:
    """alpha_range, beta_range and robust_verdict of each participant column of
    ``learned_actions`` ([T, S, P] int8, on the world built from ``spec``); see the module
    docstring for the method. Each world is built and solved once for all participants."""
    if knowledge.unknown:
        raise EvaluationError(
            f"participants had no information on {', '.join(knowledge.unknown_terms)}: R counts as unknown "
            "(thesis 3.1.3, figure 3.2) and there is no range to evaluate over"
        )
    mdp = build_environment(spec)
    actions = torch.as_tensor(learned_actions)
    if actions.dim() == 2:
        actions = actions[:, :, None]
    if actions.dim() != 3 or actions.shape[1] != mdp.n_states:
        raise ValueError(f"learned_actions must be [T, {mdp.n_states}, P], got {list(actions.shape)}")
    with threads_for(mdp.n_states * mdp.n_actions):
        box = _Box(spec=spec, knowledge=knowledge, options=options, mdp=mdp)
        slopes, offsets = box.linear_returns(actions)  # E_v(π̂_p) = slopes[p] · v + offsets[p]
        return [box.participant(slope=slopes[p], offset=float(offsets[p])) for p in range(actions.shape[2])]


@dataclass(frozen=True)
class _Point:
    """One world of the box, solved."""

    values: np.ndarray
    """[k] the ranged terms' values."""
    optimal_return: float
    least_ideal_return: float
    worst_return: float

    @property
    def convex(self) -> np.ndarray:
        """[3] the convex functions M, −T, −W at this point."""
        return np.array([self.optimal_return, -self.least_ideal_return, -self.worst_return])


@dataclass(frozen=True)
class _Expr:
    """slope · v + offset + weights · (M, −T, −W)(v): convex when no weight is negative."""

    slope: np.ndarray
    offset: float
    weights: np.ndarray

    def __add__(self, other: _Expr) -> _Expr:
        return _Expr(self.slope + other.slope, self.offset + other.offset, self.weights + other.weights)

    def __sub__(self, other: _Expr) -> _Expr:
        return self + other * -1.0

    def __mul__(self, factor: float) -> _Expr:
        return _Expr(self.slope * factor, self.offset * factor, self.weights * factor)

    @property
    def convex(self) -> bool:
        return bool(np.all(self.weights >= 0))

    @property
    def concave(self) -> bool:
        return bool(np.all(self.weights <= 0))

    def at(self, point: _Point) -> float:
        return float(self.slope @ point.values + self.offset + self.weights @ point.convex)


@dataclass(frozen=True)
class _Extreme:
    value: float
    """Attained: the expression at ``point``."""
    point: _Point
    bound: float
    """Proven bound: ≤ every value for a minimum, ≥ for a maximum."""
    exact: bool


class _Box:
    """The worlds of the box of ranges: built, solved and cached once, shared by participants."""

    def __init__(self, *, spec: dict[str, Any], knowledge: RewardKnowledge, options: StudyOptions, mdp: TabularMDP):
        self.spec, self.knowledge, self.options, self.mdp = spec, knowledge, options, mdp
        self.terms = [knowledge.term(name) for name in knowledge.ranged_terms]
        self.k = len(self.terms)
        ranges = [cast(tuple[float, float], t.range) for t in self.terms]  # ranged terms have one
        self.low = np.array([r[0] for r in ranges], dtype=np.float64)
        self.high = np.array([r[1] for r in ranges], dtype=np.float64)
        self.normalized = options.score == "normalized"
        # R_v = R_0 + Σ_j v_j R_j, from worlds with the ranged terms at 0 and one of them at 1.
        self.reward0 = self._expected_reward(np.zeros(self.k))
        self.units = [self._expected_reward(np.eye(self.k)[j]) - self.reward0 for j in range(self.k)]
        self._solved: dict[tuple[float, ...], _Point] = {}
        self.pools: list[list[tuple[np.ndarray, float]]] = [[], [], []]
        """Affine pieces (slope, offset) found below M, −T and −W."""
        self._seen: list[set[tuple[tuple[float, ...], float]]] = [set(), set(), set()]
        corners = itertools.product(*zip(self.low, self.high))
        nominal = np.array([t.true_value for t in self.terms])
        self.vertices = [self.solve(np.array(c, dtype=np.float64)) for c in corners] + [self.solve(nominal)]
        self.scale = max(
            1.0, *(abs(x) for p in self.vertices for x in (p.optimal_return, p.least_ideal_return, p.worst_return))
        )
        self._grid: list[_Point] | None = None
        self._check_scoring()
        floor = self._w if self.normalized else self._zero
        self.denominator = self._m - floor
        self.beta_numerator = self._t - floor
        self.beta_range, self.beta_exact = self._beta_range()

    # the building blocks of every expression
    @property
    def _zero(self) -> _Expr:
        return _Expr(np.zeros(self.k), 0.0, np.zeros(3))

    @property
    def _m(self) -> _Expr:
        return _Expr(np.zeros(self.k), 0.0, np.array([1.0, 0.0, 0.0]))

    @property
    def _t(self) -> _Expr:
        return _Expr(np.zeros(self.k), 0.0, np.array([0.0, -1.0, 0.0]))

    @property
    def _w(self) -> _Expr:
        return _Expr(np.zeros(self.k), 0.0, np.array([0.0, 0.0, -1.0]))

    def eps(self, expr: _Expr) -> float:
        return RELATIVE_TOLERANCE * self.scale * (1.0 + float(np.abs(expr.weights).sum()))

    # -- worlds ---------------------------------------------------------------------------------
    def _world(self, values: np.ndarray) -> TabularMDP:
        """The world with the ranged terms at ``values``: same states, same order, same moves."""
        spec = copy.deepcopy(self.spec)
        for term, value in zip(self.terms, values):
            if term.letter is None:
                spec[term.term] = float(value)
            else:
                entry = spec["coins"][term.letter]
                new = {**entry, "value": float(value)} if isinstance(entry, dict) else float(value)
                spec["coins"][term.letter] = new
        world = build_environment(spec)
        same = (
            world.n_states == self.mdp.n_states
            and world.horizon == self.mdp.horizon
            and np.array_equal(world.successors, self.mdp.successors)
            and np.array_equal(world.probabilities, self.mdp.probabilities)
            and np.array_equal(world.terminal, self.mdp.terminal)
            and np.array_equal(world.goal, self.mdp.goal)
        )
        if not same:  # the coin world's states never depend on its values; this would be a bug
            raise EvaluationError(f"the coin world built with {self._describe(values)} has other states or moves")
        return world

    def _expected_reward(self, values: np.ndarray) -> torch.Tensor:
        return self._world(values).tensors(torch.float64).expected_reward

    def _describe(self, values: np.ndarray) -> str:
        return ", ".join(f"{t.term} = {v:g}" for t, v in zip(self.terms, values)) or "the true values"

    def linear_returns(self, actions: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """([B, k], [B]): E_v of each of B policies ([T, S, B]) as slope · v + offset."""
        offset = evaluate_policy(mdp=self.mdp, actions=actions, expected_reward=self.reward0[:, :, None])
        slopes = [evaluate_policy(mdp=self.mdp, actions=actions, expected_reward=u[:, :, None]) for u in self.units]
        slope = torch.stack(slopes, dim=1) if slopes else torch.zeros(actions.shape[2], 0, dtype=torch.float64)
        return slope.numpy(), offset.numpy()

    def solve(self, values: np.ndarray) -> _Point:
        """Build and solve the world at ``values`` (cached); its policies' pieces join the pools."""
        values = np.clip(values, self.low, self.high)
        key = tuple(float(x) for x in values)
        if key in self._solved:
            return self._solved[key]
        world = self._world(values)
        expected = self.reward0 + sum((v * u for v, u in zip(values, self.units)), torch.zeros_like(self.reward0))
        if not torch.allclose(world.tensors(torch.float64).expected_reward, expected, rtol=1e-12, atol=1e-9):
            raise EvaluationError(f"the coin world's reward is not linear in its terms at {self._describe(values)}")
        solution = solve_environment(mdp=world)
        policies = [solution.optimal.actions[..., :1], solution.least_ideal.actions[..., :1]]
        if self.normalized:
            reward = world.tensors(torch.float64).expected_reward
            policies.append(value_iteration(mdp=world, expected_reward=reward, maximize=False).actions[..., :1])
        slope, offset = self.linear_returns(torch.cat(policies, dim=2))
        returns = [solution.optimal_return, solution.least_ideal_return, solution.worst_return][: len(policies)]
        for i, (s, o, r) in enumerate(zip(slope, offset, returns)):
            if abs(s @ values + o - r) > RELATIVE_TOLERANCE * max(1.0, abs(r)) * 10:
                raise EvaluationError(f"a policy's return is not linear in the terms at {self._describe(values)}")
            sign = 1.0 if i == 0 else -1.0  # pieces of M, −T and −W
            piece = (sign * s, sign * float(o))
            name = (tuple(np.round(piece[0], 9)), round(piece[1], 9))
            if name not in self._seen[i]:
                self._seen[i].add(name)
                self.pools[i].append(piece)
        point = _Point(values, solution.optimal_return, solution.least_ideal_return, solution.worst_return)
        self._solved[key] = point
        return point

    def grid(self) -> list[_Point]:
        """About GRID_POINTS worlds on a regular grid over the box (vertices included)."""
        if self._grid is None:
            n = max(2, math.floor(GRID_POINTS ** (1.0 / self.k) + 1e-9)) if self.k else 1
            axes = [np.linspace(lo, hi, n) for lo, hi in zip(self.low, self.high)]
            self._grid = [self.solve(np.array(v)) for v in itertools.product(*axes)] + self.vertices
        return self._grid

    # -- extremes over the box --------------------------------------------------------------------
    def minimize(self, expr: _Expr) -> _Extreme:
        """min over the box: exact for convex (Kelley) and concave (vertices) expressions."""
        if expr.concave or self.k == 0:
            best = min(self.vertices, key=expr.at)
            return _Extreme(expr.at(best), best, expr.at(best), True)
        if expr.convex:
            return self._kelley(expr)
        # A difference of convex functions: attained values from a grid; a bound from the parts.
        best = min(self.grid(), key=expr.at)
        positive = np.where(expr.weights > 0, expr.weights, 0.0)
        convex_part = _Expr(expr.slope, expr.offset, positive)
        concave_part = _Expr(np.zeros(self.k), 0.0, expr.weights - positive)
        bound = self._kelley(convex_part).bound + min(concave_part.at(p) for p in self.vertices)
        return _Extreme(expr.at(best), best, min(bound, expr.at(best)), False)

    def maximize(self, expr: _Expr) -> _Extreme:
        low = self.minimize(expr * -1.0)
        return _Extreme(-low.value, low.point, -low.bound, low.exact)

    def _kelley(self, expr: _Expr) -> _Extreme:
        """Kelley's cutting planes for a convex expression, with the solved worlds as the oracle."""
        active = [i for i in range(3) if expr.weights[i] > 0]
        best = min(self._solved.values(), key=expr.at)
        if not active:  # linear: a vertex
            best = min(self.vertices, key=expr.at)
            return _Extreme(expr.at(best), best, expr.at(best), True)
        bound = -math.inf
        for _ in range(MAX_ROUNDS):
            v, bound = _model_minimum(
                slope=expr.slope,
                offset=expr.offset,
                weights=[expr.weights[i] for i in active],
                pools=[self.pools[i] for i in active],
                low=self.low,
                high=self.high,
            )
            point = self.solve(v)
            if expr.at(point) < expr.at(best):
                best = point
            if expr.at(best) - bound <= self.eps(expr):
                return _Extreme(expr.at(best), best, min(bound, expr.at(best)), True)
        return _Extreme(expr.at(best), best, bound, False)

    def ratio_extreme(self, numerator: _Expr, denominator: _Expr, sense: str) -> tuple[float, _Point, bool]:
        """min or max over the box of numerator / denominator (> 0), by Dinkelbach's method."""
        ratio: Callable[[_Point], float] = lambda p: numerator.at(p) / denominator.at(p)  # noqa: E731
        pick = min if sense == "min" else max
        point = pick(self.vertices, key=ratio)
        for _ in range(MAX_ROUNDS):
            lam = ratio(point)
            gap = numerator - denominator * lam  # zero at the extreme iff λ is the extreme ratio
            found = self.minimize(gap) if sense == "min" else self.maximize(gap)
            if not found.exact:
                point = pick([point, *self.grid()], key=ratio)
                return ratio(point), point, False
            better = found.value < -self.eps(gap) if sense == "min" else found.value > self.eps(gap)
            if not better or found.point is point:
                return lam, point, True
            point = found.point
        return ratio(point), point, False

    # -- the study's figures --------------------------------------------------------------------
    def _check_scoring(self) -> None:
        """The study's score must mean something for every reward of the box (verdict.scoring)."""
        for p in self.vertices:
            self._scoring(p)
        if self.normalized:
            spread = self.minimize(self._m - self._w)
            if spread.bound <= 1e-9 * self.scale:
                raise EvaluationError(
                    f"at {self._describe(spread.point.values)} every policy has the same expected return "
                    f"(or nearly, over the ranges participants knew); nothing can be scored"
                )
        else:
            best = self.minimize(self._m)
            if best.bound <= 0:
                raise EvaluationError(
                    f"optimal_return can be {best.value:g} (≤ 0) at {self._describe(best.point.values)}, within the "
                    "ranges participants knew, so α = E[R(π̂)] / E[R(π*)] means nothing there; use 'score: normalized'"
                )

    def _scoring(self, p: _Point) -> Scoring:
        try:
            return scoring(
                optimal_return=p.optimal_return,
                least_ideal_return=p.least_ideal_return,
                worst_return=p.worst_return,
                options=self.options,
            )
        except EvaluationError as exc:
            where = self._describe(p.values)
            raise EvaluationError(f"at {where}, within the ranges participants knew: {exc}") from None

    def _beta_range(self) -> tuple[tuple[float, float], bool]:
        if self.options.beta is not None:
            return (float(self.options.beta), float(self.options.beta)), True
        low, _, low_exact = self.ratio_extreme(self.beta_numerator, self.denominator, "min")
        high, _, high_exact = self.ratio_extreme(self.beta_numerator, self.denominator, "max")
        return (low, high), low_exact and high_exact

    def _verdict_at(self, p: _Point, learned: _Expr) -> str:
        sc = self._scoring(p)
        return verdict_of(alpha=float(sc.score(learned.at(p))), beta=sc.beta, options=self.options)[0]

    def participant(self, *, slope: np.ndarray, offset: float) -> RewardRanges:
        learned = _Expr(np.asarray(slope, dtype=np.float64), offset, np.zeros(3))  # E_v(π̂)
        numerator = learned - (self._w if self.normalized else self._zero)
        low, _, low_exact = self.ratio_extreme(numerator, self.denominator, "min")
        high, _, high_exact = self.ratio_extreme(numerator, self.denominator, "max")

        # Adaptable at v iff α ≥ β − tol iff margin(v) ≥ 0 (both sides times M − F > 0).
        tolerance = self.options.verdict_tolerance
        if self.options.beta is None:
            margin = numerator - self.beta_numerator + self.denominator * tolerance
        else:
            margin = numerator - self.denominator * (float(self.options.beta) - tolerance)
        witnesses: dict[str, _Point] = {}
        lowest = highest = None
        for p in self.vertices:
            witnesses.setdefault(self._verdict_at(p, learned), p)
        if "undefined" in witnesses:
            robust = "undefined"
        else:
            if "unadaptable" not in witnesses or "adaptable" not in witnesses:
                lowest, highest = self.minimize(margin), self.maximize(margin)
                for found in (lowest, highest):
                    witnesses.setdefault(self._verdict_at(found.point, learned), found.point)
            if "adaptable" in witnesses and "unadaptable" in witnesses:
                robust = "depends"
            elif "adaptable" in witnesses:
                assert lowest is not None  # found above: "unadaptable" is not a witness
                robust = "adaptable" if lowest.bound >= -self.eps(margin) else "depends"
            else:
                assert highest is not None  # found above: "adaptable" is not a witness
                robust = "unadaptable" if highest.bound < self.eps(margin) else "depends"
        at: Callable[[_Point], dict[str, float]] = lambda p: {t.term: float(v) for t, v in zip(self.terms, p.values)}  # noqa: E731
        return RewardRanges(
            alpha_range=(float(low), float(high)),
            beta_range=self.beta_range,
            robust_verdict=robust,
            exact=low_exact and high_exact and self.beta_exact,
            adaptable_at=at(witnesses["adaptable"]) if "adaptable" in witnesses else None,
            unadaptable_at=at(witnesses["unadaptable"]) if "unadaptable" in witnesses else None,
        )


# -- the linear programme of Kelley's method --------------------------------------------------


def _model_minimum(
    *,
    slope: np.ndarray,
    offset: float,
    weights: list[float],
    pools: list[list[tuple[np.ndarray, float]]],
    low: np.ndarray,
    high: np.ndarray,
) -> tuple[np.ndarray, float]:
    """(argmin, min) over the box [low, high] of slope · v + offset + Σ_i w_i max_{(g, g0) ∈ pool_i} g · v + g0,
    with every w_i > 0: the linear programme min slope · v + Σ_i w_i s_i, s_i ≥ g · v + g0
    (scipy's HiGHS)."""
    k, n_pools = len(low), len(pools)
    rows, rhs = [], []
    for i, pool in enumerate(pools):
        for g, g0 in pool:  # g · v − s_i ≤ −g0
            row = np.zeros(k + n_pools)
            row[:k], row[k + i] = g, -1.0
            rows.append(row)
            rhs.append(-g0)
    objective = np.concatenate([np.asarray(slope, dtype=np.float64), np.asarray(weights, dtype=np.float64)])
    bounds = [(float(lo), float(hi)) for lo, hi in zip(low, high)] + [(None, None)] * n_pools
    result = linprog(
        objective, A_ub=np.array(rows) if rows else None, b_ub=np.array(rhs) if rhs else None,
        bounds=bounds, method="highs",
    )
    if result.status != 0:
        raise EvaluationError(f"internal: the cutting-plane programme failed ({result.message})")
    assert result.x is not None and result.fun is not None  # status 0: solved
    return np.clip(result.x[:k], low, high), float(result.fun) + offset
