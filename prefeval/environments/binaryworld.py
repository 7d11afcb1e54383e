"""Binaryworld (Wulfmeier, Ondrúška & Posner 2015): the benchmark where a linear reward of the
features cannot fit, because the reward depends on a *count* of them.

An N×N grid with the shared stochastic dynamics of ``gridworld.py``; each cell is blue with
probability 0.5 (else red). The features of a cell are the 9 blue indicators of its 3×3
neighbourhood in row-major order (north-west first, the cell itself in the middle); cells off
the grid are not blue. Arriving in a cell whose neighbourhood holds exactly 4 blue cells pays
+5, exactly 5 pays -5, anything else 0. Continuing task: discount 0.9, no terminal states,
uniform start. The colours are one [N, N] draw of ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from prefeval.environments.gridworld import (
    DEFAULT_SLIP,
    build_grid_mdp,
    check_grid_limits,
    check_keys,
    horizon_and_discount,
    integer_key,
    number_key,
    slip_key,
)
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.mdp import TabularMDP

NEIGHBOURHOOD = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
"""The 3×3 offsets (row, col) in feature order."""
FEATURE_NAMES = tuple(
    f"blue_{name}" for name in ("nw", "n", "ne", "w", "centre", "e", "sw", "s", "se")
)
REWARDS_BY_COUNT = {4: 5.0, 5: -5.0}
"""Reward of arriving in a cell by the number of blue cells in its neighbourhood (else 0)."""


@dataclass(frozen=True)
class BinaryWorldSpec:
    """A binaryworld, as written in an environment file (``kind: binaryworld``)."""

    name: str = "binaryworld"
    size: int = 32
    blue_probability: float = 0.5
    seed: int = 0
    discount: float = 0.9
    slip: float = DEFAULT_SLIP

    KEYS = ("kind", "name", "size", "blue_probability", "seed", "discount", "slip")

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> BinaryWorldSpec:
        kind = "binaryworld"
        check_keys(kind, spec, cls.KEYS)
        _, discount = horizon_and_discount(kind, spec, allow_horizon=False)
        return cls(
            name=str(spec.get("name", kind)),
            size=integer_key(kind, spec, "size", 32, minimum=1),
            blue_probability=number_key(kind, spec, "blue_probability", 0.5, low=0.0, high=1.0),
            seed=integer_key(kind, spec, "seed", 0, minimum=0),
            discount=discount,
            slip=slip_key(kind, spec),
        )


def blue_cells(spec: BinaryWorldSpec) -> np.ndarray:
    """[N, N] bool: which cells are blue in the seeded world."""
    rng = np.random.default_rng(spec.seed)
    return rng.random((spec.size, spec.size)) < spec.blue_probability


def binaryworld_features(blue: np.ndarray) -> np.ndarray:
    """[S, 9] float32 blue indicators of each cell's 3×3 neighbourhood (off the grid: 0)."""
    size = blue.shape[0]
    padded = np.pad(blue, 1, constant_values=False)
    columns = [padded[1 + dr : 1 + dr + size, 1 + dc : 1 + dc + size].reshape(-1) for dr, dc in NEIGHBOURHOOD]
    return np.stack(columns, axis=1).astype(np.float32)


def binaryworld_reward(features: np.ndarray) -> np.ndarray:
    """[S] arrival reward: +5 for exactly 4 blue in the neighbourhood, -5 for exactly 5."""
    count = np.rint(features.sum(axis=1)).astype(np.int64)
    reward = np.zeros(len(features))
    for n_blue, value in REWARDS_BY_COUNT.items():
        reward[count == n_blue] = value
    return reward


def build_binaryworld(spec: dict[str, Any] | BinaryWorldSpec, *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """Draw and build a binaryworld."""
    if not isinstance(spec, BinaryWorldSpec):
        spec = BinaryWorldSpec.from_dict(spec)
    check_grid_limits("binaryworld", size=spec.size, n_features=len(FEATURE_NAMES), limits=limits)
    features = binaryworld_features(blue_cells(spec))
    return build_grid_mdp(
        size=spec.size,
        state_reward=binaryworld_reward(features),
        features=features,
        feature_names=FEATURE_NAMES,
        name=spec.name,
        slip=spec.slip,
        discount=spec.discount,
    )
