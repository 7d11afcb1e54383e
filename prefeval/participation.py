"""A study file's ``participation:`` section: what gives a study its app (service.participation).

Plain parsing, as prefeval.configuration: service.studies reads it when a study is created.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefeval.errors import ConfigError, unknown_keys

if TYPE_CHECKING:
    from prefeval.mdp import TabularMDP

PARTICIPATION_KEYS = (
    "mode", "id_parameter", "consent", "instructions", "practice", "demonstrations", "comparisons", "conditions",
    "completion_url", "session_hours",
)
MODES = ("open", "invited")
STAGES = ("consent", "instructions", "practice", "demonstrations", "comparisons", "completion")
"""A session's stages in order; ``practice``, ``demonstrations`` and ``comparisons`` only where
the study has them."""
CHOICES = ("left", "right", "equal")
"""A comparison question's answers: the trajectory shown on the left, on the right, or neither."""
MAX_COMPARISONS = 100
"""Comparison questions per participant: each is a pair of trajectories the page animates."""
MAX_APP_STATES = 5000
"""The page checks every move against the whole transition table it is sent: worlds up to this size."""
MAX_TEXT = 20_000
"""Longest consent or instructions text, in characters."""
MAX_DEMONSTRATIONS = 100
MAX_CONDITIONS = 100
MAX_SESSION_HOURS = 24 * 30
MAX_STEP_MS = 86_400_000
"""A step's time is at most a day: more is a clock gone wrong, not a participant thinking."""
URL_PARAMETER = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
NAME_LENGTH = 200
"""The most characters of a condition's name (service.vocabulary.NAME_LENGTH, a participant id's)."""

@dataclass(frozen=True)
class ParticipationConfig:
    """A study's ``participation:`` section, checked."""

    mode: str
    consent: str
    instructions: str
    id_parameter: str | None = None
    practice: bool = False
    demonstrations: int = 1
    comparisons: int = 0
    conditions: tuple[str, ...] = ()
    completion_url: str | None = None
    session_hours: float = 24.0

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "conditions": list(self.conditions)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ParticipationConfig:
        """Back from ``to_dict`` (a stored, checked section)."""
        return cls(**{**data, "conditions": tuple(data.get("conditions") or ())})

    @property
    def stages(self) -> tuple[str, ...]:
        wanted = {
            "practice": self.practice, "demonstrations": self.demonstrations > 0, "comparisons": self.comparisons > 0
        }
        return tuple(s for s in STAGES if wanted.get(s, True))


def parse_participation(data: Any) -> ParticipationConfig:
    """Check a study file's ``participation:`` mapping; a ConfigError names the key."""
    if not isinstance(data, dict):
        raise ConfigError("'participation' must be a mapping (mode, id_parameter, consent, instructions, ...)")
    unknown = set(data) - set(PARTICIPATION_KEYS)
    if unknown:
        raise ConfigError(
            f"participation: {unknown_keys(unknown, PARTICIPATION_KEYS)}; it takes {', '.join(PARTICIPATION_KEYS)}"
        )
    mode = data.get("mode", "open")
    if mode not in MODES:
        raise ConfigError(f"participation.mode: must be one of {', '.join(MODES)}, got {mode!r}")
    id_parameter = data.get("id_parameter")
    if id_parameter is not None and (not isinstance(id_parameter, str) or not URL_PARAMETER.fullmatch(id_parameter)):
        raise ConfigError(
            "participation.id_parameter: must be a URL parameter's name (letters, digits, _ . -), such as "
            f"PROLIFIC_PID or workerId, got {id_parameter!r}"
        )
    if mode == "open" and id_parameter is None:
        raise ConfigError(
            "participation.id_parameter: an open study takes each participant's id from the link; name its URL "
            "parameter (PROLIFIC_PID for Prolific, workerId for MTurk), or use 'mode: invited'"
        )
    texts: dict[str, str] = {}
    for key in ("consent", "instructions"):
        text = data.get(key)
        if not isinstance(text, str) or not text.strip() or len(text) > MAX_TEXT:
            raise ConfigError(f"participation.{key}: must be a non-empty text of at most {MAX_TEXT:,} characters")
        texts[key] = text
    practice = data.get("practice", False)
    if not isinstance(practice, bool):
        raise ConfigError(f"participation.practice: must be true or false, got {practice!r}")
    demonstrations = _count(data, "demonstrations", 1, low=0, high=MAX_DEMONSTRATIONS)
    comparisons = _count(data, "comparisons", 0, low=0, high=MAX_COMPARISONS)
    if demonstrations == 0 and comparisons == 0:
        raise ConfigError(
            "participation: 'demonstrations' and 'comparisons' are both 0: participants would give nothing"
        )
    conditions = data.get("conditions", [])
    if (
        not isinstance(conditions, list) or len(conditions) > MAX_CONDITIONS
        or not all(isinstance(c, str) and c.strip() and len(c) <= NAME_LENGTH for c in conditions)
        or len(set(conditions)) != len(conditions)
    ):
        raise ConfigError(
            f"participation.conditions: must be a list of up to {MAX_CONDITIONS} different, non-empty names "
            f"of at most {NAME_LENGTH} characters"
        )
    url = data.get("completion_url")
    if url is not None and (not isinstance(url, str) or not re.fullmatch(r"https?://\S{1,2000}", url)):
        raise ConfigError(
            "participation.completion_url: must be an http(s) URL, '{code}' where the completion code goes, "
            f"got {url!r}"
        )
    hours = data.get("session_hours", 24.0)
    if isinstance(hours, bool) or not isinstance(hours, (int, float)) or not 0 < hours <= MAX_SESSION_HOURS:
        raise ConfigError(f"participation.session_hours: must be a number of hours in (0, {MAX_SESSION_HOURS}]")
    return ParticipationConfig(
        mode=mode, consent=texts["consent"], instructions=texts["instructions"], id_parameter=id_parameter,
        practice=practice, demonstrations=demonstrations, comparisons=comparisons, conditions=tuple(conditions),
        completion_url=url, session_hours=float(hours),
    )


