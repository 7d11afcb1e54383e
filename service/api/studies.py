"""Studies: create (admin), list, describe, and how far their jobs are."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse

from service import studies
from service.api.common import (
    BODY_ERRORS,
    ERRORS,
    ErrorDocument,
    HTTPFailure,
    admin,
    allow,
    budget_of,
    db_of,
    json_or_yaml_body,
    principal,
    request_body,
)
from service.api.documents import StatusDocument, StudyDocument, StudyListItem
from service.inputs import StudyIn
from service.read.queries import study_status
from service.tokens import Principal
from service.vocabulary import SCOPES

router = APIRouter(tags=["studies"])


@router.post(
    "/studies",
    status_code=201,
    response_model=StudyDocument,
    openapi_extra=request_body(
        "StudyIn", "A study file's content, as JSON or as the YAML file (application/yaml); the environment "
        "is given inline.", yaml=True,
    ),
    responses={
        **ERRORS,
        **BODY_ERRORS,
        200: {"model": StudyDocument, "description": "The same study already existed."},
        409: {"model": ErrorDocument, "description": "The name is taken by another definition."},
    },
)
def post_study(
    request: Request, who: Principal = Depends(admin), data: Any = Depends(json_or_yaml_body)
) -> JSONResponse:
    """Create a study (admin). Creating the same definition again returns it unchanged.

    A plain ``def``: FastAPI runs it in its thread pool, so building and solving the
    environment never holds the event loop and every other route keeps answering.
    """
    if isinstance(data, dict) and "environment" in data and not isinstance(data["environment"], dict):
        raise HTTPFailure(422, "'environment' must be an inline specification (a mapping with a 'kind')")
    db = db_of(request)
    with budget_of(request).running():
        if isinstance(data, dict):
            studies.check_study_keys(data, source="request")  # a misspelled key: "did you mean"
        StudyIn.model_validate(data)  # raises ValidationError: 422 naming the field
        definition = studies.parse_study(data, source="request", limits=studies.resource_limits(db.settings))
    study, created = studies.create_study(db, definition)
    info = StudyDocument.model_validate(studies.describe_study(db, study.name))
    return JSONResponse(info.model_dump(mode="json"), status_code=201 if created else 200)


@router.get("/studies", response_model=list[StudyListItem], responses=ERRORS)
def get_studies(request: Request, who: Principal = Depends(principal)) -> list[dict[str, Any]]:
    """Every study (admin), or the token's own study."""
    with db_of(request).reading() as session:
        rows = studies.list_studies(session)
    return rows if who.admin else [r for r in rows if r["name"] == who.study]


@router.get("/studies/{name}", response_model=StudyDocument, responses=ERRORS)
def get_study_document(name: str, request: Request, who: Principal = Depends(principal)) -> dict[str, Any]:
    """A study: environment, solution, configuration, job and verdict counts."""
    allow(who, name, SCOPES)
    return studies.describe_study(db_of(request), name)


@router.get("/studies/{name}/status", response_model=StatusDocument, responses=ERRORS)
def get_study_status(name: str, request: Request, who: Principal = Depends(principal)) -> dict[str, Any]:
    """Done of total, how many failed, run and wait, the time left at the last 10 minutes' rate
    (``eta_seconds``), the running and failed jobs: what ``prefeval status`` prints."""
    allow(who, name, SCOPES)
    db = db_of(request)
    return study_status(db, study=name, workers_log=not db.settings.embedded)
