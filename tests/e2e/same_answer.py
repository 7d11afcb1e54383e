"""What every path must agree on: R̂, α and the loss of a participant, bit for bit."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select

from prefeval.demonstrations import RawDemonstrationSet, resolve_batch
from prefeval.environments import build_environment, load_spec
from prefeval.evaluation import EvaluationConfig, evaluate
from tests.samples import THESIS


def in_process(raw_sets: list[RawDemonstrationSet]) -> dict[str, tuple[np.ndarray, float, float]]:
    """participant -> (R̂, α, final loss) from ``evaluate`` on the whole list as one batch: the
    same call ``prefeval evaluate`` makes."""
    spec = load_spec(THESIS / "environment.yaml")
    mdp = build_environment(spec)
    sets = resolve_batch(mdp=mdp, raw_sets=raw_sets)
    return {
        e.participant: (e.learned_reward, e.alpha, e.training_curve.loss[-1])
        for e in evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig(), spec=spec)
    }


def stored(db) -> dict[str, tuple[np.ndarray, float, float]]:
    """participant -> (R̂, α, final loss) as the workers stored them."""
    from service.store.models import EvaluationRow, Participant

    with db.reading() as session:
        rows = session.execute(select(Participant.external_id, EvaluationRow).join(EvaluationRow.participant)).all()
        return {name: (row.learned_reward, row.alpha, row.training_curve["loss"][-1]) for name, row in rows}


def assert_identical(found: dict, expected: dict) -> None:
    assert set(found) == set(expected)
    for participant, (reward, alpha, loss) in expected.items():
        got_reward, got_alpha, got_loss = found[participant]
        assert np.array_equal(got_reward, reward), f"{participant}: R̂ differs by {np.abs(got_reward - reward).max()}"
        assert (got_alpha, got_loss) == (alpha, loss), participant
