"""Health: ok or degraded for anyone; each dependency's state for the admin only.

Even the admin's details say only which dependency is down, never its host, user, database or
file: why, with passwords hidden, goes to the log.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials
from starlette.concurrency import run_in_threadpool

from service.api.common import bearer, context_of
from service.api.documents import HealthDocument
from service.context import Context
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
async def health(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> JSONResponse:
    """Whether the database, the broker and the tracking server can be reached.

    Anyone gets ``{"status": "ok"}`` or ``{"status": "degraded"}`` (503), from a probe at most
    a second old (``HEALTH_MAX_AGE_SECONDS``); the admin token gets each dependency's state,
    probed for this request.
    """
    context = context_of(request)
    state = _state_of(request)
    if credentials is not None and is_admin_token(settings=context.settings, token=credentials.credentials):
        checks = await state.probe()
        return _answer(checks, detailed=True)
    return _answer(await state.recent(), detailed=False)


HEALTH_MAX_AGE_SECONDS = 1.0
"""How old a probe anyone's /health may answer from. A probe is three round trips and about
20 ms of the interpreter (database schema, broker, tracking store); a load balancer polling
every few seconds, or a flood of anonymous calls, would otherwise pay it each time, and under
load it waited on every busy thread (p99 320 ms beside a 4.6 MB batch)."""


class HealthState:
    """The last probe of an app's dependencies. Past its age, the next caller starts a new
    probe in the background and is answered from the last one; only the first waits."""

    def __init__(self, context: Context) -> None:
        self.context = context
        self.checks: dict[str, str] | None = None
        self.at = 0.0
        self._first = asyncio.Lock()
        self._refreshing: asyncio.Task | None = None

    async def probe(self) -> dict[str, str]:
        checks = await run_in_threadpool(_probe, self.context)
        self.checks, self.at = checks, time.monotonic()
        return checks

    async def recent(self) -> dict[str, str]:
        if self.checks is None:
            async with self._first:
                if self.checks is None:
                    return await self.probe()
        assert self.checks is not None
        if time.monotonic() - self.at >= HEALTH_MAX_AGE_SECONDS and self._refreshing is None:
            self._refreshing = asyncio.create_task(self.probe())
            self._refreshing.add_done_callback(self._refreshed)
        return self.checks

    def _refreshed(self, _task: asyncio.Task) -> None:
        self._refreshing = None


def _state_of(request: Request) -> HealthState:
    if not hasattr(request.app.state, "health"):
        request.app.state.health = HealthState(context_of(request))
    return request.app.state.health


def _probe(context: Context) -> dict[str, str]:
    settings = context.settings
    checks = {"database": _check("database", lambda: context.database.check_schema())}
    checks["broker"] = "embedded" if settings.embedded else _check("broker", lambda: check_broker(settings))
    checks["tracking"] = _check("tracking server", lambda: context.tracker.check())
    return checks


def _answer(checks: dict[str, str], *, detailed: bool) -> JSONResponse:
    healthy = all(v in ("ok", "embedded") for v in checks.values())
    shown = HealthDocument(status="ok" if healthy else "degraded", **(checks if detailed else {}))
    return JSONResponse(shown.model_dump(exclude_none=True), status_code=200 if healthy else 503)


def _check(service: str, probe: Callable[[], None]) -> str:
    try:
        probe()
    except Exception as exc:  # health reports what failed instead of failing itself
        detail = exc.detail if isinstance(exc, Unavailable) else f"{type(exc).__name__}: {exc}"
        log.warning("health: the %s is unavailable: %s", service, hide_passwords(detail))
        return f"error: {exc}" if isinstance(exc, Unavailable) else f"error: the {service} is unavailable"
    return "ok"
