"""The next pairs to show a participant (active queries), for the study's app or its analysts."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Path, Query, Request

from service.api.common import ERRORS, ErrorDocument, HTTPFailure, allow, db_of, principal, settings_of
from service.api.documents import SuggestionsDocument
from service.inputs import string_problem
from service.suggestions import participant_suggestions
from service.tokens import Principal
from service.vocabulary import NAME_LENGTH

router = APIRouter(tags=["suggestions"])


@router.get(
    "/studies/{name}/participants/{participant}/suggestions",
    response_model=SuggestionsDocument,
    responses={
        **ERRORS,
        409: {"model": ErrorDocument, "description": "The study is not ready (still preparing, or failed to)."},
        422: {"model": ErrorDocument, "description": "n over PREFEVAL_MAX_SUGGESTIONS, or an unfit participant id."},
    },
)
def get_suggestions(
    name: str,
    request: Request,
    participant: str = Path(min_length=1, max_length=NAME_LENGTH),
    n: int = Query(default=5, ge=1, description="Pairs to propose; at most PREFEVAL_MAX_SUGGESTIONS."),
    who: Principal = Depends(principal),
) -> dict[str, Any]:
    """The ``n`` pairs to ask the participant next (submit or read token), best first: where the
    ensemble of its current evaluation disagrees most, the ties of R first when the study says
    ``query_ties_first``, never a pair it has answered. A participant without an evaluation
    (an id the study has not seen included) gets a cold start: the candidates in a seeded order.

    A plain ``def``: planning the members' policies runs in the thread pool, off the event loop.
    """
    allow(who, name, ("submit", "read"))
    problem = string_problem(participant)
    if problem:
        raise HTTPFailure(422, f"participant: {problem}")
    return participant_suggestions(
        db_of(request), settings=settings_of(request), study=name, participant=participant, n=n
    )
