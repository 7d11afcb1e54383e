"""A demonstration set's resolved form: the state and action indices the submit's check made,
kept on its row (``demonstration_sets.resolved``) so that nothing downstream resolves it again.

The form is one zlib-compressed array of little-endian int64, read back with ``np.frombuffer``
(no pickle, no parser):

    [N, M, L_1 … L_{N+2M}, the states of every trajectory, the actions of every trajectory]

N trajectories and M comparisons; L_i the steps (actions) of the i-th trajectory, counting the
set's trajectories first, then each comparison's ``a`` and ``b`` in turn; trajectory i's
s_0 … s_{L_i} and a_0 … a_{L_i − 1} end to end in that order. A thesis sample set is about 30
bytes and reads in 15 µs (an ``.npz`` of the same arrays: 800 bytes, 400 µs, zipfile's cost);
20 walks of 40 steps in a 5×5 coin world 1.7 kB (its JSON 6.6 kB), read in 50 µs where
resolving them again takes 1.5 ms.

The participant, the metadata and each comparison's answer are the raw JSON's, beside it.
``resolved_for`` is the key of what the indices mean: ``resolution_key`` of the format, the
environment's spec hash and the padding rule. A form under any other key, one that does not
decode, or none at all (a row stored before migration 0007) is never used: the set is resolved
from its JSON instead (``sets_of`` says which, so that a writer can keep the form it made).
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefeval.demonstrations import (
    Comparison,
    DemonstrationSet,
    RawDemonstrationSet,
    Trajectory,
    resolve_demonstrations,
)
from prefeval.hashing import canonical_hash

if TYPE_CHECKING:
    from prefeval.mdp import TabularMDP
    from service.store.models import DemonstrationSetRow

log = logging.getLogger("prefeval.store")

RESOLVED_FORMAT = 1
"""Raised when the layout above, or what a state index means for a spec, changes: every stored
form then has another key and is resolved again."""
_INT = np.dtype("<i8")


def resolution_key(*, environment_hash: str, pad_with_stay: bool) -> str:
    """What a resolved form was made for: the format, the world (its spec hash) and the padding."""
    return canonical_hash({"format": RESOLVED_FORMAT, "environment": environment_hash, "pad_with_stay": pad_with_stay})


def encode_resolved(resolved: DemonstrationSet) -> bytes:
    """The set's indices in the module's form."""
    trajectories = [*resolved.trajectories, *(t for c in resolved.comparisons for t in (c.a, c.b))]
    head = [len(resolved.trajectories), len(resolved.comparisons), *(len(t) for t in trajectories)]
    parts = [np.asarray(head), *(t.states for t in trajectories), *(t.actions for t in trajectories)]
    return zlib.compress(np.concatenate(parts).astype(_INT).tobytes(), 1)  # level 1: the submit's hot path


def decode_resolved(data: bytes, *, raw: RawDemonstrationSet, n_states: int, n_actions: int) -> DemonstrationSet:
    """The set back from ``encode_resolved``'s bytes and its raw JSON; ValueError when the bytes
    do not hold a form of this set in a world of ``n_states`` states and ``n_actions`` actions."""
    try:
        values = np.frombuffer(zlib.decompress(data), dtype=_INT).astype(np.int64)
    except (zlib.error, ValueError) as exc:  # not zlib, or not a whole number of int64
        raise ValueError(f"not a resolved set ({exc})") from None
    n, m = (int(v) for v in values[:2]) if len(values) >= 2 else (-1, -1)
    if (n, m) != (len(raw.trajectories), len(raw.comparisons)):
        raise ValueError(f"not {len(raw.trajectories)} trajectories and {len(raw.comparisons)} comparisons")
    lengths = values[2 : 2 + n + 2 * m]
    steps = int(lengths.sum())
    states, actions = values[2 + len(lengths) : -steps or None], values[len(values) - steps :]
    if (lengths < 1).any() or len(states) != steps + len(lengths) or len(values) != 2 + 2 * len(lengths) + 2 * steps:
        raise ValueError("the lengths do not add up")
    if states.size and (states.min() < 0 or states.max() >= n_states):
        raise ValueError(f"a state index outside 0..{n_states - 1}")
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        raise ValueError(f"an action index outside 0..{n_actions - 1}")
    ends = np.cumsum(lengths)
    trajectories = [
        Trajectory(states[start + i : end + i + 1], actions[start:end])
        for i, (start, end) in enumerate(zip(ends - lengths, ends))
    ]
    comparisons = tuple(
        Comparison(a=trajectories[n + 2 * i], b=trajectories[n + 2 * i + 1], preferred=answer["preferred"])
        for i, answer in enumerate(raw.comparisons)
    )
    return DemonstrationSet(raw.participant, tuple(trajectories[:n]), raw.metadata, comparisons)


@dataclass(frozen=True)
class StoredSet:
    """What a set's row holds: the set as submitted and, since 0007, its resolved form."""

    content: dict[str, Any]
    resolved: bytes | None = None
    resolved_for: str | None = None

    @classmethod
    def of_row(cls, row: DemonstrationSetRow) -> StoredSet:
        return cls(content=row.content, resolved=row.resolved, resolved_for=row.resolved_for)


def sets_of(
    stored: Sequence[StoredSet], *, mdp: TabularMDP, key: str, pad_with_stay: bool
) -> tuple[list[DemonstrationSet], list[int]]:
    """(each set resolved, the positions of those resolved here): a set's stored form when it
    was made for ``key``; else (no form yet, another key, bytes that do not decode) the set
    resolved from its JSON, raising DemonstrationError as the submit's check would have."""
    out, fresh = [], []
    for position, row in enumerate(stored):
        raw = RawDemonstrationSet.from_json(row.content)
        if row.resolved is not None and row.resolved_for == key:
            try:
                out.append(decode_resolved(row.resolved, raw=raw, n_states=mdp.n_states, n_actions=mdp.n_actions))
                continue
            except ValueError as exc:  # a damaged form: the JSON is the truth
                log.warning("the resolved form of %r does not decode (%s); resolving it again", raw.participant, exc)
        out.append(resolve_demonstrations(mdp=mdp, raw=raw, pad_with_stay=pad_with_stay))
        fresh.append(position)
    return out, fresh
