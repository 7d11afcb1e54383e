"""The study app's sessions: a participant from the recruitment link to the completion code.

A study file's ``participation:`` section (``parse_participation``) gives the study an app,
served by ``prefeval serve`` under ``/participate/{study}`` (service.api.participation). Each
participant has one session: opened by the link (``open`` mode: the recruitment platform's id
in the URL, one session per id; ``invited`` mode: a single-use link of ``create_invites``),
held by the browser as an opaque secret of which only the SHA-256 is stored. The stages are
consent, instructions, an optional practice episode (never stored), the demonstrations, the
comparison questions (where the study's learner reads comparisons), and the completion code.
Each demonstration episode and each answer is checked by the submit's own contract
(``service.inputs``, the study's ``SubmitContext``) and stored as it comes; with the last one
the participant's set goes through ``submit_and_publish``, as ``POST /studies/{name}/batches``.

The comparison questions are the study's suggestions for the participant
(``service.suggestions.ranked_pairs``: ranked by the disagreement of the ensemble of its current
evaluation where it has one, else the cold start's seeded order), chosen once when the stage
begins and kept in the session, each pair's sides in a seeded random order.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, replace
from datetime import timedelta
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import CursorResult, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from prefeval.demonstrations import DemonstrationError, RawDemonstrationSet
from prefeval.errors import ConfigError, unknown_keys
from prefeval.participation import (
    CHOICES,
    MAX_COMPARISONS,
    MAX_DEMONSTRATIONS,
    MAX_STEP_MS,
    ParticipationConfig,
    draw_step,
    server_steps,
)
from service.errors import Conflict, Forbidden, NotFound, ServiceError
from service.store.db import Database
from service.store.models import Environment, Invite, ParticipationSession, Study, utcnow
from service.vocabulary import NAME_LENGTH

if TYPE_CHECKING:
    from prefeval.mdp import TabularMDP
    from service.context import Context

class Unauthenticated(ServiceError):
    """No session credential, or a wrong or expired one: 401 (service.api.participation)."""


class Expired(Unauthenticated):
    """The session's time ran out before it finished: it is abandoned (``mark_abandoned``)."""


# --- what the page is sent of the world ------------------------------------------------------------

def world_view(spec: dict[str, Any], mdp: TabularMDP, *, observability: str, known: dict[str, Any] | None) -> dict:
    """The world as the page draws and checks it: each state's successor under each action (-1: a
    move that cannot be made), the grid and its coins, and what participants know of the reward."""
    return json.loads(_world_view(json.dumps(spec, sort_keys=True), observability, json.dumps(known, sort_keys=True)))


@lru_cache(maxsize=16)
def _world_view(spec_json: str, observability: str, known_json: str) -> str:
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it

    spec = json.loads(spec_json)
    mdp = build_mdp(spec)
    successor = mdp.successors[np.arange(mdp.n_states)[:, None], np.argmax(mdp.probabilities, axis=-1)]
    possible = mdp.probabilities.sum(axis=-1) > 0
    if mdp.cells is not None:  # a grid move that leaves the agent on its cell runs into a wall or the edge
        still = np.all(mdp.cells[successor] == mdp.cells[:, None, :], axis=-1)
        moves = np.array([name != "Stay" for name in mdp.action_names])
        possible &= ~(still & moves[None, :])
    view: dict[str, Any] = {
        "server_steps": server_steps(mdp),
        "actions": list(mdp.action_names),
        "horizon": mdp.horizon,
        "start": int(np.flatnonzero(mdp.start > 0)[0]),
        "terminal": [int(s) for s in np.flatnonzero(mdp.terminal)],
        "next": np.where(possible, successor, -1).tolist(),
        "grid": None,
        "reward": {"observability": observability, "terms": _reward_terms(spec, observability, json.loads(known_json))},
    }
    if spec.get("kind") == "coinworld":
        from prefeval.environments.coinworld import CoinWorldSpec, coinworld_states  # torch: lazy

        world = CoinWorldSpec.from_dict(spec)
        states = coinworld_states(world)
        letters = {c.letter: c.name for c in world.coin_types}
        view["grid"] = {
            "rows": mdp.grid_shape[0] if mdp.grid_shape else len(world.grid),
            "cols": mdp.grid_shape[1] if mdp.grid_shape else max(len(r) for r in world.grid),
            "map": list(world.grid),
            "cells": mdp.cells.tolist() if mdp.cells is not None else [],
            "coins": [
                {"cell": cell, "letter": letter, "name": letters[letter]}
                for cell, letter in zip(states.coin_cells.tolist(), states.coin_letters)
            ],
            "remaining": states.remaining.astype(int).tolist(),
            "in_hand": [int(s) for s in np.flatnonzero(states.in_hand)],
        }
    return json.dumps(view)


