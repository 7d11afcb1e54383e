"""Reading frozen-dataclass configurations from plain mappings (YAML, JSON, the database)."""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import yaml

from prefeval.errors import ConfigError, unknown_keys
from prefeval.json_text import scan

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


STUDY_FILE_KEYS = ("name", "description", "environment", "participation")
"""Keys of a study file that are not evaluation settings: a study file is also an evaluation
configuration (``prefeval evaluate --config``, ``simulate --config``), these keys aside."""


MAX_FILE_BYTES = 10_000_000
"""Largest YAML file read (a study, an environment, a configuration, a teachers file): the
API's default largest body, and about what pure-Python YAML parses in under a minute on a
loaded core (0.1 to 1 MB/s). Checked on the bytes read, so ``/dev/zero`` stops there too."""
MAX_DEMONSTRATION_FILE_BYTES = 100_000_000
"""Largest demonstration file read by the command line: ten API batches of the largest body;
JSON decodes it in seconds, and its objects take about ten times its size in memory."""
MAX_NESTING = 32
"""Nesting of a YAML or JSON file: study files and demonstration sets need under ten levels,
and the bound keeps every recursive walk over the content far from Python's recursion limit."""
MAX_INTEGER_DIGITS = 20
"""Longest integer literal: every count and index fits in 64 bits (Python refuses to convert
more than 4300 digits, and the conversion is quadratic below that)."""


def read_bytes(path: str | Path, *, what: str, error: Callable[[str], Exception] = ConfigError,
               max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """A file's bytes, refused past ``max_bytes`` without reading more than one byte beyond."""
    path = Path(path)
    try:
        with path.open("rb") as stream:
            # In pieces: read(max_bytes + 1) would allocate the whole limit for a small file.
            chunks, size = [], 0
            while chunk := stream.read(min(1 << 20, max_bytes + 1 - size)):
                chunks.append(chunk)
                size += len(chunk)
                if size > max_bytes:
                    raise error(f"{path}: the {what} is larger than the limit of {max_bytes:,} bytes")
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror})") from None
    return b"".join(chunks)


class _LimitedLoader(yaml.SafeLoader):
    """Safe YAML without aliases, past ``MAX_NESTING`` levels or with huge integers.

    An alias shares a node, so a few lines of them (a "billion laughs") stand for a document
    of billions of nodes that any walk over it (hashing, checking) expands; no prefeval file
    needs one. Nesting is checked before the composer recurses into the next level.
    """

    _depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()  # type: ignore[no-untyped-call]
            raise yaml.composer.ComposerError(
                None, None, f"aliases (*{event.anchor}) are not allowed in prefeval files; write the value out",
                event.start_mark,
            )
        if self._depth >= MAX_NESTING:
            raise yaml.composer.ComposerError(
                None, None, f"nested more than {MAX_NESTING} levels deep",
                self.peek_event().start_mark,  # type: ignore[no-untyped-call]
            )
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node: Any) -> int:
        digits = sum(c.isdigit() for c in str(node.value))
        if digits > MAX_INTEGER_DIGITS:
            raise yaml.constructor.ConstructorError(
                None, None, f"an integer of {digits} digits is outside the 64-bit range", node.start_mark
            )
        return super().construct_yaml_int(node)


_LimitedLoader.add_constructor("tag:yaml.org,2002:int", _LimitedLoader.construct_yaml_int)
# Every value a JSON value, as hashing, the database and the API take them: a date stays the
# text it was written as (a date object reached the study's hash as a 500), and the tags with
# no JSON form are refused.
def _as_text(loader: _LimitedLoader, node: Any) -> str:
    return str(loader.construct_scalar(node))


_LimitedLoader.add_constructor("tag:yaml.org,2002:timestamp", _as_text)


def _no_json_form(loader: _LimitedLoader, node: Any) -> Any:
    raise yaml.constructor.ConstructorError(
        None, None, f"{node.tag.rsplit(':', 1)[-1]} values (!!{node.tag.rsplit(':', 1)[-1]}) have no JSON form; "
        "write a list, a mapping or text", node.start_mark,
    )


for _tag in ("binary", "set", "omap", "pairs"):
    _LimitedLoader.add_constructor(f"tag:yaml.org,2002:{_tag}", _no_json_form)


def load_yaml(data: bytes, *, source: str, error: type[Exception] = ConfigError) -> Any:
    """Parse YAML under the limits above; a problem is ``error`` naming ``source`` and the line."""
    stream = io.BytesIO(data)
    stream.name = source  # the marks of an error name the file
    try:
        return yaml.load(stream, Loader=_LimitedLoader)
    except yaml.YAMLError as exc:
        raise error(f"{source}: not valid YAML ({_one_line(exc)})") from None


def _one_line(exc: yaml.YAMLError) -> str:
    """"line L, column C: problem" (PyYAML's own text spans lines and quotes the source)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None)
    if mark is None or problem is None:
        return " ".join(str(exc).split())
    context = getattr(exc, "context", None)
    return f"line {mark.line + 1}, column {mark.column + 1}: " + (f"{context}: " if context else "") + str(problem)


def json_depth(body: bytes) -> int:
    """How deep the brackets of a JSON text nest, counted outside strings without recursion,
    in time linear in the body (``prefeval.json_text.scan``)."""
    return scan(body).max_depth


def read_yaml(path: str | Path, *, what: str, error: type[Exception] = ConfigError) -> Any:
    """A YAML file's content; an unreadable, over-size or malformed file is ``error`` naming the file."""
    return load_yaml(read_bytes(path, what=what, error=error), source=str(path), error=error)


def config_from_dict(cls: type[T], data: dict[str, Any] | None, *, section: str) -> T:
    """Build ``cls`` from ``data``, refusing unknown keys and values of the wrong type."""
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ConfigError(f"{section}: must be a mapping")
    known = {f.name: f for f in dataclasses.fields(cls) if not f.name.startswith("_")}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{section}: {unknown_keys(unknown, known)}; allowed: {', '.join(sorted(known))}")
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
