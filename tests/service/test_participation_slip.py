"""The study app in a coin world that slips (service.participation.take_step) through FastAPI's
TestClient: the server draws where each move lands, a retry gets the same draw, a reload
resumes mid-episode, the stored episodes are the ones drawn, and nothing else is taken."""

from __future__ import annotations

import numpy as np
import yaml
from sqlalchemy import select

from prefeval.participation import draw_step
from service.store.models import DemonstrationSetRow, ParticipationSession
from service.studies import build_mdp, create_study, parse_study
from tests.samples import THESIS
from tests.service.test_participation import opened, post, stored, study_data

SLIP = 0.4
# One coin far from the base: random moves rarely end an episode before its horizon.
WORLD = {
    **yaml.safe_load((THESIS / "environment.yaml").read_text()), "grid": ["B....", ".....", "....Q"],
    "coins": {"Q": {"name": "quarter", "value": 25}}, "n_coins": 1, "slip": SLIP, "horizon": 12,
}
EPISODES = 6
SESSION_CALLS = 30
API_SETTINGS = {"PREFEVAL_APP_SESSION_CALLS": str(SESSION_CALLS)}
"""Moves are counted apart from a session's other calls: more of them than this come through."""


def make_study(api, **participation) -> None:
    create_study(api.db, parse_study({**study_data(**participation), "environment": WORLD}, base_dir=THESIS))


def state(api) -> dict:
    return api.get("/participate/app-study/api/state").json()


def step(api, episode: int, n: int, action: str):
    return post(api, "step", {"episode": episode, "step": n, "action": action, "time_ms": 300 + n})


def test_a_slip_world_is_played_step_by_step_by_the_server(api):
    make_study(api, demonstrations=EPISODES)
    mdp = build_mdp(WORLD)
    opened(api)
    post(api, "consent", {"accept": True})
    post(api, "advance", {"done": "instructions"})
    world, play = state(api)["world"], state(api)["play"]
    assert world["server_steps"] and play == {"episode": 0, "states": play["states"], "actions": []}
    names, table = world["actions"], world["next"]
    assert post(api, "episodes", {"episode": 1, "actions": ["Up"], "step_times_ms": [1]}).status_code == 409

    # The practice: a retry gets the same draw; another action for it, or a step ahead, is 409.
    s = play["states"][0]
    first = step(api, 0, 1, "Right")
    assert first.status_code == 200 and first.json()["states"][0] == s
    assert [step(api, 0, 1, "Right").json() for _ in range(3)] == [first.json()] * 3
    assert step(api, 0, 1, "Down").status_code == 409 and step(api, 0, 3, "Right").status_code == 409
    here = first.json()["state"]
    wall = next((a for a in names if table[here][names.index(a)] < 0), None)
    if wall is not None:  # an impossible move from where the slip left the participant
        assert step(api, 0, 2, wall).status_code == 422
    assert state(api)["play"]["states"] == first.json()["states"]  # a reload: the same place
    post(api, "advance", {"done": "practice"})

    rng = np.random.default_rng(7)
    moves = slipped = 0
    for episode in range(1, EPISODES + 1):
        play = state(api)["play"]  # each episode from a reload: its start drawn and kept
        assert play["episode"] == episode and play["actions"] == []
        states = play["states"]
        for n in range(1, mdp.horizon + 1):
            s = states[-1]
            possible = [a for a in range(len(names)) if table[s][a] >= 0 and names[a] != "Stay"]
            a = int(rng.choice(possible))
            answer = step(api, episode, n, names[a]).json()
            states = answer["states"]
            moves, slipped = moves + 1, slipped + (answer["state"] != table[s][a])
            if n == 3 and episode == 1:  # a reload mid-episode resumes at the same state
                assert state(api)["play"]["states"] == states
            if answer["episodes_done"] == episode:
                break
        if episode < EPISODES:
            assert step(api, episode, n, names[a]).json()["state"] == answer["state"]  # a retry of a stored step
    assert answer["stage"] == "completion" and stored(api) == {"sets": 1, "episodes": EPISODES}
    # A move is the intended one unless it slips, and a slip always lands elsewhere: near the world's rate.
    assert moves >= 50 > SESSION_CALLS and abs(slipped / moves - SLIP) < 0.25, (slipped, moves)

    with api.db.reading() as session:
        content = session.scalar(select(DemonstrationSetRow.content))
        row = session.scalar(select(ParticipationSession))
    assert [t["states"] for t in content["trajectories"]] == [e["states"] for e in row.episodes]
    assert content["metadata"]["step_times_ms"] == [e["step_times_ms"] for e in row.episodes]
    for trajectory in content["trajectories"]:
        for s, name, s2 in zip(trajectory["states"], trajectory["actions"], trajectory["states"][1:], strict=False):
            a = names.index(name)
            assert mdp.probabilities[s, a][mdp.successors[s] == s2].sum() > 0


def test_a_whole_episode_the_server_did_not_draw_is_refused(api):
    make_study(api, practice=False, demonstrations=1)
    opened(api)
    post(api, "consent", {"accept": True})
    post(api, "advance", {"done": "instructions"})
    start = state(api)["play"]["states"][0]
    made_up = {"episode": 1, "actions": ["Up", "Down"], "step_times_ms": [1, 2]}
    refused = post(api, "episodes", made_up)
    assert refused.status_code == 422 and "step by step" in refused.json()["detail"]
    with_states = post(api, "episodes", {**made_up, "states": [start, start, start]})
    assert with_states.status_code == 422
    assert stored(api) == {"sets": 0, "episodes": 0}
    assert step(api, 1, 1, "Teleport").status_code == 422 and step(api, 2, 1, "Right").status_code == 409
    assert step(api, 1, 1, "Up").status_code == 422  # from the base, in the corner: the edge
    assert state(api)["play"] == {"episode": 1, "states": [start], "actions": []}  # nothing drawn


def test_the_draws_slip_at_the_worlds_rate_and_never_change():
    mdp = build_mdp(WORLD)
    right = mdp.action_names.index("Right")
    intended = int(mdp.successors[0, np.argmax(mdp.probabilities[0, right])])
    draws = [draw_step(mdp, 11, episode, 1, 0, right) for episode in range(4000)]
    assert abs(np.mean([d != intended for d in draws]) - SLIP) < 0.03
    assert draws[:50] == [draw_step(mdp, 11, episode, 1, 0, right) for episode in range(50)]
