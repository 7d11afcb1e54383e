"""Content hashes: the same value written twice (keys in another order, other spacing) hashes
the same, so a study, environment or demonstration set sent again is found, not stored twice."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_hash(value: Any) -> str:
    """SHA-256 hex digest of ``value``'s canonical JSON: sorted keys, no spaces; a value JSON
    has no form for (a YAML date, a path) is written as its ``str``."""
    canonical = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()
