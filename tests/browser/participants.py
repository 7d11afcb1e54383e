"""Simulated participants through the study app in a real browser, and the check of what they
left: tests/browser/test_app_participants.py (a few, embedded) and bench/app_latency.py (20,
``prefeval serve`` and two Celery workers) run the same flow. Plain Python, no pytest.

The participants are the thesis's P01 and P02 (tests/samples.THESIS_SETS) and teachers of
``prefeval simulate`` (prefeval.simulation) on the thesis map: each plays its simulated
moves with key presses; in the comparisons study it also answers the page's questions as its
own reward ranks the two trajectories shown (``answer_pairs``), with the arrow and ``=`` keys.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml
from sqlalchemy import func, select

from tests.samples import STUDY_FILE, THESIS, THESIS_SETS

KEYS = {"Up": "ArrowUp", "Down": "ArrowDown", "Left": "ArrowLeft", "Right": "ArrowRight", "Stay": "."}
CHOICE_KEYS = {"left": "ArrowLeft", "right": "ArrowRight", "equal": "="}
DEMOS, COMPARES = "app-demos", "app-compare"
"""The two studies: learner demonstrations (one episode), learner both (one episode, 3 questions)."""
QUESTIONS = 3
SECTION = {"mode": "open", "id_parameter": "PROLIFIC_PID", "consent": "Do you agree?", "instructions": "Play."}


def study_files() -> dict[str, dict[str, Any]]:
    """The two study files' contents (the thesis study, renamed, with a participation section)."""
    base = yaml.safe_load(STUDY_FILE.read_text())
    return {
        DEMOS: {**base, "name": DEMOS, "participation": {**SECTION, "demonstrations": 1}},
        COMPARES: {
            **base, "name": COMPARES, "learner": "both", "seed_ensemble": 1,
            "comparisons": {"ensemble": 3, "iterations": 100},  # a verdict in seconds
            "participation": {**SECTION, "demonstrations": 1, "comparisons": QUESTIONS},
        },
    }


@dataclass
class Participant:
    pid: str
    study: str
    episodes: list[list[str]]
    answer: Callable[[list[str], list[str]], str] | None = None
    """The choice (left | right | equal) on a question's two trajectories' actions."""
    reload_at: int | None = None
    """Reload the page after this many key presses of the first episode (it starts again)."""
    reload_question: bool = False
    """Reload the page at the second question."""
    last_key: float = 0.0
    """time.monotonic() of the last key press."""
    answers: list[tuple[list[str], list[str], str]] | None = None


def participants(n_demos: int, n_compares: int) -> list[Participant]:
    """P01 and P02, then simulated teachers of every kind, in the demonstrations study, and
    optimal and thesis teachers in the comparisons study; every third reloads mid-episode."""
    from prefeval.demonstrations import RawDemonstrationSet, resolve_batch
    from prefeval.environments import build_environment, load_spec
    from prefeval.environments.coinworld import CoinWorldSpec
    from prefeval.simulation import answer_pairs, answer_worlds, parse_teachers, simulate
    from service.participation import world_view

    spec = load_spec(THESIS / "environment.yaml")
    mdp = build_environment(spec)
    view = world_view(spec, mdp, observability="full", known=None)
    entries = [
        {"kind": "optimal", "participants": 8, "demonstrations": 1},
        {"kind": "thesis", "name": "thesis-15", "participants": 8, "demonstrations": 1, "threshold": 15,
         "prefer": ["dime", "quarter", "nickel"]},
        {"kind": "quits", "participants": 4, "demonstrations": 1, "coins": 1},
        {"kind": "boltzmann", "participants": 8, "demonstrations": 1, "rationality": 0.5},
        {"kind": "noisy", "participants": 8, "demonstrations": 1, "mistake_rate": 0.1},
    ]
    teachers = parse_teachers(data=entries)
    sets = simulate(spec=spec, teachers=teachers, seed=7, mdp=mdp).sets
    by_kind: dict[str, list[RawDemonstrationSet]] = {}
    for raw in sets:  # only moves the page offers (a random move into a wall is not one)
        if all(_playable(view, t["actions"]) for t in raw.trajectories):
            by_kind.setdefault(raw.metadata["teacher"], []).append(raw)
    coinworld = CoinWorldSpec.from_dict(dict(spec))

    def answerer(teacher) -> Callable[[list[str], list[str]], str]:
        worlds = answer_worlds(mdp=mdp, teacher=teacher, coinworld=coinworld)

        def answer(left: list[str], right: list[str]) -> str:
            pair = RawDemonstrationSet(participant="q", trajectories=({"actions": left}, {"actions": right}))
            a, b = resolve_batch(mdp=mdp, raw_sets=[pair])[0].trajectories
            choice = answer_pairs(teacher=teacher, worlds=worlds, pairs=[(a, b)], rng=np.random.default_rng(0))[0]
            return {"a": "left", "b": "right", "equal": "equal"}[choice]

        return answer

    demos = [Participant(s["participant"], DEMOS, [t["actions"] for t in s["trajectories"]]) for s in THESIS_SETS[:2]]
    order = ["quits", "thesis", "optimal", "boltzmann", "noisy"]
    i = 0
    while len(demos) < n_demos:
        kind = order[i % len(order)]
        pool = by_kind[kind]
        raw = pool.pop(0)
        demos.append(Participant(raw.participant, DEMOS, [t["actions"] for t in raw.trajectories]))
        i += 1
    compares = []
    for j in range(n_compares):
        kind = ("thesis", "optimal")[j % 2]
        raw = by_kind[kind].pop(0)
        teacher = next(t for t in teachers if t.kind == kind)
        compares.append(Participant(
            raw.participant, COMPARES, [t["actions"] for t in raw.trajectories], answer=answerer(teacher),
            reload_question=j % 2 == 1,
        ))
    chosen = demos[:n_demos] + compares
    for k, p in enumerate(chosen):
        if k % 3 == 0:
            p.reload_at = 2
    return chosen


