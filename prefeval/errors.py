"""Errors a user can act on. Each message says what is wrong and where.

Every one derives from ``PrefevalError`` and carries a neutral ``code``, what kind of failure it
is; what a code becomes is the transport's business: the HTTP status in ``service.api.common``,
the exit code in ``cli.main``.
"""

from __future__ import annotations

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
