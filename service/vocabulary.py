"""The service's names and sizes, defined once: what the store, the API and the CLI share.

The lowest room of service/: it imports nothing of ours, so every other module may import it.
"""

from __future__ import annotations

JOB_STATES = ("queued", "running", "succeeded", "failed")
STUDY_STATES = ("preparing", "ready", "failed")
"""preparing: its environment is being solved by a job of its own; jobs submitted meanwhile wait."""
SCOPES = ("submit", "read")
"""What a study's token allows: posting sets, or reading results."""
NAME_LENGTH = 200
"""The most characters of a study name, participant id or label."""
HASH_LENGTH = 64
"""SHA-256 hex digests identify environments, demonstration sets, batches and configurations."""
