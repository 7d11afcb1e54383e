"""The content hash stored with every environment, study and demonstration set: a change to it
would make the same content a new row, so its digest is pinned."""

from __future__ import annotations

import datetime
import hashlib

from prefeval.hashing import canonical_hash


def test_the_digest_is_sha256_of_compact_sorted_json():
    value = {"b": 1, "a": [1, 2.5, "x"]}
    assert canonical_hash(value) == hashlib.sha256(b'{"a":[1,2.5,"x"],"b":1}').hexdigest()
    assert canonical_hash(value) == "169e17f8f54ae3608a7cad7defdcde468158fd398e9b0adf9c3628409347842d"


def test_key_order_does_not_matter_and_other_values_hash_as_their_str():
    assert canonical_hash({"a": 1, "b": 2}) == canonical_hash({"b": 2, "a": 1})
    assert canonical_hash({"when": datetime.date(2024, 1, 2)}) == canonical_hash({"when": "2024-01-02"})
