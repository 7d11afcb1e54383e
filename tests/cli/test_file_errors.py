"""The command line names what is wrong with a file it reads, in the user's terms (file, line,
what), where Python's catch-all (ValueError, RecursionError, UnicodeDecodeError, MemoryError)
used to show."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli.test_cli import THESIS_ENV, run_main


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (b'{"participant": "P1", "trajectories": [{"actions": [' + b"9" * 5000 + b"]}]}\n",
         "line 1: an integer of 5000 digits is outside the 64-bit range"),
        (b"[" * 100_000 + b"]" * 100_000, "nested 100000 levels deep; the limit is 32"),
        (b'{"participant": "P1"}\n{"participant": "\xff"}\n', "line 2: not UTF-8 text (byte 0xff"),
    ],
)
def test_a_bad_set_file_is_one_line_naming_file_line_and_what(monkeypatch, capsys, tmp_path, text, expected):
    demos = tmp_path / "sets.jsonl"
    demos.write_bytes(text)
    code, _, err = run_main(monkeypatch, capsys, "evaluate", "--env", THESIS_ENV, "--demos", str(demos))
    assert code != 0
    assert f"{demos}: {expected}" in err or f"{demos} {expected}" in err, err
    assert "Traceback" not in err and err.strip().count("\n") == 0, err


def test_dev_zero_as_a_set_file_is_refused_by_size(monkeypatch, capsys):
    code, _, err = run_main(monkeypatch, capsys, "evaluate", "--env", THESIS_ENV, "--demos", "/dev/zero")
    assert code != 0 and "/dev/zero: the demonstration file is larger than the limit of 100,000,000 bytes" in err


def test_an_alias_in_an_environment_file_is_one_line(monkeypatch, capsys, tmp_path):
    env = tmp_path / "env.yaml"
    env.write_text(Path(THESIS_ENV).read_text() + "x: &a [1, 2]\ny: *a\n")
    code, _, err = run_main(monkeypatch, capsys, "solve", "--env", str(env))
    assert code != 0
    assert err.strip().count("\n") == 0, err
    assert "aliases (*a) are not allowed" in err and str(env) in err
