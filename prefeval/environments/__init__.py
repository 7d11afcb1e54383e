"""Environment specifications -> TabularMDP.

An environment file is YAML (JSON is YAML too) with a ``kind``: ``coinworld``, ``objectworld``,
``binaryworld``, ``gridworld`` or ``tabular``. ``build_environment`` takes the parsed mapping;
``load_environment`` reads a file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefeval.configuration import load_yaml, read_bytes
from prefeval.environments.coinworld import CoinWorldSpec, build_coinworld
from prefeval.errors import SpecError
from prefeval.hashing import canonical_hash
from prefeval.limits import NO_LIMITS, ResourceLimits, largest_number
from prefeval.mdp import ReturnOverflowError, TabularMDP

__all__ = ["KINDS", "SpecError", "build_environment", "load_environment", "load_spec", "spec_hash"]


def _coinworld(spec: dict[str, Any], limits: ResourceLimits) -> TabularMDP:
    return build_coinworld(CoinWorldSpec.from_dict(spec), limits=limits)


def _objectworld(spec: dict[str, Any], limits: ResourceLimits) -> TabularMDP:
    from prefeval.environments.objectworld import build_objectworld

    return build_objectworld(spec, limits=limits)


def _binaryworld(spec: dict[str, Any], limits: ResourceLimits) -> TabularMDP:
    from prefeval.environments.binaryworld import build_binaryworld

    return build_binaryworld(spec, limits=limits)


def _gridworld(spec: dict[str, Any], limits: ResourceLimits) -> TabularMDP:
    from prefeval.environments.gridworld import build_gridworld

    return build_gridworld(spec, limits=limits)


def _tabular(spec: dict[str, Any], limits: ResourceLimits) -> TabularMDP:
    from prefeval.environments.tabular import build_tabular

    return build_tabular(spec, limits=limits)


KINDS: dict[str, Callable[[dict[str, Any], ResourceLimits], TabularMDP]] = {
    "coinworld": _coinworld,
    "objectworld": _objectworld,
    "binaryworld": _binaryworld,
    "gridworld": _gridworld,
    "tabular": _tabular,
}


def build_environment(spec: dict[str, Any], *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """Build the MDP of a parsed environment specification.

    Over ``limits`` (states, transitions, horizon, features) it is refused with
    ``LimitExceeded`` before anything of that size is allocated.
    """
    if not isinstance(spec, dict):
        raise SpecError("an environment specification must be a mapping with a 'kind'")
    kind = spec.get("kind")
    if kind not in KINDS:
        raise SpecError(f"unknown environment kind {kind!r}; known kinds: {', '.join(KINDS)}")
    try:
        return KINDS[kind](spec, limits)
    except ReturnOverflowError as exc:
        culprit = largest_number(spec)
        cause = f"{culprit[0]} {culprit[1]:g} overflows: " if culprit is not None else ""
        raise SpecError(f"{kind}: {cause}{exc}") from None


def load_spec(path: str | Path) -> dict[str, Any]:
    """Read an environment file (YAML or JSON) into a mapping."""
    path = Path(path)
    data = read_bytes(path, what="environment file", error=SpecError)
    spec = load_yaml(data, source=str(path), error=SpecError)
    if not isinstance(spec, dict):
        raise SpecError(f"{path}: an environment file must hold a mapping with a 'kind'")
    return spec


def load_environment(path: str | Path, *, limits: ResourceLimits = NO_LIMITS) -> TabularMDP:
    """Read and build an environment file."""
    spec = load_spec(path)
    try:
        return build_environment(spec, limits=limits)
    except SpecError as exc:
        raise SpecError(f"{path}: {exc}") from None


def spec_hash(spec: dict[str, Any]) -> str:
    """Content hash of a specification: the same environment written twice hashes the same."""
    return canonical_hash(spec)
