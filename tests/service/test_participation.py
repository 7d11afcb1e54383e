"""The study app (service.participation, service.api.participation) through FastAPI's TestClient:
the study file's section, sessions and their cookie, the stages, and hostile posts refused
with nothing stored."""

from __future__ import annotations

import pytest
import yaml
from sqlalchemy import func, select

from prefeval.participation import parse_participation
from service.errors import Conflict, StudyFileError
from service.read.queries import session_counts
from service.store.models import DemonstrationSetRow, Invite, ParticipationSession
from service.studies import create_study, parse_study
from tests.samples import STUDY_FILE, THESIS, THESIS_SETS

P01 = THESIS_SETS[0]["trajectories"][0]["actions"]
APP = {
    "mode": "open", "id_parameter": "PROLIFIC_PID", "consent": "You agree.", "instructions": "Collect coins.",
    "practice": True, "demonstrations": 2, "conditions": ["A", "B"],
    "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
}


def study_data(name: str = "app-study", **participation) -> dict:
    data = yaml.safe_load(STUDY_FILE.read_text())
    data.update(name=name, participation={**APP, **participation})
    return data


def make_study(api, name: str = "app-study", **participation) -> None:
    create_study(api.db, parse_study(study_data(name, **participation), base_dir=THESIS))


def opened(api, study: str = "app-study", pid: str = "p1"):
    """A fresh client's cookie jar, with the session of ``pid`` opened."""
    api.cookies.clear()
    response = api.get(f"/participate/{study}", params={"PROLIFIC_PID": pid})
    assert response.status_code == 200, response.text
    return response


def post(api, path: str, body, study: str = "app-study"):
    return api.post(f"/participate/{study}/api/{path}", json=body)


def through_practice(api, study: str = "app-study") -> None:
    assert post(api, "consent", {"accept": True}, study).json() == {"stage": "instructions"}
    assert post(api, "advance", {"done": "instructions"}, study).json() == {"stage": "practice"}
    assert post(api, "advance", {"done": "practice"}, study).json() == {"stage": "demonstrations"}


def episode(n: int, actions=P01) -> dict:
    return {"episode": n, "actions": list(actions), "step_times_ms": [400 + i for i in range(len(actions))]}


def stored(api) -> dict[str, int]:
    with api.db.reading() as session:
        return {
            "sets": session.scalar(select(func.count()).select_from(DemonstrationSetRow)),
            "episodes": sum(len(e) for e in session.scalars(select(ParticipationSession.episodes))),
        }


def test_the_section_is_checked_with_the_key_it_is_closest_to():
    with pytest.raises(StudyFileError, match="'demonstration' \\(did you mean 'demonstrations'\\?\\)"):
        parse_study({**study_data(), "participation": {**APP, "demonstration": 2}}, base_dir=THESIS)
    with pytest.raises(StudyFileError, match="learner is demonstrations, which never reads them"):
        parse_study(study_data(comparisons=3), base_dir=THESIS)
    with pytest.raises(StudyFileError, match="id_parameter"):
        parse_study(study_data(id_parameter=None), base_dir=THESIS)
    assert parse_participation({**APP, "mode": "invited"}).stages == (
        "consent", "instructions", "practice", "demonstrations", "completion"
    )
    assert "practice" not in parse_participation({**APP, "practice": False}).stages


def test_a_study_without_the_section_has_no_app(api, tokens):
    assert api.get("/participate/thesis-sample", params={"PROLIFIC_PID": "x"}).status_code == 404
    assert api.get("/participate/thesis-sample/api/state").status_code == 404
    nowhere = api.get("/participate/nowhere")
    assert nowhere.status_code == 404 and nowhere.headers["content-type"].startswith("text/html")


