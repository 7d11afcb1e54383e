"""Terminal output carries no escape sequences or control characters from the data."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from cli.output import print_table, terminal_text

HOSTILE = [
    "\x1b[2J\x1b[HP1",  # clear the screen
    "\x1b]0;owned\x07P1",  # set the window title
    "\x1b]8;;http://evil.example\x1b\\P1\x1b]8;;\x1b\\",  # a hyperlink
    "\x9b31mP1",  # 8-bit CSI
    "P\x001\x08\x7f",  # NUL, backspace, DEL
    "\u202eP1",  # right-to-left override
]


@pytest.mark.parametrize("name", HOSTILE)
def test_a_table_cell_is_cleaned(name):
    import click

    @click.command()
    def show() -> None:
        print_table([{"participant": name, "alpha": -0.5}], ["participant", "alpha"])

    output = CliRunner().invoke(show).output
    assert not any((ord(c) < 32 and c != "\n") or 0x7F <= ord(c) <= 0x9F or c == "\u202e" for c in output), repr(output)
    assert "P1" in output and "-0.5" in output


def test_newlines_are_kept_only_where_meant():
    assert terminal_text("a\nb\tc") == "a b c"  # a table cell stays on one line
    assert terminal_text("line 1\nline 2", keep="\n") == "line 1\nline 2"


def test_an_error_message_is_cleaned_and_masked(monkeypatch, capsys):
    import cli.main
    from prefeval.errors import ConfigError

    def fail(**_kwargs):
        raise ConfigError("participant \x1b]0;owned\x07P1 at postgresql://lab:pa/ss@db/p\nsecond line")

    monkeypatch.setattr(cli.main.cli, "main", fail)
    with pytest.raises(SystemExit) as exit_:
        cli.main.main()
    err = capsys.readouterr().err
    assert exit_.value.code == cli.main.EXIT_CODES[ConfigError.code] == 1
    assert "\x1b" not in err and "\x07" not in err and "pa/ss" not in err
    assert "error: participant P1 at postgresql://lab:***@db/p\nsecond line" in err
