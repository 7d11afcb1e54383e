"""Printing: numbers and aligned tables, the same in every command."""

from __future__ import annotations

import click


def number(value: float | None, digits: int = 4) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}g}" if abs(value) < 1e6 else f"{value:.4e}"


def print_table(rows: list[dict], columns: list[str]) -> None:
    widths = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in columns}
    click.echo("  ".join(c.ljust(widths[c]) for c in columns).rstrip())
    for r in rows:
        click.echo("  ".join(str(r[c]).ljust(widths[c]) for c in columns).rstrip())


def horizon_text(horizon: int | None, discount: float) -> str:
    """β depends on the horizon: spare steps spent on penalties lower π̃'s return."""
    return f"{horizon} steps" if horizon is not None else f"infinite, discount {discount:g}"


def print_agreement(evaluations) -> None:
    """Simulated participants carry ``expected_verdict``: say how many verdicts match it."""
    from prefeval.verdict import verdict_agreement

    matched, total = verdict_agreement(evaluations)
    if total:
        click.echo(f"verdicts as expected: {matched} of {total} simulated participants ({matched / total:.0%})")
