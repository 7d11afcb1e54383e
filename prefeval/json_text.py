"""The bracket structure of a JSON text, found in one vectorised pass, and a parse in pieces.

Both serve bodies up to megabytes from the open internet. The scan reads each byte once, in
numpy (which lets other threads run), so its cost is linear whatever the text holds. The parse
gives what ``json.loads`` gives, with the same hooks, but splits large arrays and objects
into pieces of whole members, each its own ``json.loads``: no single call holds the
interpreter for longer than a piece takes. Written here because a streaming parser (ijson)
would bring its own number, duplicate-key and error rules, not the standard library's.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

PIECE_BYTES = 131_072
"""The most a piece holds, unless one member alone is larger and not a container (a long
string): about 5-10 ms of ``json.loads``."""

_QUOTE, _BACKSLASH = ord('"'), ord("\\")
_OPENS, _CLOSES = b"[{", b"]}"
_STRUCTURAL = np.zeros(256, dtype=bool)
_STRUCTURAL[list(b"[]{},:")] = True
_BLOCK = 1 << 20
_STEP = np.zeros(256, dtype=np.int8)
_STEP[list(_OPENS)], _STEP[list(_CLOSES)] = 1, -1


@dataclass(frozen=True)
class Structure:
    """Where a JSON text's brackets, commas and colons are, outside its strings.

    ``positions`` are byte offsets, ``kinds`` the bytes there, ``depth`` the nesting after each
    (an open bracket counts itself). A string left open runs to the end of the text."""

    positions: np.ndarray
    kinds: np.ndarray
    depth: np.ndarray
    open_string: int | None
    """Where a string that never closes begins."""

    @property
    def max_depth(self) -> int:
        return int(self.depth.max(initial=0))


def scan(body: bytes) -> Structure:
    """The structure of ``body`` (UTF-8: every structural byte is ASCII, which no byte of a
    longer UTF-8 sequence is)."""
    if len(body) >= 2**31:
        raise ValueError("a JSON text of 2 GB or more")  # offsets are 32-bit
    codes = np.frombuffer(body, dtype=np.uint8)
    is_quote = codes == _QUOTE
    is_backslash = codes == _BACKSLASH
    if is_backslash.any() and is_quote.any():
        # A quote is escaped where an odd run of backslashes ends just before it. Prefix counts
        # and 32-bit indices: 10 MB of \" is 4.9 million quotes and as many backslashes.
        quotes, backslashes = _indices(is_quote), _indices(is_backslash)
        run_start = np.arange(len(backslashes), dtype=np.int32)
        run_start[1:][backslashes[1:] == backslashes[:-1] + 1] = 0
        np.maximum.accumulate(run_start, out=run_start)
        before = np.maximum(quotes - 1, 0)
        ends_run = is_backslash[before] & (quotes > 0)
        rank = np.cumsum(is_backslash, dtype=np.int32)[before] - 1  # the backslash just before
        run_length = quotes - backslashes[run_start[np.maximum(rank, 0)]]
        del run_start, rank, before
        is_quote[quotes[ends_run & (run_length % 2 == 1)]] = False
    del is_backslash
    positions = _indices(_STRUCTURAL[codes])
    quotes = _indices(is_quote)
    if len(quotes):  # inside a string where an odd number of real quotes come before
        positions = positions[(np.cumsum(is_quote, dtype=np.int32)[positions] & 1) == 0]
    kinds = codes[positions]
    depth = np.cumsum(_STEP[kinds], dtype=np.int32)
    open_string = int(quotes[-1]) if len(quotes) % 2 else None
    return Structure(positions, kinds, depth, open_string)


def _indices(mask: np.ndarray) -> np.ndarray:
    """Where ``mask`` is true, as 32-bit offsets, found a block at a time: numpy's own are 64-bit,
    twice the memory for each of millions."""
    found = np.empty(int(np.count_nonzero(mask)), dtype=np.int32)
    filled = 0
    for start in range(0, len(mask), _BLOCK):
        block = np.flatnonzero(mask[start : start + _BLOCK])
        found[filled : filled + len(block)] = block + start
        filled += len(block)
    return found


def loads(
    body: bytes,
    *,
    structure: Structure | None = None,
    between: Callable[[], None] = lambda: None,
    piece_bytes: int = PIECE_BYTES,
    **hooks: Any,
) -> Any:
    """``json.loads(body, **hooks)``, parsed in pieces of at most ``piece_bytes``; ``between``
    runs after each piece (a budget's check). Errors are ``json.JSONDecodeError`` placed in
    the whole text. A text that is not UTF-8 without a BOM (a NUL byte: UTF-16 or 32) is left
    whole to ``json.loads``, as is one that is not an array or object."""
    if len(body) <= piece_bytes or b"\x00" in body or body.startswith(b"\xef\xbb\xbf"):
        return json.loads(body, **hooks)
    structure = structure or scan(body)
    return _Pieces(body, structure, between, piece_bytes, hooks).value()


class _Pieces:
    def __init__(
        self, body: bytes, structure: Structure, between: Callable[[], None], piece_bytes: int, hooks: dict[str, Any]
    ):
        self.body, self.s, self.between, self.piece_bytes, self.hooks = body, structure, between, piece_bytes, hooks

    def value(self) -> Any:
        s, body = self.s, self.body
        if not len(s.positions) or s.kinds[0] not in _OPENS or body[: s.positions[0]].strip():
            return self._parse(0, len(body))  # a lone string or number, or text before the bracket
        # Refused here, not by json.loads after it has read the whole text.
        if s.open_string is not None:
            raise self._error("Unterminated string starting at", s.open_string)
        close = self._close_of(0, len(s.positions))
        if close is None:
            raise self._error("Expecting ',' delimiter", len(body))
        after = int(s.positions[close]) + 1
        if body[after:].strip():
            raise self._error("Extra data", after + len(body[after:]) - len(body[after:].lstrip()))
        return self._container(0, close)

    def _close_of(self, open_index: int, end: int) -> int | None:
        """The structural index closing the container opened at ``open_index``."""
        depth = self.s.depth
        back = np.flatnonzero(depth[open_index + 1 : end] == depth[open_index] - 1)
        return open_index + 1 + int(back[0]) if len(back) else None

    def _container(self, open_index: int, close: int) -> Any:
        s = self.s
        opener, closer = int(s.kinds[open_index]), int(s.kinds[close])
        if _CLOSES[_OPENS.index(opener)] != closer:
            raise self._error(f"'{chr(closer)}' closes the '{chr(opener)}'", int(s.positions[close]))
        inner = slice(open_index + 1, close)
        commas = np.flatnonzero((s.kinds[inner] == ord(",")) & (s.depth[inner] == s.depth[open_index]))
        commas += open_index + 1
        # Member k is body[bounds[k]:bounds[k + 1] - 1], its comma (or the bracket) after it.
        bounds = np.r_[s.positions[open_index], s.positions[commas], s.positions[close]] + 1
        is_large = np.diff(bounds) > self.piece_bytes
        # A large member alone; the others in runs, cut where the text crosses a piece's size.
        bucket = (bounds[:-1] - bounds[0]) // self.piece_bytes + 2 * np.cumsum(is_large)
        cuts = [int(c) for c in np.flatnonzero(np.diff(bucket)) + 1]
        is_array = opener == ord("[")
        out: Any = [] if is_array else {}
        lone_member = len(bounds) == 2
        for first, last in zip([0, *cuts], [*cuts, len(bounds) - 1], strict=True):
            if is_large[first]:
                member_first = open_index + 1 if first == 0 else int(commas[first - 1]) + 1
                member_last = int(commas[first]) if first < len(commas) else close
                self._large_member(out, is_array, member_first, member_last, int(bounds[first]), int(bounds[first + 1]))
                continue
            start, end = int(bounds[first]), int(bounds[last])
            if last - first == 1 and not lone_member and not self.body[start : end - 1].strip():
                # An empty member alone in its piece would parse as an empty container.
                expected = "Expecting value" if is_array else "Expecting property name enclosed in double quotes"
                raise self._error(expected, end - 1)
            self._add(out, is_array, start, end)
        return out

    def _large_member(self, out: Any, is_array: bool, first: int, last: int, start: int, end: int) -> None:
        """A member over a piece: a container is parsed in pieces of its own."""
        s, body = self.s, self.body
        value_index = first
        key = None
        if not is_array:
            if not (first < last and s.kinds[first] == ord(":") and s.depth[first] == s.depth[first - 1]):
                return self._add(out, is_array, start, end)  # no colon where one must be: json.loads says so
            colon = first
            key = self._parse(start, int(s.positions[colon]))
            if not isinstance(key, str):
                raise self._error("Expecting property name enclosed in double quotes", start)
            value_index, start = colon + 1, int(s.positions[colon]) + 1
        value: Any = None
        if value_index < last and s.kinds[value_index] in _OPENS and not body[start : s.positions[value_index]].strip():
            close = self._close_of(value_index, last + 1)
            if close is not None and close < last and not body[s.positions[close] + 1 : end - 1].strip():
                value = self._container(value_index, close)
        if value is None:  # a long string or number, or text json.loads will refuse
            value = self._parse(start, end - 1)
        if is_array:
            out.append(value)
        else:
            out[key] = value
        return None

    def _add(self, out: Any, is_array: bool, start: int, end: int) -> None:
        """Members ``body[start:end]`` (each with its comma, the last with the closing bracket)."""
        opener = b"[" if is_array else b"{"
        piece = self._parse(start, end - 1, opener)
        if is_array:
            out.extend(piece)
        else:
            out.update(piece)

    def _parse(self, start: int, end: int, opener: bytes = b"") -> Any:
        text = self.body[start:end]
        if opener:
            text = opener + text + (b"]" if opener == b"[" else b"}")
        try:
            value = json.loads(text, **self.hooks)
        except json.JSONDecodeError as exc:
            offset = len(self.body[:start].decode("utf-8", "replace"))
            raise self._error(exc.msg, None, offset + exc.pos - len(opener)) from None
        self.between()
        return value

    def _error(self, message: str, byte: int | None, char: int | None = None) -> json.JSONDecodeError:
        text = self.body.decode("utf-8", "replace")
        if char is None:
            char = len(self.body[:byte].decode("utf-8", "replace"))
        return json.JSONDecodeError(message, text, min(max(char, 0), len(text)))