def test_a_participant_plays_through_and_the_set_is_submitted(api):
    make_study(api)
    page = opened(api)
    assert "script-src 'self'" in page.headers["content-security-policy"] and "<script>" not in page.text
    cookie = page.headers["set-cookie"]
    for part in ("HttpOnly", "SameSite=strict", "Path=/participate/app-study", "Max-Age=86400"):
        assert part.lower() in cookie.lower(), cookie
    assert "secure" not in cookie.lower()  # plain http here: Secure only over https
    state = api.get("/participate/app-study/api/state").json()
    assert state["stage"] == "consent" and state["condition"] in ("A", "B")
    world = state["world"]
    assert world["horizon"] == 4 and world["grid"]["map"] == ["#Q#", "NBQ", "#D#"]
    up = world["actions"].index("Up")
    q_top = world["next"][world["start"]][up]
    assert world["next"][q_top][up] == -1  # the edge above the top quarter: not a move the page offers
    assert {t["term"]: t["value"] for t in world["reward"]["terms"]}["quarter"] == 25  # full observability

    through_practice(api)
    assert post(api, "episodes", episode(1)).json() == {"stage": "demonstrations", "episodes_done": 1}
    assert post(api, "episodes", episode(1)).status_code == 200  # a retry changes nothing
    assert stored(api) == {"sets": 0, "episodes": 1}
    opened_again = api.get("/participate/app-study", params={"PROLIFIC_PID": "p1"})  # a reload
    assert "set-cookie" not in opened_again.headers
    assert api.get("/participate/app-study/api/state").json()["episodes_done"] == 1
    assert post(api, "episodes", episode(2)).json() == {"stage": "completion", "episodes_done": 2}
    with api.db.reading() as session:
        content = session.scalar(select(DemonstrationSetRow.content))
        row = session.scalar(select(ParticipationSession))
    assert content["participant"] == "p1" and content["trajectories"] == [{"actions": P01}] * 2
    assert content["metadata"]["step_times_ms"] == [episode(1)["step_times_ms"]] * 2
    assert content["metadata"]["condition"] == row.condition
    assert content["metadata"]["completion_code"] == row.completion_code and row.batch_id
    done = post(api, "finish", {}).json()
    assert done == {"code": row.completion_code, "url": f"https://app.prolific.com/submissions/complete?cc={done['code']}"}
    results = api.get("/participate/app-study/api/state").json()
    assert results["completion"]["code"] == row.completion_code
    # A finished session takes nothing more.
    assert post(api, "episodes", episode(3)).status_code == 409
    assert post(api, "consent", {"accept": True}).status_code == 409
    assert stored(api) == {"sets": 1, "episodes": 2}
    with api.db.reading() as session:
        assert session_counts(session, row.study_id) == {
            "started": 1, "in_progress": 0, "finished": 1, "abandoned": 0
        }


def test_conditions_are_balanced(api):
    make_study(api, conditions=["A", "B", "C"])
    for i in range(6):
        opened(api, pid=f"c{i}")
    with api.db.reading() as session:
        counts = dict(
            session.execute(
                select(ParticipationSession.condition, func.count()).group_by(ParticipationSession.condition)
            ).all()
        )
    assert counts == {"A": 2, "B": 2, "C": 2}


def test_credentials_are_scoped_to_one_study_and_participant(api):
    make_study(api)
    make_study(api, "other-study")
    opened(api, pid="p1")
    secret = api.cookies.get("prefeval_session")
    # The cookie of app-study, sent (by hand: a browser would not) to other-study's routes.
    api.cookies.clear()
    opened(api, "other-study", pid="p2")
    api.cookies.clear()
    answer = api.get("/participate/other-study/api/state", headers={"cookie": f"prefeval_session={secret}"})
    assert answer.status_code == 403 and "another study" in answer.json()["detail"]
    # Without a cookie, or with a made-up one: 401, and a second opening of p1 gives no credential.
    assert api.get("/participate/app-study/api/state").status_code == 401
    made_up = {"cookie": "prefeval_session=" + "x" * 43}
    assert api.get("/participate/app-study/api/state", headers=made_up).status_code == 401
    again = api.get("/participate/app-study", params={"PROLIFIC_PID": "p1"})  # p1's link, another browser
    assert again.status_code == 409 and "set-cookie" not in again.headers


def test_hostile_posts_are_refused_and_nothing_is_stored(api):
    make_study(api)
    opened(api)
    # Episodes before the demonstrations stage.
    assert post(api, "episodes", episode(1)).status_code == 409
    through_practice(api)
    up = ["Up", "Up", "Down", "Down"]  # the second Up runs into the edge
    answer = post(api, "episodes", episode(1, up))
    assert answer.status_code == 422, answer.text
    assert answer.json()["problems"][0]["episode"] == 1 and answer.json()["problems"][0]["step"] == 2
    answer = post(api, "episodes", episode(1, ["Down", "Jump", "Up", "Up"]))
    assert answer.status_code == 422 and "episode 1, step 2" in answer.json()["detail"], answer.text
    too_long = post(api, "episodes", episode(1, [*P01, "Stay"]))
    assert too_long.status_code == 422 and "episode 1, step 5" in too_long.json()["detail"], too_long.text
    for body in (
        {"episode": 1, "actions": P01},  # no step times
        {"episode": 1, "actions": P01, "step_times_ms": [1, 2, 3, -4]},
        {"episode": 1, "actions": P01, "step_times_ms": [1, 2, 3, 4], "token": "x"},
        {"episode": True, "actions": P01, "step_times_ms": [1, 2, 3, 4]},
        [1, 2, 3],
    ):
        assert post(api, "episodes", body).status_code == 422, body
    assert post(api, "episodes", episode(2)).status_code == 409  # out of order
    oversized = api.post(
        "/participate/app-study/api/episodes", content=b'{"episode": 1, "actions": [' + b'"Up",' * 20000 + b'"Up"]}',
        headers={"content-type": "application/json"},
    )
    assert oversized.status_code == 413
    malformed = api.post(
        "/participate/app-study/api/episodes", content=b'{"episode": 1,', headers={"content-type": "application/json"}
    )
    assert malformed.status_code == 422
    not_json = api.post("/participate/app-study/api/episodes", content=b"episode=1")
    assert not_json.status_code == 415
    assert stored(api) == {"sets": 0, "episodes": 0}


