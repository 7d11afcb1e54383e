"""Demonstration sets: parsing, validation against an MDP, and the visitation they show.

A demonstration set is one participant's demonstrations (D in the thesis); each trajectory
(ζ) is given as action names from the start state, as the grid cells visited (thesis 4.1; the
start cell may be listed first, and must be when the first step is Stay), or as state indices
(and optionally actions) of a tabular MDP:

    {"participant": "P01", "metadata": {"condition": "A"},
     "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]}

Beside or instead of ``trajectories``, a set may hold the participant's pairwise answers
(Christiano et al. 2017), each side a trajectory in any of the formats above, ``equal`` a tie:

    "comparisons": [{"a": {"actions": [...]}, "b": {"cells": [...]}, "preferred": "a" | "b" | "equal"}]

A file holds one set, a JSON list of sets, or JSON Lines. Every problem is reported with the
participant, the trajectory or the comparison and its side, the step (all counted from 1) and
the reason; a batch with any problem is refused whole.
"""

from __future__ import annotations

import codecs
import itertools
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, overload

import numpy as np

from prefeval.configuration import (
    MAX_DEMONSTRATION_FILE_BYTES,
    MAX_INTEGER_DIGITS,
    MAX_NESTING,
    json_depth,
    read_bytes,
)
from prefeval.errors import PrefevalError, unknown_keys
from prefeval.hashing import canonical_hash

if TYPE_CHECKING:  # only annotations: reading and checking sets needs no torch
    from prefeval.mdp import TabularMDP


@dataclass(frozen=True)
class DemonstrationProblem:
    """One thing wrong with the input, and where."""

    reason: str
    participant: str | None = None
    trajectory: int | None = None
    """1-based index of the trajectory in its set."""
    step: int | None = None
    """1-based index of the step (action) in its trajectory."""
    source: str | None = None
    """File (and line, for JSON Lines) the set came from."""
    comparison: int | None = None
    """1-based index of the comparison in its set."""
    side: str | None = None
    """Which trajectory of the comparison: a | b."""

    def __str__(self) -> str:
        where = []
        if self.source:
            where.append(self.source)
        if self.participant is not None:
            where.append(f"participant {self.participant}")
        if self.trajectory is not None:
            where.append(f"trajectory {self.trajectory}")
        if self.comparison is not None:
            where.append(f"comparison {self.comparison}")
        if self.side is not None:
            where.append(f"side {self.side}")
        if self.step is not None:
            where.append(f"step {self.step}")
        return f"{', '.join(where)}: {self.reason}" if where else self.reason


MAX_PROBLEMS_SHOWN = 100
"""Problems a refusal's message lists (``problems`` keeps every one): enough to fix a file by."""


class DemonstrationError(PrefevalError, ValueError):
    """Demonstrations that cannot be used; ``problems`` lists every one found."""

    def __init__(self, problems: Iterable[DemonstrationProblem]):
        # Once each: a set read with problems is checked too, and may meet one of them again.
        self.problems = list(dict.fromkeys(problems))
        lines = [str(p) for p in self.problems[:MAX_PROBLEMS_SHOWN]]
        if len(self.problems) > MAX_PROBLEMS_SHOWN:
            lines.append(f"... and {len(self.problems) - MAX_PROBLEMS_SHOWN} more")
        head = f"{len(self.problems)} problem(s) in the demonstrations" if len(lines) > 1 else "bad demonstration"
        super().__init__(head + ":\n  " + "\n  ".join(lines) if len(lines) > 1 else f"{head}: {lines[0]}")


PREFERENCES = ("a", "b", "equal")
SET_KEYS = ("participant", "metadata", "trajectories", "comparisons")
"""The keys of a demonstration set."""
TRAJECTORY_KEYS = ("actions", "cells", "states", "start")
"""The keys of a trajectory."""
NO_STEPS = "a trajectory needs 'actions', 'cells' or 'states'"
LABELS = {"a": 1.0, "b": 0.0, "equal": 0.5}
"""P[a ≻ b] that each answer means; ``equal`` is a tie (thesis 3.1: a tie is an answer too)."""