def _reward_terms(spec: dict[str, Any], observability: str, known: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Each reward term as the participant knows it: its value, a range, or nothing (hidden)."""
    if spec.get("kind") != "coinworld" or observability == "unknown":
        return []
    if observability == "partial":
        from prefeval.observability import parse_knowledge  # torch: lazy

        return [
            {
                "term": t.term, "letter": t.letter,
                "value": t.true_value if t.known and not t.ranged else None,
                "range": list(t.range) if t.ranged and t.range else None,
            }
            for t in parse_knowledge(known=known, spec=spec).terms
        ]
    from prefeval.environments.coinworld import CoinWorldSpec  # torch: lazy

    world = CoinWorldSpec.from_dict(spec)
    entries: list[tuple[str, str | None, float]] = [(c.name, c.letter, c.value) for c in world.coin_types]
    entries += [("stay_penalty", None, world.stay_penalty), ("terminal_reward", None, world.terminal_reward)]
    return [{"term": term, "letter": letter, "value": value, "range": None} for term, letter, value in entries]


# --- sessions ---------------------------------------------------------------------------------------

def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


@dataclass(frozen=True)
class AppStudy:
    """A study that has an app: its row's id and name, and its participation section."""

    id: int
    name: str
    config: ParticipationConfig


def app_study(session: Session, name: str) -> AppStudy:
    """The study ``name`` with its app; NotFound (404) for no study and for a study without one."""
    row = session.execute(select(Study.id, Study.name, Study.participation).where(Study.name == name)).first()
    if row is None or row.participation is None:
        raise NotFound(f"no study app named {name!r}")
    return AppStudy(id=row.id, name=row.name, config=ParticipationConfig.from_dict(row.participation))


def open_session(
    db: Database, *, study: str, external_id: str | None = None, invite: str | None = None
) -> str | None:
    """Open a participant's session; returns its secret, for the browser's cookie, or None where
    the link's participant has one already (the browser that opened it holds it: a reload).

    ``open`` mode takes ``external_id`` (from the link's ``id_parameter``), ``invited`` mode the
    link's ``invite`` secret, each used once. A wrong invite is Forbidden; a missing one or a
    missing id is a refusal naming the parameter.
    """
    with db.transaction() as session:
        found = app_study(session, study)
        config = found.config
        invite_row = None
        if config.mode == "invited":
            if not invite:
                raise Forbidden("this study is by invitation: open it with your personal link")
            invite_row = session.scalar(
                select(Invite).where(Invite.study_id == found.id, Invite.secret_hash == _hash(invite))
            )
            if invite_row is None:
                raise Forbidden("this invitation link is not valid for this study")
            if invite_row.used_at is not None:
                return None
            external_id = invite_row.label
        elif not external_id:
            raise Unauthenticated(
                f"this link lacks the participant's id: the study expects it in the URL parameter "
                f"{config.id_parameter!r}"
            )
        assert external_id is not None
        if len(external_id) > NAME_LENGTH or not external_id.strip():
            raise Unauthenticated(f"the participant's id must be 1 to {NAME_LENGTH} characters")
        existing = session.scalar(
            select(ParticipationSession.id).where(
                ParticipationSession.study_id == found.id, ParticipationSession.external_id == external_id
            )
        )
        if existing is not None:
            return None
        secret = secrets.token_urlsafe(32)
        now = utcnow()
        if invite_row is not None:
            invite_row.used_at = now
        session.add(
            ParticipationSession(
                study_id=found.id, secret_hash=_hash(secret), external_id=external_id,
                invite_id=None if invite_row is None else invite_row.id,
                condition=_next_condition(session, found), stage=config.stages[0], episodes=[],
                completion_code=secrets.token_hex(4).upper(), created_at=now, updated_at=now,
                expires_at=now + timedelta(hours=config.session_hours),
            )
        )
        try:
            session.flush()
        except IntegrityError:  # the same participant's link opened twice at once: the first holds it
            return None
    return secret


def _next_condition(session: Session, study: AppStudy) -> str | None:
    """Balanced random assignment: one of the least-assigned conditions, chosen at random."""
    conditions = study.config.conditions
    if not conditions:
        return None
    counts = dict(
        session.execute(
            select(ParticipationSession.condition, func.count())
            .where(ParticipationSession.study_id == study.id)
            .group_by(ParticipationSession.condition)
        ).all()
    )
    fewest = min(counts.get(c, 0) for c in conditions)
    return secrets.choice([c for c in conditions if counts.get(c, 0) == fewest])


def _authenticated(session: Session, study: str, secret: str | None) -> tuple[AppStudy, ParticipationSession]:
    """The session the credential stands for, locked for update where the database can."""
    found = app_study(session, study)
    if not secret:
        raise Unauthenticated("no session in this browser: open the study's link again")
    row = session.scalar(
        select(ParticipationSession).where(ParticipationSession.secret_hash == _hash(secret)).with_for_update()
    )
    if row is None:
        raise Unauthenticated("this session is not known: open the study's link again")
    if row.study_id != found.id:
        raise Forbidden("this session belongs to another study")
    if not _done(row) and row.expires_at <= utcnow():  # abandoned (mark_abandoned, session_counts)
        raise Expired("this session has expired")
    return found, row


def session_state(db: Database, *, study: str, secret: str | None) -> dict[str, Any]:
    """What the page shows: the stage, the texts, the episodes so far, the world, the code at the end."""
    with db.transaction() as session:  # a transaction: an expired session is marked abandoned
        found, row = _authenticated(session, study, secret)
        spec, config, observability = _study_world(session, found.id)
        return _state(found, row, spec=spec, config=config, observability=observability)


def _state(found: AppStudy, row: ParticipationSession, *, spec, config, observability) -> dict[str, Any]:
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it

    app = found.config
    mdp = build_mdp(spec)
    state: dict[str, Any] = {
        "study": found.name,
        "stage": row.stage,
        "stages": list(app.stages),
        "finished": row.finished_at is not None,
        "consent": app.consent,
        "instructions": app.instructions,
        "demonstrations": app.demonstrations,
        "episodes_done": len(row.episodes),
        "comparisons": app.comparisons,
        "comparisons_done": _answered(row),
        "condition": row.condition,
        "expires_at": row.expires_at.isoformat(timespec="seconds"),
        "world": world_view(spec, mdp, observability=observability, known=config.get("known")),
    }
    if server_steps(mdp) and row.stage in ("practice", "demonstrations"):
        play = _playing(row, mdp)
        state["play"] = {k: play[k] for k in ("episode", "states", "actions")}
    if row.stage == "completion":
        state["completion"] = {"code": row.completion_code, "url": completion_url(app, row.completion_code)}
    return state


def completion_url(config: ParticipationConfig, code: str) -> str | None:
    return None if config.completion_url is None else config.completion_url.replace("{code}", code)


def advance(db: Database, *, study: str, secret: str | None, done: str) -> str:
    """Leave the stage ``done`` (consent accepted, instructions read, practice played); returns the
    next stage. Only the current stage can be left, and never the demonstrations (they end
    with their last episode) or a finished session (Conflict)."""
    with db.transaction() as session:
        found, row = _authenticated(session, study, secret)
        stages = found.config.stages
        _refuse_finished(row)
        if done not in ("consent", "instructions", "practice") or done not in stages:
            raise Conflict(f"{done!r} is not a stage this study's participants leave by a click")
        if row.stage != done:
            if stages.index(row.stage) > stages.index(done):
                return row.stage  # sent again (a retry after a lost answer): already left
            raise Conflict(f"the session is at the {row.stage} stage, not {done}")
        row.stage = stages[stages.index(done) + 1]
        return row.stage


def _done(row: ParticipationSession) -> bool:
    """The set is in (the completion stage) or the session closed: never abandoned."""
    return row.finished_at is not None or row.stage == "completion"


def _refuse_finished(row: ParticipationSession) -> None:
    if _done(row):
        raise Conflict("this session is finished: it takes nothing more")


def check_episode(body: Any) -> tuple[int, list[Any], list[int]]:
    """(episode number, actions, step times in ms) of a posted episode; BodyProblem naming the field."""
    if not isinstance(body, dict):
        raise EpisodeError("the body must be a JSON object with 'episode', 'actions' and 'step_times_ms'")
    unknown = set(body) - {"episode", "actions", "step_times_ms"}
    if unknown:
        raise EpisodeError(unknown_keys(unknown, ("episode", "actions", "step_times_ms")))
    episode, actions, times = body.get("episode"), body.get("actions"), body.get("step_times_ms")
    if isinstance(episode, bool) or not isinstance(episode, int) or not 1 <= episode <= MAX_DEMONSTRATIONS:
        raise EpisodeError(f"'episode' must be the episode's number, from 1, got {episode!r}")
    if not isinstance(actions, list) or not isinstance(times, list):
        raise EpisodeError(f"episode {episode}: 'actions' and 'step_times_ms' must be lists", episode=episode)
    if len(times) != len(actions):
        raise EpisodeError(
            f"episode {episode}: {len(actions)} actions need {len(actions)} step times, got {len(times)}",
            episode=episode,
        )
    for step, ms in enumerate(times, start=1):
        if isinstance(ms, bool) or not isinstance(ms, int) or not 0 <= ms <= MAX_STEP_MS:
            raise EpisodeError(
                f"episode {episode}, step {step}: a step time must be whole milliseconds from 0 to {MAX_STEP_MS}",
                episode=episode, step=step,
            )
    return episode, actions, times


class EpisodeError(ServiceError):
    """A posted episode that cannot be used (422), naming the episode and the step."""

    def __init__(self, message: str, *, episode: int | None = None, step: int | None = None):
        super().__init__(message)
        self.episode, self.step = episode, step


def post_episode(
    context: Context, *, study: str, secret: str | None, body: Any, run_later=None
) -> dict[str, Any]:
    """Store one finished demonstration episode; with the last, submit the participant's set.

    Checked by the submit's contract (schema, metadata limits, the study's environment) before
    anything is stored; the same episode sent again (a retry) changes nothing; another one under
    a number already taken is a Conflict, as is any episode of a finished session.
    """
    episode, actions, times = check_episode(body)
    db = context.database
    with db.transaction() as session:
        found, row = _authenticated(session, study, secret)
        done = len(row.episodes)
        if episode <= done and row.episodes[episode - 1] == body:  # a retry (its answer was lost)
            answer, raw = {"stage": row.stage, "episodes_done": done}, _unsubmitted(found, row)
        else:
            answer, raw = _new_episode(context, session, found, row, episode, actions, times)
    if raw is None:
        return answer
    stage = _submit(context, study=study, secret=secret, raw=raw, run_later=run_later)
    return {"stage": stage, "episodes_done": episode}


def _new_episode(
    context: Context, session: Session, found: AppStudy, row: ParticipationSession,
    episode: int, actions: list[str], times: list[int],
) -> tuple[dict[str, Any], RawDemonstrationSet | None]:
    """A new demonstration episode, checked and stored: (the answer, the set where it is the last part)."""
    done = len(row.episodes)
    _refuse_finished(row)
    if row.stage != "demonstrations":
        raise Conflict(f"the session is at the {row.stage} stage: episodes come at the demonstrations stage")
    if episode <= done:
        raise Conflict(f"episode {episode} is stored already, with other moves")
    if episode != done + 1:
        raise Conflict(f"episode {episode} came before episode {done + 1}")
    if _server_world(session, found):
        raise EpisodeError(
            f"episode {episode}: in this world the server draws where each move lands; play it step by step "
            "(POST .../api/step): a whole episode is taken only as the server drew it",
            episode=episode,
        )
    entry = {"episode": episode, "actions": actions, "step_times_ms": times}
    return _store_episode(context, session, found, row, entry)


def _unsubmitted(found: AppStudy, row: ParticipationSession) -> RawDemonstrationSet | None:
    """The participant's whole set where every part is stored but its submit did not go through
    (it failed after the last part was stored): the retry of the last part submits it again; the
    submit's dedup makes a second try of one that did go through change nothing."""
    if row.batch_id is not None or len(row.episodes) < found.config.demonstrations:
        return None
    questions = row.comparisons or []
    if found.config.comparisons and (
        len(questions) < found.config.comparisons or any(q["choice"] is None for q in questions)
    ):
        return None
    return participant_set(row, row.episodes)


def _store_episode(
    context: Context, session: Session, found: AppStudy, row: ParticipationSession, entry: dict[str, Any]
) -> tuple[dict[str, Any], RawDemonstrationSet | None]:
    """Check a finished episode by the submit's contract and the page's move rule, and store it:
    (the answer, the participant's whole set where it is the last part, to submit)."""
    episode = entry["episode"]
    episodes = [*row.episodes, entry]
    raw = participant_set(row, episodes)
    single = RawDemonstrationSet(
        participant=raw.participant, trajectories=(_trajectory(entry),), metadata=raw.metadata
    )
    _check(context, session, found.name, single, episode)
    _check_moves(session, found, entry, episode)
    row.episodes = episodes
    answer = {"stage": row.stage, "episodes_done": len(episodes)}
    if len(episodes) < found.config.demonstrations:
        return answer, None
    if found.config.comparisons:  # the questions come next; the set goes in with their last answer
        row.stage = "comparisons"
        return {**answer, "stage": row.stage}, None
    return answer, raw


def _trajectory(entry: dict[str, Any]) -> dict[str, Any]:
    """A stored episode as the set's trajectory: its actions, and its states where the server drew them."""
    return {"actions": entry["actions"], **({"states": entry["states"]} if "states" in entry else {})}


def _server_world(session: Session, found: AppStudy) -> bool:
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it

    return server_steps(build_mdp(_study_world(session, found.id)[0]))


# --- a world the server steps: each move drawn as it is taken ---------------------------------

STEP_KEYS = ("episode", "step", "action", "time_ms")


def _playing(row: ParticipationSession, mdp: TabularMDP) -> dict[str, Any]:
    """The episode the session is at (0: the practice), its start drawn and stored on first sight;
    the session's seed is drawn once and kept, so no draw can be taken again."""
    episode = 0 if row.stage == "practice" else len(row.episodes) + 1
    play = row.playing
    if play is None or play["episode"] != episode:
        seed = secrets.randbits(63) if play is None else play["seed"]
        start = draw_step(mdp, seed, episode, 0, None, None)
        play = {"seed": seed, "episode": episode, "states": [start], "actions": [], "step_times_ms": []}
        row.playing = play
    return dict(play)


def check_step(body: Any) -> tuple[int, int, Any, int]:
    """(episode, step, action, time in ms) of a posted step; EpisodeError naming the field."""
    if not isinstance(body, dict) or set(body) != set(STEP_KEYS):
        unknown = set(body) - set(STEP_KEYS) if isinstance(body, dict) else set()
        raise EpisodeError(
            unknown_keys(unknown, STEP_KEYS) if unknown
            else "the body must be a JSON object with 'episode', 'step', 'action' and 'time_ms'"
        )
    episode, step, action, ms = (body[k] for k in STEP_KEYS)
    if isinstance(episode, bool) or not isinstance(episode, int) or not 0 <= episode <= MAX_DEMONSTRATIONS:
        raise EpisodeError(f"'episode' must be the episode's number (0: the practice), got {episode!r}")
    if isinstance(step, bool) or not isinstance(step, int) or step < 1:
        raise EpisodeError(
            f"episode {episode}: 'step' must be the move's number, from 1, got {step!r}", episode=episode
        )
    if isinstance(ms, bool) or not isinstance(ms, int) or not 0 <= ms <= MAX_STEP_MS:
        raise EpisodeError(
            f"episode {episode}, step {step}: 'time_ms' must be whole milliseconds from 0 to {MAX_STEP_MS}",
            episode=episode, step=step,
        )
    return episode, step, action, ms


def take_step(context: Context, *, study: str, secret: str | None, body: Any, run_later=None) -> dict[str, Any]:
    """One move in a world the server steps: the state it lands in, drawn from the MDP's
    probabilities with the session's seed and stored before the answer goes. The same step sent
    again (a retry) gets the same answer; another action for a step taken, or a step out of
    order, is a Conflict. With the episode's last step the episode is stored as a posted one is
    (the same contract, its states as they were drawn); with the last episode the set goes in."""
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it

    episode, step, action, ms = check_step(body)
    with context.database.transaction() as session:
        found, row = _authenticated(session, study, secret)
        spec, config, observability = _study_world(session, found.id)
        mdp = build_mdp(spec)
        if episode and episode <= len(row.episodes):
            stored = row.episodes[episode - 1]
            if not (step <= len(stored["actions"]) and stored["actions"][step - 1] == action):
                raise Conflict(f"episode {episode} is stored already, with other moves")
            answer = _step_answer(row, stored, step, len(row.episodes))  # a retry: a failed submit is tried again
            raw = _unsubmitted(found, row) if step == len(stored["actions"]) else None
        else:
            answer, raw = _new_step(
                context, session, found, row, mdp, (spec, config, observability), episode, step, action, ms
            )
    if raw is not None:
        answer["stage"] = _submit(context, study=study, secret=secret, raw=raw, run_later=run_later)
    return answer


def _new_step(
    context: Context, session: Session, found: AppStudy, row: ParticipationSession, mdp: TabularMDP,
    world: tuple[dict[str, Any], dict[str, Any], str], episode: int, step: int, action: str, ms: int,
) -> tuple[dict[str, Any], RawDemonstrationSet | None]:
    """A move not taken before, drawn and stored: (the answer, the set where it ends the last episode)."""
    spec, config, observability = world
    _refuse_finished(row)
    if not server_steps(mdp):
        raise Conflict("this world is played on the page: post each finished episode (.../api/episodes)")
    if row.stage not in ("practice", "demonstrations"):
        raise Conflict(f"the session is at the {row.stage} stage: moves come in the practice or the demonstrations")
    play = _playing(row, mdp)
    if episode != play["episode"]:
        raise Conflict(f"the session is at episode {play['episode']}, not {episode}")
    taken = len(play["actions"])
    if step <= taken:
        if play["actions"][step - 1] != action:
            raise Conflict(f"episode {episode}, step {step} was taken already, with another action")
        return _step_answer(row, play, step, len(row.episodes)), None
    if step != taken + 1:
        raise Conflict(f"episode {episode}: step {step} came before step {taken + 1}")
    view = world_view(spec, mdp, observability=observability, known=config.get("known"))
    s = play["states"][-1]
    if action not in view["actions"]:
        raise EpisodeError(
            f"episode {episode}, step {step}: unknown action {action!r}; this world has "
            f"{', '.join(view['actions'])}", episode=episode, step=step,
        )
    a = view["actions"].index(action)
    if view["next"][s][a] < 0:
        raise EpisodeError(
            f"episode {episode}, step {step}: {action} is not a possible move here (a wall or the edge)",
            episode=episode, step=step,
        )
    if _ended(mdp, play):
        raise Conflict(f"episode {episode} is over: it has no step {step}")
    play = {
        **play, "states": [*play["states"], draw_step(mdp, play["seed"], episode, step, s, a)],
        "actions": [*play["actions"], action], "step_times_ms": [*play["step_times_ms"], ms],
    }
    row.playing = play
    if not _ended(mdp, play) or episode == 0:
        return _step_answer(row, play, step, len(row.episodes)), None
    entry = {k: play[k] for k in ("episode", "actions", "step_times_ms", "states")}
    _, raw = _store_episode(context, session, found, row, entry)
    return _step_answer(row, play, step, len(row.episodes)), raw


def _ended(mdp: TabularMDP, play: dict[str, Any]) -> bool:
    return bool(mdp.terminal[play["states"][-1]]) or len(play["actions"]) >= (mdp.horizon or 0)


def _step_answer(row: ParticipationSession, play: dict[str, Any], step: int, done: int) -> dict[str, Any]:
    """A step's answer: the state it landed in, the episode's states up to it, and the stage."""
    return {
        "episode": play["episode"], "step": step, "state": play["states"][step], "states": play["states"][: step + 1],
        "stage": row.stage, "episodes_done": done,
    }


def _submit(context: Context, *, study: str, secret: str | None, raw: RawDemonstrationSet, run_later) -> str:
    """The participant's whole set, its last part stored: in as the API's batches go. Should the
    submit fail, what was stored stays, the stage stays, and the last post may be sent again."""
    from service.submission import submit_and_publish  # the queue's client: only a submit needs it

    submitted = submit_and_publish(context, study=study, raw_sets=[raw], source="app", run_later=run_later)
    with context.database.transaction() as session:
        _, row = _authenticated(session, study, secret)
        row.batch_id, row.stage = submitted.batch_id, "completion"
        return row.stage


def _check(
    context: Context, session: Session, study: str, raw: RawDemonstrationSet, episode: int = 0, query: int = 0
) -> None:
    """One episode's or one answer's part of the set, by the submit's contract: the schema, the
    limits, the environment, with the learner that reads that part (the whole set meets the
    study's learner when it is submitted)."""
    from service.inputs import check_demonstration_sets, check_limits  # as the submit: loaded with it
    from service.studies import submit_context  # torch: lazy

    try:
        check_limits([raw], settings=context.settings)
        check_demonstration_sets([raw], settings=context.settings)
        checker = submit_context(context.database, session, study)
        replace(checker, learner="comparisons" if query else "demonstrations").check([raw])
    except DemonstrationError as exc:
        first = exc.problems[0]
        if query:
            raise ComparisonError(f"question {query}: {first.reason}", query=query) from None
        where = f"episode {episode}" + (f", step {first.step}" if first.step is not None else "")
        raise EpisodeError(f"{where}: {first.reason}", episode=episode, step=first.step) from None


def _check_moves(session: Session, found: AppStudy, entry: dict[str, Any], episode: int) -> None:
    """Refuse a move the page does not offer (a grid move into a wall or the edge): the same
    table the page checks with (``world_view``), after the submit's contract has passed. Where
    the server drew the states, each move is checked from the state it was taken in."""
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it

    spec, config, observability = _study_world(session, found.id)
    view = world_view(spec, build_mdp(spec), observability=observability, known=config.get("known"))
    drawn = entry.get("states")
    s = view["start"]
    for step, name in enumerate(entry["actions"], start=1):
        s = drawn[step - 1] if drawn else s
        target = view["next"][s][view["actions"].index(name)]
        if target < 0:
            raise EpisodeError(
                f"episode {episode}, step {step}: {name} is not a possible move here (a wall or the edge)",
                episode=episode, step=step,
            )
        s = target


def _study_world(session: Session, study_id: int) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(environment spec, configuration, reward observability) of a study."""
    spec, config, observability = session.execute(
        select(Environment.spec, Study.config, Study.reward_observability)
        .join(Environment, Environment.id == Study.environment_id)
        .where(Study.id == study_id)
    ).one()
    return spec, config, observability


def participant_set(
    row: ParticipationSession, episodes: list[dict[str, Any]], questions: list[dict[str, Any]] | None = None
) -> RawDemonstrationSet:
    """The participant's set: one trajectory per episode, one comparison per answered question
    (``a`` the left trajectory, ``b`` the right), the condition, the completion code, each
    step's time and each answer's time (ms) in the metadata."""
    metadata: dict[str, Any] = {"completion_code": row.completion_code, "source": "app"}
    if row.condition is not None:
        metadata["condition"] = row.condition
    if episodes:
        metadata["step_times_ms"] = [e["step_times_ms"] for e in episodes]
    answered = [q for q in (row.comparisons if questions is None else questions) if q["choice"] is not None]
    if answered:
        metadata["comparison_times_ms"] = [q["time_ms"] for q in answered]
    return RawDemonstrationSet(
        participant=row.external_id, trajectories=tuple(_trajectory(e) for e in episodes),
        comparisons=tuple(_comparison(q) for q in answered), metadata=metadata,
    )


# --- the comparison stage ----------------------------------------------------------------------

PREFERRED = {"left": "a", "right": "b", "equal": "equal"}
"""A choice on the page as the set's comparison says it (``a`` is the left trajectory)."""


class ComparisonError(ServiceError):
    """A posted answer that cannot be used (422), naming the question."""

    def __init__(self, message: str, *, query: int | None = None):
        super().__init__(message)
        self.query = query


def _answered(row: ParticipationSession) -> int:
    return sum(q["choice"] is not None for q in row.comparisons or [])


def _comparison(question: dict[str, Any]) -> dict[str, Any]:
    return {"a": question["left"], "b": question["right"], "preferred": PREFERRED[question["choice"]]}


def next_comparison(context: Context, *, study: str, secret: str | None) -> dict[str, Any]:
    """The next question of a session at the comparisons stage: its number, how many there are,
    and the two trajectories (actions, and the states they go through from the start, for the
    page to animate). The questions are chosen on the first call and kept: a reload, or another
    call, gets the same ones."""
    db = context.database
    with db.reading() as session:
        found, row = _authenticated(session, study, secret)
        _at_comparisons(row)
        questions, participant = list(row.comparisons), row.external_id
        spec = _study_world(session, found.id)[0] if not questions else None
    if not questions:  # chosen outside a transaction: ranking the pairs plans, and may take a second
        chosen = choose_questions(context, study=study, participant=participant, spec=spec, n=found.config.comparisons)
        with db.transaction() as session:
            found, row = _authenticated(session, study, secret)
            _at_comparisons(row)
            if not row.comparisons:  # another call may have chosen them meanwhile: the same ones
                row.comparisons = chosen
            questions = list(row.comparisons)
    done = sum(q["choice"] is not None for q in questions)
    question = questions[done]
    return {
        "query": done + 1, "of": len(questions),
        **{side: {**question[side], "states": question["states"][i]} for i, side in enumerate(("left", "right"))},
    }


def _at_comparisons(row: ParticipationSession) -> None:
    _refuse_finished(row)
    if row.stage != "comparisons":
        raise Conflict(f"the session is at the {row.stage} stage: questions come at the comparisons stage")


def choose_questions(
    context: Context, *, study: str, participant: str, spec: dict[str, Any] | None, n: int
) -> list[dict[str, Any]]:
    """The study's ``n`` suggestions for ``participant`` (``ranked_pairs``), as the session keeps
    them: each side's trajectory and states, the sides in a seeded order (the ranking puts the
    rollouts of some policies first in a pair: never always on the same side)."""
    from service.studies import build_mdp  # torch: lazy, so that reading sessions never loads it
    from service.suggestions import ranked_pairs

    assert spec is not None
    mdp = build_mdp(spec)
    pairs = ranked_pairs(context.database, study=study, participant=participant, n=n)["suggestions"]
    if not pairs:
        raise Conflict("the study's world has no two different trajectories to compare")
    questions = []
    for i, pair in enumerate(pairs):
        flip = hashlib.sha256(f"{study}:{participant}:{i}".encode()).digest()[0] & 1
        left, right = (pair["b"], pair["a"]) if flip else (pair["a"], pair["b"])
        questions.append({
            "left": left, "right": right, "states": [_walk(mdp, t) for t in (left, right)],
            "choice": None, "time_ms": None,
        })
    return questions


def _walk(mdp: TabularMDP, trajectory: dict[str, Any]) -> list[int]:
    """The states a trajectory goes through, from its start: its own where it has them (a world
    that slips), else walked in the deterministic world; a move into a wall stays, as the world
    has it (the page only shows it)."""
    if "states" in trajectory:
        return [int(s) for s in trajectory["states"]]
    s = int(np.flatnonzero(mdp.start > 0)[0])
    states = [s]
    for name in trajectory["actions"]:
        a = mdp.action_names.index(name)
        s = int(mdp.successors[s, int(np.argmax(mdp.probabilities[s, a]))])
        states.append(s)
    return states


def check_answer(body: Any) -> tuple[int, str, int]:
    """(question number, choice, time in ms) of a posted answer; ComparisonError naming the field."""
    keys = ("query", "choice", "time_ms")
    if not isinstance(body, dict):
        raise ComparisonError("the body must be a JSON object with 'query', 'choice' and 'time_ms'")
    if set(body) != set(keys):
        unknown = set(body) - set(keys)
        raise ComparisonError(
            unknown_keys(unknown, keys) if unknown else f"the answer needs {', '.join(repr(k) for k in keys)}"
        )
    query, choice, ms = body["query"], body["choice"], body["time_ms"]
    if isinstance(query, bool) or not isinstance(query, int) or not 1 <= query <= MAX_COMPARISONS:
        raise ComparisonError(f"'query' must be the question's number, from 1, got {query!r}")
    if choice not in CHOICES:
        raise ComparisonError(f"question {query}: 'choice' must be one of {', '.join(CHOICES)}", query=query)
    if isinstance(ms, bool) or not isinstance(ms, int) or not 0 <= ms <= MAX_STEP_MS:
        raise ComparisonError(
            f"question {query}: 'time_ms' must be whole milliseconds from 0 to {MAX_STEP_MS}", query=query
        )
    return query, choice, ms


def answer_comparison(
    context: Context, *, study: str, secret: str | None, body: Any, run_later=None
) -> dict[str, Any]:
    """Store one answer; with the last, submit the participant's set (demonstrations and
    comparisons). Only the next question can be answered; the same answer sent again (a retry)
    changes nothing, another answer to an answered question is a Conflict, as is any answer of
    a finished session."""
    query, choice, ms = check_answer(body)
    with context.database.transaction() as session:
        found, row = _authenticated(session, study, secret)
        questions = [dict(q) for q in row.comparisons or []]
        done = sum(q["choice"] is not None for q in questions)
        if query <= done:
            if questions[query - 1]["choice"] != choice:
                raise Conflict(f"question {query} is answered already, with another choice")
            pending = _unsubmitted(found, row)  # a retry: nothing changes, but a failed submit is tried again
            if pending is None:
                return {"stage": row.stage, "comparisons_done": done}
            raw = pending
        else:
            _at_comparisons(row)
            if not questions:
                raise Conflict("no question has been shown yet: ask for it first (GET .../api/comparison)")
            if query != done + 1:
                raise Conflict(f"question {query} came before question {done + 1}")
            questions[query - 1].update(choice=choice, time_ms=ms)
            raw = participant_set(row, row.episodes, questions)
            single = RawDemonstrationSet(
                participant=raw.participant, trajectories=(), comparisons=(_comparison(questions[query - 1]),),
                metadata=raw.metadata,
            )
            _check(context, session, study, single, query=query)
            row.comparisons = questions
            if query < len(questions):
                return {"stage": row.stage, "comparisons_done": query}
    stage = _submit(context, study=study, secret=secret, raw=raw, run_later=run_later)
    return {"stage": stage, "comparisons_done": query}


def finish(db: Database, *, study: str, secret: str | None) -> dict[str, Any]:
    """Close the session once every stage is done: the completion code and the redirect URL.
    Sent again, the same answer; before the last episode, a Conflict."""
    with db.transaction() as session:
        found, row = _authenticated(session, study, secret)
        if row.stage != "completion":
            raise Conflict(f"the session is at the {row.stage} stage: it finishes after the last stage")
        if row.finished_at is None:
            row.finished_at = utcnow()
        return {"code": row.completion_code, "url": completion_url(found.config, row.completion_code)}


# --- the link: what opening the page does ------------------------------------------------------

class RefusedLink(ServiceError):
    """A link that opens nothing here; the page says why in words (service.api.participation)."""

    def __init__(self, status: int, title: str, message: str):
        super().__init__(message)
        self.status, self.title = status, title


USED_LINK = (
    "This link has opened its session already, in another browser, and each link opens one session. "
    "If you finished the study there, your completion code was shown on its last page. "
    "If you think this is a mistake, contact the researcher."
)


def enter(
    db: Database, *, study: str, params: Mapping[str, str], secret: str | None
) -> tuple[AppStudy, str | None]:
    """What opening the page's link does: (the study, the new session's secret for the cookie),
    or (the study, None) where this browser holds the link's session already (a reload).

    Everything else is a RefusedLink: no study app here (404), a link without the participant's
    id or invitation and no session in this browser (400), a forged invitation (403), a link
    whose session another browser holds or finished (409), a session past its expiry (410:
    marked abandoned). A session credential never stands for another participant than its
    link's: a browser holding p1's session that opens p2's used link is refused, not shown p1's.
    """
    try:
        with db.reading() as session:
            found = app_study(session, study)
    except NotFound:
        raise RefusedLink(
            404, "No study here", f"There is no study {study!r} to take part in at this address: check the link."
        ) from None
    config = found.config
    external_id = params.get(config.id_parameter) if config.id_parameter else None
    invite = params.get("invite") if config.mode == "invited" else None
    link = bool(external_id or invite)
    if link:
        try:
            new = open_session(db, study=study, external_id=external_id, invite=invite)
        except (Forbidden, Unauthenticated) as exc:
            raise RefusedLink(403, "This link is not valid", f"{str(exc).capitalize()}.") from None
        if new is not None:
            return found, new
    elif not secret:
        wanted = (
            "your personal invitation link" if config.mode == "invited"
            else f"the link with your participant id (the URL parameter {config.id_parameter})"
        )
        raise RefusedLink(
            400, "This link is incomplete",
            f"This study is opened with {wanted}: open the link the recruitment site gave you.",
        )
    holder = _holder(db, found, secret)
    if holder is None and not link:
        raise RefusedLink(400, "No session in this browser", "Open the link the recruitment site gave you again.")
    if link and holder != _link_participant(db, found, external_id, invite):
        raise RefusedLink(409, "This link was used already", USED_LINK)
    return found, None


def _holder(db: Database, found: AppStudy, secret: str | None) -> str | None:
    """The participant whose session this browser's credential is (None: none, or unknown)."""
    if not secret:
        return None
    try:
        with db.transaction() as session:
            return _authenticated(session, found.name, secret)[1].external_id
    except Expired:
        mark_abandoned(db, study=found.name)
        raise RefusedLink(
            410, "This session has expired",
            "The time for this study ran out before it was finished. The episodes you played are kept; "
            "contact the researcher if you want to go on.",
        ) from None
    except Forbidden:
        raise RefusedLink(403, "This link is not valid", "This browser's session belongs to another study.") from None
    except Unauthenticated:
        return None


def _link_participant(db: Database, found: AppStudy, external_id: str | None, invite: str | None) -> str | None:
    """The participant a link names: its id (open mode) or its invitation's label."""
    if found.config.mode == "open":
        return external_id
    with db.reading() as session:
        return session.scalar(
            select(Invite.label).where(Invite.study_id == found.id, Invite.secret_hash == _hash(invite or ""))
        )


def mark_abandoned(db: Database, *, study: str | None = None) -> int:
    """Flag the sessions past their expiry that never finished (of one study, or all); returns
    how many were flagged now. Their episodes stay. Called by each worker's sweep, by ``prefeval
    status`` and ``prefeval participant sessions``, and when an expired session comes back."""
    query = (
        update(ParticipationSession)
        .where(
            ParticipationSession.abandoned.is_(False), ParticipationSession.finished_at.is_(None),
            ParticipationSession.stage != "completion", ParticipationSession.expires_at <= utcnow(),
        )
        .values(abandoned=True)
        .execution_options(synchronize_session=False)
    )
    if study is not None:
        of_study = select(Study.id).where(Study.name == study).scalar_subquery()
        query = query.where(ParticipationSession.study_id == of_study)
    with db.transaction() as session:
        result: CursorResult = session.execute(query)  # type: ignore[assignment]
        return result.rowcount or 0


def session_rows(db: Database, *, study: str) -> list[dict[str, Any]]:
    """Each app session of a study, oldest first: the participant, where it stands (in progress,
    finished, abandoned), its episodes as posted, and its completion code once its set is in."""
    with db.reading() as session:
        found = app_study(session, study)
        rows = session.scalars(
            select(ParticipationSession).where(ParticipationSession.study_id == found.id)
            .order_by(ParticipationSession.id)
        ).all()
        return [
            {
                "participant": row.external_id,
                "state": "finished" if _done(row) else "abandoned" if row.abandoned else "in progress",
                "stage": row.stage, "condition": row.condition, "episodes_done": len(row.episodes),
                "batch": row.batch_id, "completion_code": row.completion_code if _done(row) else None,
                "started_at": row.created_at.isoformat(timespec="seconds"),
                "expires_at": row.expires_at.isoformat(timespec="seconds"),
                "episodes": list(row.episodes),
            }
            for row in rows
        ]


# --- the researcher's side -----------------------------------------------------------------------

def create_invites(db: Database, *, study: str, n: int) -> list[tuple[str, str]]:
    """``n`` single-use invitations for an ``invited`` study: (label, secret) each; only the
    secrets' hashes are stored, so the secrets exist only in what is returned."""
    if not 1 <= n <= 100_000:
        raise ConfigError(f"--n must be from 1 to 100,000, got {n}")
    with db.transaction() as session:
        found = app_study(session, study)
        if found.config.mode != "invited":
            raise Conflict(f"study {study!r} is open to anyone with its link (mode: open): it takes no invitations")
        start = session.scalar(select(func.count()).where(Invite.study_id == found.id)) or 0
        made = [(f"invite-{start + i + 1:04d}", secrets.token_urlsafe(24)) for i in range(n)]
        session.add_all(Invite(study_id=found.id, secret_hash=_hash(s), label=label) for label, s in made)
    return made


def participation_link(config: dict[str, Any] | ParticipationConfig, *, study: str, base_url: str) -> str:
    """The link to give the recruitment platform (open mode: its id placeholder; invited: per invite)."""
    from urllib.parse import quote  # only study show prints a link

    app = config if isinstance(config, ParticipationConfig) else ParticipationConfig.from_dict(config)
    link = f"{base_url.rstrip('/')}/participate/{quote(study, safe='')}"
    if app.mode == "open":
        return f"{link}?{app.id_parameter}={{{{%{app.id_parameter}%}}}}"
    return f"{link}?invite=..."


__all__ = [
    "ParticipationConfig", "RefusedLink", "advance", "answer_comparison", "create_invites", "enter", "finish",
    "mark_abandoned", "next_comparison", "open_session", "participation_link", "post_episode", "session_rows",
    "session_state", "take_step", "world_view",
]
