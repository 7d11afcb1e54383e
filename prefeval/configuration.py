"""Reading frozen-dataclass configurations from plain mappings (YAML, JSON, the database)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import yaml

from prefeval.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")

SOLVERS = ("value_iteration", "q_learning")
"""Planners for π* and π̂ (``EvaluationConfig.solver``)."""
LEARNERS = ("demonstrations", "comparisons", "both")
"""What R̂ is learned from (``EvaluationConfig.learner``). Both here, not in prefeval.evaluation, so
that the service's schema names them without importing torch."""
DEFAULT_SEED_ENSEMBLE = 3
"""Seeds R̂ is learned from by default (``EvaluationConfig.seed_ensemble``): enough to see a
verdict that one seed decides."""
MAX_SEED_ENSEMBLE = 32
REWARD_INPUTS = ("state", "state_action", "transition")
"""What the learned reward reads (``EvaluationConfig.reward_inputs``, prefeval.rewards): r(s′) paid
on arrival, r(s, a), r(s, a, s′)."""


def read_yaml(path: str | Path, *, what: str, error: type[Exception] = ConfigError) -> Any:
    """A YAML file's content; an unreadable or malformed file is ``error`` naming the file."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise error(f"{path}: not valid YAML ({exc})") from None


def config_from_dict(cls: type[T], data: dict[str, Any] | None, *, section: str) -> T:
    """Build ``cls`` from ``data``, refusing unknown keys and values of the wrong type."""
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ConfigError(f"{section}: must be a mapping")
    known = {f.name: f for f in dataclasses.fields(cls) if not f.name.startswith("_")}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{section}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}")
    values = {}
    for name, value in data.items():
        default = known[name].default
        if isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{section}: {name!r} must be a list, got {value!r}")
            value = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{section}: {name!r} must be true or false, got {value!r}")
        elif isinstance(default, int) and not isinstance(default, bool):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ConfigError(f"{section}: {name!r} must be an integer, got {value!r}")
        elif isinstance(default, float):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"{section}: {name!r} must be a number, got {value!r}")
            value = float(value)
        values[name] = value
    config = cls(**values)
    check = getattr(config, "check", None)
    if check is not None:
        check()
    return config


def config_to_dict(config: Any) -> dict[str, Any]:
    """The inverse of ``config_from_dict`` (tuples become lists, nested configs mappings)."""
    out = {}
    for f in dataclasses.fields(config):
        if f.name.startswith("_"):
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            value = config_to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out
