"""The study app's routes: the participant's page and its JSON calls (service.participation).

``GET /participate/{study}`` serves the page (plain HTML, CSS and one script, shipped in
service/app/static) and opens the participant's session from the link; the browser keeps the
session's secret in a cookie that is HttpOnly, SameSite=Strict, Secure over https, scoped to
``/participate/{study}`` and expiring with the session. No token of the researcher's ever
reaches a browser. The page's calls are under ``/participate/{study}/api/``: ``state``,
``consent``, ``advance``, ``episodes``, ``step`` (a move, where the server draws where it
lands), ``comparison`` (the next question), ``comparisons``
(an answer), ``finish``. A study without a ``participation:``
section has no app: its routes are 404. The routes stay out of the OpenAPI document: they are
the participant's, not a client's.

Every answer carries a strict Content-Security-Policy (scripts and styles from this server
only, none inline) and no-store. Requests are rate-limited per session and per address, and new
sessions per address (``RateLimits``): in memory, so per API process.
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque
from importlib import resources
from typing import Any, ClassVar
from urllib.parse import quote

from fastapi import APIRouter, BackgroundTasks, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from service.api.common import HTTPFailure, context_of, db_of, json_body, settings_of
from service.participation import (
    ComparisonError,
    EpisodeError,
    RefusedLink,
    Unauthenticated,
    advance,
    answer_comparison,
    enter,
    finish,
    next_comparison,
    post_episode,
    session_state,
    take_step,
)
from service.settings import Settings

router = APIRouter(include_in_schema=False)
COOKIE = "prefeval_session"
MAX_APP_BODY = 65_536
"""A participant's post is one episode: far below the API's batch limit."""
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP, "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
    # The link may carry an invitation's secret: never in a Referer.
    "Referrer-Policy": "no-referrer",
}
STATIC = {"app.js": "text/javascript", "app.css": "text/css"}


class RateLimits:
    """Sliding windows of request times per key: (limit, seconds) for each kind of key, the
    limits from the settings (``PREFEVAL_APP_*``), the windows fixed. In memory: per process."""

    WINDOWS: ClassVar[dict[str, float]] = {
        "SESSION": 600.0, "STEPS": 600.0, "ADDRESS": 600.0, "NEW_SESSIONS": 3600.0
    }
    STEPS_PER_CALL = 10
    """A session's moves in a world the server steps are counted apart: ten for each other call
    it may make, as many as a participant pressing keys can send."""

    def __init__(self, settings: Settings) -> None:
        self.limits = {
            "SESSION": (settings.app_session_calls, self.WINDOWS["SESSION"]),
            "STEPS": (settings.app_session_calls * self.STEPS_PER_CALL, self.WINDOWS["STEPS"]),
            "ADDRESS": (settings.app_address_calls, self.WINDOWS["ADDRESS"]),
            "NEW_SESSIONS": (settings.app_new_sessions, self.WINDOWS["NEW_SESSIONS"]),
        }
        self.seen: dict[tuple[str, str], deque[float]] = {}
        self.lock = threading.Lock()  # the page's route runs in a thread pool: check and count as one

    def hit(self, kind: str, key: str) -> None:
        limit, window = self.limits[kind]
        with self.lock:
            now = time.monotonic()
            times = self.seen.setdefault((kind, key), deque())
            while times and times[0] <= now - window:
                times.popleft()
            if len(times) >= limit:
                retry = int(times[0] + window - now) + 1
                raise HTTPFailure(
                    429, "too many requests: wait a little", headers={"Retry-After": str(retry), **HEADERS}
                )
            times.append(now)
            if len(self.seen) > 100_000:  # forget idle keys, so that many addresses cannot fill memory
                for k in [k for k, v in self.seen.items() if not v or v[-1] <= now - window]:
                    del self.seen[k]


def limits_of(request: Request) -> RateLimits:
    state = request.app.state
    if not hasattr(state, "participation_limits"):
        state.participation_limits = RateLimits(settings_of(request))
    return state.participation_limits


def _address(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def _secret(request: Request) -> str | None:
    return request.cookies.get(COOKIE)


def _limit(request: Request, kind: str = "SESSION") -> None:
    limits = limits_of(request)
    limits.hit("ADDRESS", _address(request))
    secret = _secret(request)
    if secret:
        limits.hit(kind, secret)


def _answer(call, *args, **kwargs) -> Any:
    """Run a service call, turning its refusals into the app's status codes."""
    try:
        return call(*args, **kwargs)
    except Unauthenticated as exc:
        raise HTTPFailure(401, str(exc), headers=HEADERS) from None
    except EpisodeError as exc:
        raise HTTPFailure(
            422, str(exc), [{"reason": str(exc), "episode": exc.episode, "step": exc.step}], headers=HEADERS
        ) from None
    except ComparisonError as exc:
        raise HTTPFailure(422, str(exc), [{"reason": str(exc), "query": exc.query}], headers=HEADERS) from None