def test_invited_links_open_one_session_each(api):
    from service.participation import create_invites

    make_study(api, mode="invited", id_parameter=None)
    (label, secret), _ = create_invites(api.db, study="app-study", n=2)
    with api.db.reading() as session:
        hashes = set(session.scalars(select(Invite.secret_hash)))
    assert secret not in str(hashes) and len(hashes) == 2  # only hashes are stored
    api.cookies.clear()
    assert api.get("/participate/app-study", params={"invite": "forged"}).status_code == 403
    assert api.get("/participate/app-study").status_code == 400  # no invitation: a page saying so
    assert api.get("/participate/app-study/api/state").status_code == 401
    first = api.get("/participate/app-study", params={"invite": secret})
    assert "set-cookie" in first.headers
    assert api.get("/participate/app-study/api/state").json()["stage"] == "consent"
    assert api.get("/participate/app-study", params={"invite": secret}).status_code == 200  # a reload
    api.cookies.clear()
    used = api.get("/participate/app-study", params={"invite": secret})  # used once: another browser
    assert used.status_code == 409 and "set-cookie" not in used.headers
    with api.db.reading() as session:
        assert session.scalars(select(ParticipationSession.external_id)).all() == [label]


def test_the_researcher_sees_the_link_the_sessions_and_writes_invitations(api, tmp_path):
    from tests.samples import invoke

    make_study(api)
    make_study(api, "by-invitation", mode="invited", id_parameter=None)
    opened(api)
    shown = invoke(api.environ, "study", "show", "app-study", "--base-url", "https://study.example.org")
    assert "https://study.example.org/participate/app-study?PROLIFIC_PID={{%PROLIFIC_PID%}}" in shown.output
    status = invoke(api.environ, "status", "app-study")
    assert "app sessions: started 1, in progress 1, finished 0, abandoned 0" in status.output, status.output
    links = tmp_path / "links.csv"
    with pytest.raises(Conflict, match="open to anyone"):
        invoke(api.environ, "invite", "app-study", "--n", "2", "--out", str(links))
    made = invoke(api.environ, "invite", "by-invitation", "--n", "3", "--out", str(links))
    assert made.exit_code == 0, made.output
    rows = links.read_text().splitlines()
    assert rows[0] == "label,link" and len(rows) == 4 and rows[1].startswith("invite-0001,http://127.0.0.1:8000/")
    secret = rows[2].split("?invite=")[1]
    api.cookies.clear()
    assert "set-cookie" in api.get("/participate/by-invitation", params={"invite": secret}).headers


def comparison_study(api, name: str = "cmp-study", learner: str = "both", **participation) -> None:
    data = study_data(name, **{"practice": False, "demonstrations": 1, "comparisons": 3, **participation})
    data.update(learner=learner, seed_ensemble=1, comparisons={"ensemble": 2, "iterations": 20})  # a quick verdict
    create_study(api.db, parse_study(data, base_dir=THESIS))


def test_the_comparison_stage_goes_with_a_learner_that_reads_comparisons():
    both = {**study_data(comparisons=0), "learner": "both"}
    with pytest.raises(StudyFileError, match="learner is both, which learns from comparisons"):
        parse_study(both, base_dir=THESIS)
    with pytest.raises(StudyFileError, match="learner is both, which learns from demonstrations"):
        parse_study({**study_data(comparisons=2, demonstrations=0), "learner": "both"}, base_dir=THESIS)
    with pytest.raises(StudyFileError, match="both 0"):
        parse_study(study_data(demonstrations=0), base_dir=THESIS)
    only = parse_study({**study_data(comparisons=2, demonstrations=0), "learner": "comparisons"}, base_dir=THESIS)
    assert parse_participation(only.participation).stages == (
        "consent", "instructions", "practice", "comparisons", "completion"
    )


