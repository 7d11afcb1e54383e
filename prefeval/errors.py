"""Errors of the science core. Each message says what is wrong and where."""


class SpecError(ValueError):
    """An environment specification that cannot be built; the message names the key."""


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key."""


class EvaluationError(ValueError):
    """An evaluation whose figures would mean nothing (for example α with E[R(π*)] ≤ 0)."""