def _count(data: dict[str, Any], key: str, default: int, *, low: int, high: int) -> int:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"participation.{key}: must be a whole number from {low} to {high}, got {value!r}")
    return value


def check_playable(mdp: TabularMDP, *, learner: str, config: ParticipationConfig) -> None:
    """Refuse a world the app cannot play, or a learner it cannot feed, naming why.

    Comparison questions go with a learner that reads them (comparisons, both): for learner
    demonstrations they would be asked and never used, so ``comparisons`` above 0 is refused
    there; learners comparisons and both need at least one, both and demonstrations an episode.
    """
    if config.comparisons > 0 and learner == "demonstrations":
        raise ConfigError(
            f"participation.comparisons: {config.comparisons} questions, but the study's learner is demonstrations, "
            "which never reads them; set 'learner: both' (or comparisons) in the study file, or 'comparisons: 0'"
        )
    if config.comparisons == 0 and learner in ("comparisons", "both"):
        raise ConfigError(
            f"participation.comparisons: the study's learner is {learner}, which learns from comparisons; "
            "set 'comparisons' to the questions each participant answers"
        )
    if config.demonstrations == 0 and learner in ("demonstrations", "both"):
        raise ConfigError(
            f"participation.demonstrations: the study's learner is {learner}, which learns from demonstrations; "
            "set 'demonstrations' to at least 1"
        )
    if mdp.n_states > MAX_APP_STATES:
        raise ConfigError(
            f"participation: the world has {mdp.n_states:,} states; the app plays worlds of up to {MAX_APP_STATES:,}"
        )
    if mdp.horizon is None:
        raise ConfigError("participation: the app needs a finite horizon (each episode ends after it)")


def server_steps(mdp: TabularMDP) -> bool:
    """Whether the server takes each step (a world that slips, or has several start states): the
    page cannot know where a move lands, so it asks; a deterministic world is played on the page."""
    return not mdp.deterministic or int((mdp.start > 0).sum()) != 1


def draw_step(mdp: TabularMDP, seed: int, episode: int, step: int, state: int | None, action: int | None) -> int:
    """The state an episode's ``step`` lands in: the start state for step 0, else the successor
    of ``state`` under ``action``, drawn from the MDP's probabilities. The generator is seeded by
    (seed, episode, step), so one session's draw for a step is always the same one."""
    rng = np.random.default_rng([seed, episode, step])
    if step == 0:
        return int(rng.choice(mdp.n_states, p=mdp.start / mdp.start.sum()))
    assert state is not None and action is not None
    probabilities = mdp.probabilities[state, action]
    slot = int(rng.choice(len(probabilities), p=probabilities / probabilities.sum()))
    return int(mdp.successors[state, slot])
