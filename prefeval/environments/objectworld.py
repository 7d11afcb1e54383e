"""Objectworld (Levine, Popović & Koltun 2011), the standard benchmark of nonlinear IRL.

An N×N grid with the shared stochastic dynamics of ``gridworld.py`` (0.7 intended, 0.075 each
other action, off-grid moves stay). Each cell holds an object with probability
``object_probability``; an object has an outer and an inner colour, each uniform over
``n_colours`` colours. The features are continuous: the Euclidean distance from the cell to the
nearest object of each outer colour, then of each inner colour (2 · n_colours columns; √(2N²)
when no object has that colour). The true reward of arriving in a cell is

    +5   if the distance to outer colour 0 is < 3 and to outer colour 1 is < 2,
    -10  if only the first holds,
     0   otherwise,

so it is a nonlinear (logical) function of two of the features, and the inner colours are
distractors. Rewards are paid on arrival and the task is continuing (discount 0.9, no terminal
states, uniform start).

The layout is drawn from ``numpy.random.default_rng(seed)`` in a fixed order (occupancy, then
outer colours, then inner colours, each as one [N, N] draw), so a seed names one world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefeval.environments.gridworld import (
    DEFAULT_SLIP,
    build_grid_mdp,
    check_grid_limits,
    check_keys,
    grid_cells,
    horizon_and_discount,
    integer_key,
    number_key,
    slip_key,
)
from prefeval.errors import SpecError
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.mdp import TabularMDP

NEAR_OUTER_0 = 3.0
"""Distance to outer colour 0 under which the reward is not zero."""
NEAR_OUTER_1 = 2.0
"""Distance to outer colour 1 under which (together with the first) the reward is positive."""
REWARD_BOTH = 5.0
REWARD_FIRST_ONLY = -10.0
_MAX_PAIRS = 1 << 22
"""Cell-object distance pairs computed at once; bounds the memory of big worlds."""


@dataclass(frozen=True)
class ObjectWorldSpec:
    """An objectworld, as written in an environment file (``kind: objectworld``)."""

    name: str = "objectworld"
    size: int = 32
    object_probability: float = 0.05
    n_colours: int = 2
    seed: int = 0
    discount: float = 0.9
    slip: float = DEFAULT_SLIP

    KEYS = ("kind", "name", "size", "object_probability", "n_colours", "seed", "discount", "slip")

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> ObjectWorldSpec:
        kind = "objectworld"
        check_keys(kind, spec, cls.KEYS)
        _, discount = horizon_and_discount(kind, spec, allow_horizon=False)
        n_colours = integer_key(kind, spec, "n_colours", 2)
        if n_colours < 2:
            raise SpecError(
                f"objectworld: 'n_colours' must be at least 2 (the reward uses outer colours 0 and 1), got {n_colours}"
            )
        return cls(
            name=str(spec.get("name", kind)),
            size=integer_key(kind, spec, "size", 32, minimum=1),
            object_probability=number_key(kind, spec, "object_probability", 0.05, low=0.0, high=1.0),
            n_colours=n_colours,
            seed=integer_key(kind, spec, "seed", 0, minimum=0),
            discount=discount,
            slip=slip_key(kind, spec),
        )


@dataclass(frozen=True)
class ObjectLayout:
    """The objects of one world, in row-major order of their cells."""

    cells: np.ndarray
    """[M, 2] int64 (row, col) of each object."""
    outer: np.ndarray
    """[M] int64 outer colour."""
    inner: np.ndarray
    """[M] int64 inner colour."""
    size: int
    n_colours: int


def object_layout(spec: ObjectWorldSpec) -> ObjectLayout:
    """Draw the objects of a seeded world."""
    rng = np.random.default_rng(spec.seed)
    shape = (spec.size, spec.size)
    occupied = rng.random(shape) < spec.object_probability
    outer = rng.integers(0, spec.n_colours, size=shape)
    inner = rng.integers(0, spec.n_colours, size=shape)
    rows, cols = np.nonzero(occupied)  # row-major
    return ObjectLayout(
        cells=np.stack([rows, cols], axis=1).astype(np.int64),
        outer=outer[rows, cols].astype(np.int64),
        inner=inner[rows, cols].astype(np.int64),
        size=spec.size,
        n_colours=spec.n_colours,
    )


def nearest_distance(cells: np.ndarray, points: np.ndarray, *, missing: float) -> np.ndarray:
    """[S] Euclidean distance from each cell to the nearest of ``points`` ([M, 2]).

    Broadcasts cells × points in chunks of cells so a big world does not need an S × M array;
    ``missing`` is the distance when there are no points.
    """
    cells = np.asarray(cells, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.full(len(cells), missing)
    out = np.empty(len(cells))
    chunk = max(1, _MAX_PAIRS // len(points))
    for begin in range(0, len(cells), chunk):
        diff = cells[begin : begin + chunk, None, :] - points[None, :, :]
        out[begin : begin + chunk] = np.sqrt(np.einsum("smk,smk->sm", diff, diff).min(axis=1))
    return out


def objectworld_features(layout: ObjectLayout) -> tuple[np.ndarray, tuple[str, ...]]:
    """[S, 2C] float64 distances (outer colours, then inner colours) and their names."""
    cells = grid_cells(layout.size)
    missing = math.sqrt(2.0 * layout.size**2)
    columns, names = [], []
    for part, colours in (("outer", layout.outer), ("inner", layout.inner)):
        for c in range(layout.n_colours):  # 2C columns, each over every cell at once
            columns.append(nearest_distance(cells, layout.cells[colours == c], missing=missing))
            names.append(f"{part}_{c}_distance")
    return np.stack(columns, axis=1), tuple(names)


def objectworld_reward(features: np.ndarray) -> np.ndarray:
    """[S] the true reward of arriving in each cell, from the outer colour 0 and 1 distances."""
    near_first = features[:, 0] < NEAR_OUTER_0
    near_second = features[:, 1] < NEAR_OUTER_1
    return np.where(near_first & near_second, REWARD_BOTH, np.where(near_first, REWARD_FIRST_ONLY, 0.0))


def build_objectworld(spec: dict[str, Any] | ObjectWorldSpec, *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """Draw and build an objectworld."""
    if not isinstance(spec, ObjectWorldSpec):
        spec = ObjectWorldSpec.from_dict(spec)
    check_grid_limits("objectworld", size=spec.size, n_features=2 * spec.n_colours, limits=limits)
    features, names = objectworld_features(object_layout(spec))
    return build_grid_mdp(
        size=spec.size,
        state_reward=objectworld_reward(features),
        features=features.astype(np.float32),
        feature_names=names,
        name=spec.name,
        slip=spec.slip,
        discount=spec.discount,
    )
