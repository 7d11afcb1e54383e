"""Simulated participants through the study app in a real browser (tests/browser/participants.py):
P01, P02 and ``prefeval simulate`` teachers play the thesis map with key presses, two answer
comparison questions in a learner-both study, some reload mid-episode or mid-questions; their
sets in SQL hold exactly the moves and answers given (0 lost, 0 duplicated) and their verdicts
and α equal ``evaluate`` on the exported sets. Embedded mode and 6 participants here;
bench/app_latency.py runs 20 through ``prefeval serve`` and two Celery workers."""

from __future__ import annotations

from service.studies import create_study, parse_study
from tests.browser.participants import check, participants, play, study_files
from tests.samples import THESIS, make_settings, serving


def test_simulated_participants_through_the_app_get_evaluate_s_verdicts(browser, tmp_path, templates):
    from service.api import create_app
    from service.store.db import Database

    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=templates.sqlite(tmp_path / "prefeval.db"))
    db = Database(settings)
    for data in study_files().values():
        create_study(db, parse_study(data, base_dir=THESIS))
    chosen = participants(n_demos=4, n_compares=2)
    assert {p.study for p in chosen if p.answer} == {"app-compare"} and any(p.reload_at for p in chosen)
    with serving(create_app(settings)) as base:
        for p in chosen:
            play(browser, base, p)
    assert check(db, chosen) == {"participants": 6, "sets": 6, "evaluations": 6}
    db.dispose()
