"""A plain tabular MDP written out as arrays (``kind: tabular``), for MDPs built elsewhere.

The file (JSON or YAML) lists every transition as a row ``[state, action, next_state,
probability, reward]``; the action is an index or one of the ``actions`` names. The reward is
R(s, a, s') of that row. Several rows may name the same (s, a, s'): their probabilities add and
the reward of the merged outcome is their probability-weighted mean (the expected reward is
unchanged). Every action of every non-terminal state needs rows whose probabilities sum to 1;
terminal states are absorbing and take no rows. The rows are checked as whole numpy columns
and grouped per (state, action) into padded [S, A, K] outcome lists for
``TabularMDP.from_outcomes``; every error names the key, and the row or (state, action).

Keys: ``name``, ``n_states``, ``n_actions`` or ``actions`` (names; default a0 … a{n-1}),
``transitions``, ``features`` ([S][F]; default one-hot states), ``feature_names``, ``start`` (a
state or S probabilities; default state 0), ``terminal`` (default none), ``goal`` (terminal
states that complete the task; default all terminal states), ``horizon`` (int or null) and
``discount`` (default 0.9 without a horizon, 1.0 with one).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from prefeval.environments.gridworld import check_keys, horizon_and_discount, integer_key
from prefeval.errors import SpecError
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.mdp import MDPError, ReturnOverflowError, TabularMDP

KIND = "tabular"
KEYS = (
    "kind", "name", "n_states", "n_actions", "actions", "transitions", "features", "feature_names",
    "start", "terminal", "goal", "horizon", "discount",
)
COLUMNS = ("state", "action", "next_state", "probability", "reward")
PROBABILITY_TOLERANCE = 1e-6


def _fail(message: str) -> SpecError:
    return SpecError(f"{KIND}: {message}")


def _is_integer(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    return isinstance(value, (int, np.integer)) or (isinstance(value, float) and value.is_integer())


def _actions(spec: dict[str, Any]) -> tuple[str, ...]:
    n_actions = integer_key(KIND, spec, "n_actions", None, minimum=1)
    names = spec.get("actions")
    if names is None:
        if n_actions is None:
            raise _fail("give 'n_actions' or 'actions' (a list of action names)")
        return tuple(f"a{i}" for i in range(n_actions))
    if not isinstance(names, (list, tuple)) or not names or not all(isinstance(n, str) and n for n in names):
        raise _fail("'actions' must be a non-empty list of action names")
    if len(set(names)) != len(names):
        duplicate = next(n for i, n in enumerate(names) if n in names[:i])
        raise _fail(f"'actions' names {duplicate!r} twice")
    if n_actions is not None and n_actions != len(names):
        raise _fail(f"'n_actions' is {n_actions} but 'actions' lists {len(names)} names")
    return tuple(names)


def _state_list(spec: dict[str, Any], key: str, n_states: int, default: list[int]) -> np.ndarray:
    """[S] bool mask of a list of state indices."""
    states = spec.get(key, default)
    if states is None:
        states = []
    if not isinstance(states, (list, tuple)):
        raise _fail(f"{key!r} must be a list of state indices, got {states!r}")
    mask = np.zeros(n_states, dtype=bool)
    for i, s in enumerate(states):  # a short list of indices, not a loop over the states
        if not _is_integer(s):
            raise _fail(f"{key!r} entry {i}: {s!r} is not a state index")
        if not 0 <= int(s) < n_states:
            raise _fail(f"{key!r} entry {i}: state {int(s)} is out of range (n_states is {n_states})")
        mask[int(s)] = True
    return mask


def _first_bad_row(rows: Sequence[Any], check: Callable[[Any], bool]) -> int:
    return next(i for i, row in enumerate(rows) if not check(row))


def _transition_columns(
    spec: dict[str, Any], n_states: int, actions: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows as arrays (state, action, next_state [R] int64; probability, reward [R])."""
    rows = spec.get("transitions")
    if not isinstance(rows, (list, tuple)) or not rows:
        raise _fail("'transitions' must be a non-empty list of [state, action, next_state, probability, reward] rows")

    def shaped(row: Any) -> bool:
        return isinstance(row, (list, tuple)) and len(row) == len(COLUMNS)

    if not all(map(shaped, rows)):
        i = _first_bad_row(rows, shaped)
        raise _fail(f"transitions row {i}: expected [state, action, next_state, probability, reward], got {rows[i]!r}")
    # One object array per column (fromiter keeps a stray nested list as one element).
    table = [np.fromiter(column, dtype=object, count=len(rows)) for column in zip(*rows)]

    def integer_column(j: int) -> np.ndarray:
        column = table[j]
        ok = np.fromiter(map(_is_integer, column), dtype=bool, count=len(column))
        if not ok.all():
            i = int(np.argmin(ok))
            raise _fail(f"transitions row {i}: {COLUMNS[j]} {column[i]!r} is not an integer")
        return column.astype(np.int64)

    def number_column(j: int) -> np.ndarray:
        column = table[j]
        ok = np.fromiter(
            (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in column),
            dtype=bool,
            count=len(column),
        )
        values = np.where(ok, column, np.nan).astype(np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise _fail(f"transitions row {i}: {COLUMNS[j]} {column[i]!r} is not a finite number")
        return values

    def in_range(values: np.ndarray, j: int) -> np.ndarray:
        bad = (values < 0) | (values >= n_states)
        if bad.any():
            i = int(np.argmax(bad))
            raise _fail(f"transitions row {i}: {COLUMNS[j]} {values[i]} is out of range (n_states is {n_states})")
        return values

    state = in_range(integer_column(0), 0)
    next_state = in_range(integer_column(2), 2)

    # Actions: names or indices, in one pass over the column.
    index_of = {name: i for i, name in enumerate(actions)}
    raw = table[1]
    action = np.fromiter(
        (index_of.get(v, -1) if isinstance(v, str) else (int(v) if _is_integer(v) else -2) for v in raw),
        dtype=np.int64,
        count=len(raw),
    )
    named = np.fromiter((isinstance(v, str) for v in raw), dtype=bool, count=len(raw))
    bad = (action < 0) | (action >= len(actions))
    if bad.any():
        i = int(np.argmax(bad))
        if named[i]:
            reason = f"unknown action {raw[i]!r}; actions are {', '.join(actions)}"
        elif action[i] == -2:
            reason = f"action {raw[i]!r} is neither an action index nor a name"
        else:
            reason = f"action {action[i]} is out of range (n_actions is {len(actions)})"
        raise _fail(f"transitions row {i}: {reason}")

    probability = number_column(3)
    bad = (probability < 0) | (probability > 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise _fail(f"transitions row {i}: probability {probability[i]} is not in [0, 1]")
    reward = number_column(4)
    return state, action, next_state, probability, reward


def _outcomes(
    state: np.ndarray, action: np.ndarray, next_state: np.ndarray, probability: np.ndarray, reward: np.ndarray,
    n_states: int, n_actions: int, limits: ResourceLimits,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Group the rows per (state, action) into padded [S, A, K] outcome lists.

    Padding slots point at the state itself with probability zero, as in ``from_outcomes``.
    """
    pair = state * n_actions + action
    order = np.argsort(pair, kind="stable")  # keeps the file order within a pair
    pair_sorted = pair[order]
    counts = np.bincount(pair, minlength=n_states * n_actions)
    n_outcomes = max(1, int(counts.max()))
    # One (state, action) with many rows pads every other pair to as many: S·A·K entries.
    limits.check_transitions(
        n_states * n_actions * n_outcomes, where=KIND, what=f"transition entries S·A·K (K = {n_outcomes} outcomes)"
    )
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(pair)) - first[pair_sorted]
    shape = (n_states * n_actions, n_outcomes)
    next_states = np.repeat(np.arange(n_states, dtype=np.int64), n_actions)[:, None].repeat(n_outcomes, axis=1)
    probabilities = np.zeros(shape)
    rewards = np.zeros(shape)
    next_states[pair_sorted, slot] = next_state[order]
    probabilities[pair_sorted, slot] = probability[order]
    rewards[pair_sorted, slot] = reward[order]
    full = (n_states, n_actions, n_outcomes)
    return (
        next_states.reshape(full),
        probabilities.reshape(full),
        rewards.reshape(full),
        counts.reshape(n_states, n_actions),
    )


def _features(spec: dict[str, Any], n_states: int, limits: ResourceLimits) -> tuple[np.ndarray, tuple[str, ...]]:
    raw = spec.get("features")
    if raw is None:
        features = np.eye(n_states, dtype=np.float32)
        default_names = tuple(f"state_{s}" for s in range(n_states))
    else:
        if not isinstance(raw, (list, tuple)) or len(raw) != n_states:
            size = len(raw) if isinstance(raw, (list, tuple)) else type(raw).__name__
            raise _fail(f"'features' must be a list of n_states = {n_states} rows, got {size}")
        try:
            features = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            lengths = [len(r) if isinstance(r, (list, tuple)) else None for r in raw]
            i = next((i for i, n in enumerate(lengths) if n != lengths[0] or n is None), 0)
            raise _fail(f"'features' row {i} is not a list of numbers of the same length as row 0") from None
        if features.ndim != 2 or features.shape[1] == 0:
            raise _fail(f"'features' must be [n_states][F] numbers with F >= 1, got shape {list(features.shape)}")
        limits.check_features(n_states, features.shape[1], where=KIND)
        bad = ~np.isfinite(features)
        if bad.any():
            s, f = np.argwhere(bad)[0]
            raise _fail(f"'features' row {s}, column {f} is not finite")
        features = features.astype(np.float32)
        default_names = tuple(f"f{i}" for i in range(features.shape[1]))
    names = spec.get("feature_names")
    if names is None:
        return features, default_names
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise _fail("'feature_names' must be a list of strings")
    if len(names) != features.shape[1]:
        raise _fail(f"'feature_names' has {len(names)} names for {features.shape[1]} feature columns")
    return features, tuple(names)


def _start(spec: dict[str, Any], n_states: int) -> np.ndarray:
    raw = spec.get("start", 0)
    start = np.zeros(n_states)
    if _is_integer(raw):
        if not 0 <= int(raw) < n_states:
            raise _fail(f"'start' state {int(raw)} is out of range (n_states is {n_states})")
        start[int(raw)] = 1.0
        return start
    if not isinstance(raw, (list, tuple)) or len(raw) != n_states:
        raise _fail(f"'start' must be a state index or a list of n_states = {n_states} probabilities")
    try:
        start = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail("'start' must be a list of numbers") from None
    if start.ndim != 1 or not np.all(np.isfinite(start)) or (start < 0).any():
        raise _fail("'start' probabilities must be finite and non-negative")
    if abs(start.sum() - 1.0) > PROBABILITY_TOLERANCE:
        raise _fail(f"'start' probabilities sum to {start.sum():.6g}, not 1")
    return start


def build_tabular(spec: dict[str, Any], *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """Check and build a ``kind: tabular`` specification."""
    check_keys(KIND, spec, KEYS)
    n_states = integer_key(KIND, spec, "n_states", None, minimum=1)
    if n_states is None:
        raise _fail("'n_states' is required")
    limits.check_states(n_states, where=KIND)  # before the [S] masks below
    if spec.get("features") is None:  # one-hot states are S × S: refused before the rows are read
        limits.check_features(n_states, n_states, where=f"{KIND} (default one-hot features, F = n_states)")
    horizon, discount = horizon_and_discount(KIND, spec)
    limits.check_horizon(horizon, where=KIND)
    n_actions_given = integer_key(KIND, spec, "n_actions", None, minimum=1)
    if n_actions_given is not None:  # before a{i} names are made for each of them
        limits.check_transitions(n_states * n_actions_given, where=KIND, what="state-action pairs S·A")
    actions = _actions(spec)
    n_actions = len(actions)
    limits.check_transitions(n_states * n_actions, where=KIND, what="state-action pairs S·A")
    terminal = _state_list(spec, "terminal", n_states, [])
    goal = _state_list(spec, "goal", n_states, list(np.flatnonzero(terminal)))
    if np.any(goal & ~terminal):
        s = int(np.argmax(goal & ~terminal))
        raise _fail(f"'goal' state {s} is not terminal (goal states must also be listed in 'terminal')")

    state, action, next_state, probability, reward = _transition_columns(spec, n_states, actions)
    from_terminal = terminal[state]
    if from_terminal.any():
        i = int(np.argmax(from_terminal))
        raise _fail(
            f"transitions row {i}: state {state[i]} is terminal (absorbing); terminal states take no transitions"
        )
    next_states, probabilities, rewards, counts = _outcomes(
        state, action, next_state, probability, reward, n_states, n_actions, limits
    )
    live = ~terminal
    missing = (counts == 0) & live[:, None]
    if missing.any():
        s, a = np.argwhere(missing)[0]
        raise _fail(
            f"transitions: state {s}, action {actions[a]!r} has no rows (every action of a non-terminal "
            "state needs rows whose probabilities sum to 1)"
        )
    totals = probabilities.sum(axis=-1)
    wrong = (np.abs(totals - 1.0) > PROBABILITY_TOLERANCE) & live[:, None]
    if wrong.any():
        s, a = np.argwhere(wrong)[0]
        rows = np.flatnonzero((state == s) & (action == a))
        listed = ", ".join(map(str, rows[:8])) + (", ..." if len(rows) > 8 else "")
        raise _fail(
            f"transitions for state {s}, action {actions[a]!r} (rows {listed}): probabilities sum to "
            f"{totals[s, a]:.6g}, not 1"
        )
    features, feature_names = _features(spec, n_states, limits)
    try:
        return TabularMDP.from_outcomes(
            next_states=next_states,
            probabilities=probabilities,
            rewards=rewards,
            features=features,
            start=_start(spec, n_states),
            terminal=terminal,
            goal=goal,
            horizon=horizon,
            discount=discount,
            action_names=actions,
            feature_names=feature_names,
            name=str(spec.get("name", KIND)),
        ).validate()
    except ReturnOverflowError:
        raise  # build_environment names the number of the spec that overflows
    except MDPError as exc:  # the checks above should catch everything; keep the kind prefix
        raise _fail(str(exc)) from None