def _json(data: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(data, status_code=status, headers=HEADERS)


@router.get("/participate/{study}")
def page(study: str, request: Request) -> Response:
    """The app's page; opens the participant's session where the link is new. A link that opens
    nothing (``enter``'s refusals, a rate limit) gets a page saying why: HTML, not JSON."""
    db = db_of(request)
    base = f"/participate/{quote(study, safe='')}"
    try:
        _limit(request)
        params = request.query_params
        if params:  # a link (a reload carries it too): counted against the new sessions' limit
            limits_of(request).hit("NEW_SESSIONS", _address(request))
        found, secret = enter(db, study=study, params=params, secret=_secret(request))
    except RefusedLink as exc:
        return _refused(base, exc.status, exc.title, str(exc))
    except HTTPFailure as exc:  # 429: too many
        return _refused(base, exc.status, "Please wait a little", "Too many requests came from here: "
                        "try again in a few minutes.", exc.headers)
    response = HTMLResponse(_template("participate.html", base=base, study=study), headers=HEADERS)
    if secret is not None:
        response.set_cookie(
            COOKIE, secret, max_age=int(found.config.session_hours * 3600), path=base, httponly=True,
            samesite="strict", secure=request.url.scheme == "https",
        )
    return response


def _template(name: str, **values: str) -> str:
    text = resources.files("service.app").joinpath("static", name).read_text("utf-8")
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", html.escape(value, quote=True))
    return text


def _refused(base: str, status: int, title: str, message: str, headers: dict | None = None) -> HTMLResponse:
    """The page of a link that opens nothing: the app's stylesheet, no script."""
    body = _template("refused.html", base=base, title=title, message=message)
    return HTMLResponse(body, status_code=status, headers={**HEADERS, **(headers or {})})


@router.get("/participate/{study}/static/{name}")
def static(study: str, name: str) -> Response:
    """The page's stylesheet and script: the same for every study (a refused link's page of a
    study that has no app uses the stylesheet too)."""
    if name not in STATIC:
        raise HTTPFailure(404, f"no file {name!r}", headers=HEADERS)
    content = resources.files("service.app").joinpath("static", name).read_bytes()
    return Response(content, media_type=STATIC[name], headers=HEADERS)


@router.get("/participate/{study}/api/state")
def state(study: str, request: Request) -> JSONResponse:
    _limit(request)
    return _json(_answer(session_state, db_of(request), study=study, secret=_secret(request)))


async def _body(request: Request) -> Any:
    if request.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
        raise HTTPFailure(415, "the body must be JSON (Content-Type: application/json)", headers=HEADERS)
    body = await request.body()
    if len(body) > MAX_APP_BODY:
        raise HTTPFailure(413, f"the body is over the app's limit of {MAX_APP_BODY} bytes", headers=HEADERS)
    return await json_body(request)


@router.post("/participate/{study}/api/consent")
async def consent(study: str, request: Request) -> JSONResponse:
    _limit(request)
    body = await _body(request)
    if body != {"accept": True}:
        raise HTTPFailure(422, "consent is given by posting {\"accept\": true}", headers=HEADERS)
    stage = await run_in_threadpool(
        _answer, advance, db_of(request), study=study, secret=_secret(request), done="consent"
    )
    return _json({"stage": stage})


@router.post("/participate/{study}/api/advance")
async def advance_stage(study: str, request: Request) -> JSONResponse:
    """Leave the instructions or the practice: {"done": "instructions" | "practice"}."""
    _limit(request)
    body = await _body(request)
    if not isinstance(body, dict) or set(body) != {"done"} or body["done"] not in ("instructions", "practice"):
        raise HTTPFailure(422, "post {\"done\": \"instructions\"} or {\"done\": \"practice\"}", headers=HEADERS)
    stage = await run_in_threadpool(
        _answer, advance, db_of(request), study=study, secret=_secret(request), done=body["done"]
    )
    return _json({"stage": stage})


@router.post("/participate/{study}/api/episodes")
async def episodes(study: str, request: Request, background: BackgroundTasks) -> JSONResponse:
    """One finished demonstration episode: {"episode": n, "actions": [...], "step_times_ms": [...]}."""
    return await _post_part(post_episode, study, request, background)


@router.post("/participate/{study}/api/step")
async def take_a_step(study: str, request: Request, background: BackgroundTasks) -> JSONResponse:
    """One move where the server takes each step (a world that slips, or has several start
    states): {"episode": n, "step": k, "action": name, "time_ms": ms} -> the state it lands in."""
    return await _post_part(take_step, study, request, background, limit="STEPS")


async def _post_part(
    call, study: str, request: Request, background: BackgroundTasks, limit: str = "SESSION"
) -> JSONResponse:
    """A part of the participant's set (an episode, an answer, a move): with the last, the set
    is submitted, its jobs run after the response where they run in this process."""
    _limit(request, limit)
    body = await _body(request)
    done = await run_in_threadpool(
        _answer, call, context_of(request), study=study, secret=_secret(request), body=body,
        run_later=background.add_task,
    )
    return _json(done)


@router.get("/participate/{study}/api/comparison")
def comparison(study: str, request: Request) -> JSONResponse:
    """The next comparison question: {"query": n, "of": K, "left": {...}, "right": {...}}, each side
    a trajectory's actions and the states it goes through. A plain ``def``: choosing the
    questions plans (the thread pool, off the event loop)."""
    _limit(request)
    return _json(_answer(next_comparison, context_of(request), study=study, secret=_secret(request)))


@router.post("/participate/{study}/api/comparisons")
async def comparisons(study: str, request: Request, background: BackgroundTasks) -> JSONResponse:
    """One answer: {"query": n, "choice": "left" | "right" | "equal", "time_ms": ms}; with the last,
    the set is submitted."""
    return await _post_part(answer_comparison, study, request, background)


@router.post("/participate/{study}/api/finish")
def finish_session(study: str, request: Request) -> JSONResponse:
    _limit(request)
    return _json(_answer(finish, db_of(request), study=study, secret=_secret(request)))
