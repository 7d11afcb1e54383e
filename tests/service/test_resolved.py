"""A set's resolved form (service.store.resolved): what decodes is what was resolved, array
for array, and only under the key it was made for."""

from __future__ import annotations

import dataclasses
import io
import logging

import numpy as np
import pytest

from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.environments import load_environment
from service.store.resolved import (
    StoredSet,
    decode_resolved,
    encode_resolved,
    resolution_key,
    sets_of,
)
from tests.samples import THESIS, THESIS_SETS

ANSWERS = {  # P01's and P02's walks as a pairwise answer, beside P03's demonstration
    **THESIS_SETS[2], "participant": "P04-both",
    "comparisons": [
        {"a": {"actions": ["Down", "Up", "Right", "Left"]}, "b": {"actions": ["Down", "Up", "Stay", "Stay"]},
         "preferred": "a"},
        {"a": {"cells": [[1, 1], [2, 1], [1, 1], [1, 2], [1, 1]]}, "b": {"actions": ["Right", "Left", "Down", "Up"]},
         "preferred": "equal"},
    ],
}


def same(found, expected, where: str = "") -> None:
    """Equal value for value: arrays in dtype and every element (NaN equal to NaN), dataclasses
    field by field."""
    if isinstance(expected, np.ndarray):
        assert isinstance(found, np.ndarray) and found.dtype == expected.dtype, where
        assert np.array_equal(found, expected, equal_nan=expected.dtype.kind == "f"), where
    elif dataclasses.is_dataclass(expected):
        for f in dataclasses.fields(expected):
            same(getattr(found, f.name), getattr(expected, f.name), f"{where}.{f.name}")
    elif isinstance(expected, (list, tuple)):
        assert len(found) == len(expected), where
        for i, (a, b) in enumerate(zip(found, expected)):
            same(a, b, f"{where}[{i}]")
    elif isinstance(expected, float) and np.isnan(expected):
        assert np.isnan(found), where
    else:
        assert found == expected, where


def test_the_form_round_trips_padding_comparisons_and_many_trajectories():
    mdp = load_environment(THESIS / "environment.yaml")
    short = {"participant": "short", "trajectories": [{"actions": ["Down", "Up"]}, {"actions": ["Right"]}]}
    raw = parse_demonstration_sets([*THESIS_SETS, ANSWERS, short])
    for resolved, source in zip(resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=True), raw):
        data = encode_resolved(resolved)
        back = decode_resolved(data, raw=source, n_states=mdp.n_states, n_actions=mdp.n_actions)
        same(back, resolved)
        assert len(data) < 100  # tens of bytes for the thesis sets
    assert [len(t) for t in back.trajectories] == [4, 4]  # padded with Stay to the horizon


def test_a_form_is_used_only_for_its_world_and_padding(caplog):
    mdp = load_environment(THESIS / "environment.yaml")
    (raw,) = parse_demonstration_sets([THESIS_SETS[0]])
    (resolved,) = resolve_batch(mdp=mdp, raw_sets=[raw])
    key = resolution_key(environment_hash="a" * 64, pad_with_stay=False)
    assert key != resolution_key(environment_hash="b" * 64, pad_with_stay=False)
    assert key != resolution_key(environment_hash="a" * 64, pad_with_stay=True)
    # A form of another world, bytes that are not a form, and an .npz with a pickled array: none used.
    wrong = dataclasses.replace(resolved, trajectories=(dataclasses.replace(
        resolved.trajectories[0], states=resolved.trajectories[0].states + mdp.n_states),))
    pickled = io.BytesIO()
    np.savez(pickled, counts=np.array([1, 0], dtype=object), lengths=np.array([4]), states=np.zeros(5, int),
             actions=np.zeros(4, int))
    for data in (encode_resolved(wrong), b"not an npz", pickled.getvalue()):
        with pytest.raises(ValueError):
            decode_resolved(data, raw=raw, n_states=mdp.n_states, n_actions=mdp.n_actions)
        with caplog.at_level(logging.WARNING, logger="prefeval.store"):
            sets, fresh = sets_of([StoredSet(raw.to_json(), data, key)], mdp=mdp, key=key, pad_with_stay=False)
        assert fresh == [0] and "resolving it again" in caplog.text
        same(sets, [resolved])
    good = StoredSet(raw.to_json(), encode_resolved(resolved), key)
    assert sets_of([good], mdp=mdp, key=key, pad_with_stay=False)[1] == []
    other = resolution_key(environment_hash="b" * 64, pad_with_stay=False)
    assert sets_of([good], mdp=mdp, key=other, pad_with_stay=False)[1] == [0]  # another world: resolved
