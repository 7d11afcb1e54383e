"""The study app against misuse, refused links and the participant's way out: a link that opens
nothing gets a page in words (the JSON calls keep JSON); a credential never stands for another
participant; a finished session replayed, 1,000 sessions from one address, impossible and
malformed posts are refused with 4xx and nothing stored (docs/participation.md's "Hostile
tests" table); expired sessions are marked abandoned, listed with their episodes; withdrawal
deletes the app's session with the rest."""

from __future__ import annotations

import asyncio
import json
from datetime import timedelta

import httpx
import pytest
from sqlalchemy import func, select, update

from service.api.participation import RateLimits
from service.read.queries import session_counts
from service.store.models import AuditEntry, Invite, Participant, ParticipationSession, utcnow
from tests.samples import invoke
from tests.service.test_participation import (
    P01,
    episode,
    make_study,
    opened,
    post,
    stored,
    through_practice,
)

STATE = "/participate/app-study/api/state"


def sessions(api) -> int:
    with api.db.reading() as session:
        return session.scalar(select(func.count()).select_from(ParticipationSession)) or 0


def snapshot(api) -> dict:
    """Everything a participant's call could change: sets, episodes, sessions and their stages."""
    with api.db.reading() as session:
        stages = sorted(session.execute(select(ParticipationSession.external_id, ParticipationSession.stage)).all())
    return {**stored(api), "sessions": stages}


def refused_page(response, status: int, words: str) -> None:
    """An HTML page in words, with the app's stylesheet and no script, never a JSON error."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("text/html"), response.headers
    assert words in response.text, response.text
    assert "<script" not in response.text and "/static/app.css" in response.text
    assert "script-src 'self'" in response.headers["content-security-policy"]


def finished(api, pid: str) -> str:
    """``pid`` through every stage; returns their session's secret."""
    opened(api, pid=pid)
    through_practice(api)
    assert post(api, "episodes", episode(1)).status_code == 200
    assert post(api, "episodes", episode(2)).json()["stage"] == "completion"
    assert post(api, "finish", {}).status_code == 200
    return api.cookies.get("prefeval_session")


def expire(api, pid: str) -> None:
    with api.db.transaction() as session:
        session.execute(
            update(ParticipationSession).where(ParticipationSession.external_id == pid)
            .values(expires_at=utcnow() - timedelta(minutes=1))
        )


def test_a_link_that_opens_nothing_gets_a_page_saying_why(api):
    make_study(api)
    make_study(api, "by-invitation", mode="invited", id_parameter=None)
    refused_page(api.get("/participate/nowhere", params={"PROLIFIC_PID": "p1"}), 404, "There is no study")
    css = api.get("/participate/nowhere/static/app.css")  # the refused page's stylesheet, for any study
    assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
    api.cookies.clear()
    refused_page(api.get("/participate/app-study"), 400, "URL parameter PROLIFIC_PID")
    refused_page(api.get("/participate/by-invitation"), 400, "personal invitation link")
    refused_page(api.get("/participate/by-invitation", params={"invite": "forged"}), 403, "not valid for this study")
    opened(api, pid="late")
    expire(api, "late")
    refused_page(api.get("/participate/app-study", params={"PROLIFIC_PID": "late"}), 410, "ran out")
    # The JSON calls keep JSON errors: the page's script reads them.
    state = api.get(STATE)
    assert state.status_code == 401 and state.json()["detail"] == "this session has expired"
    assert snapshot(api) == {"sets": 0, "episodes": 0, "sessions": [("late", "consent")]}


def test_a_credential_never_stands_for_another_participant(api):
    make_study(api)
    opened(api, pid="p2")
    through_practice(api)
    before = snapshot(api)
    opened(api, pid="p1")  # p1's browser
    # p1's credential with p2's link: p2's session is not handed over, nor is p1's shown as p2's.
    refused_page(api.get("/participate/app-study", params={"PROLIFIC_PID": "p2"}), 409, "used already")
    assert api.get(STATE).json()["stage"] == "consent"  # still p1's own session
    # No call names a participant: the credential alone says whose, so p2 cannot be named in one.
    through_practice(api)
    named = post(api, "episodes", {**episode(1), "participant": "p2"})
    assert named.status_code == 422 and "participant" in named.json()["detail"]
    assert snapshot(api) == {**before, "sessions": [("p1", "demonstrations"), ("p2", "demonstrations")]}
    # p1's episode lands in p1's session, never in p2's.
    assert post(api, "episodes", episode(1)).status_code == 200
    with api.db.reading() as session:
        episodes = dict(session.execute(select(ParticipationSession.external_id, ParticipationSession.episodes)).all())
    assert len(episodes["p1"]) == 1 and episodes["p2"] == []


