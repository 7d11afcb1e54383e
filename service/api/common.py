"""What every router shares: who is asking, the request body, the error documents, the body limit."""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from prefeval.configuration import load_yaml
from prefeval.demonstrations import DemonstrationError
from prefeval.errors import ErrorCode, PrefevalError
from service.api.documents import ErrorDocument
from service.context import Context
from service.errors import ExportError, StudyFileError, Unavailable
from service.inputs import BodyError, Budget, body_place, parse_json, string_problem, validation_errors
from service.settings import Settings
from service.store.db import Database
from service.tokens import Principal, authenticate
from service.vocabulary import NAME_LENGTH, PARAM_KEY_LENGTH

MAX_ID = 2**31 - 1
"""Ids are INTEGER columns, 32-bit on PostgreSQL; a larger one (an id or a cursor) is refused
(422), not passed to the driver, whose out-of-range error would be a 500."""
HTTP_STATUS: dict[ErrorCode, int] = {
    "invalid": 422, "not_found": 404, "forbidden": 403, "conflict": 409, "unavailable": 503,
}
"""What the API answers for each kind of user error (prefeval.errors.ErrorCode)."""
log = logging.getLogger("prefeval.api")
bearer = HTTPBearer(auto_error=False, description="An admin token, or a study's submit or read token.")

ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorDocument, "description": "No token, or a wrong or revoked one."},
    403: {
        "model": ErrorDocument,
        "description": "A token of another study or scope (the refusal names no other study).",
    },
    404: {"model": ErrorDocument, "description": "No such study, batch or job, or one this token may not see."},
    503: {
        "model": ErrorDocument,
        "description": "The database or the broker cannot be reached; the detail says which, and nothing of where.",
    },
}
BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    413: {"model": ErrorDocument, "description": "The body is over PREFEVAL_MAX_BODY_BYTES."},
    422: {
        "model": ErrorDocument,
        "description": "Bad input: every problem, naming the field, participant, trajectory and step.",
    },
}


class HTTPFailure(Exception):
    def __init__(self, status: int, detail: str, problems: list[dict] | None = None, headers: dict | None = None):
        self.status, self.detail, self.problems, self.headers = status, detail, problems or [], headers


def context_of(request: Request) -> Context:
    """The app's context, built once by ``create_app``."""
    return request.app.state.context


def settings_of(request: Request) -> Settings:
    return context_of(request).settings


def db_of(request: Request) -> Database:
    return context_of(request).database


