"""The HTTP API for study apps (FastAPI), calling the same service functions as the command line.

Access: an admin token (``PREFEVAL_ADMIN_TOKEN``) creates studies and tokens; a study's
submit token submits batches and reads that study's batches and jobs; its read token reads
results and summaries. No token or a wrong one is 401; a token of another study or scope 403.
Bad input is 422 naming the participant, trajectory and step; a body over the limit 413; a
database or broker that cannot be reached 503. Nothing of a refused request is written.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Callable

from fastapi import BackgroundTasks, Depends, FastAPI, Path, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from prefeval.demonstrations import DemonstrationError, parse_demonstration_sets
from prefeval.errors import PrefevalError
from service.db import Database, database
from service.errors import BrokerUnavailable
from service.jobs import batch_detail, check_limits, job_detail, submit_batch
from service.queue import check_broker, publish
from service.reports import results_csv, results_page, study_summary
from service.settings import Settings
from service.studies import create_study, describe_study, list_studies, parse_study
from service.tokens import SCOPES, Principal, authenticate, create_token, revoke_token

API_VERSION = "1"
MAX_ID = 2**63 - 1
"""Ids are 64-bit in both databases; a larger one is refused (422), not passed to the driver."""
bearer = HTTPBearer(auto_error=False, description="An admin token, or a study's submit or read token.")

# -- request and response documents ----------------------------------------------------------

TRAJECTORY_SCHEMA = {
    "type": "object",
    "description": "One demonstration: action names from the start state, grid cells visited, or state indices.",
    "properties": {
        "actions": {"type": "array", "items": {"type": ["string", "integer"]}},
        "cells": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
        "states": {"type": "array", "items": {"type": "integer"}},
    },
}
SET_SCHEMA = {
    "type": "object",
    "required": ["participant", "trajectories"],
    "properties": {
        "participant": {"type": "string", "description": "The study's pseudonymous participant id."},
        "metadata": {"type": "object", "description": "Such as the condition."},
        "trajectories": {"type": "array", "items": TRAJECTORY_SCHEMA, "minItems": 1},
    },
}
BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {
            "description": "Demonstration sets, as the command line reads them: one set or a list.",
            "oneOf": [SET_SCHEMA, {"type": "array", "items": SET_SCHEMA, "minItems": 1}],
        }}},
    }
}
STUDY_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {
            "type": "object",
            "required": ["name", "environment", "reward_observability"],
            "description": "A study file's content; the environment is given inline.",
            "properties": {
                "name": {"type": "string"},
                "description": {"type": "string"},
                "environment": {"type": "object", "description": "An environment specification with a 'kind'."},
                "reward_observability": {"type": "string", "enum": ["full", "partial", "unknown"]},
                "known": {
                    "type": "object",
                    "description": "With partial: per coin type or reward term, true, false or {range: [low, high]}.",
                },
                "beta": {"type": ["number", "null"]},
                "verdict_tolerance": {"type": "number", "minimum": 0},
                "max_optimality_gap": {"type": "number", "minimum": 0},
                "score": {"type": "string", "enum": ["ratio", "normalized"]},
                "pad_with_stay": {"type": "boolean"},
                "solver": {"type": "string", "enum": ["value_iteration", "q_learning"]},
                "irl": {"type": "object"},
                "q_learning": {"type": "object"},
            },
        }}},
    }
}


class Problem(BaseModel):
    reason: str
    participant: str | None = None
    trajectory: int | None = None
    step: int | None = None
    source: str | None = None


class ErrorDocument(BaseModel):
    detail: str
    problems: list[Problem] = Field(default_factory=list)


class SubmittedDocument(BaseModel):
    batch_id: str
    study: str
    job_ids: list[int]
    new_job_ids: list[int]
    published: bool
    """False when the broker could not be reached: the jobs are stored and the sweep publishes them."""


class TokenRequest(BaseModel):
    scope: str = Field(description="submit | read")
    label: str | None = Field(default=None, max_length=200)


ERRORS = {
    401: {"model": ErrorDocument, "description": "No token, or a wrong or revoked one."},
    403: {"model": ErrorDocument, "description": "A token of another study or scope."},
    404: {"model": ErrorDocument, "description": "No such study, batch or job."},
    503: {"model": ErrorDocument, "description": "The database or the broker cannot be reached."},
}
BODY_ERRORS = {
    413: {"model": ErrorDocument, "description": "The body is over PREFEVAL_MAX_BODY_BYTES."},
    422: {"model": ErrorDocument, "description": "Bad input: every problem, with participant, trajectory and step."},
}


class HTTPFailure(Exception):
    def __init__(self, status: int, detail: str, problems: list[dict] | None = None, headers: dict | None = None):
        self.status, self.detail, self.problems, self.headers = status, detail, problems or [], headers


# -- the app ------------------------------------------------------------------------------------


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings.from_env()
    app = FastAPI(
        title="prefeval",
        version=API_VERSION,
        description=(
            "Is each participant's preference compatible with the task? Submit demonstration sets "
            "of a study's participants; prefeval learns each reward with Deep MaxEnt IRL and gives "
            "α, β and a verdict (thesis eq. 3.1, 3.2)."
        ),
    )
    app.state.settings = settings

    def db() -> Database:
        return database(settings)

    def principal(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Principal:
        if credentials is None or not credentials.credentials:
            raise HTTPFailure(401, "a bearer token is required (Authorization: Bearer ...)", headers={"WWW-Authenticate": "Bearer"})
        who = authenticate(db(), settings=settings, token=credentials.credentials)
        if who is None:
            raise HTTPFailure(401, "the token is wrong or revoked", headers={"WWW-Authenticate": "Bearer"})
        return who

    def admin(who: Principal = Depends(principal)) -> Principal:
        if not who.admin:
            raise HTTPFailure(403, "this needs the admin token")
        return who

    def allow(who: Principal, study: str, scopes: tuple[str, ...]) -> None:
        if who.admin:
            return
        if who.study != study:
            raise HTTPFailure(403, f"this token belongs to another study, not {study!r}")
        if who.scope not in scopes:
            raise HTTPFailure(403, f"this needs a {' or '.join(scopes)} token of study {study!r}; this one is {who.scope}")

    _errors(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    @app.get("/health", tags=["service"], responses={503: {"description": "Something cannot be reached."}})
    def health() -> JSONResponse:
        """Whether the database, the broker and the tracking server can be reached."""
        checks = {"database": _check(lambda: db().check_schema())}
        checks["broker"] = "embedded" if settings.embedded else _check(lambda: check_broker(settings))
        checks["tracking"] = _check(lambda: _tracker(settings).check())
        healthy = all(v in ("ok", "embedded") for v in checks.values())
        return JSONResponse({"status": "ok" if healthy else "unavailable", **checks}, status_code=200 if healthy else 503)

    @app.post("/studies", status_code=201, tags=["studies"], openapi_extra=STUDY_BODY,
              responses={**ERRORS, **BODY_ERRORS, 200: {"description": "The same study already existed."},
                         409: {"model": ErrorDocument, "description": "The name is taken by another definition."}})
    async def post_study(request: Request, who: Principal = Depends(admin)) -> JSONResponse:
        """Create a study (admin). Creating the same definition again returns it unchanged."""
        data = await _json_body(request)
        if isinstance(data, dict) and not isinstance(data.get("environment"), dict) and "environment" in data:
            raise HTTPFailure(422, "'environment' must be an inline specification (a mapping with a 'kind')")
        definition = parse_study(data, source="request")
        study, created = await run_in_threadpool(create_study, db(), definition)
        info = await run_in_threadpool(describe_study, db(), study.name)
        return JSONResponse(jsonable_encoder(info), status_code=201 if created else 200)

    @app.get("/studies", tags=["studies"], responses=ERRORS)
    def get_studies(who: Principal = Depends(principal)) -> list[dict[str, Any]]:
        """Every study (admin), or the token's own study."""
        with db().reading() as session:
            rows = list_studies(session)
        return rows if who.admin else [r for r in rows if r["name"] == who.study]

    @app.get("/studies/{name}", tags=["studies"], responses=ERRORS)
    def get_study_document(name: str, who: Principal = Depends(principal)) -> dict[str, Any]:
        """A study: environment, solution, configuration, job and verdict counts."""
        allow(who, name, SCOPES)
        return describe_study(db(), name)

    @app.post("/studies/{name}/tokens", status_code=201, tags=["tokens"], responses=ERRORS)
    def post_token(name: str, body: TokenRequest, who: Principal = Depends(admin)) -> dict[str, Any]:
        """A new submit or read token for the study (admin); the token is in this response only."""
        if body.scope not in SCOPES:
            raise HTTPFailure(422, f"'scope' must be one of {', '.join(SCOPES)}, got {body.scope!r}")
        token, info = create_token(db(), study=name, scope=body.scope, label=body.label)
        return {**info, "token": token}

    @app.delete("/tokens/{token_id}", tags=["tokens"], responses=ERRORS)
    def delete_token(token_id: int = Path(ge=1, le=MAX_ID), who: Principal = Depends(admin)) -> dict[str, Any]:
        """Revoke a token (admin); it is refused from then on."""
        return revoke_token(db(), token_id=token_id)

    @app.post("/studies/{name}/batches", status_code=202, tags=["batches"], openapi_extra=BATCH_BODY,
              response_model=SubmittedDocument, responses={**ERRORS, **BODY_ERRORS})
    async def post_batch(name: str, request: Request, background: BackgroundTasks, who: Principal = Depends(principal)):
        """Submit demonstration sets: checked whole, stored in one transaction, then queued.

        The same set sent again is the same job. 202 with the batch id and the job ids.
        """
        allow(who, name, ("submit",))
        data = await _json_body(request)
        raw_sets = parse_demonstration_sets(data, source="request")
        check_limits(raw_sets, settings=settings)
        submitted = await run_in_threadpool(submit_batch, db(), study=name, raw_sets=raw_sets, source="api")
        published = True
        if submitted.to_publish:
            if settings.embedded:  # no broker: run them here, after the response is sent
                background.add_task(publish, db(), settings=settings, job_ids=submitted.to_publish)
            else:
                try:
                    await run_in_threadpool(publish, db(), settings=settings, job_ids=submitted.to_publish)
                except BrokerUnavailable:
                    published = False  # stored; the workers' sweep publishes unpublished jobs
        return SubmittedDocument(
            batch_id=submitted.batch_id, study=submitted.study, job_ids=submitted.job_ids,
            new_job_ids=submitted.new_job_ids, published=published,
        )

    @app.get("/batches/{batch_id}", tags=["batches"], responses=ERRORS)
    def get_batch(batch_id: str = Path(max_length=36), who: Principal = Depends(principal)) -> dict[str, Any]:
        """A batch's jobs and their states."""
        info = batch_detail(db(), batch_id=batch_id)
        allow(who, info["study"], SCOPES)
        return info

    @app.get("/jobs/{job_id}", tags=["batches"], responses=ERRORS)
    def get_job(job_id: int = Path(ge=1, le=MAX_ID), who: Principal = Depends(principal)) -> dict[str, Any]:
        """A job: state, progress, attempts, error, and its evaluation once done."""
        info = job_detail(db(), job_id=job_id)
        allow(who, info["study"], SCOPES)
        return info

    @app.get("/studies/{name}/results", tags=["results"], responses=ERRORS)
    def get_results(
        name: str,
        request: Request,
        verdict: str | None = Query(default=None, description="adaptable | unadaptable | undefined"),
        batch: str | None = Query(default=None, description="A batch id, or the start of one."),
        limit: int = Query(default=100, ge=1, le=1000),
        offset: int = Query(default=0, ge=0, le=MAX_ID),
        format: str = Query(default="json", pattern="^(json|csv)$"),
        who: Principal = Depends(principal),
    ):
        """One row per participant. Filter participant metadata with ``metadata.KEY=VALUE``."""
        allow(who, name, ("read",))
        metadata = {k[len("metadata."):]: v for k, v in request.query_params.items() if k.startswith("metadata.")}
        total, rows = results_page(
            db(), study=name, verdict=verdict, batch=batch, metadata=metadata, limit=limit, offset=offset
        )
        if format == "csv":
            return PlainTextResponse(results_csv(rows), media_type="text/csv", headers={"X-Total-Count": str(total)})
        return {"study": name, "total": total, "limit": limit, "offset": offset, "results": rows}

    @app.get("/studies/{name}/summary", tags=["results"], responses=ERRORS)
    def get_summary(name: str, who: Principal = Depends(principal)) -> dict[str, Any]:
        """Counts by verdict and preference case, α statistics and β."""
        allow(who, name, ("read",))
        return study_summary(db(), study=name)

    return app


