"""Withdrawal, exclusion, archiving and deletion (admin): service.stewardship over HTTP.

The participant goes in the body, never the path, so that no access log keeps its id. Each
answer is the audit row the action wrote (AuditDocument); a repeated action answers the row of
the first, with ``again`` true, and finishes what MLflow still had to delete.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from service import stewardship
from service.api.common import BODY_ERRORS, ERRORS, ErrorDocument, admin, context_of, db_of, json_body, request_body
from service.api.documents import AuditDocument
from service.inputs import ExclusionRequest, InclusionRequest, WithdrawalRequest
from service.tokens import Principal

router = APIRouter(tags=["withdrawal and exclusion"])
CONFLICT: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorDocument, "description": "The study's state does not allow it."},
}


def _answer(outcome: stewardship.Outcome) -> dict[str, Any]:
    return {**outcome.entry, "again": outcome.again, "warning": outcome.warning}


@router.post(
    "/studies/{name}/withdrawals",
    response_model=AuditDocument,
    openapi_extra=request_body("WithdrawalRequest", "The participant who withdraws, and why."),
    responses={**ERRORS, **BODY_ERRORS},
)
def post_withdrawal(
    name: str, request: Request, who: Principal = Depends(admin), data: Any = Depends(json_body)
) -> dict[str, Any]:
    """Withdraw a participant (admin): their sets, jobs, evaluations and MLflow runs are deleted;
    the audit row keeps who, when, why and an opaque hash of the participant id."""
    body = WithdrawalRequest.model_validate(data)
    return _answer(stewardship.withdraw_participant(
        context_of(request), study=name, participant=body.participant, reason=body.reason,
        operator=stewardship.ADMIN_OPERATOR,
    ))


@router.post(
    "/studies/{name}/exclusions",
    response_model=AuditDocument,
    openapi_extra=request_body("ExclusionRequest", "The participant or batch to leave out, and why."),
    responses={**ERRORS, **BODY_ERRORS},
)
def post_exclusion(
    name: str, request: Request, who: Principal = Depends(admin), data: Any = Depends(json_body)
) -> dict[str, Any]:
    """Leave a participant or a batch out of the analysis (admin); nothing is deleted."""
    body = ExclusionRequest.model_validate(data)
    return _answer(stewardship.exclude(
        db_of(request), study=name, participant=body.participant, batch=body.batch, reason=body.reason,
        operator=stewardship.ADMIN_OPERATOR,
    ))


@router.post(
    "/studies/{name}/inclusions",
    response_model=AuditDocument,
    openapi_extra=request_body("InclusionRequest", "The excluded participant or batch to take back."),
    responses={**ERRORS, **BODY_ERRORS},
)
def post_inclusion(
    name: str, request: Request, who: Principal = Depends(admin), data: Any = Depends(json_body)
) -> dict[str, Any]:
    """Take an excluded participant or batch back into the analysis (admin)."""
    body = InclusionRequest.model_validate(data)
    return _answer(stewardship.exclude(
        db_of(request), study=name, participant=body.participant, batch=body.batch, excluded=False,
        operator=stewardship.ADMIN_OPERATOR,
    ))


@router.post("/studies/{name}/archive", response_model=AuditDocument, responses={**ERRORS, **CONFLICT})
def post_archive(name: str, request: Request, who: Principal = Depends(admin)) -> dict[str, Any]:
    """Archive a ready study (admin): read-only, a submit to it is 409 naming its state."""
    return _answer(stewardship.archive_study(db_of(request), study=name, operator=stewardship.ADMIN_OPERATOR))


@router.delete("/studies/{name}", response_model=AuditDocument, responses=ERRORS)
def delete_study(name: str, request: Request, who: Principal = Depends(admin)) -> dict[str, Any]:
    """Delete a study (admin) with its participants, sets, jobs, evaluations, tokens and MLflow
    experiment; ``removed`` counts what went. Its environment and solution stay."""
    return _answer(stewardship.delete_study(context_of(request), study=name, operator=stewardship.ADMIN_OPERATOR))