def principal(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Principal:
    return principal_of(credentials, db=db_of(request), settings=settings_of(request))


def principal_of(credentials: HTTPAuthorizationCredentials | None, *, db: Database, settings: Settings) -> Principal:
    """Who the bearer token stands for; 401 without one, or for a wrong or revoked one."""
    if credentials is None or not credentials.credentials:
        raise HTTPFailure(
            401, "a bearer token is required (Authorization: Bearer ...)", headers={"WWW-Authenticate": "Bearer"}
        )
    who = authenticate(db, settings=settings, token=credentials.credentials)
    if who is None:
        raise HTTPFailure(401, "the token is wrong or revoked", headers={"WWW-Authenticate": "Bearer"})
    return who


def admin(who: Principal = Depends(principal)) -> Principal:
    if not who.admin:
        raise HTTPFailure(403, "this needs the admin token")
    return who


def allow(who: Principal, study: str, scopes: tuple[str, ...]) -> None:
    """Refuse a token of another study or scope; the refusal never names a study it may not see."""
    if who.admin:
        return
    if who.study != study:
        raise HTTPFailure(403, "this token belongs to another study")
    if who.scope not in scopes:
        raise HTTPFailure(403, f"this needs a {' or '.join(scopes)} token of this study; this one is {who.scope}")


def check_parameters(request: Request) -> None:
    """Refuse (422, naming the parameter) a path or query parameter no route could use: NUL or
    another control character, or one over its length. Every route depends on this (create_app),
    before its own parameters and the token: PostgreSQL refuses NUL in text, and a JSON path of
    SQLite a control character, with a server error the caller would otherwise get."""
    problems = [
        problem
        for where, name, value in (
            *(("path", name, value) for name, value in request.path_params.items()),
            *(("query", name, value) for name, value in request.query_params.multi_items()),
        )
        if (problem := _parameter_problem(where, name, value, settings=settings_of(request)))
    ]
    if problems:
        raise HTTPFailure(422, "; ".join(problems), [{"reason": p} for p in problems])


def _parameter_problem(where: str, name: str, value: str, *, settings: Settings) -> str | None:
    shown = f"{where}.{ascii(name[:60]) if string_problem(name) or len(name) > 60 else name}"
    if where == "query" and (string_problem(name) or len(name) > PARAM_KEY_LENGTH):
        # A query name is a route's parameter or "metadata." and an MLflow param name (250 at most).
        reason = string_problem(name) or f"is over {PARAM_KEY_LENGTH} characters"
        return f"{shown}: the parameter's name {reason}"
    # Path parameters are names and ids (NAME_LENGTH at most); a query value may be a metadata
    # value, which is never longer than a participant's whole metadata.
    limit = NAME_LENGTH if where == "path" else settings.max_metadata_bytes
    problem = string_problem(value) or (f"is over the limit of {limit} characters" if len(value) > limit else None)
    return f"{shown}: {problem}" if problem else None


INLINE_BODY_BYTES = 65_536
"""Bodies up to this size are parsed on the event loop (well under a millisecond); larger ones
in the thread pool, so that no body holds every other route."""


def budget_of(request: Request) -> Budget:
    """The request's CPU budget for parsing and checking its body (PREFEVAL_MAX_REQUEST_SECONDS)."""
    if not hasattr(request.state, "budget"):
        request.state.budget = Budget(settings_of(request).max_request_seconds)
    return request.state.budget


async def json_body(request: Request) -> Any:
    """The body decoded by the strict parser of service.inputs (no NaN, no deep nesting, no huge integers)."""
    body = await request.body()  # BodyLimit has bounded it already
    budget = budget_of(request)
    if len(body) <= INLINE_BODY_BYTES:
        return _parse_counted(budget, body)
    return await run_in_threadpool(_parse_counted, budget, body)


YAML_TYPES = ("application/yaml", "application/x-yaml", "text/yaml")
"""Content types of a body read as YAML (a study file as written)."""


async def json_or_yaml_body(request: Request) -> Any:
    """The body as YAML where its content type says so, under the command line's limits (no
    aliases, nesting, integer digits: prefeval.configuration.load_yaml); else as ``json_body``."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type not in YAML_TYPES:
        return await json_body(request)
    body = await request.body()  # BodyLimit has bounded it already
    return await run_in_threadpool(_parse_yaml_counted, budget_of(request), body)


def _parse_yaml_counted(budget: Budget, body: bytes) -> Any:
    with budget.running():
        return load_yaml(body, source="request", error=StudyFileError)


def _parse_counted(budget: Budget, body: bytes) -> Any:
    with budget.running():
        return parse_json(body)


def install_error_handlers(app: FastAPI) -> None:
    def document(status: int, detail: str, problems=None, headers=None) -> JSONResponse:
        return JSONResponse({"detail": detail, "problems": problems or []}, status_code=status, headers=headers)

    @app.exception_handler(HTTPFailure)
    async def failure(_request, exc: HTTPFailure):
        return document(exc.status, exc.detail, exc.problems, exc.headers)

    @app.exception_handler(DemonstrationError)
    async def demonstrations(_request, exc: DemonstrationError):  # can list a problem per set: a thread's work
        return await run_in_threadpool(
            lambda: document(422, str(exc), [dataclasses.asdict(p) for p in exc.problems])
        )

    @app.exception_handler(BodyError)
    async def bad_body(_request, exc: BodyError):  # the path, as a set's places where it points into one
        return document(HTTP_STATUS[exc.code], str(exc), [{"reason": str(exc), **body_place(exc.path)}])

    @app.exception_handler(Unavailable)
    async def unavailable(request: Request, exc: Unavailable):  # which server, to the caller; where, to the log
        log.warning("%s %s: %s", request.method, request.url.path, exc.detail)
        return document(HTTP_STATUS[exc.code], str(exc))

    @app.exception_handler(ExportError)
    async def bad_export(_request, exc: ExportError):  # the file and line it names, as the problem's source
        return document(HTTP_STATUS[exc.code], str(exc), [{"reason": str(exc), "source": exc.source}])

    @app.exception_handler(PrefevalError)
    async def user_error(_request, exc: PrefevalError):
        return document(HTTP_STATUS[exc.code], str(exc))

    @app.exception_handler(ValidationError)
    async def invalid_body(_request, exc: ValidationError):  # a body checked against service.inputs
        problems = validation_errors(exc)
        return document(422, "; ".join(p["reason"] for p in problems) or "invalid request", problems)

    @app.exception_handler(RequestValidationError)
    async def invalid(_request, exc: RequestValidationError):
        problems = [{"reason": f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"} for e in exc.errors()]
        return document(422, "; ".join(p["reason"] for p in problems) or "invalid request", problems)


class CollectionPause:
    """The garbage collector's automatic passes held off while large bodies are handled.

    A full pass walks every live object and holds the interpreter meanwhile: with a 4.6 MB
    batch's parsed objects alive, passes of 100-230 ms came every second or so, and no route
    answered during one (``/health`` p99 320 ms). Parsed JSON holds no reference cycles, so
    nothing waits on the collector; it resumes when the last large request has answered.
    Counted, for large requests that overlap; one event loop runs them all, hence no lock."""

    def __init__(self) -> None:
        self.holders = 0
        self._resume = False

    def hold(self) -> None:
        if self.holders == 0:
            self._resume = gc.isenabled()
            gc.disable()
        self.holders += 1

    def release(self) -> None:
        self.holders -= 1
        if self.holders == 0 and self._resume:
            gc.enable()


@dataclasses.dataclass(frozen=True)
class Cap:
    """A route's own body limit: its bytes and the setting that names them."""

    max_bytes: int
    setting: str


class BodyLimit:
    """Refuse bodies over ``max_bytes`` with 413, by Content-Length or while streaming; hold
    the collector off (``CollectionPause``) from a body over INLINE_BODY_BYTES until the answer
    starts (not through the embedded mode's jobs, which run after it).

    ``routes``: (method, path) → the ``Cap`` of a route whose body is an archive streamed to a
    file, not JSON to parse: its own limit, and no pause (its objects are not the body's)."""

    def __init__(self, app, max_bytes: int, routes: dict[tuple[str, str], Cap] | None = None):
        self.app, self.routes = app, routes or {}
        self.cap = Cap(max_bytes, "PREFEVAL_MAX_BODY_BYTES")
        self.pause = CollectionPause()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        own = self.routes.get((scope.get("method", ""), scope.get("path", "")))
        cap = own or self.cap
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > cap.max_bytes):
            return await self._refuse(send, cap)
        seen, holding = 0, False

        def hold() -> None:
            nonlocal holding
            if not holding and own is None:
                holding = True
                self.pause.hold()

        def release() -> None:
            nonlocal holding
            if holding:
                holding = False
                self.pause.release()

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > cap.max_bytes:
                    raise _TooLarge()
                if seen > INLINE_BODY_BYTES:
                    hold()
            return message

        async def answering_send(message):
            if message["type"] == "http.response.start":
                release()
            await send(message)

        try:
            await self.app(scope, limited_receive, answering_send)
        except _TooLarge:
            release()
            await self._refuse(send, cap)
        finally:
            release()

    @staticmethod
    async def _refuse(send, cap: Cap):
        body = json.dumps(
            {
                "detail": f"the request body is over the limit of {cap.max_bytes} bytes ({cap.setting})",
                "problems": [],
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def request_body(model: Any, description: str, *, yaml: bool = False) -> dict[str, Any]:
    """``openapi_extra`` declaring a body the route reads itself (through ``json_body``, or
    ``json_or_yaml_body`` with ``yaml``)."""
    schema = {"schema": {"$ref": f"#/components/schemas/{model}", "description": description}}
    types = ("application/json", *(YAML_TYPES if yaml else ()))
    return {"requestBody": {"required": True, "content": {t: schema for t in types}}}