def _tracker(settings: Settings):
    from service.tracking import Tracker

    return Tracker(tracking_uri=settings.tracking_uri, timeout_seconds=settings.tracking_timeout_seconds)


def _check(probe: Callable[[], None]) -> str:
    try:
        probe()
    except Exception as exc:  # health reports what failed instead of failing itself
        return f"error: {str(exc).splitlines()[0][:300]}"
    return "ok"


async def _json_body(request: Request) -> Any:
    body = await request.body()  # BodyLimit has bounded it already
    if not body:
        raise HTTPFailure(422, "the request needs a JSON body")
    try:
        return json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise HTTPFailure(422, f"the body is not valid JSON ({exc})") from None


def _problems(exc: DemonstrationError) -> list[dict]:
    return [dataclasses.asdict(p) for p in exc.problems]


def _errors(app: FastAPI) -> None:
    def document(status: int, detail: str, problems=None, headers=None) -> JSONResponse:
        return JSONResponse({"detail": detail, "problems": problems or []}, status_code=status, headers=headers)

    @app.exception_handler(HTTPFailure)
    async def failure(_request, exc: HTTPFailure):
        return document(exc.status, exc.detail, exc.problems, exc.headers)

    @app.exception_handler(DemonstrationError)
    async def demonstrations(_request, exc: DemonstrationError):
        return document(422, str(exc), _problems(exc))

    @app.exception_handler(PrefevalError)
    async def user_error(_request, exc: PrefevalError):  # every user error carries its status
        return document(exc.http_status, str(exc))

    @app.exception_handler(RequestValidationError)
    async def invalid(_request, exc: RequestValidationError):
        problems = [{"reason": f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"} for e in exc.errors()]
        return document(422, "; ".join(p["reason"] for p in problems) or "invalid request", problems)




class BodyLimit:
    """Refuse bodies over ``max_bytes`` with 413, by Content-Length or while streaming."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await self._refuse(send)
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge()
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._refuse(send)

    async def _refuse(self, send):
        body = json.dumps({
            "detail": f"the request body is over the limit of {self.max_bytes} bytes (PREFEVAL_MAX_BODY_BYTES)",
            "problems": [],
        }).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass
