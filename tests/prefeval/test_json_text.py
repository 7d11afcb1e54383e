"""prefeval.json_text: the structure scan and the parse in pieces give what json.loads gives."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prefeval import json_text

TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",)) | st.sampled_from('"\\[]{},:'), max_size=12)
VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**30), 10**30) | st.floats(allow_nan=False) | TEXT,
    lambda children: st.lists(children, max_size=6) | st.dictionaries(TEXT, children, max_size=6),
    max_leaves=40,
)


def encoded(value, spaced: bool) -> bytes:
    text = json.dumps(value, ensure_ascii=False, indent=1 if spaced else None)
    return text.encode("utf-8")


def depth_by_recursion(value) -> int:
    if isinstance(value, list):
        return 1 + max((depth_by_recursion(v) for v in value), default=0)
    if isinstance(value, dict):
        return 1 + max((depth_by_recursion(v) for v in value.values()), default=0)
    return 0


@settings(max_examples=300, deadline=None)
@given(VALUES, st.booleans(), st.integers(1, 64))
def test_pieces_parse_to_what_json_loads_gives(value, spaced, piece_bytes):
    body = encoded(value, spaced)
    assert json_text.loads(body, piece_bytes=piece_bytes) == json.loads(body)
    assert json_text.scan(body).max_depth == depth_by_recursion(value)


@settings(max_examples=300, deadline=None)
@given(VALUES, st.integers(0, 10_000), st.sampled_from([b"", b",", b"]", b"}", b":", b'"', b"\\", b"x", b"[", b"{"]),
       st.integers(1, 32))
def test_a_broken_text_is_refused_where_json_loads_refuses_it(value, at, insert, piece_bytes):
    body = encoded(value, False)
    at %= len(body) + 1
    broken = body[:at] + insert + body[at + (insert == b""):]
    try:
        expected = json.loads(broken)
    except ValueError:  # JSONDecodeError, or UnicodeDecodeError where a character was cut
        with pytest.raises(ValueError):
            json_text.loads(broken, piece_bytes=piece_bytes)
    else:
        assert json_text.loads(broken, piece_bytes=piece_bytes) == expected


def test_duplicate_keys_keep_the_first_place_and_the_last_value_across_pieces():
    body = b'{"a": 1, "b": [' + b"0," * 50 + b'0], "a": 2}'
    assert list(json_text.loads(body, piece_bytes=8).items()) == list(json.loads(body).items())


def test_an_error_in_a_piece_is_placed_in_the_whole_text():
    body = b'[\n"\xc3\xa9t\xc3\xa9",' + b"1," * 40 + b"\n 1 2]"
    with pytest.raises(json.JSONDecodeError) as whole:
        json.loads(body)
    with pytest.raises(json.JSONDecodeError) as pieces:
        json_text.loads(body, piece_bytes=16)
    assert (pieces.value.lineno, pieces.value.colno) == (whole.value.lineno, whole.value.colno)


def test_escaped_quotes_and_brackets_in_strings_do_not_count():
    body = rb'["\\", "\"[[", {"k\\\"": "]}"}, [[["\\\\"]]]]'
    assert json_text.scan(body).max_depth == 4
    assert json_text.loads(body, piece_bytes=4) == json.loads(body)


def test_an_unterminated_string_is_refused_without_reading_on():
    body = b'{"participant": "' + b'\\"' * 100_000
    with pytest.raises(json.JSONDecodeError, match="Unterminated string"):
        json_text.loads(body)
    assert json_text.scan(body).max_depth == 1


def test_the_hooks_reach_every_piece():
    body = json.dumps([[1, 2.5, float("nan")]] * 100).encode()
    seen = json_text.loads(body, piece_bytes=32, parse_int=lambda t: ("int", t), parse_constant=lambda t: t)
    assert seen == [[("int", "1"), 2.5, "NaN"]] * 100


def test_between_runs_after_every_piece():
    body = json.dumps(list(range(10_000))).encode()
    calls = []
    assert json_text.loads(body, piece_bytes=1024, between=lambda: calls.append(1)) == list(range(10_000))
    assert len(body) / 1024 <= len(calls) <= 2 * len(body) / 1024 + 2
