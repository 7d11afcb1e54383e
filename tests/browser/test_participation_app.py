"""The study app in a real browser: the thesis's P01 played with key presses, with a reload in
the middle, through to the completion code; the verdict stored equals ``prefeval evaluate``'s
on the same moves (tests/cli/expected/thesis-evaluate.jsonl, which tests/cli checks). A world
that slips is played the same way, each move a server step."""

from __future__ import annotations

import json

import pytest
import yaml
from sqlalchemy import select

from service.store.models import EvaluationRow, ParticipationSession
from service.studies import create_study, parse_study
from tests.samples import ROOT, STUDY_FILE, THESIS, THESIS_SETS, make_settings, serving

P01 = THESIS_SETS[0]["trajectories"][0]["actions"]
KEYS = {"Up": "ArrowUp", "Down": "ArrowDown", "Left": "ArrowLeft", "Right": "ArrowRight", "Stay": "."}


def test_p01_plays_through_the_page_with_a_reload(browser, tmp_path, templates):
    from service.api import create_app
    from service.store.db import Database

    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=templates.sqlite(tmp_path / "prefeval.db"))
    db = Database(settings)
    data = {**yaml.safe_load(STUDY_FILE.read_text()), "participation": {
        "mode": "open", "id_parameter": "PROLIFIC_PID", "consent": "Do you agree?", "instructions": "Collect coins.",
        "practice": True, "demonstrations": 1, "completion_url": "https://example.org/done?cc={code}",
    }}
    create_study(db, parse_study(data, base_dir=THESIS))
    with serving(create_app(settings)) as base:
        browser.navigate(f"{base}/participate/thesis-sample?PROLIFIC_PID=P01")
        browser.wait("document.body.dataset.stage === 'consent'", what="the consent page")
        browser.click("#accept")
        browser.wait("document.body.dataset.stage === 'instructions'", what="the instructions")
        browser.reload()  # in the middle: the same stage comes back
        browser.wait("document.body.dataset.stage === 'instructions'", what="the instructions after a reload")
        browser.click("#instructions-done")
        browser.wait("document.body.dataset.stage === 'practice'", what="the practice")
        assert browser.evaluate("document.querySelector('[data-action=\"0\"]').disabled") is False
        for action in ("Up", "Up"):  # the second runs into the edge: not taken, said so
            browser.press(KEYS[action])
        assert "not possible" in browser.evaluate("document.getElementById('status').textContent")
        for action in ("Down", "Stay", "Stay"):
            browser.press(KEYS[action])
        browser.wait("document.body.dataset.stage === 'demonstrations'", what="the demonstrations")
        for action in P01:
            browser.press(KEYS[action])
        code = browser.wait(
            "document.body.dataset.stage === 'finished' && document.getElementById('code').textContent",
            what="the completion code",
        )
        assert browser.evaluate("document.getElementById('redirect').href") == f"https://example.org/done?cc={code}"
        browser.reload()  # a finished session shows its code again, and takes nothing more
        assert browser.wait("document.getElementById('code').textContent", what="the code after a reload") == code

    expected = json.loads((ROOT / "tests" / "cli" / "expected" / "thesis-evaluate.jsonl").read_text().splitlines()[0])
    with db.reading() as session:
        row = session.scalar(select(ParticipationSession))
        evaluation = session.scalar(select(EvaluationRow))
        assert evaluation is not None, "the embedded job did not run"
        assert row.completion_code == code and row.finished_at is not None
        assert [e["actions"] for e in row.episodes] == [P01]
        assert (evaluation.verdict, evaluation.alpha, evaluation.preference_case) == (
            expected["verdict"], pytest.approx(expected["alpha"]), expected["preference_case"]
        )
        assert evaluation.participant.external_id == "P01"
        assert evaluation.participant.metadata_["completion_code"] == code
    db.dispose()


def test_a_world_that_slips_is_played_through_the_server_with_a_reload(browser, tmp_path, templates):
    """Each key press is a server step: the page shows where the draw landed, a reload mid-episode
    comes back to the same cell, and the stored episode's states are the server's draws."""
    from service.api import create_app
    from service.store.db import Database
    from tests.service.test_participation_slip import WORLD

    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=templates.sqlite(tmp_path / "prefeval.db"))
    db = Database(settings)
    data = {**yaml.safe_load(STUDY_FILE.read_text()), "environment": WORLD, "participation": {
        "mode": "open", "id_parameter": "PROLIFIC_PID", "consent": "Do you agree?", "instructions": "Collect coins.",
    }}
    create_study(db, parse_study(data, base_dir=THESIS))
    ready = (
        "document.body.dataset.stage !== 'demonstrations' || "
        "[...document.querySelectorAll('#buttons button')].some(b => !b.disabled)"
    )
    where = "document.getElementById('where').textContent + document.getElementById('steps').textContent"
    with serving(create_app(settings)) as base:
        browser.navigate(f"{base}/participate/thesis-sample?PROLIFIC_PID=S01")
        browser.wait("document.body.dataset.stage === 'consent'", what="the consent page")
        browser.click("#accept")
        browser.wait("document.body.dataset.stage === 'instructions'", what="the instructions")
        browser.click("#instructions-done")
        browser.wait("document.body.dataset.stage === 'demonstrations'", what="the demonstrations")
        for press in range(60):  # a move into the edge is not taken: keys until the horizon
            if press == 5:
                before = browser.evaluate(where)
                browser.reload()
                browser.wait("document.body.dataset.stage === 'demonstrations'", what="the episode after a reload")
                assert browser.evaluate(where) == before and "12 steps" not in before
            browser.press(KEYS[("Right", "Down", "Left", "Up")[press % 4]])
            browser.wait(ready, what="the server's answer")
            if browser.evaluate("document.body.dataset.stage") != "demonstrations":
                break
        browser.wait("document.body.dataset.stage === 'finished'", what="the completion page")
    with db.reading() as session:
        row = session.scalar(select(ParticipationSession))
        assert len(row.episodes) == 1 and row.episodes[0]["states"] == row.playing["states"]
        assert len(row.episodes[0]["states"]) == len(row.episodes[0]["actions"]) + 1 <= WORLD["horizon"] + 1
    db.dispose()