def test_a_finished_session_replayed_takes_nothing(api):
    make_study(api)
    secret = finished(api, "p1")
    code = post(api, "finish", {}).json()["code"]
    before = snapshot(api)
    assert before == {"sets": 1, "episodes": 2, "sessions": [("p1", "completion")]}
    # Every call of the session again, in order, with its credential.
    replies = [
        post(api, "consent", {"accept": True}).status_code,
        post(api, "advance", {"done": "instructions"}).status_code,
        post(api, "advance", {"done": "practice"}).status_code,
        post(api, "episodes", episode(2, ["Up", "Right", "Left", "Down"])).status_code,
        post(api, "episodes", episode(3)).status_code,
    ]
    assert replies == [409] * 5
    assert post(api, "finish", {}).json()["code"] == code  # the same answer, nothing new
    # The same link in a fresh browser: no second session, no second code.
    api.cookies.clear()
    refused_page(api.get("/participate/app-study", params={"PROLIFIC_PID": "p1"}), 409, "used already")
    assert code not in api.get("/participate/app-study", params={"PROLIFIC_PID": "p1"}).text
    assert snapshot(api) == before and secret


def test_a_thousand_sessions_from_one_address_open_a_hundred(api):
    """1,000 links opened at once, 50 at a time, from one address: the limit holds under
    concurrency (the page's route runs in a thread pool), and the refused get a page, not JSON."""
    make_study(api)
    limit = api.settings.app_new_sessions

    async def flood() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=api.app)  # the app itself, without TestClient's portal per request
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as client:
            answers: list[httpx.Response] = []
            for start in range(0, 1000, 50):
                answers += await asyncio.gather(*(
                    client.get("/participate/app-study", params={"PROLIFIC_PID": f"flood{i}"})
                    for i in range(start, start + 50)
                ))
            return answers

    answers = asyncio.run(flood())
    codes = [a.status_code for a in answers]
    assert codes.count(200) == limit and codes.count(429) == 1000 - limit
    refused_page(next(a for a in answers if a.status_code == 429), 429, "try again in a few minutes")
    assert 0 < int(answers[-1].headers["retry-after"]) <= 3600
    assert sessions(api) == limit


def test_the_limits_are_settings(api):
    make_study(api)
    api.app.state.participation_limits = RateLimits(api.settings.replace(app_new_sessions=3, app_session_calls=4))
    codes, secret = [], None
    for i in range(5):
        api.cookies.clear()
        codes.append(api.get("/participate/app-study", params={"PROLIFIC_PID": f"s{i}"}).status_code)
        secret = api.cookies.get("prefeval_session") or secret
    assert codes == [200, 200, 200, 429, 429] and sessions(api) == 3
    api.cookies.clear()
    assert secret is not None
    api.cookies.set("prefeval_session", secret)  # the third session's: 4 calls in 10 minutes
    assert [api.get(STATE).status_code for _ in range(5)] == [200, 200, 200, 200, 429]


def test_oversized_and_malformed_posts_store_nothing(api):
    make_study(api)
    opened(api)
    through_practice(api)
    before = snapshot(api)
    for path, body in (
        ("consent", {"accept": "yes"}), ("consent", []), ("advance", {"done": "demonstrations"}),
        ("advance", {"done": "instructions", "also": 1}), ("episodes", {}), ("episodes", "episode 1"),
        ("episodes", {"episode": 1, "actions": [["Up"]] * 4, "step_times_ms": [1] * 4}),
        ("episodes", {"episode": 1, "actions": P01, "step_times_ms": [1, 2, 3, 10**12]}),
        ("episodes", {"episode": 10**6, "actions": P01, "step_times_ms": [1] * 4}),
    ):
        answer = post(api, path, body)
        assert answer.status_code == 422, (path, body, answer.text)
    deep = b'{"episode": 1, "actions": ' + b"[" * 5000 + b"]" * 5000 + b', "step_times_ms": []}'
    for content in (deep, b"\xff\xfe{}", b'{"episode": 1, "actions": ["Up"]', b"null"):
        answer = api.post("/participate/app-study/api/episodes", content=content,
                          headers={"content-type": "application/json"})
        assert 400 <= answer.status_code < 500 and answer.headers["content-type"] == "application/json", content[:40]
    huge = api.post("/participate/app-study/api/episodes", content=b"[" + b"0," * 400_000 + b"0]",
                    headers={"content-type": "application/json"})
    assert huge.status_code == 413
    assert snapshot(api) == before