def _playable(view: dict[str, Any], actions: list[str]) -> bool:
    s = view["start"]
    for name in actions:
        s = view["next"][s][view["actions"].index(name)]
        if s < 0:
            return False
    return True


def play(browser, base: str, p: Participant) -> None:
    """One participant from the link to the completion code, by key presses and clicks."""
    browser.navigate(f"{base}/participate/{p.study}?PROLIFIC_PID={p.pid}")
    browser.wait("document.body.dataset.stage === 'consent'", what=f"{p.pid}: the consent page")
    browser.click("#accept")
    browser.wait("document.body.dataset.stage === 'instructions'", what=f"{p.pid}: the instructions")
    browser.click("#instructions-done")
    for n, actions in enumerate(p.episodes):
        browser.wait(
            f"document.body.dataset.stage === 'demonstrations' && document.body.dataset.episodes === '{n}'",
            what=f"{p.pid}: episode {n + 1}",
        )
        if n == 0 and p.reload_at is not None:
            for action in actions[: p.reload_at]:
                browser.press(KEYS[action])
            browser.reload()  # the episode in progress starts again
            browser.wait(
                "document.body.dataset.stage === 'demonstrations' && document.body.dataset.episodes === '0' "
                "&& document.getElementById('steps').textContent.startsWith('4 ')",
                what=f"{p.pid}: the episode again after a reload",
            )
        for action in actions:
            browser.press(KEYS[action])
            p.last_key = time.monotonic()
    if p.answer is not None:
        p.answers = []
        for q in range(1, QUESTIONS + 1):
            ready = f"document.body.dataset.stage === 'comparisons' && document.body.dataset.query === '{q}'"
            browser.wait(ready, what=f"{p.pid}: question {q}")
            if q == 2 and p.reload_question:
                browser.reload()
                browser.wait(ready, what=f"{p.pid}: question {q} after a reload")
            left, right = (
                json.loads(browser.evaluate(f"JSON.stringify(document.getElementById('moves-{side}').dataset.actions)"))
                for side in ("left", "right")
            )
            choice = p.answer(left.split(",") if left else [], right.split(",") if right else [])
            p.answers.append((left, right, choice))
            browser.press(CHOICE_KEYS[choice])
            p.last_key = time.monotonic()
    browser.wait(
        "document.body.dataset.stage === 'finished' && document.getElementById('code').textContent",
        what=f"{p.pid}: the completion code",
    )


def check(db, chosen: list[Participant]) -> dict[str, Any]:
    """What the participants left, against ``evaluate`` on the sets exported from SQL: one set
    per participant holding the moves pressed (0 lost, 0 duplicated), one evaluation each, its
    verdict and α those of ``evaluate``. Returns the counts."""
    import pytest

    from prefeval.demonstrations import RawDemonstrationSet, resolve_batch
    from prefeval.environments import build_environment, load_spec
    from prefeval.evaluation import EvaluationConfig, evaluate
    from service.store.models import DemonstrationSetRow, EvaluationRow, Study
    from service.store.models import Participant as Row

    spec = load_spec(THESIS / "environment.yaml")
    mdp = build_environment(spec)
    files = study_files()
    counts = {"participants": len(chosen), "sets": 0, "evaluations": 0}
    for study in (DEMOS, COMPARES):
        mine = {p.pid: p for p in chosen if p.study == study}
        if not mine:
            continue
        with db.reading() as session:
            rows = session.execute(
                select(Row.external_id, DemonstrationSetRow.content)
                .join(DemonstrationSetRow, DemonstrationSetRow.participant_id == Row.id)
                .join(Study, Study.id == Row.study_id).where(Study.name == study)
            ).all()
            stored = dict(session.execute(
                select(Row.external_id, EvaluationRow).join(EvaluationRow.participant)
                .join(Study, Study.id == Row.study_id).where(Study.name == study)
            ).all())
            evaluations = session.scalar(
                select(func.count()).select_from(EvaluationRow).join(EvaluationRow.participant)
                .join(Study, Study.id == Row.study_id).where(Study.name == study)
            )
        names = [name for name, _ in rows]
        assert sorted(names) == sorted(mine), f"{study}: sets of {sorted(names)}, participants {sorted(mine)}"
        assert evaluations == len(mine), f"{study}: {evaluations} evaluations of {len(mine)} participants"
        counts["sets"] += len(rows)
        counts["evaluations"] += evaluations
        exported = []
        for name, content in rows:
            p = mine[name]
            assert [t["actions"] for t in content["trajectories"]] == p.episodes, name
            if p.answers is not None:
                key = {"left": "a", "right": "b", "equal": "equal"}
                assert [(c["a"]["actions"], c["b"]["actions"], c["preferred"]) for c in content["comparisons"]] == [
                    (left.split(",") if left else [], right.split(",") if right else [], key[c])
                    for left, right, c in p.answers
                ], name
            exported.append(RawDemonstrationSet(
                participant=name, trajectories=tuple(content["trajectories"]),
                comparisons=tuple(content.get("comparisons", ())), metadata=content.get("metadata", {}),
            ))
        config = EvaluationConfig.from_dict(files[study], study_file=True)
        expected = evaluate(mdp=mdp, demonstrations=resolve_batch(mdp=mdp, raw_sets=exported), config=config, spec=spec)
        for e in expected:
            got = stored[e.participant]
            assert (got.verdict, got.alpha) == (e.verdict, pytest.approx(e.alpha, abs=1e-9)), e.participant
    return counts
