"""Resource limits: refuse an environment or a configuration before anything its size is allocated.

A library caller passes nothing and gets no limit (``ResourceLimits()``); the service builds
the limits from its settings, with ``setting_prefix="PREFEVAL_"`` so that every refusal names
the environment variable that raises it:

    tabular: n_states 1000000000000 is over the limit of 2,000,000 states (PREFEVAL_MAX_STATES)

Every check is arithmetic on numbers read from the specification or the configuration; none
builds an array.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from prefeval.errors import ConfigError, LimitExceeded


@dataclass(frozen=True)
class ResourceLimits:
    """The largest environment and configuration accepted; None is no limit."""

    max_states: int | None = None
    max_transitions: int | None = None
    """Stored (state, action, successor) entries, and stored feature entries S · F."""
    max_horizon: int | None = None
    max_features: int | None = None
    max_network_parameters: int | None = None
    max_irl_iterations: int | None = None
    max_q_learning_episodes: int | None = None
    max_q_learning_steps: int | None = None
    """``q_learning.max_steps``: steps of one episode."""
    max_layers: int | None = None
    """Hidden layers of the reward network (``len(irl.hidden_sizes)``)."""
    max_layer_width: int | None = None
    max_comparison_iterations: int | None = None
    max_ensemble: int | None = None
    """``comparisons.ensemble``: reward models per participant."""
    max_seed_ensemble: int | None = None
    setting_prefix: str = ""
    """Prefix of the setting named in a refusal: "PREFEVAL_" names PREFEVAL_MAX_STATES."""

    def setting(self, name: str) -> str:
        return f"{self.setting_prefix}{name.upper()}" if self.setting_prefix else name

    def check(self, name: str, value: int, *, where: str, what: str, unit: str) -> None:
        """Refuse ``value`` over the limit ``name``: "where: what value is over the limit of N unit (SETTING)"."""
        limit = getattr(self, name)
        if limit is not None and value > limit:
            raise LimitExceeded(
                f"{where}: {what} {value} is over the limit of {limit:,} {unit} ({self.setting(name)})"
            )

    # -- environments -----------------------------------------------------------------------
    def check_states(self, n_states: int, *, where: str, what: str = "n_states") -> None:
        self.check("max_states", n_states, where=where, what=what, unit="states")

    def check_transitions(self, entries: int, *, where: str, what: str) -> None:
        self.check("max_transitions", entries, where=where, what=what, unit="entries")

    def check_horizon(self, horizon: int | None, *, where: str) -> None:
        if horizon is not None:
            self.check("max_horizon", horizon, where=where, what="horizon", unit="steps")

    def check_features(self, n_states: int, n_features: int, *, where: str) -> None:
        """F columns (the network's input) and the S · F stored entries of the feature matrix."""
        self.check("max_features", n_features, where=where, what="features (columns)", unit="features")
        self.check_transitions(n_states * n_features, where=where, what="feature entries S·F")

    # -- configurations ---------------------------------------------------------------------
    def check_network(self, hidden_sizes: Iterable[int], *, n_features: int, where: str = "irl") -> None:
        hidden_sizes = list(hidden_sizes)
        self.check("max_layers", len(hidden_sizes), where=where, what="hidden layers (hidden_sizes)", unit="layers")
        widest = max(hidden_sizes, default=0)
        self.check("max_layer_width", widest, where=where, what="hidden layer width", unit="units")
        parameters = network_parameters(n_features=n_features, hidden_sizes=hidden_sizes)
        self.check(
            "max_network_parameters", parameters, where=where,
            what=f"hidden_sizes {hidden_sizes} on {n_features} feature(s) make", unit="parameters",
        )

    def check_config(self, config: Any, *, n_features: int | None = None) -> None:
        """An ``EvaluationConfig``: its sizes under the limits and its numbers sensible.

        Without ``n_features`` the network is checked with one input feature, a lower bound;
        check it again with the environment's once it is known.
        """
        irl = config.irl
        check_irl_numbers(irl)
        self.check("max_irl_iterations", irl.iterations, where="irl", what="iterations", unit="iterations")
        self.check(
            "max_q_learning_episodes", config.q_learning.episodes, where="q_learning", what="episodes", unit="episodes"
        )
        self.check(
            "max_q_learning_steps", config.q_learning.max_steps, where="q_learning", what="max_steps", unit="steps"
        )
        comparisons = config.comparisons
        self.check(
            "max_comparison_iterations", comparisons.iterations, where="comparisons", what="iterations",
            unit="iterations",
        )
        self.check("max_ensemble", comparisons.ensemble, where="comparisons", what="ensemble", unit="reward models")
        self.check("max_seed_ensemble", config.seed_ensemble, where="study", what="seed_ensemble", unit="seeds")
        self.check_network(irl.hidden_sizes, n_features=n_features or 1)


def network_parameters(*, n_features: int, hidden_sizes: Iterable[int]) -> int:
    """Weights and biases of one reward network F → hidden … → 1: Σ fan_in · fan_out + fan_out."""
    sizes = [int(n_features), *(int(h) for h in hidden_sizes), 1]
    return sum(fan_in * fan_out + fan_out for fan_in, fan_out in itertools.pairwise(sizes))


def check_irl_numbers(irl: Any) -> None:
    """Values ``IRLConfig.check`` lets through that would only waste a worker: an infinite or
    huge step (``learning_rate: 1e308`` diverges at once), a negative or infinite tolerance."""
    rate = irl.learning_rate
    if not (math.isfinite(rate) and 0 < rate <= 1):
        raise ConfigError(f"irl: 'learning_rate' must be a finite number in (0, 1], got {rate}")
    if not (math.isfinite(irl.tolerance) and irl.tolerance >= 0):
        raise ConfigError(f"irl: 'tolerance' must be a finite number >= 0, got {irl.tolerance}")
    if not (math.isfinite(irl.soft_tolerance) and irl.soft_tolerance > 0):
        raise ConfigError(f"irl: 'soft_tolerance' must be a finite number > 0, got {irl.soft_tolerance}")
    if not math.isfinite(irl.weight_decay):
        raise ConfigError(f"irl: 'weight_decay' must be finite, got {irl.weight_decay}")


def largest_number(value: Any, path: str = "") -> tuple[str, float] | None:
    """(where, number) of the largest magnitude in a parsed specification, or None: the
    likely culprit when finite numbers overflow."""
    if isinstance(value, bool):
        return None
    if isinstance(value, str):  # YAML 1.1 reads 1e308 (no dot) as a string; the builders take it
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, (int, float)):
        return (path or "the value", float(value)) if math.isfinite(float(value)) else None
    items: Any = ()
    if isinstance(value, dict):
        items = ((f"{path}.{k}" if path else str(k), v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(value))
    found = [f for where, item in items if (f := largest_number(item, where)) is not None]
    return max(found, key=lambda f: abs(f[1]), default=None)


NO_LIMITS = ResourceLimits()
