"""Errors a user can act on. Each message says what is wrong and where.

Every one derives from ``PrefevalError`` and carries a neutral ``code``, what kind of failure it
is; what a code becomes is the transport's business: the HTTP status in ``service.api.common``,
the exit code in ``cli.main``.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import ClassVar, Literal

ErrorCode = Literal["invalid", "not_found", "forbidden", "conflict", "unavailable"]
ERROR_CODES: tuple[ErrorCode, ...] = ("invalid", "not_found", "forbidden", "conflict", "unavailable")


class PrefevalError(Exception):
    """Base of every error a user can act on (bad input, a refused request, a server down)."""

    code: ClassVar[ErrorCode] = "invalid"
    """invalid (the input, a setting or a limit), not_found, forbidden, conflict, or unavailable
    (a server that cannot be reached: trying again later may help)."""


class SpecError(PrefevalError, ValueError):
    """An environment specification that cannot be built; the message names the key."""


class ConfigError(PrefevalError, ValueError):
    """A configuration value that cannot be used; the message names the key."""


class EvaluationError(PrefevalError, ValueError):
    """An evaluation whose figures would mean nothing (for example α with E[R(π*)] ≤ 0)."""


class DivergenceError(EvaluationError):
    """The IRL diverged (a non-finite loss): the message names the participant and iteration."""


class LimitExceeded(PrefevalError, ValueError):
    """Input over one of the resource limits; the message names the limit and its setting."""


class NonFiniteError(EvaluationError):
    """A figure derived from finite input came out infinite or NaN (an overflow): the message
    names the figure and, where it can, the number of the input that overflowed."""


def did_you_mean(word: object, choices: Iterable[object]) -> str:
    """" (did you mean 'x'?)" for the choice closest to a misspelled ``word`` (difflib), or ""."""
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def unknown_keys(unknown: Iterable[object], allowed: Iterable[object]) -> str:
    """"unknown key 'x' (did you mean 'y'?)": each unknown key, with the allowed one it is closest to."""
    allowed = list(allowed)
    named = [repr(key) + did_you_mean(key, allowed) for key in sorted(unknown, key=str)]
    return f"unknown key{'s' if len(named) > 1 else ''} {', '.join(named)}"
