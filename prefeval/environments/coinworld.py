"""The coin world: the thesis sample environment (figure 3.6, table 3.1), generalised to any map.

The rules are those of docs/design.md, which are normative:
- ``B`` base (the start), ``#`` wall, ``.`` floor, one letter per declared coin type.
- Actions Up, Down, Left, Right, Stay. Stay, or a move into a wall: stay, ``stay_penalty``.
- Onto the base: the hand empties; with ``n_coins`` collected the episode ends with
  ``terminal_reward``, else reward 0.
- Onto a coin cell whose coin is still there, with an empty hand: collect it (it is in hand),
  reward the coin's value. Any other move: reward 0.
- ``slip``: a move goes in one of the other four directions (Stay included) uniformly.

States are (position, coins collected, coin in hand, done), enumerated breadth-first from the
base and only as far as the horizon reaches, all in numpy over whole frontiers at a time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from prefeval.errors import SpecError, unknown_keys
from prefeval.limits import NO_LIMITS, ResourceLimits
from prefeval.mdp import TabularMDP

ACTIONS = ("Up", "Down", "Left", "Right", "Stay")
STAY = 4
_MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
MAX_COINS = 40  # the collected set is a bit mask inside an int64 state code
DEFAULT_MAX_STATES = 20_000_000
N_FIXED_FEATURES = 5
"""Feature columns besides one count per coin type: x, y, coin_type (first), in_hand, done (last)."""
DENSE_CODES = 1 << 25
"""Up to this many possible state codes, the search marks the states it has seen in a table
indexed by code (a byte each) instead of merging sorted arrays every step."""
# State codes and their parts: int64 arrays, or one np.int64 (the start state).
_Ints: TypeAlias = np.ndarray | np.int64


@dataclass(frozen=True)
class CoinType:
    letter: str
    name: str
    value: float


@dataclass(frozen=True)
class CoinWorldSpec:
    """A coin world, as written in an environment YAML file (``kind: coinworld``)."""

    name: str
    grid: tuple[str, ...]
    coin_types: tuple[CoinType, ...]
    n_coins: int | None = None
    """Coins to collect; None means every coin on the map."""
    horizon: int | None = None
    """Steps allowed; None means the fewest steps that complete the task."""
    stay_penalty: float = -1.0
    terminal_reward: float = 100.0
    slip: float = 0.0

    KEYS = ("kind", "name", "grid", "coins", "n_coins", "horizon", "stay_penalty", "terminal_reward", "slip")

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> CoinWorldSpec:
        unknown = sorted(set(spec) - set(cls.KEYS))
        if unknown:
            raise SpecError(f"coinworld: {unknown_keys(unknown, cls.KEYS)}; allowed: {', '.join(cls.KEYS)}")
        grid = spec.get("grid")
        if not isinstance(grid, (list, tuple)) or not grid or not all(isinstance(r, str) for r in grid):
            raise SpecError("coinworld: 'grid' must be a non-empty list of strings, one per row")
        coins = spec.get("coins") or {}
        if not isinstance(coins, dict):
            raise SpecError("coinworld: 'coins' must map a letter to {name, value}")
        coin_types = []
        # By letter, not as written: a stored spec comes back with its keys reordered (JSON
        # columns sort them), and the feature columns must not depend on that.
        for letter, entry in sorted(coins.items(), key=lambda item: str(item[0])):
            if not isinstance(letter, str) or len(letter) != 1 or not letter.isalpha() or letter == "B":
                raise SpecError(f"coinworld: coin key {letter!r} must be one letter other than B")
            if isinstance(entry, (int, float)):
                entry = {"name": letter, "value": entry}
            if not isinstance(entry, dict) or "value" not in entry:
                raise SpecError(f"coinworld: coin {letter!r} needs a 'value'")
            try:
                value = float(entry["value"])
            except (TypeError, ValueError):
                raise SpecError(f"coinworld: coin {letter!r} has a value that is not a number") from None
            coin_types.append(CoinType(letter, str(entry.get("name", letter)), value))

        def number(key: str, default: float | None, kind: type[float] | type[int] = float) -> Any:
            value: Any = spec.get(key, default)
            if value is None and default is None:  # an optional key; null elsewhere is not a number
                return None
            try:
                return kind(value)
            except (TypeError, ValueError):
                raise SpecError(f"coinworld: {key!r} must be a number, got {value!r}") from None

        slip = number("slip", 0.0)
        if not 0.0 <= slip <= 1.0:
            raise SpecError(f"coinworld: 'slip' must lie in [0, 1], got {slip}")
        result = cls(
            name=str(spec.get("name", "coinworld")),
            grid=tuple(grid),
            coin_types=tuple(coin_types),
            n_coins=number("n_coins", None, int),
            horizon=number("horizon", None, int),
            stay_penalty=number("stay_penalty", -1.0),
            terminal_reward=number("terminal_reward", 100.0),
            slip=slip,
        )
        result.layout()  # refuse a bad map now, with its row and column
        return result

    def layout(self) -> _Layout:
        return _Layout.from_spec(self)


@dataclass(frozen=True)
class _Layout:
    """The map compiled to lookup tables over the non-wall cells ("positions")."""

    cells: np.ndarray  # [n_pos, 2] (row, col)
    base: int
    move: np.ndarray  # [n_pos, 4] target position of each move, -1 for a wall
    coin_at: np.ndarray  # [n_pos] coin index on that cell, -1 for none
    coin_value: np.ndarray  # [C]
    coin_type: np.ndarray  # [C] index into spec.coin_types
    type_at: np.ndarray  # [n_pos] printed coin type + 1, 0 for none
    shape: tuple[int, int]

    @classmethod
    def from_spec(cls, spec: CoinWorldSpec) -> _Layout:
        letters = {t.letter: i for i, t in enumerate(spec.coin_types)}
        n_rows, n_cols = len(spec.grid), max(len(row) for row in spec.grid)
        index = -np.ones((n_rows, n_cols), dtype=np.int64)
        cells: list[tuple[int, int]] = []
        coin_cells: list[tuple[int, int]] = []  # (cell, coin type)
        bases: list[int] = []
        for r, row in enumerate(spec.grid):
            for c, ch in enumerate(row):
                if ch == "#" or ch == " ":
                    continue
                if ch not in letters and ch not in ".B":
                    raise SpecError(
                        f"coinworld: grid row {r}, column {c}: {ch!r} is not '#', '.', 'B' or a declared coin "
                        f"({', '.join(letters) or 'none declared'})"
                    )
                index[r, c] = len(cells)
                cells.append((r, c))
                if ch == "B":
                    bases.append(len(cells) - 1)
                elif ch in letters:
                    coin_cells.append((len(cells) - 1, letters[ch]))
        if len(bases) != 1:
            raise SpecError(f"coinworld: the grid must have exactly one base 'B', found {len(bases)}")
        if len(coin_cells) > MAX_COINS:
            raise SpecError(f"coinworld: {len(coin_cells)} coins on the map; at most {MAX_COINS} are supported")
        cells_arr = np.array(cells, dtype=np.int64)
        move = -np.ones((len(cells), 4), dtype=np.int64)
        for a, (dr, dc) in enumerate(_MOVES):
            r, c = cells_arr[:, 0] + dr, cells_arr[:, 1] + dc
            inside = (r >= 0) & (r < n_rows) & (c >= 0) & (c < n_cols)
            move[inside, a] = index[r[inside], c[inside]]
        coin_at = -np.ones(len(cells), dtype=np.int64)
        type_at = np.zeros(len(cells), dtype=np.int64)
        for i, (pos, t) in enumerate(coin_cells):
            coin_at[pos] = i
            type_at[pos] = t + 1
        return cls(
            cells=cells_arr,
            base=bases[0],
            move=move,
            coin_at=coin_at,
            coin_value=np.array([spec.coin_types[t].value for _, t in coin_cells], dtype=np.float64),
            coin_type=np.array([t for _, t in coin_cells], dtype=np.int64),
            type_at=type_at,
            shape=(n_rows, n_cols),
        )


class _Codes:
    """Pack (position, collected mask, in hand, done) into one int64 per state."""

    def __init__(self, n_pos: int) -> None:
        self.n_pos = n_pos

    def encode(self, pos: _Ints, mask: _Ints, hand: _Ints, done: _Ints) -> _Ints:
        return ((mask * self.n_pos + pos) * 2 + hand) * 2 + done

    def count(self, n_coins_on_map: int) -> int:
        """How many codes a map with that many coins can make (one past the largest)."""
        return int(self.encode(np.int64(0), np.int64(1) << n_coins_on_map, np.int64(0), np.int64(0)))

    def decode(self, code: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        done = code % 2
        hand = (code // 2) % 2
        rest = code // 4
        return rest % self.n_pos, rest // self.n_pos, hand, done


def _step(
    layout: _Layout, spec: CoinWorldSpec, n_coins: int, pos: np.ndarray, mask: np.ndarray, hand: np.ndarray,
    executed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One executed action (no slip) for arrays of live states: (pos, mask, hand, done, reward)."""
    if executed == STAY:
        target = np.full_like(pos, -1)
    else:
        target = layout.move[pos, executed]
    blocked = target < 0
    new_pos = np.where(blocked, pos, target)
    reward = np.where(blocked, spec.stay_penalty, 0.0)
    at_base = ~blocked & (new_pos == layout.base)
    finish = at_base & (np.bitwise_count(mask) >= n_coins)
    new_hand = np.where(at_base, 0, hand)
    coin = layout.coin_at[new_pos]
    bit = np.left_shift(np.int64(1), np.maximum(coin, 0))
    collect = ~blocked & (coin >= 0) & (hand == 0) & ((mask & bit) == 0)
    new_mask = np.where(collect, mask | bit, mask)
    new_hand = np.where(collect, 1, new_hand)
    reward = np.where(collect, layout.coin_value[np.maximum(coin, 0)] if len(layout.coin_value) else 0.0, reward)
    reward = np.where(finish, spec.terminal_reward, reward)
    return new_pos, new_mask, new_hand, finish.astype(np.int64), reward