def test_an_expired_session_is_marked_abandoned_and_listed_with_its_episodes(api):
    make_study(api)
    opened(api, pid="gone")
    through_practice(api)
    assert post(api, "episodes", episode(1)).status_code == 200
    opened(api, pid="here")
    expire(api, "gone")
    expire(api, "here")  # opened, never played
    status = invoke(api.environ, "status", "app-study")
    assert "app sessions: started 2, in progress 0, finished 0, abandoned 2" in status.output, status.output
    with api.db.reading() as session:
        assert set(session.scalars(select(ParticipationSession.external_id).where(ParticipationSession.abandoned))) == {
            "gone", "here"
        }
    listed = invoke(api.environ, "participant", "sessions", "app-study", "--json")
    rows = {r["participant"]: r for r in map(json.loads, listed.output.splitlines())}
    assert rows["gone"]["state"] == "abandoned" and rows["gone"]["completion_code"] is None
    assert rows["gone"]["episodes"] == [episode(1)]
    assert rows["gone"]["batch"] is None  # an abandoned session never submitted a set
    table = invoke(api.environ, "participant", "sessions", "app-study")
    assert table.output.splitlines()[0].split()[:3] == ["participant", "state", "stage"]
    assert "gone         abandoned  demonstrations  1" in table.output, table.output


def test_a_finished_session_is_never_abandoned(api):
    from service.participation import mark_abandoned

    make_study(api)
    finished(api, "done")
    expire(api, "done")
    assert mark_abandoned(api.db) == 0
    with api.db.reading() as session:
        study_id = session.scalar(select(ParticipationSession.study_id))
        assert session_counts(session, study_id)["finished"] == 1


@pytest.mark.parametrize("played", ["finished", "abandoned"])
def test_withdrawal_deletes_the_app_session_and_its_episodes(api, played):
    make_study(api)
    opened(api, pid="stays")
    if played == "finished":
        finished(api, "leaves")
    else:
        opened(api, pid="leaves")
        through_practice(api)
        assert post(api, "episodes", episode(1)).status_code == 200
        expire(api, "leaves")
    done = invoke(api.environ, "participant", "withdraw", "app-study", "leaves", "--reason", "consent withdrawn")
    assert done.exit_code == 0, done.output
    with api.db.reading() as session:
        left = session.scalars(select(ParticipationSession.external_id)).all()
        entry = session.scalar(select(AuditEntry).where(AuditEntry.action == "withdraw"))
        participants = session.scalars(select(Participant.external_id)).all()
    assert left == ["stays"] and "leaves" not in participants
    assert entry.removed["app_sessions"] == 1
    assert entry.removed["app_episodes"] == (2 if played == "finished" else 1)
    assert entry.removed["sets"] == (1 if played == "finished" else 0)
    assert stored(api)["episodes"] == 0
    again = invoke(api.environ, "participant", "withdraw", "app-study", "leaves", "--reason", "consent withdrawn")
    assert again.exit_code == 0  # a second withdrawal finds the first


def test_withdrawal_of_an_invited_participant_keeps_the_link_used(api):
    from service.participation import create_invites

    make_study(api, mode="invited", id_parameter=None)
    (label, secret), = create_invites(api.db, study="app-study", n=1)
    api.cookies.clear()
    assert api.get("/participate/app-study", params={"invite": secret}).status_code == 200
    assert invoke(api.environ, "participant", "withdraw", "app-study", label, "--reason", "r").exit_code == 0
    assert sessions(api) == 0
    api.cookies.clear()
    refused_page(api.get("/participate/app-study", params={"invite": secret}), 409, "used already")
    with api.db.reading() as session:
        assert session.scalar(select(Invite.used_at)) is not None
