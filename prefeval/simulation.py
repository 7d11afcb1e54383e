"""Simulated participants whose true verdict is known (thesis 3.1).

Thesis 3.1 models a participant as acting on an intermediate reward R̄, derived from the true
reward R, in which values the participant thinks differ too little to matter are equal (a tie),
and preference breaks those ties: R̄ ──preference──► R̂. A simulated participant (a *teacher*)
makes that model executable. Its own reward is known exactly, so the α an evaluation should
give it and the verdict it deserves are known before any IRL runs, and an evaluation can be
checked against them.

α (eq. 3.2) is defined on π̂, the policy optimal under the *learned* reward, not on the
demonstrations. A correct learner recovers the teacher's own reward (up to what the data
decide), so the truth is the α of the policy optimal under the teacher's own reward:

- ``expected_alpha``: that α; ``expected_verdict``: its verdict (``verdict_of`` with β).
  - optimal, boltzmann, noisy: their reward is R, so the truth is π*'s α (1: every
    R-optimal policy has the same return), adaptable whenever β ≤ 1. The noise of a
    Boltzmann or noisy teacher is execution, not preference; a greedy π̂ removes it.
  - thesis: R̄ with the preference; their policy is already the deterministic optimum of R̄
    and then the preference bonus, so the truth is the α of that policy.
  - quits: their behaviour (π* until ``coins`` coins are back at base, then Stay) is not
    optimal under R, so their own reward is read as R truncated there: after that point
    nothing pays or costs (no coin, no completion reward, no Stay penalty). The behaviour is
    an optimal policy of that reward (where π*'s first coins are the most valuable ones
    within reach, as on every map here), so the truth is the α of the behaviour: the
    thesis's unadaptable P02.
- ``behaviour_alpha``: the α of the teacher's behaviour policy itself (stochastic for
  boltzmann and noisy), exact; what its demonstrations are worth under R on average.

Teacher kinds:

- ``optimal``: π* under R, each tie (thesis 3.1.1, case 2a) broken by one random choice among
  the optimal actions at each (t, s), fixed for the participant.
- ``thesis`` (coin worlds): the thesis's R̄ (3.1, 3.3.1). Coin values within ``threshold`` of
  each other, chained, are one value, their mean: new ties (case 2b). ``prefer`` (coin names,
  most preferred first) breaks the ties of R̄ and only those, lexicographically: first the
  R̄-optimal actions (value iteration under R̄, every optimal action kept), then among them the
  ones that maximise a preference bonus paid on collecting a coin, weighted so that one more
  of a preferred coin outweighs any number of less preferred ones. Remaining ties: the lowest
  action index.
- ``boltzmann``: soft-optimal under R, π_t(a | s) ∝ exp(rationality · Q*_t(s, a)).
- ``noisy``: π* with probability 1 − ``mistake_rate``, else a uniformly random action; each
  trajectory is dropped with probability ``skip_rate`` (not submitted, as in B-Pref), keeping
  at least one.
- ``quits`` (coin worlds): π* until ``coins`` coins are collected and brought back to base,
  then Stay (the thesis's unadaptable participant of 3.3.2: Down, Up, Stay, Stay).

A teacher with ``comparisons: N`` also answers N pairwise comparisons (Christiano et al. 2017):
pairs drawn uniformly from the candidate pool that suggestions start from (``candidate_pool``:
rollouts of π*, ties at random, of π̃ and of random policies), each labelled by the teacher's
own reward: R for optimal, boltzmann and noisy teachers, R̄ and then the preference bonus for
thesis teachers (lexicographic, as their policy). ``equal`` when the returns differ by less
than ``tie_margin``; otherwise, with ``rationality``, ``a`` with the Bradley–Terry probability
σ(rationality · (G(a) − G(b))), without it the better one; a noisy teacher answers uniformly at
random with probability ``mistake_rate``. ``demonstrations: 0`` gives comparisons only; a quits
teacher has no reward to compare by and takes none.

Every expectation is exact (``evaluate_policy`` over the teacher's policy, stochastic ones
included; π*'s return from ``solve_environment``); only the demonstrations and comparisons
are sampled, from the teacher's policy and the MDP's transitions, seeded per (seed, teacher
entry, participant). A participant's id carries the seed (``participant_id``), so that the sets
of two seeds submitted to one study are two sets of participants, never one participant's
resubmission.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from prefeval.demonstrations import RawDemonstrationSet, Trajectory, true_return
from prefeval.environments import build_environment
from prefeval.environments.coinworld import (
    CoinType,
    CoinWorldSpec,
    CoinWorldStates,
    build_coinworld,
    coinworld_states,
)
from prefeval.errors import ConfigError, SpecError, unknown_keys
from prefeval.mdp import TabularMDP
from prefeval.planning import TIE_TOLERANCE, completion_probabilities, evaluate_policy, value_iteration
from prefeval.rewards import expected_reward
from prefeval.solution import EnvironmentSolution, solve_environment
from prefeval.threads import threads_for
from prefeval.verdict import PROBABILITY_TOLERANCE, StudyOptions, scoring, verdict_of

TEACHER_KINDS = ("optimal", "thesis", "boltzmann", "noisy", "quits")
COIN_WORLD_KINDS = ("thesis", "quits")
"""Teachers whose model needs a coin world (coin values, collected coins, the base)."""
REWARD_R_KINDS = ("optimal", "boltzmann", "noisy")
"""Teachers whose own reward is R: the truth is π*'s α, whatever noise their behaviour has."""
COMMON_KEYS = ("kind", "participants", "demonstrations", "name", "max_steps", "comparisons", "tie_margin")
COMPARISON_KEYS = ("rationality",)
"""Keys every kind but quits takes when it answers comparisons (boltzmann's own rationality too)."""
DEFAULT_TIE_MARGIN = 1e-6
EXPLORATION_RATES = (0.25, 0.5)
"""Candidate pools also roll out π* taking a uniformly random action at these rates."""
KIND_KEYS: dict[str, tuple[str, ...]] = {
    "optimal": (),
    "thesis": ("threshold", "prefer"),
    "boltzmann": ("rationality",),
    "noisy": ("mistake_rate", "skip_rate"),
    "quits": ("coins",),
}
REQUIRED_KEYS: dict[str, tuple[str, ...]] = {"boltzmann": ("rationality",), "quits": ("coins",)}
MAX_STEPS_WEIGHT = 0.01
"""Without a horizon and without ``max_steps``, a trajectory runs until γ^t falls below this."""


