"""Errors a user can act on. Each message says what is wrong and where.

Every one derives from ``PrefevalError``, which carries what the command line exits with and
what the HTTP API answers, so neither keeps its own map of errors.
"""

from __future__ import annotations

from typing import ClassVar


class PrefevalError(Exception):
    """Base of every error a user can act on (bad input, a refused request, a server down)."""

    exit_code: ClassVar[int] = 1
    """What ``prefeval`` exits with."""
    http_status: ClassVar[int] = 422
    """What the HTTP API answers."""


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
