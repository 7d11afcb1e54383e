"""Health: ok or degraded for anyone; each dependency's state for the admin only.

Even the admin's details say only which dependency is down, never its host, user, database or
file: why, with passwords hidden, goes to the log.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials

from service.api.common import bearer, context_of
from service.api.documents import HealthDocument
from service.errors import Unavailable
from service.queue import check_broker
from service.settings import hide_passwords
from service.tokens import is_admin_token

router = APIRouter(tags=["service"])
log = logging.getLogger("prefeval.api")


@router.get(
    "/health",
    response_model=HealthDocument,
    response_model_exclude_none=True,
    responses={503: {"model": HealthDocument, "description": "Something cannot be reached (degraded)."}},
)
def health(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> JSONResponse:
    """Whether the database, the broker and the tracking server can be reached.

    Anyone gets ``{"status": "ok"}`` or ``{"status": "degraded"}`` (503); the admin token
    also gets each dependency's state.
    """
    context = context_of(request)
    settings = context.settings
    checks = {"database": _check("database", lambda: context.database.check_schema())}
    checks["broker"] = "embedded" if settings.embedded else _check("broker", lambda: check_broker(settings))
    checks["tracking"] = _check("tracking server", lambda: context.tracker.check())
    healthy = all(v in ("ok", "embedded") for v in checks.values())
    shown = HealthDocument(status="ok" if healthy else "degraded")
    if credentials is not None and is_admin_token(settings=settings, token=credentials.credentials):
        shown = HealthDocument(status=shown.status, **checks)
    return JSONResponse(shown.model_dump(exclude_none=True), status_code=200 if healthy else 503)


def _check(service: str, probe: Callable[[], None]) -> str:
    try:
        probe()
    except Exception as exc:  # health reports what failed instead of failing itself
        detail = exc.detail if isinstance(exc, Unavailable) else f"{type(exc).__name__}: {exc}"
        log.warning("health: the %s is unavailable: %s", service, hide_passwords(detail))
        return f"error: {exc}" if isinstance(exc, Unavailable) else f"error: the {service} is unavailable"
    return "ok"
