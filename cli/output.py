"""Printing: numbers and aligned tables, the same in every command.

Every value printed here may come from a participant's file or an HTTP client, so it is
cleaned of terminal control first (``terminal_text``): an ANSI or OSC escape sequence in a
participant's name would otherwise recolour, retitle or rewrite the researcher's terminal.
"""

from __future__ import annotations

import re
import sys

import click

from prefeval.verdict import verdict_agreement

# ESC sequences (CSI ``ESC [ ... final``, OSC/DCS/APC/PM/SOS strings up to BEL or ST, and the
# two-byte ones), and their 8-bit C1 forms (CSI U+009B, OSC U+009D, ...).
_ESCAPES = re.compile(
    r"(?:\x1b\[|\x9b)[0-?]*[ -/]*[@-~]"  # CSI: colours, cursor moves, erase
    r"|(?:\x1b[\]PX^_]|[\x90\x98\x9d\x9e\x9f])[^\x07\x1b\x9c]*(?:\x07|\x1b\\|\x9c)?"  # OSC, DCS, ...: titles, links
    r"|\x1b[ -/]*[0-~]?"  # other escapes (and a lone ESC)
)
# C0 controls, DEL, C1 controls, and the bidirectional overrides that reorder what is shown.
_CONTROLS = re.compile(r"[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def progress_bar(length: int, label: str):
    """The bar of every command that works through participants (evaluate, simulate, submit):
    on stderr, so that stdout stays the data (``--json``, ``--out -``)."""
    return click.progressbar(length=length, label=label, file=sys.stderr)


def terminal_text(value: object, *, keep: str = "") -> str:
    """``str(value)`` without escape sequences and control characters (``keep``: those meant,
    such as ``"\\n"`` in a multi-line message); each removed control becomes nothing, a tab
    or newline not kept becomes a space."""
    text = _ESCAPES.sub("", str(value))

    def replace(match: re.Match[str]) -> str:
        char = match.group()
        if char in keep:
            return char
        return " " if char in "\t\n\r" else ""

    return _CONTROLS.sub(replace, text)


def number(value: float | None, digits: int = 4) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}g}" if abs(value) < 1e6 else f"{value:.4e}"


def interval(low: float | None, high: float | None, digits: int = 6) -> str:
    """α's interval over R̂'s optimal policies and seeds: one number where it is one."""
    if low is None or high is None:
        return "-"
    low_text, high_text = number(low, digits), number(high, digits)
    return low_text if low_text == high_text else f"{low_text}..{high_text}"


def duration_text(seconds: float) -> str:
    """``45 s``, ``12 min``, ``3 h 20 min``: a time left, as a person reads it."""
    seconds = round(seconds)
    if seconds < 90:
        return f"{seconds} s"
    minutes = round(seconds / 60)
    return f"{minutes} min" if minutes < 90 else f"{minutes // 60} h {minutes % 60} min"


def print_table(rows: list[dict], columns: list[str]) -> None:
    """Columns aligned to their widest cell; every cell on one line, cleaned of controls."""
    cells = [{c: terminal_text(r[c]) for c in columns} for r in rows]
    widths = {c: max(len(c), *(len(r[c]) for r in cells)) for c in columns}
    click.echo("  ".join(c.ljust(widths[c]) for c in columns).rstrip())
    for r in cells:
        click.echo("  ".join(r[c].ljust(widths[c]) for c in columns).rstrip())


def horizon_text(horizon: int | None, discount: float) -> str:
    """β depends on the horizon: spare steps spent on penalties lower π̃'s return."""
    return f"{horizon} steps" if horizon is not None else f"infinite, discount {discount:g}"


def print_agreement(evaluations) -> None:
    """Simulated participants carry ``expected_verdict``: say how many verdicts match it."""
    matched, total = verdict_agreement(evaluations)
    if total:
        click.echo(f"verdicts as expected: {matched} of {total} simulated participants ({matched / total:.0%})")