def test_a_participant_answers_the_suggested_questions_and_the_set_carries_them(api):
    from service.suggestions import ranked_pairs

    comparison_study(api)
    opened(api, "cmp-study")
    assert post(api, "consent", {"accept": True}, "cmp-study").json() == {"stage": "instructions"}
    assert post(api, "advance", {"done": "instructions"}, "cmp-study").json() == {"stage": "demonstrations"}
    assert api.get("/participate/cmp-study/api/comparison").status_code == 409  # not yet
    assert post(api, "episodes", episode(1), "cmp-study").json() == {"stage": "comparisons", "episodes_done": 1}
    assert stored(api)["sets"] == 0  # the set waits for the answers
    assert post(api, "comparisons", {"query": 1, "choice": "left", "time_ms": 5}, "cmp-study").status_code == 409
    first = api.get("/participate/cmp-study/api/comparison").json()
    assert api.get("/participate/cmp-study/api/comparison").json() == first  # kept: a reload sees the same
    world = api.get("/participate/cmp-study/api/state").json()["world"]
    assert first["query"] == 1 and first["of"] == 3
    for side in ("left", "right"):  # each side's states follow its actions through the page's world
        states, actions = first[side]["states"], first[side]["actions"]
        assert states[0] == world["start"] and len(states) == len(actions) + 1
        for s, name, t in zip(states, actions, states[1:]):
            assert world["next"][s][world["actions"].index(name)] in (t, -1)
    suggested = ranked_pairs(api.db, study="cmp-study", participant="p1", n=3)["suggestions"]
    pair = {tuple(first[side]["actions"]) for side in ("left", "right")}
    assert pair == {tuple(suggested[0][k]["actions"]) for k in ("a", "b")}

    for body in (
        {"query": 1, "choice": "up", "time_ms": 5},
        {"query": 1, "choice": "left"},
        {"query": 1, "choice": "left", "time_ms": -1},
        {"query": 1, "choice": "left", "time_ms": 5, "preferred": "a"},
        {"query": "1", "choice": "left", "time_ms": 5},
    ):
        assert post(api, "comparisons", body, "cmp-study").status_code == 422, body
    assert post(api, "comparisons", {"query": 2, "choice": "left", "time_ms": 5}, "cmp-study").status_code == 409
    answers = ["left", "equal", "right"]
    shown = []
    for n, choice in enumerate(answers, start=1):
        question = api.get("/participate/cmp-study/api/comparison").json()
        assert question["query"] == n
        shown.append((question["left"]["actions"], question["right"]["actions"]))
        body = {"query": n, "choice": choice, "time_ms": 100 * n}
        assert post(api, "comparisons", body, "cmp-study").json()["comparisons_done"] == n
        if n == 1:
            assert post(api, "comparisons", body, "cmp-study").status_code == 200  # a retry
            other = {**body, "choice": "right"}
            assert post(api, "comparisons", other, "cmp-study").status_code == 409
            assert api.get("/participate/cmp-study/api/state").json()["comparisons_done"] == 1
    assert api.get("/participate/cmp-study/api/state").json()["stage"] == "completion"
    with api.db.reading() as session:
        content = session.scalar(select(DemonstrationSetRow.content))
    assert content["trajectories"] == [{"actions": P01}]
    assert content["comparisons"] == [
        {"a": {"actions": left}, "b": {"actions": right}, "preferred": {"left": "a", "right": "b", "equal": "equal"}[c]}
        for (left, right), c in zip(shown, answers)
    ]
    assert content["metadata"]["comparison_times_ms"] == [100, 200, 300]
    # Finished: no question, no other answer, one set.
    assert api.get("/participate/cmp-study/api/comparison").status_code == 409
    assert post(api, "comparisons", {"query": 3, "choice": "left", "time_ms": 1}, "cmp-study").status_code == 409
    assert post(api, "comparisons", {"query": 4, "choice": "left", "time_ms": 1}, "cmp-study").status_code == 409
    assert stored(api)["sets"] == 1


def test_a_submit_that_fails_after_the_last_episode_goes_in_with_the_retry(api, monkeypatch):
    """The last episode is stored before its set's submit; a submit that fails there (the store
    or the queue away for a moment) leaves the session at its stage, and the page's retry of the
    same episode submits the set, once."""
    import service.submission
    from service.errors import StoreUnavailable

    make_study(api, name="retry-study")
    opened(api, "retry-study")
    through_practice(api, "retry-study")
    assert post(api, "episodes", episode(1), "retry-study").status_code == 200
    real = service.submission.submit_and_publish

    def away(*args, **kwargs):
        raise StoreUnavailable("the database went away for a moment")

    monkeypatch.setattr(service.submission, "submit_and_publish", away)
    assert post(api, "episodes", episode(2), "retry-study").status_code == 503
    assert stored(api) == {"sets": 0, "episodes": 2}
    assert api.get("/participate/retry-study/api/state").json()["stage"] == "demonstrations"
    monkeypatch.setattr(service.submission, "submit_and_publish", real)
    assert post(api, "episodes", episode(2), "retry-study").json() == {"stage": "completion", "episodes_done": 2}
    assert post(api, "episodes", episode(2), "retry-study").json()["stage"] == "completion"  # once more: no second set
    assert stored(api) == {"sets": 1, "episodes": 2}
    assert post(api, "finish", {}, "retry-study").status_code == 200