@dataclass(frozen=True)
class RawDemonstrationSet:
    """A demonstration set as submitted, before it is checked against an environment."""

    participant: str
    trajectories: tuple[dict[str, Any], ...]
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str | None = None
    comparisons: tuple[dict[str, Any], ...] = ()
    """{"a": trajectory, "b": trajectory, "preferred": "a" | "b" | "equal"}, as submitted."""

    def to_json(self) -> dict[str, Any]:
        """The submitted form. A set without comparisons has no ``comparisons`` key, so its hash
        is what it was before comparisons existed; one with only comparisons has no ``trajectories``."""
        out: dict[str, Any] = {"participant": self.participant, "metadata": self.metadata}
        if self.trajectories or not self.comparisons:
            out["trajectories"] = list(self.trajectories)
        if self.comparisons:
            out["comparisons"] = list(self.comparisons)
        return out

    @classmethod
    def from_json(cls, content: dict[str, Any], *, source: str | None = None) -> RawDemonstrationSet:
        """Back from ``to_json`` (content already checked when it was submitted)."""
        return cls(
            participant=content["participant"], trajectories=tuple(content.get("trajectories") or ()),
            metadata=dict(content.get("metadata") or {}), source=source,
            comparisons=tuple(content.get("comparisons") or ()),
        )

    def content_hash(self) -> str:
        """Hash of the set's content: the same set sent again is the same job."""
        return canonical_hash(self.to_json())


