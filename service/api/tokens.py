"""Study tokens (admin): create, revoke."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Path, Request

from service.api.common import BODY_ERRORS, ERRORS, MAX_ID, admin, db_of, json_body, request_body
from service.api.documents import NewTokenDocument, TokenDocument
from service.inputs import TokenRequest
from service.tokens import Principal, create_token, revoke_token

router = APIRouter(tags=["tokens"])


@router.post(
    "/studies/{name}/tokens",
    status_code=201,
    response_model=NewTokenDocument,
    openapi_extra=request_body("TokenRequest", "The token's scope and an optional label."),
    responses={**ERRORS, **BODY_ERRORS},
)
def post_token(
    name: str, request: Request, who: Principal = Depends(admin), data: Any = Depends(json_body)
) -> dict[str, Any]:
    """A new submit or read token for the study (admin); the token is in this response only."""
    body = TokenRequest.model_validate(data)  # the strict parser's and the schema's errors, as every route's
    token, info = create_token(db_of(request), study=name, scope=str(body.scope), label=body.label)
    return {**info, "token": token}


@router.delete("/tokens/{token_id}", response_model=TokenDocument, responses=ERRORS)
def delete_token(
    request: Request, token_id: int = Path(ge=1, le=MAX_ID), who: Principal = Depends(admin)
) -> dict[str, Any]:
    """Revoke a token (admin); it is refused from then on."""
    return revoke_token(db_of(request), token_id=token_id)
