"""The next pairs to show a participant: ``prefeval suggest`` and the suggestions route.

A participant's current evaluation (the one of its latest set) holds the ensemble members
R̂_k the comparison learners trained; ``prefeval.active_queries.suggest_pairs`` ranks candidate
pairs by how much the members disagree on them, leaving out the pairs the participant has
answered in any of its sets. A participant with no evaluation yet, or one learned from
demonstrations alone (no members), gets a cold start: the same candidates in a seeded order,
the ties of R first when the study asks for them. An id the study has not seen is such a
participant, so a study app can ask for a newcomer's first questions.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

from sqlalchemy import select

from prefeval.demonstrations import Comparison
from service.errors import Conflict, LimitExceeded
from service.settings import Settings
from service.store.db import Database
from service.store.models import DemonstrationSetRow, EvaluationRow, Participant
from service.store.resolved import StoredSet, sets_of
from service.studies import config_of, get_study, mdp_of, set_key_of, solution_of


def participant_suggestions(
    db: Database, *, settings: Settings, study: str, participant: str, n: int = 5
) -> dict[str, Any]:
    """The ``n`` pairs to ask ``participant`` of ``study`` next, best first, and what ranked them."""
    if not 1 <= n <= settings.max_suggestions:
        raise LimitExceeded(
            f"n must lie between 1 and {settings.max_suggestions} ({settings.ENVIRONMENT['max_suggestions']}), got {n}"
        )
    return ranked_pairs(db, study=study, participant=participant, n=n)


def ranked_pairs(db: Database, *, study: str, participant: str, n: int) -> dict[str, Any]:
    """``participant_suggestions`` without the API's limit on ``n``: the study app asks for its
    study file's ``comparisons`` at once."""
    with db.reading() as session:
        row = get_study(session, study)
        if row.solution is None:
            raise Conflict(f"study {row.name!r} is {row.state}; suggestions need its solution")
        mdp, solution, config = mdp_of(row.environment), solution_of(row.solution), config_of(row)
        person = session.scalar(
            select(Participant).where(Participant.study_id == row.id, Participant.external_id == participant)
        )
        current, stored = None, None
        if person is not None:
            current = session.scalar(
                select(EvaluationRow)
                .where(EvaluationRow.participant_id == person.id)
                .order_by(EvaluationRow.job_id.desc())
                .limit(1)
            )
            stored = [
                StoredSet.of_row(s) for s in session.scalars(
                    select(DemonstrationSetRow)
                    .where(DemonstrationSetRow.participant_id == person.id, DemonstrationSetRow.n_comparisons > 0)
                    .order_by(DemonstrationSetRow.id)
                )
            ]
        key = set_key_of(row)
    answered = _answered(mdp, stored or [], key=key, pad_with_stay=config.study.pad_with_stay)
    members = None if current is None else current.member_rewards
    options = config.comparisons
    from prefeval.active_queries import suggest_pairs  # rollouts and planning: torch, loaded when asked

    pairs = suggest_pairs(
        mdp=mdp,
        solution=solution,
        member_rewards=members,
        comparisons=answered,
        n=n,
        query_ties_first=options.query_ties_first,
        seed=_seed(options.seed, participant),
        random_answer_rate=options.random_answer_rate,
    )
    return {
        "study": row.name,
        "participant": participant,
        "answered": len(answered),
        "evaluation_job": None if current is None else current.job_id,
        "learner": None if current is None else current.learner,
        "ensemble": 0 if members is None else int(members.shape[0]),
        "query_ties_first": options.query_ties_first,
        "suggestions": [pair.to_json() for pair in pairs],
    }


def _answered(mdp, stored: Sequence[StoredSet], *, key: str, pad_with_stay: bool) -> list[Comparison]:
    """The comparisons of every stored set, from the indices the submit's check stored (a set
    stored before 0007 and not run since: resolved here)."""
    sets, _ = sets_of(stored, mdp=mdp, key=key, pad_with_stay=pad_with_stay)
    return [comparison for s in sets for comparison in s.comparisons]


def _seed(study_seed: int, participant: str) -> int:
    """The study's seed and the participant: the same questions for the same participant each
    time it asks (until it answers), other ones for another participant."""
    digest = hashlib.sha256(f"{study_seed}:{participant}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1