@dataclass(frozen=True)
class Trajectory:
    """One demonstration ζ as indices into an MDP."""

    states: np.ndarray
    """[L + 1] int64: s_0 … s_L."""
    actions: np.ndarray
    """[L] int64: a_0 … a_{L-1}."""

    def __len__(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class Comparison:
    """One pairwise answer: trajectories ``a`` and ``b`` and which the participant preferred."""

    a: Trajectory
    b: Trajectory
    preferred: str
    """a | b | equal."""

    @property
    def label(self) -> float:
        return LABELS[self.preferred]


@dataclass(frozen=True)
class DemonstrationSet:
    """One participant's demonstrations D and comparisons, resolved against an MDP."""

    participant: str
    trajectories: tuple[Trajectory, ...]
    metadata: dict[str, Any] = field(default_factory=dict)
    comparisons: tuple[Comparison, ...] = ()

    def arrival_visitation(self, n_states: int) -> np.ndarray:
        """μ_D [S]: visits to each state after a step, averaged over the trajectories."""
        arrivals = np.concatenate([t.states[1:] for t in self.trajectories])
        return np.bincount(arrivals, minlength=n_states) / len(self.trajectories)

    def reaching_a_goal(self, goal: np.ndarray) -> int:
        """How many trajectories reach a goal state (``goal`` [S], bool)."""
        return sum(bool(goal[t.states].any()) for t in self.trajectories)

    def true_returns(self, mdp: TabularMDP) -> np.ndarray:
        """[N] each trajectory's return under the true reward R(s, a, s')."""
        return np.array([true_return(mdp, t) for t in self.trajectories])


def true_return(mdp: TabularMDP, trajectory: Trajectory) -> float:
    """The trajectory's discounted return under the true reward R(s, a, s')."""
    s, a, s2 = trajectory.states[:-1], trajectory.actions, trajectory.states[1:]
    slot = np.argmax((mdp.successors[s] == s2[:, None]) & (mdp.probabilities[s, a] > 0), axis=1)
    return float((mdp.rewards[s, a, slot] * mdp.discount ** np.arange(len(a))).sum())


# -- reading files ----------------------------------------------------------------------------

def parse_demonstration_sets(data: Any, *, source: str | None = None) -> list[RawDemonstrationSet]:
    """One set (a mapping) or a list of sets, already decoded from JSON."""
    sets, problems = _parse_sets(data, source)
    if problems:
        raise DemonstrationError(problems)
    return sets


def _parse_sets(data: Any, source: str | None) -> tuple[list[RawDemonstrationSet], list[DemonstrationProblem]]:
    """(the sets that name a participant, problems with or without) of one decoded JSON value:
    a set with problems is kept, as far as it reads, for ``read_demonstration_files`` to check."""
    items = data if isinstance(data, list) else [data]
    sets, problems = [], []
    for i, item in enumerate(items, start=1):
        where = source if not isinstance(data, list) else f"{source or 'input'} item {i}"
        found, wrong = _raw_set(item, where)
        sets.extend([found] if found is not None else [])
        problems.extend(wrong)
    return sets, problems


def read_demonstration_file(path: str | Path) -> list[RawDemonstrationSet]:
    """A JSON file (one set or a list) or a JSON Lines file (one set per line).

    Read under the limits of ``prefeval.configuration`` (bytes, nesting, integer digits); any
    problem with the text is reported with the file and line."""
    sets, problems = _read_file(Path(path))
    if problems:
        raise DemonstrationError(problems)
    return sets


def read_demonstration_files(
    paths: Sequence[str | Path], *, check: Callable[[list[RawDemonstrationSet]], object]
) -> list[RawDemonstrationSet]:
    """The sets of every file, in one pass: where any text or shape is wrong, the sets that
    could be read are ``check``ed too (resolved against the environment), and every problem
    of both kinds is refused at once, so that one run lists them all."""
    sets, problems = [], []
    for path in paths:
        found, wrong = _read_file(Path(path))
        sets.extend(found)
        problems.extend(wrong)
    if problems:
        try:
            check(sets)
        except DemonstrationError as exc:
            problems.extend(exc.problems)
        raise DemonstrationError(problems)
    return sets


def _read_file(path: Path) -> tuple[list[RawDemonstrationSet], list[DemonstrationProblem]]:
    """(the sets read, the problems found) of one demonstration file."""

    def refuse(reason: str, where: str = str(path)) -> DemonstrationError:
        return DemonstrationError([DemonstrationProblem(reason, source=where)])

    try:
        return _read_sets(path, refuse)
    except DemonstrationError as exc:
        return [], exc.problems


def _read_sets(
    path: Path, refuse: Callable[[str], DemonstrationError]
) -> tuple[list[RawDemonstrationSet], list[DemonstrationProblem]]:
    data = read_bytes(
        path, what="demonstration file", max_bytes=MAX_DEMONSTRATION_FILE_BYTES,
        error=lambda message: refuse(message.removeprefix(f"{path}: ")),
    )
    try:
        # A byte-order mark (spreadsheets write one) is no part of the JSON.
        text = data.removeprefix(codecs.BOM_UTF8).decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise refuse(f"line {line}: not UTF-8 text (byte {data[exc.start]:#04x}: {exc.reason})") from None
    try:
        sets, problems = _parse_sets(_json(text), str(path))
    except _TextProblem as whole:
        if whole.decoding is None:
            raise refuse(whole.reason) from None
        first = next((line for line in text.splitlines() if line.strip()), "")
        if not _is_json(first) or len(text.strip().splitlines()) == 1:
            # Not JSON Lines either: report the one real syntax error, with its place.
            raise refuse(whole.reason) from None
        sets, problems = _read_lines(path, text)
    if not sets and not problems:
        raise refuse("no demonstration sets in the file")
    return sets, problems


def _read_lines(path: Path, text: str) -> tuple[list[RawDemonstrationSet], list[DemonstrationProblem]]:
    """The sets of a JSON Lines text, one a line, and the problems of every line."""
    sets, problems = [], []
    for number, row in enumerate(text.splitlines(), start=1):
        if not row.strip():
            continue
        where = f"{path} line {number}"
        try:
            found, wrong = _parse_sets(_json(row), where)
        except _TextProblem as exc:
            syntax = exc.decoding
            reason = exc.reason if syntax is None else f"not valid JSON ({syntax.msg}, column {syntax.colno})"
            problems.append(DemonstrationProblem(reason.removeprefix("line 1: "), source=where))
            continue
        sets.extend(found)
        problems.extend(wrong)
    return sets, problems


class _TextProblem(Exception):
    """A JSON text that cannot be taken; ``decoding`` is set for a plain syntax error."""

    def __init__(self, reason: str, decoding: json.JSONDecodeError | None = None):
        super().__init__(reason)
        self.reason, self.decoding = reason, decoding


class _Unfit:
    """Stands for a number literal that cannot be taken (too many digits, not finite)."""

    def __init__(self, token: str, reason: str):
        self.token, self.reason = token, reason


def _int(token: str) -> int | _Unfit:
    digits = len(token.lstrip("-"))
    if digits > MAX_INTEGER_DIGITS:
        return _Unfit(token, f"an integer of {digits} digits is outside the 64-bit range")
    return int(token)


def _float(token: str) -> float | _Unfit:
    value = float(token)
    return value if math.isfinite(value) else _Unfit(token, f"{token} is not allowed: numbers must be finite")


def _json(text: str) -> Any:
    """Decode JSON under the nesting and number limits; a problem says its line."""
    depth = json_depth(text.encode("utf-8", "surrogatepass"))
    if depth > MAX_NESTING:
        raise _TextProblem(f"nested {depth} levels deep; the limit is {MAX_NESTING}")
    try:
        data = json.loads(
            text, parse_int=_int, parse_float=_float,
            parse_constant=lambda token: _Unfit(token, f"{token} is not allowed: numbers must be finite"),
        )
    except json.JSONDecodeError as exc:
        raise _TextProblem(f"not valid JSON ({exc.msg}, line {exc.lineno}, column {exc.colno})", exc) from None
    unfit = _first_unfit(data)
    if unfit is not None:
        line = text.count("\n", 0, max(text.find(unfit.token), 0)) + 1
        raise _TextProblem(f"line {line}: {unfit.reason}")
    return data


def _first_unfit(value: Any) -> _Unfit | None:
    if isinstance(value, _Unfit):
        return value
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    return next((found for item in items if (found := _first_unfit(item)) is not None), None)


def _is_json(text: str) -> bool:
    try:
        _json(text)
    except _TextProblem:
        return False
    return True


def _raw_set(item: Any, source: str | None) -> tuple[RawDemonstrationSet | None, list[DemonstrationProblem]]:
    """(the set as far as it reads, None without a participant; its problems). A set with
    problems keeps its well-formed parts for checking (``read_demonstration_files``)."""
    if not isinstance(item, dict):
        return None, [DemonstrationProblem("a demonstration set must be an object", source=source)]
    participant = item.get("participant")
    if not isinstance(participant, (str, int)) or str(participant).strip() == "":
        return None, [DemonstrationProblem("'participant' (a non-empty id) is missing", source=source)]
    participant = str(participant)
    unknown = set(item) - set(SET_KEYS)
    problems = []
    if unknown:
        problems.append(DemonstrationProblem(unknown_keys(unknown, SET_KEYS), participant, source=source))
    metadata = item.get("metadata") or {}
    if not isinstance(metadata, dict):
        problems.append(DemonstrationProblem("'metadata' must be an object", participant, source=source))
        metadata = {}
    trajectories = item.get("trajectories", [])
    comparisons = item.get("comparisons", [])
    if not isinstance(trajectories, list):
        problems.append(DemonstrationProblem("'trajectories' must be a list", participant, source=source))
        trajectories = []
    if not isinstance(comparisons, list):
        problems.append(DemonstrationProblem("'comparisons' must be a list", participant, source=source))
        comparisons = []
    if not trajectories and not comparisons and not problems:
        problems.append(
            DemonstrationProblem("'trajectories' or 'comparisons' must be a non-empty list", participant, source=source)
        )
    for i, trajectory in enumerate(trajectories, start=1):
        if not _has_steps(trajectory):
            problems.append(DemonstrationProblem(NO_STEPS, participant, i, source=source))
    for i, comparison in enumerate(comparisons, start=1):
        problems.extend(_comparison_problems(comparison, participant, i, source))
    return RawDemonstrationSet(participant, tuple(trajectories), dict(metadata), source, tuple(comparisons)), problems


def _has_steps(trajectory: Any) -> bool:
    return isinstance(trajectory, dict) and bool({"actions", "cells", "states"} & set(trajectory))


def _comparison_problems(
    comparison: Any, participant: str, index: int, source: str | None
) -> list[DemonstrationProblem]:
    """What is wrong with one submitted comparison's shape (its trajectories are resolved later)."""

    def problem(reason: str, side: str | None = None) -> DemonstrationProblem:
        return DemonstrationProblem(reason, participant, source=source, comparison=index, side=side)

    if not isinstance(comparison, dict):
        return [problem("a comparison must be an object with 'a', 'b' and 'preferred'")]
    problems = []
    unknown = set(comparison) - {"a", "b", "preferred"}
    if unknown:
        problems.append(problem(unknown_keys(unknown, ("a", "b", "preferred"))))
    for side in ("a", "b"):
        if side not in comparison:
            problems.append(problem(f"'{side}' (a trajectory) is missing", side))
        elif not _has_steps(comparison[side]):
            problems.append(problem(NO_STEPS, side))
    preferred = comparison.get("preferred")
    if preferred not in PREFERENCES:
        problems.append(problem(f"'preferred' must be one of {', '.join(PREFERENCES)}, got {preferred!r}"))
    return problems


# -- resolving against an MDP -----------------------------------------------------------------

class _Fail(Protocol):
    """Records a problem of one trajectory (its place in the set already bound)."""

    def __call__(self, reason: str, step: int | None = None) -> None: ...


def resolve_demonstrations(
    *, mdp: TabularMDP, raw: RawDemonstrationSet, pad_with_stay: bool = False
) -> DemonstrationSet:
    """Turn a submitted set into state and action indices, or raise with every problem."""
    problems: list[DemonstrationProblem] = []

    def failing(**where: Any) -> _Fail:
        def fail(reason: str, step: int | None = None) -> None:
            problems.append(DemonstrationProblem(reason, raw.participant, step=step, source=raw.source, **where))

        return fail

    trajectories = []
    for i, trajectory in enumerate(raw.trajectories, start=1):
        resolved = _resolve_trajectory(mdp, trajectory, pad_with_stay, failing(trajectory=i))
        if resolved is not None:
            trajectories.append(resolved)
    comparisons = []
    for i, comparison in enumerate(raw.comparisons, start=1):
        if not isinstance(comparison, dict):
            continue  # a set read with problems (read_demonstration_files): its reader named this one
        a, b = (
            _resolve_trajectory(mdp, comparison[side], pad_with_stay, failing(comparison=i, side=side))
            if side in comparison else None
            for side in ("a", "b")
        )
        if a is not None and b is not None and comparison.get("preferred") in PREFERENCES:
            comparisons.append(Comparison(a=a, b=b, preferred=comparison["preferred"]))
    if problems:
        raise DemonstrationError(problems)
    return DemonstrationSet(raw.participant, tuple(trajectories), raw.metadata, tuple(comparisons))


def resolve_batch(
    *, mdp: TabularMDP, raw_sets: list[RawDemonstrationSet], pad_with_stay: bool = False
) -> list[DemonstrationSet]:
    """Resolve a whole batch; refuse it whole, listing the problems of every set."""
    problems, resolved = [], []
    seen: dict[str, int] = {}
    for index, raw in enumerate(raw_sets, start=1):
        if raw.participant in seen:
            problems.append(DemonstrationProblem(
                f"appears twice in the batch (sets {seen[raw.participant]} and {index})",
                raw.participant,
                source=raw.source,
            ))
            continue
        seen[raw.participant] = index
        try:
            resolved.append(resolve_demonstrations(mdp=mdp, raw=raw, pad_with_stay=pad_with_stay))
        except DemonstrationError as exc:
            problems.extend(exc.problems)
    if problems:
        raise DemonstrationError(problems)
    return resolved


def _resolve_trajectory(
    mdp: TabularMDP,
    trajectory: dict[str, Any],
    pad_with_stay: bool,
    fail: _Fail,
) -> Trajectory | None:
    """One trajectory as indices, or None after ``fail(reason, step)`` (step None: the whole)."""
    if not _has_steps(trajectory):
        fail(NO_STEPS)
        return None
    unknown = set(trajectory) - set(TRAJECTORY_KEYS)
    if unknown:
        fail(unknown_keys(unknown, TRAJECTORY_KEYS))
        return None
    state = _start_state(mdp, trajectory, fail)
    if state is None:
        return None
    states, actions = [state], []

    if "states" in trajectory:
        steps = trajectory["states"]
        if not isinstance(steps, list) or len(steps) < 1:
            fail("'states' must be a list of state indices, the start first")
            return None
        for position, s in enumerate(steps):
            if not _is_index(s, mdp.n_states):
                what = "start state" if position == 0 else "state"
                fail(
                    f"{what} index {s!r} is out of range (the MDP has {mdp.n_states} states)", position or None
                )
                return None
        states = [int(s) for s in steps]
        given = trajectory.get("actions")
        if given is not None and len(given) != len(states) - 1:
            fail(f"{len(states)} states need {len(states) - 1} actions, got {len(given)}")
            return None
        for step, (s, s2) in enumerate(itertools.pairwise(states), start=1):
            if mdp.terminal[s]:
                fail(f"the episode already ended at step {step - 1}", step)
                return None
            if given is not None:
                a = _action(mdp, given[step - 1])
                if a is None:
                    fail(_unknown_action(mdp, given[step - 1]), step)
                    return None
                if _probability(mdp, s, a, s2) <= 0:
                    fail(f"state {s2} cannot follow state {s} under action {mdp.action_names[a]}", step)
                    return None
            else:
                probs = _probability(mdp, s, None, s2)
                if probs.max() <= 0:
                    fail(f"state {s2} cannot follow state {s} under any action", step)
                    return None
                a = int(np.argmax(probs))
            actions.append(a)
    elif "cells" in trajectory:
        if mdp.cells is None:
            fail("'cells' needs a grid world; give 'states' for this environment")
            return None
        cells = trajectory["cells"]
        if not isinstance(cells, list) or not all(_is_cell(c) for c in cells):
            fail("'cells' must be a list of [row, col] pairs")
            return None
        if cells and tuple(cells[0]) == tuple(mdp.cells[state]):
            cells = cells[1:]  # the start cell may be listed first
        for step, cell in enumerate(cells, start=1):
            if mdp.terminal[state]:
                fail(f"the episode already ended at step {step - 1}", step)
                return None
            succ = mdp.successors[state]
            reach = mdp.probabilities[state].max(axis=0) > 0
            match = np.flatnonzero(reach & np.all(mdp.cells[succ] == np.asarray(cell), axis=1))
            if match.size == 0:
                here = tuple(int(v) for v in mdp.cells[state])
                fail(f"cell {tuple(cell)} is not one move away from {here}", step)
                return None
            slot = match[0]
            actions.append(int(np.argmax(mdp.probabilities[state, :, slot])))
            state = int(succ[slot])
            states.append(state)
    else:
        names = trajectory["actions"]
        if not isinstance(names, list):
            fail("'actions' must be a list of action names")
            return None
        if names and not mdp.deterministic:
            fail("action names alone do not say where a stochastic world went; give 'cells' or 'states'")
            return None
        for step, name in enumerate(names, start=1):
            if mdp.terminal[state]:
                fail(f"the episode already ended at step {step - 1}", step)
                return None
            a = _action(mdp, name)
            if a is None:
                fail(_unknown_action(mdp, name), step)
                return None
            actions.append(a)
            state = int(mdp.successors[state, np.argmax(mdp.probabilities[state, a])])
            states.append(state)

    if not actions:
        fail("the trajectory has no steps")
        return None
    if mdp.horizon is not None:
        if len(actions) > mdp.horizon:
            fail(f"{len(actions)} steps is longer than the horizon ({mdp.horizon})", mdp.horizon + 1)
            return None
        if len(actions) < mdp.horizon and not mdp.terminal[states[-1]]:
            if not pad_with_stay:
                fail(
                    f"stops after {len(actions)} steps, before the horizon ({mdp.horizon}), without finishing "
                    "the task (to accept it, set 'pad_with_stay: true' in the study file or --config)",
                    len(actions) + 1,
                )
                return None
            stay = _action(mdp, "Stay")
            if stay is None:
                fail("'pad_with_stay: true' is set, but this environment has no Stay action")
                return None
            while len(actions) < mdp.horizon:
                actions.append(stay)
                state = int(mdp.successors[states[-1], np.argmax(mdp.probabilities[states[-1], stay])])
                states.append(state)
    return Trajectory(np.array(states, dtype=np.int64), np.array(actions, dtype=np.int64))


def _start_state(mdp: TabularMDP, trajectory: dict[str, Any], fail: Callable[[str], None]) -> int | None:
    start = trajectory.get("start")
    if "states" in trajectory:
        steps = trajectory["states"]
        if isinstance(steps, list) and steps and _is_index(steps[0], mdp.n_states):
            return int(steps[0])
    if start is not None:
        if _is_index(start, mdp.n_states):
            return int(start)
        if _is_cell(start) and mdp.cells is not None:
            match = np.flatnonzero(np.all(mdp.cells == np.asarray(start), axis=1) & (mdp.start > 0))
            if match.size:
                return int(match[0])
        fail(f"start {start!r} is not a start state of this environment")
        return None
    candidates = np.flatnonzero(mdp.start > 0)
    if len(candidates) == 1:
        return int(candidates[0])
    if "states" in trajectory:
        fail("'states' must start with a state index in range")
        return None
    fail("this environment has several start states: give 'start' (a state index or [row, col])")
    return None


def _is_index(value: object, n: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < n


def _is_cell(value: object) -> bool:
    return isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, int) for v in value)


