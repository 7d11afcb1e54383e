"""Files read with limits: YAML without aliases, nesting and size caps; demonstration files
whose text is refused in the user's terms (file, line, what is wrong)."""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import pytest

from prefeval.configuration import MAX_FILE_BYTES, MAX_NESTING, read_yaml
from prefeval.demonstrations import DemonstrationError, read_demonstration_file
from prefeval.environments import load_spec
from prefeval.errors import ConfigError, SpecError

BILLION_LAUGHS = "kind: coinworld\n" + "a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
    f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 10)
)


def test_an_alias_bomb_is_refused_at_once_in_little_memory(tmp_path: Path) -> None:
    path = tmp_path / "environment.yaml"
    path.write_text(BILLION_LAUGHS)  # 9**10 = 3.5e9 strings when expanded
    tracemalloc.start()
    started = time.perf_counter()
    with pytest.raises(SpecError, match=r"line 3, column 10: aliases \(\*a0\) are not allowed"):
        load_spec(path)
    seconds = time.perf_counter() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"alias bomb refused in {seconds * 1000:.1f} ms, peak {peak / 1e6:.2f} MB")
    assert seconds < 1.0
    assert peak < 100e6


def test_deep_nesting_is_refused_with_its_line(tmp_path: Path) -> None:
    path = tmp_path / "study.yaml"
    path.write_text("name: x\nenvironment:\n  deep: " + "[" * 100_000 + "]" * 100_000 + "\n")
    started = time.perf_counter()
    message = rf"{path}: not valid YAML \(line 3, column 39: nested more than {MAX_NESTING} levels deep\)"
    with pytest.raises(ConfigError, match=message):
        read_yaml(path, what="study file")
    assert time.perf_counter() - started < 5


def test_an_over_size_file_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    path = tmp_path / "environment.yaml"
    path.write_bytes(b"kind: coinworld\n" + b"#" * MAX_FILE_BYTES)
    with pytest.raises(SpecError, match=rf"larger than the limit of {MAX_FILE_BYTES:,} bytes"):
        load_spec(path)
    with pytest.raises(ConfigError, match="larger than the limit"):
        read_yaml("/dev/zero", what="configuration")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b"iterations: " + b"9" * 5000 + b"\n", r"line 1, column 13: an integer of 5000 digits"),
        (b"name: \xff\n", r"invalid start byte"),
        (b"a: [1\n", r"line 2, column 1: while parsing a flow sequence"),
    ],
)
def test_bad_yaml_text_names_the_file_and_what(tmp_path: Path, text: bytes, message: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_bytes(text)
    with pytest.raises(ConfigError, match=rf"(?s){path}: not valid YAML \(.*{message}"):
        read_yaml(path, what="configuration")


def test_plain_yaml_still_reads(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("irl: {hidden_sizes: [8, 8], learning_rate: 0.01}\nseed: 0x10\n")
    assert read_yaml(path, what="configuration") == {"irl": {"hidden_sizes": [8, 8], "learning_rate": 0.01}, "seed": 16}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b'{"participant": "P1", "trajectories": [{"actions": [' + b"9" * 5000 + b"]}]}\n",
         r"big: line 1: an integer of 5000 digits is outside the 64-bit range"),
        (b'{"participant": "P0", "trajectories": [{"actions": ["Up"]}]}\n{"participant": "P1", "x": 1e999}\n',
         r"big line 2: 1e999 is not allowed: numbers must be finite"),
        (b"[" * 100_000 + b"]" * 100_000, r"big: nested 100000 levels deep; the limit is 32"),
        (b'{"participant": "P1"}\n{"participant": "P\xff"}\n', r"big: line 2: not UTF-8 text \(byte 0xff"),
    ],
)
def test_a_bad_demonstration_file_is_named_in_the_users_terms(tmp_path: Path, text: bytes, message: str) -> None:
    path = tmp_path / "big"
    path.write_bytes(text)
    with pytest.raises(DemonstrationError, match=message):
        read_demonstration_file(path)


def test_a_demonstration_file_without_end_is_refused_by_size() -> None:
    with pytest.raises(DemonstrationError, match=r"/dev/zero: the demonstration file is larger than the limit"):
        read_demonstration_file("/dev/zero")