# -- teachers -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Teacher:
    """One entry of a teachers file: ``participants`` simulated participants of one kind."""

    kind: str
    """optimal | thesis | boltzmann | noisy | quits."""
    participants: int
    demonstrations: int
    """Trajectories per demonstration set (before ``skip_rate`` drops any)."""
    prefix: str
    """Participant ids are ``s{seed}-{prefix}-{number}`` (``participant_id``)."""
    entry: int
    """1-based position of the entry in the file (for messages)."""
    options: dict[str, Any] = field(default_factory=dict)
    """The kind's options as given (recorded in each set's metadata)."""
    max_steps: int | None = None
    """Trajectory length without a horizon; None: until γ^t < MAX_STEPS_WEIGHT."""
    threshold: float = 0.0
    prefer: tuple[str, ...] = ()
    rationality: float = 1.0
    mistake_rate: float = 0.0
    skip_rate: float = 0.0
    coins: int = 0
    comparisons: int = 0
    """Pairwise comparisons per set."""
    tie_margin: float = DEFAULT_TIE_MARGIN
    """Returns closer than this are answered ``equal``."""
    noisy_comparisons: bool = False
    """``rationality`` was given: answers follow Bradley–Terry with it; else the better one."""

    @property
    def where(self) -> str:
        return f"teachers entry {self.entry} ({self.kind})"


def parse_teachers(*, data: Any) -> tuple[Teacher, ...]:
    """Check a teachers file's content (a list of entries); every error names the entry and key."""
    if not isinstance(data, list) or not data:
        raise ConfigError(
            "teachers: the file must hold a non-empty list of entries, "
            "each with 'kind', 'participants', 'demonstrations'"
        )
    kinds = [entry.get("kind") if isinstance(entry, dict) else None for entry in data]
    teachers = [_teacher(entry, i, kinds) for i, entry in enumerate(data, start=1)]
    owner: dict[str, int] = {}
    for t in teachers:
        if t.prefix in owner:
            raise ConfigError(
                f"{t.where}: participant ids '{t.prefix}-…' are already used by entry {owner[t.prefix]}; "
                "give a different 'name'"
            )
        owner[t.prefix] = t.entry
    return tuple(teachers)