def _action(mdp: TabularMDP, name: object) -> int | None:
    if isinstance(name, int) and not isinstance(name, bool):
        return name if 0 <= name < mdp.n_actions else None
    return mdp.action_names.index(name) if name in mdp.action_names else None


def _unknown_action(mdp: TabularMDP, name: object) -> str:
    return f"unknown action {name!r} (actions are {', '.join(mdp.action_names)})"


@overload
def _probability(mdp: TabularMDP, s: int, a: None, s2: int) -> np.ndarray: ...
@overload
def _probability(mdp: TabularMDP, s: int, a: int, s2: int) -> float: ...
def _probability(mdp: TabularMDP, s: int, a: int | None, s2: int) -> np.ndarray | float:
    """T(s, a, s2), or over all actions [A] when a is None."""
    hit = mdp.successors[s] == s2
    probs = (mdp.probabilities[s][:, hit]).sum(axis=-1)
    return probs if a is None else float(probs[a])


def check_learner_input(*, learner: str, sets: Sequence[DemonstrationSet | RawDemonstrationSet]) -> None:
    """Refuse, naming every participant, sets that lack what the learner learns from."""
    problems = []
    for s in sets:
        if learner in ("comparisons", "both") and not s.comparisons:
            problems.append(
                DemonstrationProblem(
                    f"learner {learner} needs comparisons; this set has none (give it 'comparisons', "
                    "or set 'learner: demonstrations' in the study file)", s.participant,
                )
            )
        if learner in ("demonstrations", "both") and not s.trajectories:
            problems.append(
                DemonstrationProblem(
                    f"learner {learner} needs demonstrations ('trajectories'); this set has none (give it "
                    "'trajectories', or set 'learner: comparisons' in the study file)", s.participant
                )
            )
    if problems:
        raise DemonstrationError(problems)
