"""N×N stochastic grid worlds: the shared dynamics of objectworld and binaryworld, and a plain
seeded benchmark gridworld (``kind: gridworld``).

Dynamics (Levine et al. 2011; Alger's irl toolkit with ``wind = 0.3``): five actions Up, Down,
Left, Right, Stay, in the coin world's order. The intended action is executed with probability
``1 - slip`` (0.7) and each of the other four with ``slip / 4`` (0.075); Stay slips too. An
executed move off the grid stays in place. Rewards are paid on *arrival*: R(s, a, s') = r(s').

States are the cells in row-major order (s = row * N + col, Up = row - 1). Every state has the
same five successor slots, one per executed action (Up, Down, Left, Right, Stay); a move off
the grid puts its mass on the Stay slot and leaves its own slot (which then names the state
itself) at probability zero, so each reachable state has exactly one slot with mass. Building
the sparse arrays directly like this, instead of through ``TabularMDP.from_outcomes`` (which
sorts [S, A·K] outcome lists), keeps a 1000×1000 grid to a second or two and about 0.5 GB.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, overload

import numpy as np

from prefeval.errors import SpecError, unknown_keys
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.mdp import ExecutedActions, TabularMDP

ACTIONS = ("Up", "Down", "Left", "Right", "Stay")
STAY = 4
_MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)], dtype=np.int64)
DEFAULT_SLIP = 0.3
"""0.7 for the intended action, 0.075 for each of the other four (the toolkit's wind 0.3)."""
DEFAULT_DISCOUNT = 0.9


# -- spec helpers shared by the grid-based worlds and the tabular loader ------------------------
def check_keys(kind: str, spec: dict[str, Any], allowed: Sequence[str]) -> None:
    """Refuse keys a world does not know: a typo must not silently fall back to a default."""
    unknown = sorted(str(k) for k in set(spec) - set(allowed))
    if unknown:
        raise SpecError(f"{kind}: {unknown_keys(unknown, allowed)}; allowed: {', '.join(allowed)}")


@overload
def integer_key(kind: str, spec: dict[str, Any], key: str, default: int, *, minimum: int | None = None) -> int: ...
@overload
def integer_key(
    kind: str, spec: dict[str, Any], key: str, default: None, *, minimum: int | None = None
) -> int | None: ...
def integer_key(
    kind: str, spec: dict[str, Any], key: str, default: int | None, *, minimum: int | None = None
) -> int | None:
    """An integer-valued key (None stays None where the default is None: an optional key);
    2.0 is accepted, 2.5, True and "2" are not."""
    value = spec.get(key, default)
    if value is None and default is None:
        return None
    if isinstance(value, bool) or not (
        isinstance(value, (int, np.integer)) or (isinstance(value, float) and value.is_integer())
    ):
        raise SpecError(f"{kind}: {key!r} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise SpecError(f"{kind}: {key!r} must be at least {minimum}, got {value}")
    return value


@overload
def number_key(
    kind: str, spec: dict[str, Any], key: str, default: float, *,
    low: float | None = None, high: float | None = None, high_open: bool = False,
) -> float: ...
@overload
def number_key(
    kind: str, spec: dict[str, Any], key: str, default: None, *,
    low: float | None = None, high: float | None = None, high_open: bool = False,
) -> float | None: ...
def number_key(
    kind: str,
    spec: dict[str, Any],
    key: str,
    default: float | None,
    *,
    low: float | None = None,
    high: float | None = None,
    high_open: bool = False,
) -> float | None:
    """A finite real-valued key in [low, high] (or [low, high) with ``high_open``); None stays
    None where the default is None (an optional key)."""
    value = spec.get(key, default)
    if value is None and default is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SpecError(f"{kind}: {key!r} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise SpecError(f"{kind}: {key!r} must be finite, got {value}")
    too_high = high is not None and (value >= high if high_open else value > high)
    if (low is not None and value < low) or too_high:
        closing = ")" if high_open else "]"
        raise SpecError(f"{kind}: {key!r} must lie in [{low}, {high}{closing}, got {value}")
    return value


def horizon_and_discount(kind: str, spec: dict[str, Any], *, allow_horizon: bool = True) -> tuple[int | None, float]:
    """``horizon`` (None: discounted infinite horizon) and ``discount`` (0.9 / 1.0 by default)."""
    horizon = integer_key(kind, spec, "horizon", None, minimum=1) if allow_horizon else None
    if horizon is None:
        discount = number_key(kind, spec, "discount", DEFAULT_DISCOUNT, low=0.0, high=1.0, high_open=True)
    else:
        discount = number_key(kind, spec, "discount", 1.0, low=0.0, high=1.0)
    return horizon, discount


def slip_key(kind: str, spec: dict[str, Any]) -> float:
    return number_key(kind, spec, "slip", DEFAULT_SLIP, low=0.0, high=1.0)


def check_grid_limits(
    kind: str, *, size: int, n_features: int, horizon: int | None = None, limits: ResourceLimits
) -> None:
    """An N×N grid against the limits, before any of its [S, 5, 5] arrays exists."""
    n_states = size * size
    limits.check_states(n_states, where=kind, what=f"size {size} makes")
    limits.check_transitions(n_states * len(ACTIONS) * len(ACTIONS), where=kind, what="transition entries S·A·5")
    limits.check_features(n_states, n_features, where=kind)
    limits.check_horizon(horizon, where=kind)


# -- dynamics ------------------------------------------------------------------------------------
def grid_cells(size: int) -> np.ndarray:
    """[S, 2] int64 (row, col) of each state, row-major."""
    index = np.arange(size * size, dtype=np.int64)
    return np.stack([index // size, index % size], axis=1)


def grid_targets(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each executed action leads: (targets [S, 5] int64, inside [S, 5] bool).

    ``inside`` is False for a move off the grid, whose target is then the state itself.
    """
    cells = grid_cells(size)
    rows = cells[:, 0:1] + _MOVES[None, :, 0]
    cols = cells[:, 1:2] + _MOVES[None, :, 1]
    inside = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    targets = np.where(inside, rows * size + cols, np.arange(size * size, dtype=np.int64)[:, None])
    return targets, inside


def slip_matrix(slip: float = DEFAULT_SLIP) -> np.ndarray:
    """[A, K]: probability that intending action a executes action k."""
    n = len(ACTIONS)
    return np.eye(n) * (1.0 - slip) + (1.0 - np.eye(n)) * (slip / (n - 1))


def grid_outcomes(size: int, slip: float = DEFAULT_SLIP) -> tuple[np.ndarray, np.ndarray]:
    """Per-(state, action) outcome lists for ``TabularMDP.from_outcomes``: ([S, A, K], [S, A, K]).

    Outcome k is the executed action k (K = 5): next_states[s, a, k] is where action k leads
    from s (s itself off the grid) and probabilities[s, a, k] = 0.7 if k == a else 0.075.
    """
    targets, _ = grid_targets(size)
    n_states, n_actions = size * size, len(ACTIONS)
    shape = (n_states, n_actions, n_actions)
    next_states = np.broadcast_to(targets[:, None, :], shape).copy()
    probabilities = np.broadcast_to(slip_matrix(slip)[None], shape).copy()
    return next_states, probabilities


def grid_transitions(size: int, slip: float = DEFAULT_SLIP) -> tuple[np.ndarray, np.ndarray]:
    """The sparse layout the grid MDPs use: (successors [S, 5], probabilities [S, A, 5]).

    Slot k is executed action k; the mass of a move off the grid is moved onto the Stay slot,
    so no two slots with mass name the same state.
    """
    targets, inside = grid_targets(size)
    matrix = slip_matrix(slip)
    probabilities = np.empty((size * size, len(ACTIONS), len(ACTIONS)), dtype=np.float64)
    np.multiply(inside[:, None, :], matrix[None], out=probabilities)
    blocked_mass = (~inside).astype(np.float64) @ matrix.T  # [S, A]: mass of off-grid moves
    probabilities[:, :, STAY] += blocked_mass
    return targets, probabilities


def build_grid_mdp(
    *,
    size: int,
    state_reward: np.ndarray,
    features: np.ndarray,
    feature_names: Sequence[str],
    name: str,
    slip: float = DEFAULT_SLIP,
    horizon: int | None = None,
    discount: float = DEFAULT_DISCOUNT,
    start: np.ndarray | None = None,
) -> TabularMDP:
    """A TabularMDP on the N×N grid with the reward ``state_reward`` [S] paid on arrival.

    No state is terminal (the grid worlds are continuing tasks); ``start`` defaults to uniform.
    """
    n_states = size * size
    successors, probabilities = grid_transitions(size, slip)
    targets, _ = grid_targets(size)
    state_reward = np.asarray(state_reward, dtype=np.float64)
    rewards = np.empty_like(probabilities)
    rewards[...] = state_reward[successors][:, None, :]
    if start is None:
        start = np.full(n_states, 1.0 / n_states)
    no_states = np.zeros(n_states, dtype=bool)
    return TabularMDP(
        successors=successors,
        probabilities=probabilities,
        rewards=rewards,
        features=np.ascontiguousarray(features, dtype=np.float32),
        start=np.asarray(start, dtype=np.float64),
        terminal=no_states,
        goal=no_states.copy(),
        horizon=horizon,
        discount=float(discount),
        action_names=ACTIONS,
        feature_names=tuple(feature_names),
        cells=grid_cells(size),
        grid_shape=(size, size),
        name=name,
        executed=ExecutedActions(successors=targets, mix=slip_matrix(slip)),
    ).validate()


# -- kind: gridworld -----------------------------------------------------------------------------
@dataclass(frozen=True)
class GridWorldSpec:
    """A plain benchmark gridworld: random Gaussian features, a random linear reward of them.

    It has no structure to find on purpose: it measures how the solvers scale with S.
    """

    name: str = "gridworld"
    size: int = 10
    horizon: int | None = None
    discount: float = DEFAULT_DISCOUNT
    slip: float = DEFAULT_SLIP
    seed: int = 0
    n_features: int = 8
    start: str = "uniform"

    KEYS = ("kind", "name", "size", "horizon", "discount", "slip", "seed", "n_features", "start")
    STARTS = ("uniform", "corner")

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> GridWorldSpec:
        kind = "gridworld"
        check_keys(kind, spec, cls.KEYS)
        horizon, discount = horizon_and_discount(kind, spec)
        start = spec.get("start", "uniform")
        if start not in cls.STARTS:
            raise SpecError(f"{kind}: 'start' must be one of {', '.join(cls.STARTS)}, got {start!r}")
        return cls(
            name=str(spec.get("name", kind)),
            size=integer_key(kind, spec, "size", 10, minimum=1),
            horizon=horizon,
            discount=discount,
            slip=slip_key(kind, spec),
            seed=integer_key(kind, spec, "seed", 0, minimum=0),
            n_features=integer_key(kind, spec, "n_features", 8, minimum=1),
            start=start,
        )


def build_gridworld(spec: dict[str, Any] | GridWorldSpec, *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """``kind: gridworld``: features ~ N(0, 1) [S, F] float32, reward r(s') = features(s') · w."""
    if not isinstance(spec, GridWorldSpec):
        spec = GridWorldSpec.from_dict(spec)
    check_grid_limits("gridworld", size=spec.size, n_features=spec.n_features, horizon=spec.horizon, limits=limits)
    n_states = spec.size * spec.size
    rng = np.random.default_rng(spec.seed)
    features = rng.standard_normal((n_states, spec.n_features), dtype=np.float32)
    weights = rng.standard_normal(spec.n_features)
    state_reward = features.astype(np.float64) @ weights
    start = None
    if spec.start == "corner":
        start = np.zeros(n_states)
        start[0] = 1.0
    return build_grid_mdp(
        size=spec.size,
        state_reward=state_reward,
        features=features,
        feature_names=[f"f{i}" for i in range(spec.n_features)],
        name=spec.name,
        slip=spec.slip,
        horizon=spec.horizon,
        discount=spec.discount,
        start=start,
    )