def _successor_codes(
    layout: _Layout, spec: CoinWorldSpec, n_coins: int, codes_: _Codes, codes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[N, 5] successor codes and rewards of each executed action; done states stay put."""
    pos, mask, hand, done = codes_.decode(codes)
    next_codes = np.empty((len(codes), len(ACTIONS)), dtype=np.int64)
    rewards = np.zeros((len(codes), len(ACTIONS)))
    for e in range(len(ACTIONS)):  # five actions, each over the whole array
        p, m, h, d, r = _step(layout, spec, n_coins, pos, mask, hand, e)
        next_codes[:, e] = np.where(done == 1, codes, codes_.encode(p, m, h, d))
        rewards[:, e] = np.where(done == 1, 0.0, r)
    return next_codes, rewards


@dataclass(frozen=True)
class CoinWorldStates:
    """What each state of ``build_coinworld(spec)`` is, in the MDP's state order."""

    collected: np.ndarray
    """[S] int64: coins collected so far (the number of coins gone from the map)."""
    in_hand: np.ndarray
    """[S] bool: a coin is in hand (collected, not yet brought back to base)."""
    done: np.ndarray
    """[S] bool: the episode is over (the task was completed)."""
    coin_cells: np.ndarray
    """[C, 2] int64: (row, col) of each coin of the map, in the order of ``remaining``'s columns."""
    coin_letters: tuple[str, ...]
    """[C] the letter of each coin of the map."""
    remaining: np.ndarray
    """[S, C] bool: which coins are still on the map (what a view of the state draws)."""


def coinworld_states(
    spec: CoinWorldSpec, *, max_states: int = DEFAULT_MAX_STATES, limits: ResourceLimits = NO_LIMITS
) -> CoinWorldStates:
    """The collected count, coin in hand and done flag of each state of ``build_coinworld(spec)``."""
    layout, codes_, _, states, _ = _enumerate(spec, max_states, limits)
    _, mask, hand, done = codes_.decode(states)
    positions = np.flatnonzero(layout.coin_at >= 0)
    coin_cells = np.empty((len(layout.coin_value), 2), dtype=np.int64)
    coin_cells[layout.coin_at[positions]] = layout.cells[positions]
    bits = np.left_shift(np.int64(1), np.arange(len(layout.coin_value), dtype=np.int64))
    return CoinWorldStates(
        collected=np.bitwise_count(mask).astype(np.int64), in_hand=hand == 1, done=done == 1,
        coin_cells=coin_cells, coin_letters=tuple(spec.coin_types[t].letter for t in layout.coin_type),
        remaining=(mask[:, None] & bits[None, :]) == 0,
    )


def _enumerate(
    spec: CoinWorldSpec, max_states: int, limits: ResourceLimits = NO_LIMITS
) -> tuple[_Layout, _Codes, int, np.ndarray, int]:
    """(layout, codes, n_coins, state codes in breadth-first order, horizon) of a coin world."""
    where = f"coinworld {spec.name!r}"
    limits.check_horizon(spec.horizon, where=where)  # before a search that deep
    limits.check_features(1, N_FIXED_FEATURES + len(spec.coin_types), where=where)
    layout = spec.layout()
    n_coins_on_map = len(layout.coin_value)
    n_coins = n_coins_on_map if spec.n_coins is None else spec.n_coins
    if not 0 <= n_coins <= n_coins_on_map:
        raise SpecError(f"coinworld: n_coins is {n_coins} but the map has {n_coins_on_map} coins")
    if spec.horizon is not None and spec.horizon < 1:
        raise SpecError(f"coinworld: 'horizon' must be at least 1, got {spec.horizon}")
    # Every open cell is a state (empty-handed, nothing collected) once the search walks there:
    # a map with more open cells than the limit is refused before the search starts.
    limits.check_states(len(layout.cells), where=where, what="open cells on the map")
    limit_bound = False
    if limits.max_states is not None and limits.max_states < max_states:
        limit_bound = True
        max_states = limits.max_states
    codes_ = _Codes(len(layout.cells))
    start = codes_.encode(np.int64(layout.base), np.int64(0), np.int64(0), np.int64(0))

    # Breadth-first search, a whole frontier per step, up to the horizon (or, with no horizon
    # given, until the first finished state: that depth is the default horizon).
    levels = [np.array([start], dtype=np.int64)]
    n_codes = codes_.count(n_coins_on_map)
    marked = np.zeros(n_codes, dtype=bool) if n_codes <= DENSE_CODES else None
    if marked is not None:
        marked[start] = True
    seen = levels[0]  # sorted, when there is no table
    n_seen = 1
    horizon = spec.horizon
    depth = 0
    while horizon is None or depth < horizon:
        frontier = levels[-1]
        frontier = frontier[frontier % 2 == 0]  # done states are absorbing
        if frontier.size == 0:
            break
        nxt, _ = _successor_codes(layout, spec, n_coins, codes_, frontier)
        if marked is not None:
            nxt = nxt[~marked[nxt]]  # most successors are known: drop them before sorting
            fresh = np.unique(nxt)
            marked[fresh] = True
        else:
            nxt = np.unique(nxt)
            fresh = nxt[~_sorted_contains(seen, nxt)]
        depth += 1
        if fresh.size == 0:
            break
        levels.append(fresh)
        n_seen += fresh.size
        if marked is None:
            seen = np.sort(np.concatenate([seen, fresh]), kind="stable")  # a merge of two sorted runs
        if n_seen > max_states:
            if limit_bound:
                limits.check_states(int(n_seen), where=where, what=f"reachable states by step {depth}:")
            raise SpecError(
                f"coinworld {spec.name!r}: more than {max_states:,} reachable states by step {depth}; "
                "shorten the horizon, lower n_coins, or raise max_states"
            )
        if horizon is None and np.any(fresh % 2 == 1):
            horizon = depth
    if horizon is None:
        raise SpecError(
            f"coinworld {spec.name!r}: the task (collect {n_coins} coins, return to base) cannot be completed"
        )
    limits.check_horizon(int(horizon), where=where)  # the default: fewest steps that complete the task

    states = np.concatenate(levels)  # breadth-first order: the start state is index 0
    return layout, codes_, n_coins, states, int(horizon)


def build_coinworld(
    spec: CoinWorldSpec, *, max_states: int = DEFAULT_MAX_STATES, limits: ResourceLimits = NO_LIMITS
) -> TabularMDP:
    """Enumerate the reachable states of a coin world and build its MDP (under ``limits``)."""
    layout, codes_, n_coins, states, horizon = _enumerate(spec, max_states, limits)
    n_actions = len(ACTIONS)
    limits.check_transitions(
        len(states) * n_actions * n_actions, where=f"coinworld {spec.name!r}", what="transition entries S·A·5"
    )
    next_codes, rewards = _successor_codes(layout, spec, n_coins, codes_, states)
    n_codes = codes_.count(len(layout.coin_value))
    if n_codes <= DENSE_CODES:  # a table from code to state: a look-up each, not a binary search
        index_of = np.full(n_codes, -1, dtype=np.int64)
        index_of[states] = np.arange(len(states))
        found = index_of[next_codes]
        known = found >= 0
    else:
        order = np.argsort(states)
        sorted_states = states[order]
        where = np.searchsorted(sorted_states, next_codes).clip(max=len(states) - 1)
        known = sorted_states[where] == next_codes
        found = order[where]
    # States first reached at the horizon never act; their unexplored successors point home.
    next_index = np.where(known, found, np.arange(len(states))[:, None])

    slip_matrix = np.eye(n_actions) * (1.0 - spec.slip)
    slip_matrix[:STAY, :] += (1.0 - np.eye(n_actions))[:STAY, :] * (spec.slip / 4.0)
    slip_matrix[STAY] = np.eye(n_actions)[STAY]  # Stay never slips
    pos, mask, hand, done = codes_.decode(states)
    terminal = done == 1
    features, feature_names = _features(layout, spec, pos, mask, hand, done)
    start_dist = np.zeros(len(states))
    start_dist[0] = 1.0
    return TabularMDP.from_executed_actions(
        successors=next_index,
        rewards=rewards,
        mix=slip_matrix,
        terminal=terminal,
        features=features,
        start=start_dist,
        goal=terminal.copy(),
        horizon=int(horizon),
        discount=1.0,
        action_names=ACTIONS,
        feature_names=feature_names,
        cells=layout.cells[pos],
        grid_shape=layout.shape,
        name=spec.name,
    ).validate()


def _features(
    layout: _Layout, spec: CoinWorldSpec, pos: np.ndarray, mask: np.ndarray, hand: np.ndarray, done: np.ndarray
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Thesis 4.1: (x, y, coin type printed on the cell, count collected of each coin type), then
    what else the state is: a coin in hand, the task done. Without the last two, standing with
    a coin in hand and without one, or the finished state and the base, look alike."""
    columns = [layout.cells[pos, 1], layout.cells[pos, 0], layout.type_at[pos]]
    names = ["x", "y", "coin_type"]
    for t, coin_type in enumerate(spec.coin_types):
        type_bits = np.int64(0)
        for i in np.flatnonzero(layout.coin_type == t):
            type_bits |= np.int64(1) << np.int64(i)
        columns.append(np.bitwise_count(mask & type_bits))
        names.append(f"count_{coin_type.name}")
    columns += [hand, done]
    names += ["in_hand", "done"]
    return np.stack(columns, axis=1).astype(np.float32), tuple(names)


def _sorted_contains(sorted_values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    where = np.searchsorted(sorted_values, queries).clip(max=len(sorted_values) - 1)
    contains: np.ndarray = sorted_values[where] == queries
    return contains