def _teacher(entry: Any, index: int, kinds: list[Any]) -> Teacher:
    if not isinstance(entry, dict):
        raise ConfigError(f"teachers entry {index}: must be a mapping with 'kind', 'participants' and 'demonstrations'")
    kind = entry.get("kind")
    if kind not in TEACHER_KINDS:
        raise ConfigError(f"teachers entry {index}: 'kind' must be one of {', '.join(TEACHER_KINDS)}, got {kind!r}")
    where = f"teachers entry {index} ({kind})"
    allowed = COMMON_KEYS + KIND_KEYS[kind]
    if entry.get("comparisons") and kind != "quits":
        allowed += tuple(k for k in COMPARISON_KEYS if k not in allowed)
    unknown = sorted(set(entry) - set(allowed), key=str)
    if unknown:
        raise ConfigError(
            f"{where}: {unknown_keys(unknown, allowed)}; a {kind} teacher takes {', '.join(allowed)}"
        )
    missing = [k for k in ("participants", "demonstrations", *REQUIRED_KEYS.get(kind, ())) if k not in entry]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(map(repr, missing))}")

    def integer(key: str, minimum: int) -> int:
        value = entry[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise ConfigError(f"{where}: {key!r} must be an integer >= {minimum}, got {value!r}")
        return value

    def number(key: str, low: float, high: float = math.inf) -> float:
        value = entry[key]
        if not _is_number(value) or not math.isfinite(value) or not low <= value <= high:
            span = f"in [{low:g}, {high:g}]" if math.isfinite(high) else f">= {low:g}"
            raise ConfigError(f"{where}: {key!r} must be a number {span}, got {value!r}")
        return float(value)

    fields: dict[str, Any] = {
        "participants": integer("participants", 1),
        "demonstrations": integer("demonstrations", 0),
    }
    if "comparisons" in entry:
        fields["comparisons"] = integer("comparisons", 0)
        if fields["comparisons"] and kind == "quits":
            raise ConfigError(f"{where}: a quits teacher has no reward to compare by; 'comparisons' must be 0")
    if fields["demonstrations"] + fields.get("comparisons", 0) == 0:
        raise ConfigError(f"{where}: 'demonstrations' and 'comparisons' are both 0: nothing to simulate")
    if "tie_margin" in entry:
        fields["tie_margin"] = number("tie_margin", 0.0)
    fields["noisy_comparisons"] = "rationality" in entry
    if "max_steps" in entry:
        fields["max_steps"] = integer("max_steps", 1)
    if "name" in entry:
        name = entry["name"]
        if not isinstance(name, str) or not name.strip() or name != name.strip():
            raise ConfigError(f"{where}: 'name' must be a non-empty string without surrounding spaces, got {name!r}")
        prefix = name
    else:  # the kind, numbered by entry when several entries share it
        prefix = kind if kinds.count(kind) == 1 else f"{kind}{index}"
    if "threshold" in entry:
        fields["threshold"] = number("threshold", 0.0)
    if "prefer" in entry:
        prefer = entry["prefer"]
        if (
            not isinstance(prefer, list)
            or not prefer
            or not all(isinstance(p, str) and p for p in prefer)
            or len(set(prefer)) != len(prefer)
        ):
            raise ConfigError(f"{where}: 'prefer' must be a non-empty list of distinct coin names, got {prefer!r}")
        fields["prefer"] = tuple(prefer)
    if "rationality" in entry:
        fields["rationality"] = number("rationality", 0.0)
    for key in ("mistake_rate", "skip_rate"):
        if key in entry:
            fields[key] = number(key, 0.0, 1.0)
    if "coins" in entry:
        fields["coins"] = integer("coins", 0)
    options = {k: entry[k] for k in (*KIND_KEYS[kind], *COMPARISON_KEYS, "tie_margin") if k in entry}
    return Teacher(kind=kind, prefix=prefix, entry=index, options=options, **fields)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_teachers(*, teachers: Sequence[Teacher], mdp: TabularMDP, coinworld: CoinWorldSpec | None) -> None:
    """Refuse teachers that do not apply to this world, naming the entry."""
    for t in teachers:
        if t.kind in COIN_WORLD_KINDS and coinworld is None:
            raise ConfigError(f"{t.where}: this teacher needs a coin world (kind: coinworld); {mdp.name!r} is not one")
        if t.max_steps is not None and mdp.finite_horizon:
            raise ConfigError(
                f"{t.where}: 'max_steps' is for worlds without a horizon; {mdp.name!r} has horizon {mdp.horizon}"
            )
        if t.prefer:
            assert coinworld is not None  # 'prefer' is a thesis teacher's, checked just above
            names = [c.name for c in coinworld.coin_types]
            unknown = [p for p in t.prefer if p not in names]
            if unknown:
                raise ConfigError(
                    f"{t.where}: 'prefer' names unknown coin(s) {', '.join(map(repr, unknown))}; "
                    f"the coins are {', '.join(names)}"
                )


# -- the thesis's intermediate reward R̄ (3.1) ------------------------------------------------------
def intermediate_values(*, values: Sequence[float], threshold: float) -> list[float]:
    """R̄'s coin values: values within ``threshold`` of each other, chained, become their mean.

    Sorted, a new group starts where the gap to the previous value exceeds the threshold, so
    5, 10 and 25 with threshold 15 are one group (13.33…), and with threshold 10 two (7.5, 25).
    """
    order = sorted(range(len(values)), key=lambda i: values[i])
    groups: list[list[int]] = []
    for i in order:
        if groups and values[i] - values[groups[-1][-1]] <= threshold:
            groups[-1].append(i)
        else:
            groups.append([i])
    out = [0.0] * len(values)
    for group in groups:
        mean = sum(values[i] for i in group) / len(group)
        for i in group:
            out[i] = mean
    return out


def preference_weights(*, coinworld: CoinWorldSpec, prefer: Sequence[str]) -> dict[str, int]:
    """Lexicographic bonus per coin name: one more of a preferred coin beats any number of the
    less preferred ones (w_last = 1, w_i = 1 + Σ_{j > i} w_j · most_j); others get 0.

    most_j is how many coins of type j one episode can collect (on the map, at most n_coins).
    """
    grid = "".join(coinworld.grid)
    n_coins = (
        coinworld.n_coins if coinworld.n_coins is not None else sum(grid.count(c.letter) for c in coinworld.coin_types)
    )
    most = {c.name: min(grid.count(c.letter), n_coins) for c in coinworld.coin_types}
    weights = {c.name: 0 for c in coinworld.coin_types}
    below = 0
    for name in reversed(prefer):
        weights[name] = below + 1
        below += weights[name] * most[name]
    return weights


def _rebuilt(mdp: TabularMDP, coinworld: CoinWorldSpec, values: Sequence[float], **changes: Any) -> TabularMDP:
    """The same coin world with other coin values (and ``changes``), checked to have the same
    states, successors and transitions as ``mdp``: only the reward may differ."""
    coin_types = tuple(CoinType(c.letter, c.name, float(v)) for c, v in zip(coinworld.coin_types, values))
    other = build_coinworld(dataclasses.replace(coinworld, coin_types=coin_types, **changes))
    same = (
        other.n_states == mdp.n_states
        and np.array_equal(other.successors, mdp.successors)
        and np.array_equal(other.probabilities, mdp.probabilities)
        and np.array_equal(other.terminal, mdp.terminal)
        and other.horizon == mdp.horizon
    )
    if not same:
        raise SpecError(
            f"coinworld {coinworld.name!r}: the re-valued world does not have the same states as the true one"
        )
    return other


def thesis_actions(
    *, mdp: TabularMDP, coinworld: CoinWorldSpec, threshold: float, prefer: Sequence[str]
) -> torch.Tensor:
    """[T, S] the thesis participant's policy: optimal under R̄, ties of R̄ broken by ``prefer``
    lexicographically and exactly, then by the lowest action index."""
    values = [c.value for c in coinworld.coin_types]
    bar = _rebuilt(mdp, coinworld, intermediate_values(values=values, threshold=threshold))
    under_bar = value_iteration(mdp=mdp, expected_reward=bar.tensors(torch.float64).expected_reward, keep_best=True)
    if not prefer:
        return under_bar.actions[..., 0]
    weights = preference_weights(coinworld=coinworld, prefer=prefer)
    bonus_world = _rebuilt(
        mdp, coinworld, [weights[c.name] for c in coinworld.coin_types], stay_penalty=0.0, terminal_reward=0.0
    )
    bonus = bonus_world.tensors(torch.float64).expected_reward
    # Integer bonuses are compared exactly only while value_iteration's tie tolerance is below 1/2.
    largest = float(bonus.max()) * (mdp.horizon or 1)
    if largest * TIE_TOLERANCE >= 0.5:
        raise ConfigError(f"'prefer' over {len(prefer)} coins needs bonuses too large to compare exactly ({largest:g})")
    # Only R̄'s optimal actions are allowed, so the bonus decides only between what R̄ rates equal.
    assert under_bar.best is not None  # keep_best
    return value_iteration(mdp=mdp, expected_reward=bonus, allowed=under_bar.best[..., 0]).actions[..., 0]


# -- policies -----------------------------------------------------------------------------------
def random_optimal_actions(*, best: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """[T, S] one uniformly random optimal action per (t, s), from ``best`` [T, S, A] bool."""
    keys = rng.random(tuple(best.shape))
    keys[~best.numpy()] = -1.0
    return torch.as_tensor(keys.argmax(axis=-1))


def optimal_q(*, mdp: TabularMDP) -> torch.Tensor:
    """Q*_t(s, a) [T, S, A] under R by exact backward induction (T = 1: stationary, converged)."""
    tensors = mdp.tensors(torch.float64)
    reward = tensors.expected_reward[:, :, None]
    if mdp.horizon is None:
        values = value_iteration(mdp=mdp, expected_reward=reward).values
        return (reward + mdp.discount * tensors.expected_next(values))[None, :, :, 0]
    q = torch.empty(mdp.horizon, mdp.n_states, mdp.n_actions, dtype=torch.float64)
    values = torch.zeros(mdp.n_states, 1, dtype=torch.float64)
    for t in reversed(range(mdp.horizon)):
        step = reward + mdp.discount * tensors.expected_next(values)  # [S, A, 1]
        q[t] = step[:, :, 0]
        values = step.max(dim=1).values
    return q


def boltzmann_policy(*, mdp: TabularMDP, rationality: float) -> torch.Tensor:
    """π_t(a | s) ∝ exp(rationality · Q*_t(s, a)), [T, S, A]."""
    return torch.softmax(rationality * optimal_q(mdp=mdp), dim=-1)


def _one_hot(actions: torch.Tensor, n_actions: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(actions.long(), n_actions).to(torch.float64)


@dataclass(frozen=True)
class TeacherPolicy:
    """How one simulated participant acts."""

    policy: torch.Tensor
    """[T, S, A] float64 π_t(a | s); T = horizon, or 1 (stationary)."""
    intermediate_reward: dict[str, float] | None = None
    """R̄'s coin values by coin name (``thesis`` teachers)."""


class _Policies:
    """Teacher policies of one world; the ones that are the same for every participant of an
    entry (thesis, boltzmann) are computed once."""

    def __init__(self, mdp: TabularMDP, solution: EnvironmentSolution, coinworld: CoinWorldSpec | None):
        self.mdp, self.solution, self.coinworld = mdp, solution, coinworld
        self._shared: dict[int, TeacherPolicy] = {}
        self._states: CoinWorldStates | None = None

    def of(self, teacher: Teacher, rng: np.random.Generator) -> TeacherPolicy:
        mdp = self.mdp
        if teacher.kind in ("thesis", "boltzmann"):
            if teacher.entry not in self._shared:
                self._shared[teacher.entry] = self._shared_policy(teacher)
            return self._shared[teacher.entry]
        assert self.solution.optimal.best is not None  # solve_environment keeps it
        actions = random_optimal_actions(best=self.solution.optimal.best[..., 0], rng=rng)  # π*, ties at random
        if teacher.kind == "quits":
            assert self.coinworld is not None  # check_teachers: a coin-world kind
            if self._states is None:
                self._states = coinworld_states(self.coinworld)
            states = self._states
            quit_ = torch.as_tensor((states.collected >= teacher.coins) & ~states.in_hand & ~states.done)
            actions = torch.where(quit_[None], mdp.action_index("Stay"), actions)
        policy = _one_hot(actions, mdp.n_actions)
        if teacher.kind == "noisy":
            policy = (1.0 - teacher.mistake_rate) * policy + teacher.mistake_rate / mdp.n_actions
        return TeacherPolicy(policy=policy)

    def _shared_policy(self, teacher: Teacher) -> TeacherPolicy:
        if teacher.kind == "boltzmann":
            return TeacherPolicy(policy=boltzmann_policy(mdp=self.mdp, rationality=teacher.rationality))
        cw = self.coinworld
        assert cw is not None  # check_teachers: a coin-world kind
        actions = thesis_actions(mdp=self.mdp, coinworld=cw, threshold=teacher.threshold, prefer=teacher.prefer)
        values = intermediate_values(values=[c.value for c in cw.coin_types], threshold=teacher.threshold)
        return TeacherPolicy(
            policy=_one_hot(actions, self.mdp.n_actions),
            intermediate_reward={c.name: v for c, v in zip(cw.coin_types, values)},
        )


# -- sampling -----------------------------------------------------------------------------------
def _draw(rng: np.random.Generator, probabilities: np.ndarray, rows: int | None = None) -> np.ndarray:
    """One index per row of ``probabilities`` [N, K] (rows sum to 1, or 0 for unused rows);
    ``rows`` draws that many from a single row [1, K]."""
    u = rng.random(len(probabilities) if rows is None else rows)
    if rows is None:
        index = (np.cumsum(probabilities, axis=1) < u[:, None]).sum(axis=1)
    else:  # the same count of cumulative values below u, without an [N, K] array
        index = np.searchsorted(np.cumsum(probabilities[0]), u, side="left")
    last_possible = probabilities.shape[1] - 1 - np.argmax(probabilities[:, ::-1] > 0, axis=1)
    drawn: np.ndarray = np.minimum(index, last_possible)  # rounding of the cumulative sum never picks p = 0
    return drawn


def trajectory_steps(*, mdp: TabularMDP, max_steps: int | None = None) -> int:
    """Steps of a sampled trajectory: the horizon, else ``max_steps``, else until γ^t < 1%."""
    if mdp.horizon is not None:
        return mdp.horizon
    if max_steps is not None:
        return max_steps
    if mdp.discount <= 0:
        return 1
    return max(1, math.ceil(math.log(MAX_STEPS_WEIGHT) / math.log(mdp.discount)))


def sample_trajectories(
    *, mdp: TabularMDP, policy: torch.Tensor, n: int, rng: np.random.Generator, max_steps: int | None = None
) -> list[Trajectory]:
    """``n`` trajectories of ``policy`` [T, S, A] from the start distribution, through the MDP's
    transitions (slip included), until a terminal state or the horizon (``max_steps`` without one)."""
    n_steps = trajectory_steps(mdp=mdp, max_steps=max_steps)
    table = policy.numpy()
    state = _draw(rng, mdp.start[None], rows=n)
    states = np.empty((n, n_steps + 1), dtype=np.int64)
    actions = np.empty((n, n_steps), dtype=np.int64)
    length = np.full(n, n_steps, dtype=np.int64)
    states[:, 0] = state
    live = ~mdp.terminal[state]
    length[~live] = 0
    for t in range(n_steps):  # every trajectory at once
        action = _draw(rng, table[min(t, len(table) - 1), state])
        slot = _draw(rng, mdp.probabilities[state, action])
        state = np.where(live, mdp.successors[state, slot], state)
        actions[:, t], states[:, t + 1] = action, state
        ended = live & mdp.terminal[state]
        length[ended] = t + 1
        live &= ~ended
    return [
        Trajectory(states=states[i, : length[i] + 1].copy(), actions=actions[i, : length[i]].copy()) for i in range(n)
    ]


def trajectory_json(*, mdp: TabularMDP, trajectory: Trajectory) -> dict[str, Any]:
    """The submitted form: action names where the world is deterministic with one start state
    (they say where it went), else the state indices with the actions."""
    names = [mdp.action_names[a] for a in trajectory.actions]
    if mdp.deterministic and np.count_nonzero(mdp.start) == 1:
        return {"actions": names}
    return {"states": [int(s) for s in trajectory.states], "actions": names}


# -- comparisons --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    """A trajectory that may be shown in a comparison, and the policy it is a rollout of."""

    source: str
    """optimal | optimal+ε (π* with random actions at rate ε) | least_ideal | learned | member-k | random."""
    trajectory: Trajectory


def candidate_pool(
    *,
    mdp: TabularMDP,
    solution: EnvironmentSolution,
    rng: np.random.Generator,
    rewards: Mapping[str, np.ndarray] | None = None,
    rollouts: int = 8,
    random_rollouts: int = 16,
    max_steps: int | None = None,
) -> list[Candidate]:
    """Distinct trajectories to compare: rollouts of π* (every tie at random, so each way through
    a tie of R shows up), of π* with random actions (``EXPLORATION_RATES``), of π̃, of the
    optimal policy of each learned reward in ``rewards`` (name -> [S], [S, A] or [S, A, U], all of
    one shape: π̂, the ensemble's members)
    and of the uniformly random policy; the first source of a trajectory is kept."""
    assert solution.optimal.best is not None  # solve_environment keeps it
    best = solution.optimal.best[..., 0].to(torch.float64)
    policies: list[tuple[str, torch.Tensor, int]] = [
        ("optimal", best / best.sum(dim=-1, keepdim=True), rollouts),
        ("least_ideal", _one_hot(solution.least_ideal.actions[..., 0], mdp.n_actions), rollouts),
    ]
    if rewards:
        names = list(rewards)
        stacked = torch.as_tensor(np.stack([rewards[n] for n in names], axis=-1), dtype=torch.float64)
        expected = expected_reward(mdp=mdp, reward=stacked)
        actions = value_iteration(mdp=mdp, expected_reward=expected).actions  # [T, S, B]
        policies += [(n, _one_hot(actions[..., i], mdp.n_actions), rollouts) for i, n in enumerate(names)]
    uniform = torch.full((1, mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions, dtype=torch.float64)
    # π* with random actions: near-optimal trajectories that differ from π*'s in a few places,
    # which a uniformly random walk in a larger world almost never is.
    for rate in EXPLORATION_RATES:
        policies.append((f"optimal+{rate:g}", (1.0 - rate) * policies[0][1] + rate * uniform, rollouts))
    policies.append(("random", uniform, random_rollouts))
    pool: dict[bytes, Candidate] = {}
    for source, policy, n in policies:
        for t in sample_trajectories(mdp=mdp, policy=policy, n=n, rng=rng, max_steps=max_steps):
            if len(t):
                pool.setdefault(t.states.tobytes() + b"|" + t.actions.tobytes(), Candidate(source, t))
    return list(pool.values())


def answer_worlds(*, mdp: TabularMDP, teacher: Teacher, coinworld: CoinWorldSpec | None) -> tuple[TabularMDP, ...]:
    """The rewards a teacher compares by, most important first: R; for thesis teachers R̄, then
    the preference bonus (the lexicographic order its policy follows)."""
    if teacher.kind != "thesis":
        return (mdp,)
    assert coinworld is not None  # check_teachers: a coin-world kind
    values = intermediate_values(values=[c.value for c in coinworld.coin_types], threshold=teacher.threshold)
    worlds = [_rebuilt(mdp, coinworld, values)]
    if teacher.prefer:
        weights = preference_weights(coinworld=coinworld, prefer=teacher.prefer)
        worlds.append(_rebuilt(
            mdp, coinworld, [weights[c.name] for c in coinworld.coin_types], stay_penalty=0.0, terminal_reward=0.0
        ))
    return tuple(worlds)


def simulate_comparisons(
    *, teacher: Teacher, worlds: Sequence[TabularMDP], pool: Sequence[Candidate], n: int, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """``n`` answers on pairs drawn uniformly from ``pool``, in the submitted form (``trajectory_json``)."""
    if len(pool) < 2:
        raise ConfigError(f"{teacher.where}: the world has fewer than two distinct trajectories to compare")
    first = rng.integers(len(pool), size=n)
    second = (first + rng.integers(1, len(pool), size=n)) % len(pool)  # never the same trajectory
    pairs = [(pool[i].trajectory, pool[j].trajectory) for i, j in zip(first.tolist(), second.tolist())]
    answers = answer_pairs(teacher=teacher, worlds=worlds, pairs=pairs, rng=rng)
    mdp = worlds[0]
    return [
        {"a": trajectory_json(mdp=mdp, trajectory=a), "b": trajectory_json(mdp=mdp, trajectory=b), "preferred": answer}
        for (a, b), answer in zip(pairs, answers)
    ]


def answer_pairs(
    *,
    teacher: Teacher,
    worlds: Sequence[TabularMDP],
    pairs: Sequence[tuple[Trajectory, Trajectory]],
    rng: np.random.Generator,
) -> list[str]:
    """The teacher's answer (a | b | equal) on each pair: lexicographically over the returns under
    ``worlds`` (``answer_worlds``), ``equal`` where none differs by ``tie_margin``, with its noise."""
    n = len(pairs)
    returns = np.array([[[true_return(w, t) for w in worlds] for t in pair] for pair in pairs]).reshape(n, 2, -1)
    difference = returns[:, 0] - returns[:, 1]  # [n, levels]
    decides = np.abs(difference) >= teacher.tie_margin
    level = np.argmax(decides, axis=1)
    decided = decides.any(axis=1)
    margin = difference[np.arange(n), level]
    if teacher.noisy_comparisons:
        with np.errstate(over="ignore"):
            prefer_a = rng.random(n) < 1.0 / (1.0 + np.exp(-teacher.rationality * margin))
    else:
        prefer_a = margin > 0
    preferred = np.where(decided, np.where(prefer_a, "a", "b"), "equal")
    if teacher.kind == "noisy" and teacher.mistake_rate > 0:
        mistaken = rng.random(n) < teacher.mistake_rate
        preferred = np.where(mistaken, np.where(rng.random(n) < 0.5, "a", "b"), preferred)
    return [str(p) for p in preferred.tolist()]


# -- the whole simulation -----------------------------------------------------------------------
def participant_id(seed: int, prefix: str, number: int, width: int = 2) -> str:
    """``s{seed}-{prefix}-{number}``: the seed in the id, since the same teachers file with
    another seed makes other participants (a study keeps one current set per id)."""
    return f"s{seed}-{prefix}-{number:0{width}d}"


@dataclass(frozen=True)
class Simulation:
    """Simulated demonstration sets and the world they were made on."""

    mdp: TabularMDP
    solution: EnvironmentSolution
    sets: tuple[RawDemonstrationSet, ...]
    """One per participant, in the teachers file's order; ``metadata`` carries ``teacher``, its
    options, ``expected_alpha`` and ``expected_verdict`` (the policy optimal under the
    teacher's own reward) and ``behaviour_alpha`` (the teacher's own policy)."""


def simulate(
    *,
    spec: Mapping[str, Any],
    teachers: Sequence[Teacher],
    seed: int,
    options: StudyOptions = StudyOptions(),
    mdp: TabularMDP | None = None,
    solution: EnvironmentSolution | None = None,
    progress: Callable[[int], None] | None = None,
) -> Simulation:
    """Simulate every teacher entry's participants on the environment ``spec``.

    ``mdp`` and ``solution`` may be given when already built from ``spec``. ``options`` sets
    the score mode, a fixed β and the verdict's tolerance (``prefeval.verdict``). ``progress``
    is called with the number of participants simulated so far, after each one.
    """
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"the seed must be an integer >= 0, got {seed!r}")
    mdp = mdp if mdp is not None else build_environment(dict(spec))
    coinworld = CoinWorldSpec.from_dict(dict(spec)) if spec.get("kind") == "coinworld" else None
    check_teachers(teachers=teachers, mdp=mdp, coinworld=coinworld)
    with threads_for(mdp.n_states * mdp.n_actions):
        solution = solution if solution is not None else solve_environment(mdp=mdp)
        score = scoring(
            optimal_return=solution.optimal_return,
            least_ideal_return=solution.least_ideal_return,
            worst_return=solution.worst_return,
            options=options,
        )
        policies = _Policies(mdp, solution, coinworld)
        worlds: dict[int, tuple[TabularMDP, ...]] = {}
        sets = []
        for teacher in teachers:
            width = max(2, len(str(teacher.participants)))
            for p in range(teacher.participants):
                rng = np.random.default_rng(np.random.SeedSequence([seed, teacher.entry, p]))
                acting = policies.of(teacher, rng)
                behaviour_alpha = float(score.score(float(evaluate_policy(mdp=mdp, policy=acting.policy)[0])))
                # The truth is the α of the policy optimal under the teacher's own reward.
                own_optimum = teacher.kind in REWARD_R_KINDS
                alpha = float(score.score(solution.optimal_return)) if own_optimum else behaviour_alpha
                # π* completes as the study requires by construction; a thesis or quits teacher's own
                # optimum is its behaviour, which may not.
                completes = own_optimum or float(
                    completion_probabilities(mdp=mdp, policy=acting.policy)[0]
                ) >= solution.completion_threshold - PROBABILITY_TOLERANCE
                verdict, _ = verdict_of(alpha=alpha, beta=score.beta, options=options, completes=completes)
                trajectories = sample_trajectories(
                    mdp=mdp, policy=acting.policy, n=teacher.demonstrations, rng=rng, max_steps=teacher.max_steps
                ) if teacher.demonstrations else []
                if teacher.skip_rate > 0 and trajectories:
                    kept = rng.random(len(trajectories)) >= teacher.skip_rate
                    if not kept.any():
                        kept[rng.integers(len(trajectories))] = True
                    trajectories = [t for t, keep in zip(trajectories, kept) if keep]
                metadata: dict[str, Any] = {"teacher": teacher.kind, **teacher.options}
                if acting.intermediate_reward is not None:
                    metadata["intermediate_reward"] = acting.intermediate_reward
                metadata.update(expected_alpha=alpha, expected_verdict=verdict, behaviour_alpha=behaviour_alpha)
                comparisons: list[dict[str, Any]] = []
                if teacher.comparisons:
                    if teacher.entry not in worlds:
                        worlds[teacher.entry] = answer_worlds(mdp=mdp, teacher=teacher, coinworld=coinworld)
                    pool = candidate_pool(mdp=mdp, solution=solution, rng=rng, max_steps=teacher.max_steps)
                    comparisons = simulate_comparisons(
                        teacher=teacher, worlds=worlds[teacher.entry], pool=pool, n=teacher.comparisons, rng=rng
                    )
                sets.append(
                    RawDemonstrationSet(
                        participant=participant_id(seed, teacher.prefix, p + 1, width),
                        trajectories=tuple(trajectory_json(mdp=mdp, trajectory=t) for t in trajectories),
                        metadata=metadata,
                        comparisons=tuple(comparisons),
                    )
                )
                if progress is not None:
                    progress(len(sets))
    return Simulation(mdp=mdp, solution=solution, sets=tuple(sets))
